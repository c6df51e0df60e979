"""The 200 Hz preintegration front: microseconds per IMU sample and per re-anchor (medians). Prints JSON.

Run: python benchmarks/bench_front.py
"""
from __future__ import annotations

import json
import statistics
import time

import numpy as np

from estimator.front import PreintegrationFront
from estimator.types import ImuSample, NavEstimate


def main() -> None:
    rng = np.random.default_rng(0)
    n = 20000
    acc = np.array([0.0, 0.0, -9.81]) + 0.3 * rng.standard_normal((n, 3))
    gyr = 0.5 * rng.standard_normal((n, 3))
    samples = [ImuSample(k * 0.005, acc[k], gyr[k]) for k in range(n)]
    front = PreintegrationFront()
    front.add_imu(samples[0])
    front.set_anchor(NavEstimate(0.0, np.eye(3), np.zeros(3), np.zeros(3)))
    per_sample, per_anchor = [], []
    for k in range(1, n):
        t0 = time.perf_counter()
        front.add_imu(samples[k])
        per_sample.append(time.perf_counter() - t0)
        if k % 7 == 0 and k > 10:  # a 30 Hz backend result 50 ms old
            a = samples[k - 10]
            t0 = time.perf_counter()
            front.set_anchor(NavEstimate(a.t, np.eye(3), np.zeros(3), np.zeros(3)))
            per_anchor.append(time.perf_counter() - t0)
    print(json.dumps({"front_us_per_imu_sample_median": 1e6 * statistics.median(per_sample),
                      "front_us_per_imu_sample_p99": 1e6 * float(np.percentile(per_sample, 99)),
                      "reanchor_us_median (10 samples re-integrated)": 1e6 * statistics.median(per_anchor)},
                     indent=2))


if __name__ == "__main__":
    main()
