"""Realtime factor of whole lockstep flights (sim seconds per wall second), median over repeats. Prints JSON.

Run: python benchmarks/bench_flight.py [--speed 0.9] [--repeats 3] [--camera landmarks render]
                                      [--estimator truth|smoother]
(truth: issue 2's loop alone; smoother: issue 3's VIO in the loop. The flight's time excludes the batch reference,
which runs afterwards in the metrics.)
"""
from __future__ import annotations

import argparse
import json
import os
import statistics

from phonepilot.config import FlightConfig
from phonepilot.fly import run_flight


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--speed", type=float, default=0.9)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--camera", nargs="+", default=["landmarks", "render"])
    ap.add_argument("--estimator", default="truth", choices=["truth", "smoother"])
    args = ap.parse_args()
    out = {"experiment": "figure8", "speed": args.speed, "estimator": args.estimator, "cpu_count": os.cpu_count(),
           "load_avg_1min": os.getloadavg()[0]}
    for camera in args.camera:
        rtf, wall, sim = [], [], 0.0
        for r in range(args.repeats):
            _, result, _, _, _ = run_flight(FlightConfig(experiment="figure8", speed=args.speed, camera=camera,
                                                         seed=r, estimator=args.estimator))
            rtf.append(result.sim_duration_s / result.wall_s)
            wall.append(result.wall_s)
            sim = result.sim_duration_s
        out[camera] = {"realtime_factor_median": statistics.median(rtf), "realtime_factors": rtf,
                       "wall_s_median": statistics.median(wall), "sim_s": sim}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
