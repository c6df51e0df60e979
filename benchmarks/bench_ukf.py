"""The paper's 200 Hz UKF (estimator/ukf.py): microseconds per IMU sample and per delayed pose update (replay of
about 10 samples), median and p99, each the median of 3 runs. Prints JSON.

Run: cd /work/main && PYTHONPATH=. python benchmarks/bench_ukf.py [--samples 6000]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from control import so3
from estimator.types import ImuSample, NavEstimate
from estimator.ukf import Ukf, UkfOptions


def one_run(options: UkfOptions, n: int, seed: int) -> dict[str, float]:
    """Hover-like synthetic IMU at 200 Hz and a pose 50 ms old every 7 samples (a 30 Hz VIO): per-call times."""
    rng = np.random.default_rng(seed)
    dt = 0.005
    acc = np.array([0.0, 0.0, -9.81]) + 0.3 * rng.standard_normal((n, 3))
    gyr = 0.2 * rng.standard_normal((n, 3))
    samples = [ImuSample(k * dt, acc[k], gyr[k]) for k in range(n)]
    ukf = Ukf(options)
    ukf.initialize(NavEstimate(0.0, np.eye(3), np.zeros(3), np.zeros(3)))
    history = [ukf.latest]
    per_imu, per_pose = [], []
    for k in range(1, n):
        t0 = time.perf_counter()
        history.append(ukf.add_imu(samples[k]))
        per_imu.append(time.perf_counter() - t0)
        if k % 7 == 0 and k > 10:  # a pose captured 10 samples (50 ms) ago, near the filter's own estimate
            h = history[k - 10]
            pose = NavEstimate(h.t, h.R_wb @ so3.exp(0.005 * rng.standard_normal(3)),
                               h.p_w + 0.01 * rng.standard_normal(3), h.v_w)
            t0 = time.perf_counter()
            ukf.add_pose(pose)
            per_pose.append(time.perf_counter() - t0)
    us = 1e6
    return {"imu_us_median": us * statistics.median(per_imu), "imu_us_p99": us * float(np.percentile(per_imu, 99)),
            "pose_us_median": us * statistics.median(per_pose),
            "pose_us_p99": us * float(np.percentile(per_pose, 99))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--samples", type=int, default=6000, help="IMU samples per run (default 6000, 30 s)")
    n = ap.parse_args().samples
    out = {"samples_per_run": n, "runs": 3, "replayed_samples_per_pose": 10}
    for name, opts in (("gyro_bias_state (n=15, default)", UkfOptions()),
                       ("paper_state (n=12)", UkfOptions(estimate_gyro_bias=False)),
                       ("naive_no_replay (n=15)", UkfOptions(replay=False))):
        runs = [one_run(opts, n, seed) for seed in range(3)]
        out[name] = {k: round(statistics.median(r[k] for r in runs), 1) for k in runs[0]}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
