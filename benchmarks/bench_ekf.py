"""The EKF VIO baseline (estimator/ekf/): CPU ms per camera frame and accuracy on lockstep figure-8s (0.9 m/s by
default, default phone IMU, 0.5 px landmark camera), from the pad at 2.9 s to the end of the recording. Prints JSON.

Each seed's recording is replayed as a flight feeds its backend: the IMU up to each frame's time + 20 ms, then
the frame; the filter starts from the truth at 2.9 s with the biases a static initialisation reads on the pad
(gyro mean, accel excess over g along gravity; phonepilot/estimators.py). --calibrated applies the flight's
one-time IMU calibration (phonepilot.fly.sim_imu_calibration, 0.1 % residual) to every sample first.

BLAS runs single-threaded unless OPENBLAS_NUM_THREADS is set: on this two-core machine a second BLAS thread
only spins on the filter's small matrices and doubles process_time without making it faster.

Run: python benchmarks/bench_ekf.py [--seeds 0 1 2] [--duration 40] [--speed 0.9] [--calibrated]
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from control import so3  # noqa: E402
from estimator.ekf import EkfOptions, EkfVio  # noqa: E402
from estimator.smoother_options import SmootherOptions  # noqa: E402
from estimator.types import ImuSample, NavEstimate  # noqa: E402
from evaluation.flight_metrics import nees as position_nees, position_covariance_world  # noqa: E402
from phonepilot.vio_data import fly, intrinsics_of, truth  # noqa: E402
from sim.camera import CameraModel  # noqa: E402


def static_start(imu, log, k0: int) -> NavEstimate:
    """Truth at sample k0 with the pad's static bias estimates (the first 0.1 s skipped)."""
    acc = np.mean([s.accel_b for s in imu[20:k0 + 1]], axis=0)
    b_g = np.mean([s.gyro_b for s in imu[20:k0 + 1]], axis=0)
    tr = truth(log, float(log["t"][k0]))
    return NavEstimate(tr.t, tr.R_wb, tr.p_w, tr.v_w, acc / np.linalg.norm(acc) * (np.linalg.norm(acc) - 9.81), b_g)


def run(data: dict, options: EkfOptions, t_start: float) -> dict:
    log, imu = data["log"], data["imu"]
    ekf = EkfVio(options, SmootherOptions().T_bc, intrinsics_of(CameraModel()))
    k0 = int(round(t_start * 200))
    for s in imu[:k0 + 1]:
        ekf.add_imu(s)
    ekf.initialize(static_start(imu, log, k0))
    ki, cpu, wall, out = k0 + 1, [], [], []
    for fr in data["frames"]:
        if fr.t <= log["t"][k0]:
            continue
        while ki < len(imu) and imu[ki].t <= fr.t + 0.02:
            ekf.add_imu(imu[ki])
            ki += 1
        c0, w0 = time.process_time(), time.perf_counter()
        est = ekf.add_frame(fr)
        cpu.append(1e3 * (time.process_time() - c0))
        wall.append(1e3 * (time.perf_counter() - w0))
        out.append((est, truth(log, fr.t)))
    e = np.array([a.p_w - b.p_w for a, b in out])
    P_w = position_covariance_world(np.array([a.R_wb for a, _ in out]), np.array([a.cov for a, _ in out]))
    n = position_nees(e, P_w)
    ang = np.degrees([so3.angle_between(a.R_wb, b.R_wb) for a, b in out])
    h = ekf.health
    return {"frames": len(out), "t_end_s": float(out[-1][0].t),
            "position_rmse_m": dict(zip("xyz", np.sqrt(np.mean(e ** 2, axis=0)).round(4).tolist())),
            "position_max_error_m": round(float(np.linalg.norm(e, axis=1).max()), 4),
            "orientation_rms_deg": round(float(np.sqrt(np.mean(ang ** 2))), 3),
            "nees_position_mean": round(float(n.mean()), 2),
            "frame_cpu_ms": {"median": round(float(np.median(cpu)), 2),
                             "p95": round(float(np.percentile(cpu, 95)), 2), "max": round(float(np.max(cpu)), 2)},
            "frame_wall_ms_median": round(float(np.median(wall)), 2),
            "health": {k: h[k] for k in ("n_msckf_total", "slam_initialized", "rejected", "update_failures")}}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--duration", type=float, default=40.0, help="recording length [s]")
    ap.add_argument("--start", type=float, default=2.9, help="filter start [s] (on the pad before 3 s)")
    ap.add_argument("--speed", type=float, default=0.9, help="figure-8 peak speed [m/s]")
    ap.add_argument("--calibrated", action="store_true", help="apply the flight's IMU calibration")
    ap.add_argument("--max-clones", type=int, default=EkfOptions().max_clones)
    ap.add_argument("--max-slam", type=int, default=EkfOptions().max_slam)
    ap.add_argument("--iekf", type=int, default=EkfOptions().iekf_iterations, help="iterations per update")
    args = ap.parse_args()
    opts = replace(EkfOptions(), max_clones=args.max_clones, max_slam=args.max_slam, iekf_iterations=args.iekf,
                   slam_min_obs=min(args.max_clones, EkfOptions().slam_min_obs))
    res = {"speed_mps": args.speed, "duration_s": args.duration, "start_s": args.start,
           "calibrated": args.calibrated,
           "options": {"max_clones": opts.max_clones, "max_slam": opts.max_slam,
                       "iekf_iterations": opts.iekf_iterations},
           "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"), "seeds": {}}
    for seed in args.seeds:
        data = fly(False, args.duration, seed=seed, speed=args.speed)
        if args.calibrated:
            from phonepilot.fly import sim_imu_calibration
            cal = sim_imu_calibration(seed)
            data = dict(data, imu=[ImuSample(s.t, *cal.apply(s.accel_b, s.gyro_b)) for s in data["imu"]])
        res["seeds"][str(seed)] = run(data, opts, args.start)
    s = list(res["seeds"].values())
    res["summary"] = {"worst_axis_rmse_m": max(max(r["position_rmse_m"].values()) for r in s),
                      "nees_position_mean": [r["nees_position_mean"] for r in s],
                      "frame_cpu_ms_median": [r["frame_cpu_ms"]["median"] for r in s]}
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
