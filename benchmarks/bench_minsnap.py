"""Benchmark of control.minsnap on the figure-8: QP solve, time allocation, sampling. Prints JSON (medians).

Run: python benchmarks/bench_minsnap.py [--repeats 50]
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import numpy as np

from control import minsnap, trajectories


def _median_ms(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    W = trajectories.figure8_waypoints()
    track, limits = trajectories.figure8_track(2.3)
    times = track.times
    out: dict = {"segments": int(track.n_segments), "variables": int(4 * 8 * track.n_segments)}
    for solver in ("proxqp", "qrqp"):
        minsnap.minimum_snap(W, times, solver=solver)  # builds and caches the solver
        out[f"qp_solve_ms_median_{solver}"] = _median_ms(lambda: minsnap.minimum_snap(W, times, solver=solver),
                                                         args.repeats)
    rel = trajectories._figure8_relative_times()
    out["time_allocation_ms_median"] = _median_ms(
        lambda: minsnap.allocate_times(W, limits, relative_times=rel, exact_speed=True), max(5, args.repeats // 5))
    out["time_allocation_balanced15_ms_median"] = _median_ms(
        lambda: minsnap.allocate_times(W, minsnap.Limits(1.0, 100.0, math.radians(80.0)), exact_speed=True,
                                       balance_iters=15), 3)
    out["trajectory_maxima_ms_median"] = _median_ms(lambda: minsnap.trajectory_maxima(track), args.repeats)
    mission = trajectories.figure8(2.3)
    rng = np.random.default_rng(0)
    ts = rng.uniform(0.0, mission.duration, 20000).tolist()
    t0 = time.perf_counter()
    for t in ts:
        track.sample(t * track.duration / mission.duration)
    out["poly_sample_us_mean"] = 1e6 * (time.perf_counter() - t0) / len(ts)
    t0 = time.perf_counter()
    for t in ts:
        mission.sample(t)
    out["mission_sample_us_mean"] = 1e6 * (time.perf_counter() - t0) / len(ts)
    grid = np.linspace(0.0, mission.duration, 10000)
    out["mission_sample_many_10k_ms"] = _median_ms(lambda: mission.sample_many(grid), 10)
    fig8 = {}
    for v in (0.5, 0.9, 1.8, 2.3):
        m = trajectories.figure8(v)
        fig8[str(v)] = {"peak_speed": m.metadata["peak_speed_mps"], "peak_acc": m.metadata["peak_acc_mps2"],
                        "peak_tilt_deg": m.metadata["peak_tilt_deg"], "track_s": m.metadata["track_duration_s"],
                        "mission_s": m.duration}
    out["figure8"] = fig8
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
