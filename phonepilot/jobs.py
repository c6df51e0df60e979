"""A seeded, resumable runner of many flights in parallel processes: the engine of ``phonepilot compare`` (and of
the campaigns that extend it).

Each job is one FlightConfig (the seed is in it) flown by ``python -m phonepilot fly --config ... --out
ROOT/<name>`` in a child process of its own, at most ``workers`` at a time. A flight's run folder is built under
a temporary name and renamed when whole (phonepilot/run_folder.py), so a folder ROOT/<name> that exists is a
finished job: a restarted run skips it and redoes only the others. The config a folder was flown with must be
the job's, else the folder belongs to another run and the runner refuses to mix them. A child that fails
without a run folder (a crash, a kill) is recorded as failed with the tail of its log, and the other jobs go on.

Where the children run is the executor's business (:class:`Executor`): :class:`LocalExecutor` (the default)
starts them as local processes; :class:`RayExecutor` runs each as a Ray task that starts the same command on
whichever node Ray picks, writing into the same (shared) folder. The flight is a pure function of its config,
so the results are the same either way. A child dies with the process that started it (Linux:
PR_SET_PDEATHSIG), so a killed runner leaves no flight running on: only ``.<name>.partial-*`` folders, which
the next start removes.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol, Sequence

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


def fly_args(job: FlightJob, config_path: Path, out: Path, batch: bool) -> list[str]:
    """The child's command after the interpreter: ``-m phonepilot fly --config ... --out ... --quiet``."""
    return (["-m", "phonepilot", "fly", "--config", str(config_path), "--out", str(out), "--quiet"]
            + ([] if batch else ["--no-batch"]))


class Handle(Protocol):
    """A started child: poll() -> exit code once it has ended, else None; kill() stops it."""

    def poll(self) -> int | None: ...

    def kill(self) -> None: ...


class Executor(Protocol):
    """Runs the runner's children: start(args, log, env) runs ``<python> *args`` with stdout and stderr into
    the file ``log`` and the variables ``env`` set (over the executor's own environment)."""

    def start(self, args: list[str], log: Path, env: dict[str, str]) -> Handle: ...


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def start_child(cmd: list[str], log: Path, env: dict[str, str]) -> subprocess.Popen:
    """Popen(cmd) with stdout and stderr into ``log`` (created), ``env`` over os.environ; on Linux the child
    is killed when this process (the thread that started it) dies."""
    with open(log, "w") as fh:
        return subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env={**os.environ, **env},
                                preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)


class _LocalHandle:
    def __init__(self, proc: subprocess.Popen):
        self.proc = proc

    def poll(self) -> int | None:
        return self.proc.poll()

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()


@dataclass
class LocalExecutor:
    """Children as processes of this machine, run by ``python``."""

    python: str = sys.executable

    def start(self, args: list[str], log: Path, env: dict[str, str]) -> Handle:
        return _LocalHandle(start_child([self.python, *args], log, env))


def _make_ray_task() -> Callable[[list[str], str, dict[str, str], str], int]:
    """The body of a Ray task: run ``<the worker's python> *args`` as a child of the worker (killed with it,
    as :func:`start_child`), wait, return its exit code. A nested function that imports only the standard
    library, so that Ray ships it by value: the workers need not import phonepilot themselves."""

    def task(args: list[str], log: str, env: dict[str, str], cwd: str) -> int:
        import ctypes
        import os
        import signal
        import subprocess
        import sys

        def die_with_parent() -> None:
            try:
                ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
            except (OSError, AttributeError):
                pass

        with open(log, "w") as fh:
            proc = subprocess.Popen([sys.executable, *args], stdout=fh, stderr=subprocess.STDOUT,
                                    env={**os.environ, **env}, cwd=cwd if os.path.isdir(cwd) else None,
                                    preexec_fn=die_with_parent if sys.platform.startswith("linux") else None)
        return proc.wait()

    return task


class _RayHandle:
    def __init__(self, ray, ref, log: Path):
        self.ray, self.ref, self.log = ray, ref, log

    def poll(self) -> int | None:
        ready, _ = self.ray.wait([self.ref], timeout=0)
        if not ready:
            return None
        try:
            return int(self.ray.get(self.ref))
        except Exception as e:  # the task itself failed (worker lost, node died): say so in the job's log
            with open(self.log, "a") as fh:
                fh.write(f"\nray task failed: {type(e).__name__}: {e}\n")
            return -1

    def kill(self) -> None:
        self.ray.cancel(self.ref, force=True)  # kills the worker, and with it the flight (PR_SET_PDEATHSIG)


