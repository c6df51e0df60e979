"""A seeded, resumable runner of many flights in parallel processes: the engine of ``phonepilot compare`` (and of
the campaigns that extend it).

Each job is one FlightConfig (the seed is in it) flown by ``python -m phonepilot fly --config ... --out
ROOT/<name>`` in a child process of its own, at most ``workers`` at a time. A flight's run folder is built under
a temporary name and renamed when whole (phonepilot/run_folder.py), so a folder ROOT/<name> that exists is a
finished job: a restarted run skips it and redoes only the others. The config a folder was flown with must be
the job's, else the folder belongs to another run and the runner refuses to mix them. A child that fails
without a run folder (a crash, a kill) is recorded as failed with the tail of its log, and the other jobs go on.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from evaluation.atomic import atomic_write_text
from phonepilot.config import RUN_METADATA_KEYS, FlightConfig

LOG_DIR = "logs"
CONFIG_DIR = "configs"


class JobError(ValueError):
    """The runner refuses the jobs or the output folder; the message names what is wrong."""


@dataclass(frozen=True)
class FlightJob:
    """One flight: its config and the name of its run folder under the runner's root."""

    config: FlightConfig
    name: str

    @staticmethod
    def of(config: FlightConfig, tag: str = "") -> "FlightJob":
        c = config.validate()
        speed = "" if c.experiment == "step" else f"-{c.speed:g}"
        return FlightJob(c, f"{c.experiment}{speed}-{c.estimator}-{c.camera}-s{c.seed}{tag}")


@dataclass
class JobResult:
    """What became of a job: status "done" (flown now), "skipped" (finished before), or "failed"; wall [s] of
    the child process (0 when skipped); log: the child's stderr file; error: the log's tail when failed."""

    job: FlightJob
    status: str
    wall_s: float = 0.0
    log: Path | None = None
    error: str = ""
    metrics: dict | None = field(default=None, repr=False)


def _same_config(folder: Path, config: FlightConfig) -> bool:
    try:
        d = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError):
        return False
    return {k: v for k, v in d.items() if k not in RUN_METADATA_KEYS} == config.to_dict()


def _load_metrics(folder: Path) -> dict | None:
    try:
        return json.loads((folder / "metrics.json").read_text())
    except (OSError, ValueError):
        return None


def check_jobs(jobs: Sequence[FlightJob], root: Path) -> None:
    """Refuse duplicate names, and run folders under root flown with another config than their job's."""
    names = [j.name for j in jobs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise JobError(f"two jobs would write the same run folder: {', '.join(dup)}")
    for j in jobs:
        d = Path(root) / j.name
        if d.exists() and not _same_config(d, j.config):
            raise JobError(f"{d} exists but was not flown with this job's configuration (its config.json "
                           f"differs or is missing); use another --out folder or remove it")


def _clean_partials(root: Path) -> None:
    """Remove the temporary folders of flights killed while writing (``.<name>.partial-*``)."""
    for p in Path(root).glob(".*.partial-*"):
        shutil.rmtree(p, ignore_errors=True)


def _tail(path: Path, n: int = 12) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def run_jobs(jobs: Sequence[FlightJob], root: Path, workers: int = 2, batch: bool = False,
             progress: Callable[[JobResult, int, int], None] | None = None,
             python: str = sys.executable) -> list[JobResult]:
    """Fly every job not finished yet, ``workers`` child processes at a time; return one JobResult per job in
    the order given. batch: also compute the smoother's batch reference (costly; off: ``fly --no-batch``).
    progress(result, n_finished, n_jobs) is called as each job ends (skipped ones first)."""
    if workers < 1:
        raise JobError(f"workers must be >= 1, got {workers}")
    root = Path(root)
    check_jobs(jobs, root)
    root.mkdir(parents=True, exist_ok=True)
    _clean_partials(root)
    (root / LOG_DIR).mkdir(exist_ok=True)
    (root / CONFIG_DIR).mkdir(exist_ok=True)
    results: dict[str, JobResult] = {}
    todo: list[FlightJob] = []
    for j in jobs:
        if (root / j.name).exists():
            results[j.name] = JobResult(j, "skipped", metrics=_load_metrics(root / j.name))
            if progress:
                progress(results[j.name], len(results), len(jobs))
        else:
            todo.append(j)
    running: list[tuple[FlightJob, subprocess.Popen, float, Path, object]] = []
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    try:
        while todo or running:
            while todo and len(running) < workers:
                j = todo.pop(0)
                cfg = root / CONFIG_DIR / f"{j.name}.json"
                atomic_write_text(cfg, json.dumps(j.config.to_dict(), indent=2) + "\n")
                log = root / LOG_DIR / f"{j.name}.log"
                fh = open(log, "w")
                cmd = [python, "-m", "phonepilot", "fly", "--config", str(cfg), "--out", str(root / j.name),
                       "--quiet"] + ([] if batch else ["--no-batch"])
                running.append((j, subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env),
                                time.perf_counter(), log, fh))
            time.sleep(0.2)
            still = []
            for j, proc, t0, log, fh in running:
                rc = proc.poll()
                if rc is None:
                    still.append((j, proc, t0, log, fh))
                    continue
                fh.close()
                folder = root / j.name
                if folder.exists():
                    r = JobResult(j, "done", time.perf_counter() - t0, log, metrics=_load_metrics(folder))
                else:
                    r = JobResult(j, "failed", time.perf_counter() - t0, log, f"exit {rc}: {_tail(log)}")
                results[j.name] = r
                if progress:
                    progress(r, len(results), len(jobs))
            running = still
    finally:  # interrupted: stop the children; their partial folders are removed on the next start
        for _, proc, _, _, fh in running:
            proc.kill()
            proc.wait()
            fh.close()
    return [results[j.name] for j in jobs]


def print_progress(r: JobResult, done: int, total: int) -> None:
    """One line per finished job on stderr."""
    m = r.metrics or {}
    extra = f" ({r.wall_s:.0f} s)" if r.status == "done" else ""
    status = m.get("status", r.error.splitlines()[0] if r.error else "")
    sys.stderr.write(f"  [{done:3d}/{total}] {r.status:7s} {r.job.name}{extra}: {status}\n")
    sys.stderr.flush()
