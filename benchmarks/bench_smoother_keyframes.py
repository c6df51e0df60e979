"""The smoother's keyframe policies against the EKF VIO on the same open-loop recordings of the paper's
experiments (landmark camera, default sensors, the IMU corrected with the flight's sim calibration; the
estimators start from the truth at the take-off). Prints JSON: per experiment and seed the ATE over the track
window (every frame's output), the mean position NEES, per-frame CPU (median, p99; keyframes apart) and total
CPU seconds per flight second.

Run: python benchmarks/bench_smoother_keyframes.py [--seeds 0 1] [--exps figure8:2.3 ces:0.9]
       [--config name 'keyframe_flow=6/228.5, window_keyframes=18'] ...
"""
from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimator.ekf import EkfOptions, EkfVio  # noqa: E402
from estimator.smoother import Smoother, SmootherOptions  # noqa: E402
from estimator.types import FeatureFrame, ImuSample  # noqa: E402
from phonepilot.config import FlightConfig  # noqa: E402
from phonepilot.experiments import build_mission  # noqa: E402
from phonepilot.fly import sim_imu_calibration  # noqa: E402
from phonepilot.runner import LockstepFlight  # noqa: E402
from phonepilot.vio_data import intrinsics_of, replay  # noqa: E402
from sim.camera import CameraModel  # noqa: E402
from sim.camera_sources import LandmarkSource  # noqa: E402
from sim.imu import ImuOptions  # noqa: E402
from sim.landmarks import LandmarkCameraOptions  # noqa: E402
from sim.world import build_room  # noqa: E402

EXPS = ["step:0.9", "figure8:0.5", "figure8:0.9", "figure8:1.8", "figure8:2.3", "ces:0.9"]
CONFIGS = {"default": "", "motion": "keyframe_flow=6/228.5, window_keyframes=18"}


def record(exp: str, speed: float, seed: int) -> dict:
    """Fly the experiment's mission on the truth; the phone IMU (calibrated) and the landmark camera's frames."""
    cfg = FlightConfig(experiment=exp, speed=speed, seed=seed)
    mission, model, obs = build_mission(cfg), CameraModel(), []
    flight = LockstepFlight(mission, seed, room_builder=lambda c, s: build_room(c, cfg.room, s),
                            camera_factory=lambda c, room, s: LandmarkSource(room, model, s, LandmarkCameraOptions()),
                            phone_imu=ImuOptions(), on_frame=lambda frame, t_available: obs.append(frame))
    try:
        log = flight.run().log
    finally:
        flight.close()
    cal = sim_imu_calibration(seed)
    return {"log": log, "takeoff": mission.phase_window("takeoff"), "track": mission.phase_window("track"),
            "frames": [FeatureFrame(o.t_capture, o.track_ids, o.uv, model.pixels_to_normalised(o.uv)) for o in obs],
            "imu": [ImuSample(float(t), *cal.apply(a, g))
                    for t, a, g in zip(log["t"], log["imu_accel_b"], log["imu_gyro_b"])]}


class _Timed:
    def __init__(self, est):
        self.est, self.frame_cpu, self.kf, self.imu_cpu = est, [], [], 0.0

    def __getattr__(self, k):
        return getattr(self.est, k)

    def add_imu(self, s):
        t0 = time.process_time()
        self.est.add_imu(s)
        self.imu_cpu += time.process_time() - t0

    def add_frame(self, f):
        n = self.est.health.get("keyframes", 0)
        t0 = time.process_time()
        r = self.est.add_frame(f)
        self.frame_cpu.append(time.process_time() - t0)
        self.kf.append(self.est.health.get("keyframes", 0) > n)
        return r


def evaluate(data: dict, est) -> dict:
    w = _Timed(est)
    out, _ = replay(data, w, data["takeoff"][0])
    t0, t1 = data["track"]
    sel = [(x, tr) for x, tr in out if t0 <= x.t <= t1]
    e = np.array([x.p_w - tr.p_w for x, tr in sel])
    nees = [float(d @ np.linalg.solve(x.R_wb @ x.cov[3:6, 3:6] @ x.R_wb.T, d))
            for x, tr in sel if x.cov is not None for d in [x.p_w - tr.p_w]]
    ms, kf = 1e3 * np.array(w.frame_cpu), np.array(w.kf)
    return {"ate_mm": float(1e3 * np.sqrt(np.mean(np.sum(e ** 2, 1)))),
            "nees_position_mean": float(np.mean(nees)) if nees else None,
            "frame_ms_median": float(np.median(ms)), "frame_ms_p99": float(np.percentile(ms, 99)),
            "keyframe_ms_median": float(np.median(ms[kf])), "keyframe_ms_p99": float(np.percentile(ms[kf], 99)),
            "cpu_s_per_flight_s": float((ms.sum() / 1e3 + w.imu_cpu) / (out[-1][1].t - data["takeoff"][0])),
            "keyframes": int(kf.sum())}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--exps", nargs="+", default=EXPS)
    ap.add_argument("--config", nargs=2, action="append", metavar=("NAME", "KWARGS"))
    a = ap.parse_args()
    configs = dict(a.config) if a.config else CONFIGS
    res: dict = {}
    for spec in a.exps:
        exp, speed = spec.split(":")
        for seed in a.seeds:
            data = record(exp, float(speed), seed)
            row = {"ekf": evaluate(data, EkfVio(EkfOptions(), SmootherOptions().T_bc,
                                                camera=intrinsics_of(CameraModel())))}
            for name, kw in configs.items():
                row[name] = evaluate(data, Smoother(replace(SmootherOptions(), **eval(f"dict({kw})"))))
            res[f"{spec}/seed{seed}"] = row
    summary = {n: float(np.mean([r[n]["ate_mm"] / r["ekf"]["ate_mm"] for r in res.values()]))
               for n in configs}
    print(json.dumps({"runs": res, "mean_ate_ratio_to_ekf": summary}, indent=1))


if __name__ == "__main__":
    main()
