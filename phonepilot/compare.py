"""``phonepilot compare``: the paper's experiments flown by each estimation pipeline on the same seeds (so on the
same sensor streams), through the resumable runner of phonepilot/jobs.py, then one comparison report."""
from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Sequence

from evaluation.atomic import atomic_write_text
from phonepilot.config import ESTIMATORS, ConfigError, FlightConfig
from phonepilot.jobs import FlightJob, print_progress, run_jobs

SUITES: dict[str, tuple[tuple[str, float | None], ...]] = {
    # the paper's Sec. V: the step response, the figure-8 at its four peak speeds, the CES demonstration
    "paper": (("step", None), ("figure8", 0.5), ("figure8", 0.9), ("figure8", 1.8), ("figure8", 2.3),
              ("ces", None)),
    # a quick look (tests, a first try): one figure-8
    "quick": (("figure8", 0.9),),
}
DEFAULT_PIPELINES = ("ekf", "smoother")


def suite_jobs(suite: str, seeds: Sequence[int], pipelines: Sequence[str], camera: str,
               bias_sweep_deg: float | None = None) -> list[FlightJob]:
    """One job per (experiment, speed, seed, pipeline) of the suite, seeds outermost; bias_sweep_deg: the
    missions' (None: FlightConfig's default)."""
    if suite not in SUITES:
        raise ConfigError(f"unknown suite {suite!r}; choose one of {', '.join(SUITES)}")
    for p in pipelines:
        if p not in ESTIMATORS:
            raise ConfigError(f"unknown pipeline {p!r}; choose from {', '.join(ESTIMATORS)}")
    if not seeds:
        raise ConfigError("no seeds given")
    jobs = []
    for seed in seeds:
        for experiment, speed in SUITES[suite]:
            for p in pipelines:
                c = FlightConfig(experiment=experiment, estimator=p, camera=camera, seed=seed)
                if bias_sweep_deg is not None:
                    c = replace(c, bias_sweep_deg=bias_sweep_deg)
                if speed is not None:
                    c = replace(c, speed=speed)
                jobs.append(FlightJob.of(c))
    return jobs


def parse_seeds(text: str) -> list[int]:
    """"0,1,2" or "0-9" (or a mix: "0-2,7") -> sorted unique seeds."""
    out: set[int] = set()
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part:
                a, b = part.split("-", 1)
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                out.update(range(lo, hi + 1))
            elif part:
                out.add(int(part))
    except ValueError:
        raise ConfigError(f"seeds must look like 0,1,2 or 0-9, got {text!r}") from None
    if not out or min(out) < 0:
        raise ConfigError(f"seeds must be non-negative integers, got {text!r}")
    return sorted(out)


def run_compare(suite: str, seeds: Sequence[int], out: Path, pipelines: Sequence[str] = DEFAULT_PIPELINES,
                camera: str = "landmarks", workers: int | None = None, batch: bool = False,
                quiet: bool = False, bias_sweep_deg: float | None = None) -> dict:
    """Fly what is not flown yet under ``out``, then write out/comparison.json and out/report.html."""
    from evaluation.comparison_report import write_comparison
    jobs = suite_jobs(suite, seeds, pipelines, camera, bias_sweep_deg)
    if workers is None:  # a rendered flight keeps two render processes busy beside its own
        cores = os.cpu_count() or 1
        workers = max(1, min(len(jobs), cores if camera == "landmarks" else cores // 2))
    out = Path(out)
    meta = {"suite": suite, "seeds": list(seeds), "camera": camera, "pipelines": list(pipelines),
            "workers": workers, "batch": batch, "bias_sweep_deg": jobs[0].config.bias_sweep_deg}
    if not quiet:
        sys.stderr.write(f"phonepilot compare: {len(jobs)} flights ({suite} suite, seeds {list(seeds)}, "
                         f"{camera} camera) in {workers} processes -> {out}\n")
    t0 = time.perf_counter()
    results = run_jobs(jobs, out, workers=workers, batch=batch, progress=None if quiet else print_progress)
    meta["wall_s"] = time.perf_counter() - t0
    meta["jobs"] = [{"name": r.job.name, "status": r.status, "wall_s": r.wall_s, "error": r.error or None}
                    for r in results]
    atomic_write_text(out / "compare_config.json", json.dumps(meta, indent=2) + "\n")
    comparison = write_comparison(out, [out / j.name for j in jobs], pipelines, meta)
    if not quiet:
        s = comparison["summary"]
        for p in pipelines:
            ps = s[p]
            ate = ps["ate_mean_m"]
            print(f"{p:9s} ATE mean {'-' if ate is None else f'{ate * 1e3:.1f} mm'}, "
                  f"{ps['completed']}/{ps['flights']} complete")
        if s.get("ate_ratio") is not None:
            print(f"ATE ratio smoother/ekf: {s['ate_ratio']:.2f}")
        print(f"report: {out / 'report.html'}  ({meta['wall_s']:.0f} s)")
    return comparison
