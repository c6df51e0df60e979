"""The VIO smoother: ms per keyframe update (covariance included) and per camera frame, on a lockstep
figure-8 (0.9 m/s by default, default phone IMU, 0.5 px landmark camera), from the ground at 2.9 s to 28 s. Prints JSON.

With --extrinsic and/or --time-offset the same recording is run twice, the calibration options off and on, and
both results print side by side ("off", "on"), with the calibration estimates of the "on" run. --wrong-extrinsic
DEG MM starts both runs from a T_bc off by DEG (about (1, 1, 1)/sqrt(3) in the body) and MM (along (1, -1, 1)/sqrt(3));
--inject-time-offset S shifts every frame stamp by -S (t_imu = t_camera + S).

--repeat N runs each configuration N times (default 3) and reports the medians over the runs; --config NAME KWARGS
(SmootherOptions fields, repeatable) adds configurations beside the default, run interleaved with it in the same
process, with their ratios to the default ("configs"). BLAS runs single-threaded, as in a flight (phonepilot sets it).

Run: python benchmarks/bench_smoother.py [--keyframe-every K] [--extrinsic] [--time-offset] [--repeat N]
       [--config NAME 'relinearize_threshold=0.1']
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import phonepilot  # noqa: E402,F401  (before numpy: it pins BLAS to one thread, as in a flight)
import numpy as np  # noqa: E402

from control import so3  # noqa: E402
from estimator.smoother import Smoother, SmootherOptions  # noqa: E402
from evaluation.flight_metrics import nees as position_nees, position_covariance_world  # noqa: E402
from estimator.smoother_smart import SmartSmoother  # noqa: E402
from phonepilot.vio_data import fly, perturbed_T_bc, shift_frames, truth  # noqa: E402



def position_rmse(out) -> np.ndarray:
    """Per-axis RMSE (3,) [m] of (estimate, truth) pairs."""
    e = np.array([est.p_w - tru.p_w for est, tru in out])
    return np.sqrt(np.mean(e ** 2, axis=0))


def run(data: dict, sm: Smoother) -> dict:
    """Replay the recording into the smoother from 2.9 s; timings (CPU), accuracy, NEES."""
    log, imu = data["log"], data["imu"]
    k0 = int(round(2.9 * 200))
    for s in imu[:k0 + 1]:
        sm.add_imu(s)
    sm.initialize(truth(log, float(log["t"][k0])))
    ki, kf_ms, frame_ms, out = k0 + 1, [], [], []
    cpu0 = time.process_time()
    for fr in data["frames"]:
        if fr.t <= log["t"][k0]:
            continue
        while ki < len(imu) and imu[ki].t <= fr.t + 0.02:
            sm.add_imu(imu[ki])
            ki += 1
        n_kf = sm.health["keyframes"] + sm.health["resets"]
        c0 = time.process_time()
        est = sm.add_frame(fr)
        dt = 1e3 * (time.process_time() - c0)
        frame_ms.append(dt)
        if sm.health["keyframes"] + sm.health["resets"] > n_kf:
            kf_ms.append(dt)
        out.append((est, truth(log, fr.t)))
    cpu = time.process_time() - cpu0
    rmse = position_rmse(out)
    kf = [(est, tru) for est, tru in out if est.cov is not None]  # position NEES at the keyframes
    nees = position_nees(np.array([e.p_w - t.p_w for e, t in kf]).reshape(-1, 3), position_covariance_world(
        np.array([e.R_wb for e, _ in kf]).reshape(-1, 3, 3), np.array([e.cov for e, _ in kf]).reshape(-1, 9, 9)))
    res = {
        "backend_keyframe_ms": {"median": float(np.median(kf_ms)), "p99": float(np.percentile(kf_ms, 99))},
        "backend_ms_per_frame_mean": float(np.mean(frame_ms)),
        "keyframes": len(kf_ms), "frames": len(frame_ms), "cpu_s": cpu,
        "position_rmse_m": dict(zip("xyz", rmse.round(4).tolist())),
        "resets": sm.health["resets"],
        "nees_position_mean": float(np.mean(nees)) if len(nees) else None,
    }
    if "calibration" in sm.health:
        c = sm.calibration()
        res["calibration"] = {"T_bc": c.T_bc.tolist(), "t_d_s": c.t_d,
                              "T_bc_sigma": None if c.T_bc_sigma is None else c.T_bc_sigma.round(5).tolist(),
                              "t_d_sigma_s": c.t_d_sigma}
    return res


def median_of_runs(runs: list[dict]) -> dict:
    """One result of repeated runs of one configuration: the timings are the medians over the runs (each
    run's keyframe median, p99, per-frame mean); accuracy and the rest come from the first run (the runs are
    deterministic)."""
    out = dict(runs[0])
    out["backend_keyframe_ms"] = {q: float(np.median([r["backend_keyframe_ms"][q] for r in runs]))
                                  for q in ("median", "p99")}
    out["backend_ms_per_frame_mean"] = float(np.median([r["backend_ms_per_frame_mean"] for r in runs]))
    out["cpu_s"] = float(np.median([r["cpu_s"] for r in runs]))
    out["keyframe_median_ms_per_run"] = [round(r["backend_keyframe_ms"]["median"], 2) for r in runs]
    return out


def calibration_errors(T_true: np.ndarray, t_d_true: float, res: dict) -> dict:
    """Rotation [deg], translation [mm] and time offset [ms] errors of a run's calibration estimates."""
    c = res.get("calibration")
    if c is None:
        return {"T_bc_rotation_error_deg": None, "T_bc_translation_error_mm": None, "t_d_error_ms": None}
    T = np.array(c["T_bc"])
    return {"T_bc_rotation_error_deg": float(np.degrees(so3.angle_between(T[:3, :3], T_true[:3, :3]))),
            "T_bc_translation_error_mm": float(1e3 * np.linalg.norm(T[:3, 3] - T_true[:3, 3])),
            "t_d_error_ms": float(1e3 * (c["t_d_s"] - t_d_true))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--keyframe-every", type=int, default=SmootherOptions().keyframe_every)
    ap.add_argument("--window-s", type=float, default=SmootherOptions().window_s)
    ap.add_argument("--no-covariance", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--smart", action="store_true", help="smart projection factors instead of landmarks")
    ap.add_argument("--speed", type=float, default=0.9, help="figure-8 peak speed [m/s]")
    ap.add_argument("--extrinsic", action="store_true", help="also run with estimate_extrinsic on")
    ap.add_argument("--time-offset", action="store_true", help="also run with estimate_time_offset on")
    ap.add_argument("--wrong-extrinsic", type=float, nargs=2, default=(0.0, 0.0), metavar=("DEG", "MM"))
    ap.add_argument("--inject-time-offset", type=float, default=0.0, metavar="S")
    ap.add_argument("--repeat", type=int, default=3, help="runs per configuration (timings: median over them)")
    ap.add_argument("--config", nargs=2, action="append", metavar=("NAME", "KWARGS"),
                    help="a SmootherOptions variant run beside the default, e.g. thr 'relinearize_threshold=0.1'")
    args = ap.parse_args()
    data = fly(False, 28.0, seed=args.seed, speed=args.speed)
    opts = replace(SmootherOptions(), keyframe_every=args.keyframe_every, window_s=args.window_s,
                   covariance=not args.no_covariance)
    T_true = opts.T_bc
    opts = replace(opts, T_bc=perturbed_T_bc(T_true, *args.wrong_extrinsic))
    if args.inject_time_offset:
        data = shift_frames(data, args.inject_time_offset)
    head = {"vision": "smart" if args.smart else "landmarks", "seed": args.seed, "speed_mps": args.speed,
            "keyframe_every": opts.keyframe_every, "window_s": opts.window_s, "covariance": opts.covariance}
    if args.extrinsic or args.time_offset:
        on = replace(opts, estimate_extrinsic=args.extrinsic, estimate_time_offset=args.time_offset)
        head.update(wrong_extrinsic_deg_mm=list(args.wrong_extrinsic), injected_time_offset_s=args.inject_time_offset,
                    off=run(data, Smoother(opts)), on=run(data, Smoother(on)))
        head["on"].update(calibration_errors(T_true, args.inject_time_offset, head["on"]))
        print(json.dumps(head, indent=1))
        return
    configs = {"default": opts}
    for name, kw in args.config or []:
        configs[name] = replace(opts, **eval(f"dict({kw})"))
    runs: dict[str, list[dict]] = {n: [] for n in configs}
    for _ in range(args.repeat):  # interleaved, so that a slow spell of the machine hits every configuration
        for name, o in configs.items():
            runs[name].append(run(data, SmartSmoother(o) if args.smart else Smoother(o)))
    out = {n: median_of_runs(r) for n, r in runs.items()}
    head["repeat"] = args.repeat
    if len(configs) == 1:
        print(json.dumps({**head, **out["default"]}, indent=1))
        return
    base = out["default"]["backend_keyframe_ms"]
    for n, r in out.items():
        r["keyframe_median_ratio_to_default"] = r["backend_keyframe_ms"]["median"] / base["median"]
        r["keyframe_p99_ratio_to_default"] = r["backend_keyframe_ms"]["p99"] / base["p99"]
    print(json.dumps({**head, "configs": out}, indent=1))


if __name__ == "__main__":
    main()