class RayExecutor:
    """Children as Ray tasks (``cpus_per_job`` CPUs each), on the cluster at ``address`` ("auto": the one
    this machine belongs to, or a new local instance when there is none). Every node must see the output
    folder at the same path (a shared file system) and have phonepilot importable; the task's child gets this
    source tree on PYTHONPATH and this process's BLAS thread settings, so that it computes what a local child
    computes. close() shuts down a local instance this executor started."""

    def __init__(self, address: str = "auto", cpus_per_job: float = 1.0, quiet: bool = False):
        try:
            import ray
        except ImportError:
            raise JobError("--ray needs the ray package: pip install 'phonepilot[ray]'") from None
        import logging
        self.ray = ray
        self.started = False
        kw = dict(include_dashboard=False, log_to_driver=False,
                  logging_level=logging.WARNING if quiet else logging.INFO)
        if not ray.is_initialized():
            if address == "auto" and not os.environ.get("RAY_ADDRESS"):
                try:
                    ray.init(address="auto", **kw)
                except (ConnectionError, RuntimeError):
                    ray.init(**kw)  # no cluster running: a local instance on this machine's cores
                    self.started = True
            else:
                try:
                    ray.init(address=None if address == "auto" else address, **kw)
                except (ConnectionError, RuntimeError, ValueError) as e:
                    raise JobError(f"cannot connect to the Ray cluster at {address}: {e}") from None
        self.cpus_per_job = float(cpus_per_job)
        self._task = ray.remote(num_cpus=self.cpus_per_job, max_retries=0)(_make_ray_task())
        src = str(Path(__file__).resolve().parents[1])  # the folder holding phonepilot/
        path = os.environ.get("PYTHONPATH")
        self._env = {"PYTHONPATH": src + (os.pathsep + path if path else "")}
        for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            self._env[v] = os.environ.get(v, "1")  # Ray sets its own per task; the flight wants ours

    @property
    def slots(self) -> int:
        """How many jobs the cluster runs at once: its CPUs / cpus_per_job (at least 1)."""
        return max(1, int(self.ray.cluster_resources().get("CPU", 1) // self.cpus_per_job))

    def start(self, args: list[str], log: Path, env: dict[str, str]) -> Handle:
        ref = self._task.remote(list(args), str(log), {**env, **self._env}, os.getcwd())
        return _RayHandle(self.ray, ref, Path(log))

    def close(self) -> None:
        if self.started and self.ray.is_initialized():
            self.ray.shutdown()
        self.started = False


def run_jobs(jobs: Sequence[FlightJob], root: Path, workers: int = 2, batch: bool = False,
             progress: Callable[[JobResult, int, int], None] | None = None,
             python: str = sys.executable, executor: Executor | None = None) -> list[JobResult]:
    """Fly every job not finished yet, ``workers`` children at a time; return one JobResult per job in the
    order given. batch: also compute the smoother's batch reference (costly; off: ``fly --no-batch``).
    progress(result, n_finished, n_jobs) is called as each job ends (skipped ones first). executor: where the
    children run (default: LocalExecutor(python), processes of this machine)."""
    if workers < 1:
        raise JobError(f"workers must be >= 1, got {workers}")
    executor = LocalExecutor(python) if executor is None else executor
    root = Path(root).absolute()  # children (perhaps on other nodes) get absolute paths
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
    running: list[tuple[FlightJob, Handle, float, Path]] = []
    env = {"PYTHONUNBUFFERED": "1"}
    try:
        while todo or running:
            while todo and len(running) < workers:
                j = todo.pop(0)
                cfg = root / CONFIG_DIR / f"{j.name}.json"
                atomic_write_text(cfg, json.dumps(j.config.to_dict(), indent=2) + "\n")
                log = root / LOG_DIR / f"{j.name}.log"
                handle = executor.start(fly_args(j, cfg, root / j.name, batch), log, env)
                running.append((j, handle, time.perf_counter(), log))
            time.sleep(0.2)
            still = []
            for j, handle, t0, log in running:
                rc = handle.poll()
                if rc is None:
                    still.append((j, handle, t0, log))
                    continue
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
        for _, handle, _, _ in running:
            handle.kill()
    return [results[j.name] for j in jobs]


def print_progress(r: JobResult, done: int, total: int) -> None:
    """One line per finished job on stderr."""
    m = r.metrics or {}
    extra = f" ({r.wall_s:.0f} s)" if r.status == "done" else ""
    status = m.get("status", r.error.splitlines()[0] if r.error else "")
    sys.stderr.write(f"  [{done:3d}/{total}] {r.status:7s} {r.job.name}{extra}: {status}\n")
    sys.stderr.flush()
