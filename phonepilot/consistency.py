"""Consistency of the VIO covariance: the position NEES of the backend's estimates over seeds.

``python -m phonepilot.consistency --seeds 10 [--experiment figure8 --speed 0.9] [--jobs 2] [--estimator ekf]``
flies the experiment closed loop on the smoother (or the EKF VIO + UKF; landmark camera) for seeds 0 .. n-1, takes each flight's mean position
NEES (estimation.vio.nees_position_mean of :func:`phonepilot.fly.compute_metrics`: keyframes of the tracking
phase, covariance rotated into the world, against the simulator's truth) and prints JSON: the per-seed means,
their average, and the two-sided 95 % band of chi-square(3 n) / n, the band of an average of n independent
chi-square(3) values (issue 3, "Consistency": about 1.7 to 4.7 for n = 10). Exit status 0 when the average lies
inside the band, 1 when it does not (or a flight gave no NEES), 2 on bad arguments.
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

from scipy.stats import chi2

from phonepilot.config import EXPERIMENTS, ConfigError, FlightConfig

DOF = 3  # position


def nees_band(n_runs: int, level: float = 0.95, dof: int = DOF) -> tuple[float, float]:
    """Two-sided ``level`` band of the average of n_runs independent chi-square(dof) values:
    chi2.ppf((1 -+ level) / 2, dof n) / n."""
    if n_runs < 1:
        raise ValueError(f"need at least one run for a NEES band, got {n_runs}")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    a = 0.5 * (1.0 - level)
    return float(chi2.ppf(a, dof * n_runs) / n_runs), float(chi2.ppf(1.0 - a, dof * n_runs) / n_runs)


def seed_nees(experiment: str, speed: float, seed: int, estimator: str = "smoother") -> dict[str, Any]:
    """Fly one seed (the estimator's pipeline, landmark camera, no graph recording) and return its NEES
    summary."""
    from phonepilot.fly import compute_metrics, run_flight
    config = FlightConfig(experiment=experiment, speed=speed, estimator=estimator, camera="landmarks",
                          seed=seed).validate()
    mission, result, _, _, _ = run_flight(config, record_graph=False)
    m = compute_metrics(config, mission, result)
    vio = (m.get("estimation") or {}).get("vio") or {}
    return {"seed": seed, "status": m["status"], "nees_position_mean": vio.get("nees_position_mean"),
            "nees_samples": vio.get("nees_samples", 0), "ate_m": vio.get("ate_m"),
            "position_rmse_m": vio.get("position_rmse_m")}


def consistency(seeds: Sequence[int], experiment: str = "figure8", speed: float = 0.9, jobs: int = 1,
                level: float = 0.95, estimator: str = "smoother") -> dict[str, Any]:
    """Fly every seed and compare the average of the per-seed mean position NEES with the chi-square band
    for len(seeds) runs. ``inside`` is true only when every flight gave a NEES and the average is in the band."""
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("no seeds to fly")
    if jobs > 1:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as ex:
            runs = list(ex.map(seed_nees, [experiment] * len(seeds), [speed] * len(seeds), seeds,
                               [estimator] * len(seeds)))
    else:
        runs = [seed_nees(experiment, speed, s, estimator) for s in seeds]
    values = [r["nees_position_mean"] for r in runs if r["nees_position_mean"] is not None]
    lo, hi = nees_band(len(seeds), level)
    avg = float(sum(values) / len(values)) if values else None
    missing = [r["seed"] for r in runs if r["nees_position_mean"] is None]
    return {"experiment": experiment, "speed": speed if experiment != "step" else None, "estimator": estimator,
            "camera": "landmarks", "seeds": seeds, "per_seed": runs,
            "nees_position_mean_per_seed": [r["nees_position_mean"] for r in runs],
            "nees_position_mean": avg, "level": level, "chi2_dof": DOF * len(seeds), "band": [lo, hi],
            "seeds_without_nees": missing,
            "inside": bool(avg is not None and not missing and lo <= avg <= hi)}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m phonepilot.consistency", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=10, help="number of seeds, 0 .. n-1 (default 10)")
    p.add_argument("--first-seed", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--experiment", choices=EXPERIMENTS, default="figure8", help="default figure8")
    p.add_argument("--speed", type=float, default=0.9, help="peak speed [m/s] (default 0.9; step ignores it)")
    p.add_argument("--jobs", type=int, default=1, help="flights in parallel (processes; default 1)")
    p.add_argument("--estimator", choices=("smoother", "ekf"), default="smoother",
                   help="the pipeline: smoother (default) or ekf (the paper's EKF VIO + UKF)")
    a = p.parse_args(argv)
    if a.seeds < 1 or a.first_seed < 0 or a.jobs < 1:
        p.error("--seeds and --jobs must be >= 1, --first-seed >= 0")
    if not math.isfinite(a.speed):
        p.error("--speed must be finite")
    try:
        FlightConfig(experiment=a.experiment, speed=a.speed, estimator=a.estimator, camera="landmarks").validate()
    except ConfigError as e:
        p.error(str(e))
    out = consistency(range(a.first_seed, a.first_seed + a.seeds), a.experiment, a.speed, a.jobs,
                      estimator=a.estimator)
    print(json.dumps(out, indent=2))
    return 0 if out["inside"] else 1


if __name__ == "__main__":
    sys.exit(main())
