"""``phonepilot campaign``: N seeded flights of one experiment, optionally with randomised start poses, speeds,
textures, sensor noise, wind and faults, through the resumable runner of phonepilot/jobs.py (local processes,
or Ray tasks with ``--ray``), then a summary (evaluation/campaign_summary.py).

Flight k (0 <= k < N) has seed ``base_seed + k``; its randomised values are drawn from
``np.random.default_rng([base_seed, k])`` (:func:`sample_flight`, then :func:`sample_faults`), within
:class:`RandomizationRanges`, and written into its own config, so every flight can be flown again alone with
``phonepilot fly --config OUT/configs/<name>.json``. Flight k's config depends on (base_seed, k) only: a
campaign grown from N to M flights keeps its first N flights (and does not fly them again).

Faults (``--faults FILE``): a JSON list of fault templates, each a fault dict as FlightConfig.faults takes
(kinds and parameters: sim/faults.py) in which any value may instead be drawn per flight:
``{"uniform": [lo, hi]}`` (a float), ``{"integers": [lo, hi]}`` (an integer, both ends included) or
``{"choice": [a, b, ...]}``; and an optional ``"probability"`` (default 1): the chance that the fault is in a
given flight. Or ``{"one_of": [template, ...]}``: exactly one of the templates per flight, picked uniformly.
Example: ``[{"kind": "camera_blackout", "t_start": {"uniform": [12, 30]}, "duration": {"uniform": [0.2, 2.0]}}]``.
Presets instead of a file: a fault kind's name (sim/faults.py: its documented worst setting in every flight)
or ``worst`` (one kind per flight, picked uniformly, at its worst setting); their start time is drawn in
FAULT_START_S, inside the tracking phase of every experiment (the whole-flight kinds, imu_saturation and
camera_imu_offset, start at 0).
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from evaluation.atomic import atomic_write_text
from evaluation.campaign_summary import (FailureCriteria, flight_outcome, path_checks, summarize,
                                         write_campaign_report, write_summary_json)
from phonepilot.config import CAMERAS, ESTIMATORS, EXPERIMENTS, MAX_SPEED, ConfigError, FlightConfig
from phonepilot.jobs import FlightJob, JobResult, check_jobs, run_jobs

CONFIG_FILE = "campaign_config.json"
FAULT_START_S = (10.0, 20.0)
"""Where the presets' faults start [s] (uniform): the tracking phase of every experiment holds
[10, 30] s (the figure-8 at 2.3 m/s tracks from 10 to 30 s), so a 10 s fault ends inside it."""


@dataclass(frozen=True)
class RandomizationRanges:
    """Where ``--randomize`` draws each flight's values (uniformly, bounds included):

    ==================  ===============================  =====================================================
    value               range (default)                  FlightConfig field
    ==================  ===============================  =====================================================
    pad offset          dx, dy in [-0.3, 0.3] m          ``pad_offset`` (from the room's default pad)
    start yaw           [-30, 30] deg                    ``yaw0_deg`` (the pad's heading)
    peak speed          figure8 [0.5, 2.3] m/s (the      ``speed`` (step: not used, not drawn into the
                        paper's), ces [0.5, 1.2] m/s     config)
    texture seed        integer in [0, 2**31 - 1]        ``texture_seed`` (textures and landmark map)
    sensor noise scale  [0.5, 1.5]                       ``noise_scale`` (every IMU and camera noise sigma)
    steady wind         [0, 1.0] m/s, direction from     ``wind_mps``
                        the flight's seed
    ==================  ===============================  =====================================================

    Each flight's generator is ``np.random.default_rng([base_seed, k])``; the draws are taken in the order
    of the table (dx, dy, yaw, speed, texture seed, noise scale, wind; the speed is drawn for every
    experiment, so the order does not depend on it), then the faults'. Values are rounded to 4 decimals
    (the config files stay readable; the bounds hold after rounding).
    """

    pad_offset_m: float = 0.3
    """Half-width of the square the pad's xy offset is drawn from [m]."""
    yaw0_deg: float = 30.0
    """Largest start yaw either way [deg]."""
    speed_figure8_mps: tuple[float, float] = (0.5, 2.3)
    """figure8 peak speed range [m/s]."""
    speed_ces_mps: tuple[float, float] = (0.5, 1.2)
    """ces peak speed range [m/s]."""
    texture_seed_max: int = 2**31 - 1
    """Largest texture seed."""
    noise_scale: tuple[float, float] = (0.5, 1.5)
    """Sensor noise scale range [-]."""
    wind_mps: tuple[float, float] = (0.0, 1.0)
    """Steady wind speed range [m/s]."""

    def speed_range(self, experiment: str) -> tuple[float, float] | None:
        """The peak speed range of an experiment, None for step (which has no speed)."""
        return {"figure8": self.speed_figure8_mps, "ces": self.speed_ces_mps}.get(experiment)

    def validate(self) -> "RandomizationRanges":
        def rng(name, lo_min, hi_max):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo_min <= lo <= hi <= hi_max):
                raise ConfigError(f"randomization range {name} must satisfy {lo_min:g} <= lo <= hi <= "
                                  f"{hi_max:g}, got {(lo, hi)}")
        for name in ("speed_figure8_mps", "speed_ces_mps"):
            rng(name, 1e-3, MAX_SPEED)
        rng("noise_scale", 0.0, math.inf)
        rng("wind_mps", 0.0, math.inf)
        for name in ("pad_offset_m", "yaw0_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"randomization range {name} must be a finite number >= 0, got {v!r}")
        if not 0 <= self.texture_seed_max < 2**63:
            raise ConfigError(f"texture_seed_max must be in [0, 2**63), got {self.texture_seed_max}")
        return self


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    """Uniform in [lo, hi], rounded to 4 decimals and clipped back into the range."""
    return float(min(max(round(lo + (hi - lo) * float(rng.random()), 4), lo), hi))


def flight_rng(base_seed: int, k: int) -> np.random.Generator:
    """Flight k's generator of randomised values."""
    return np.random.default_rng([int(base_seed), int(k)])


def sample_flight(rng: np.random.Generator, experiment: str,
                  ranges: RandomizationRanges = RandomizationRanges()) -> dict[str, Any]:
    """One flight's randomised values, in FlightConfig fields: pad_offset [dx, dy] [m], yaw0_deg [deg],
    speed [m/s] (absent for step), texture_seed, noise_scale [-], wind_mps [m/s]."""
    a, y = ranges.pad_offset_m, ranges.yaw0_deg
    out: dict[str, Any] = {"pad_offset": [_u(rng, -a, a), _u(rng, -a, a)], "yaw0_deg": _u(rng, -y, y)}
    speed = float(rng.random())
    sr = ranges.speed_range(experiment)
    if sr is not None:
        out["speed"] = float(min(max(round(sr[0] + (sr[1] - sr[0]) * speed, 4), sr[0]), sr[1]))
    out["texture_seed"] = int(rng.integers(0, ranges.texture_seed_max, endpoint=True))
    out["noise_scale"] = _u(rng, *ranges.noise_scale)
    out["wind_mps"] = _u(rng, *ranges.wind_mps)
    return out


# ---- faults ---------------------------------------------------------------------------------------------


def fault_preset(name: str) -> list | dict | None:
    """The templates of a preset name (see the module docstring), None if ``name`` is not one."""
    from sim.faults import KINDS, worst_setting

    def worst(kind: str) -> dict:
        d = worst_setting(kind)
        if d.get("t_start", 0.0) != 0.0:
            d["t_start"] = {"uniform": list(FAULT_START_S)}
        return d
    if name == "worst":
        return {"one_of": [worst(k) for k in KINDS]}
    return [worst(name)] if name in KINDS else None


def load_fault_templates(spec: str | Path | None) -> list | dict | None:
    """The templates of --faults: none (None), a preset's (:func:`fault_preset`) or a FILE's, checked for
    shape (the fault kinds and parameters themselves are checked by FlightConfig.validate on each drawn
    flight)."""
    if spec is None or str(spec) == "none":
        return None
    preset = fault_preset(str(spec)) if not Path(spec).exists() else None
    if preset is not None:
        return preset
    p = Path(spec)
    try:
        t = json.loads(p.read_text())
    except OSError as e:
        raise ConfigError(f"cannot read the faults file {p}: {e.strerror}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"faults file {p} is not valid JSON: {e}") from None
    _check_templates(t, str(p))
    return t


def _check_templates(t, where: str) -> None:
    if isinstance(t, dict) and set(t) == {"one_of"}:
        t = t["one_of"]
        if not isinstance(t, list) or not t:
            raise ConfigError(f"{where}: one_of must be a non-empty list of fault templates")
    if not isinstance(t, list):
        raise ConfigError(f"{where}: want a list of fault templates or {{\"one_of\": [...]}}")
    for i, f in enumerate(t):
        if not isinstance(f, dict) or not isinstance(f.get("kind"), str):
            raise ConfigError(f"{where}: fault template {i} must be an object with a \"kind\"")
        p = f.get("probability", 1.0)
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 <= p <= 1.0:
            raise ConfigError(f"{where}: fault template {i}: probability must be in [0, 1], got {p!r}")
        for key, v in f.items():
            if isinstance(v, dict):
                _check_draw(v, f"{where}: fault template {i}, {key}")


def _check_draw(v: dict, where: str) -> None:
    if len(v) != 1 or next(iter(v)) not in ("uniform", "integers", "choice"):
        raise ConfigError(f"{where}: a drawn value is {{\"uniform\": [lo, hi]}}, {{\"integers\": [lo, hi]}} "
                          f"or {{\"choice\": [...]}}, got {v!r}")
    how, arg = next(iter(v.items()))
    if how == "choice":
        if not isinstance(arg, list) or not arg:
            raise ConfigError(f"{where}: choice needs a non-empty list")
        return
    if (not isinstance(arg, list) or len(arg) != 2
            or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in arg)
            or arg[0] > arg[1] or (how == "integers" and not all(float(x).is_integer() for x in arg))):
        raise ConfigError(f"{where}: {how} needs [lo, hi] with lo <= hi" + (" (integers)" if how == "integers"
                                                                            else "") + f", got {arg!r}")


def _draw(v, rng: np.random.Generator):
    if not isinstance(v, dict):
        return v
    how, arg = next(iter(v.items()))
    if how == "uniform":
        return _u(rng, float(arg[0]), float(arg[1]))
    if how == "integers":
        return int(rng.integers(int(arg[0]), int(arg[1]), endpoint=True))
    return arg[int(rng.integers(len(arg)))]


def sample_faults(templates, rng: np.random.Generator) -> list[dict]:
    """The faults of one flight drawn from the templates (see the module docstring); [] for None."""
    if templates is None:
        return []
    if isinstance(templates, dict):
        templates = [templates["one_of"][int(rng.integers(len(templates["one_of"])))]]
    out = []
    for t in templates:
        p = float(t.get("probability", 1.0))
        if float(rng.random()) >= p:  # drawn for every template, so each one's values stay put
            continue
        out.append({k: _draw(v, rng) for k, v in t.items() if k != "probability"})
    return out


# ---- the campaign's flights -----------------------------------------------------------------------------


def _with_fields(config: FlightConfig, values: dict[str, Any], why: str) -> FlightConfig:
    """config with ``values`` set; a clear error if this FlightConfig lacks a field (issue 6's fields)."""
    known = {f.name for f in fields(FlightConfig)}
    missing = sorted(set(values) - known)
    if missing:
        raise ConfigError(f"{why} needs the flight option(s) {', '.join(missing)}, which this phonepilot's "
                          f"FlightConfig does not have")
    conv = {k: tuple(v) if isinstance(v, list) and k == "pad_offset" else v for k, v in values.items()}
    if "faults" in conv:
        conv["faults"] = tuple(conv["faults"])
    return replace(config, **conv)


def job_name(experiment: str, k: int, seed: int) -> str:
    return f"{experiment}-{k:04d}-s{seed}"


@dataclass(frozen=True)
class CampaignFlight:
    """One flight of a campaign: its index k, its job, what was drawn for it."""

    k: int
    job: FlightJob
    sampled: dict
    faults: tuple[dict, ...]


def campaign_flights(flights: int, experiment: str, camera: str = "landmarks", estimator: str = "smoother",
                     base_seed: int = 0, randomize: bool = False, fault_templates=None,
                     ranges: RandomizationRanges = RandomizationRanges()) -> list[CampaignFlight]:
    """The campaign's N flights: flight k has seed base_seed + k and, with randomize, the values of
    :func:`sample_flight`; with fault templates, the faults of :func:`sample_faults` (both from
    flight_rng(base_seed, k))."""
    if isinstance(flights, bool) or not isinstance(flights, int) or flights < 1:
        raise ConfigError(f"--flights must be a positive integer, got {flights!r}")
    if isinstance(base_seed, bool) or not isinstance(base_seed, int) or base_seed < 0:
        raise ConfigError(f"--seed must be a non-negative integer, got {base_seed!r}")
    for name, v, valid in (("experiment", experiment, EXPERIMENTS), ("camera", camera, CAMERAS),
                           ("estimator", estimator, ESTIMATORS)):
        if v not in valid:
            raise ConfigError(f"unknown {name} {v!r}; choose one of {', '.join(valid)}")
    ranges.validate()
    out = []
    for k in range(flights):
        seed = base_seed + k
        c = FlightConfig(experiment=experiment, estimator=estimator, camera=camera, seed=seed)
        rng = flight_rng(base_seed, k)
        sampled = sample_flight(rng, experiment, ranges)  # drawn always: the faults' draws come after
        faults = sample_faults(fault_templates, rng)
        if randomize:
            c = _with_fields(c, sampled, "--randomize")
        if fault_templates is not None:
            c = _with_fields(c, {"faults": faults}, "--faults")
        try:
            c = c.validate()
        except ConfigError as e:
            raise ConfigError(f"flight {k} (seed {seed}): {e}") from None
        out.append(CampaignFlight(k, FlightJob(c, job_name(experiment, k, seed)),
                                  sampled if randomize else {}, tuple(faults)))
    return out


# ---- records --------------------------------------------------------------------------------------------


def rerun_command(out: Path, name: str) -> str:
    """The command that flies one campaign flight again, alone."""
    return f"phonepilot fly --config {Path(out) / 'configs' / (name + '.json')} --out runs/rerun-{name}"


def flight_checks(folder: Path, room: str) -> dict | None:
    """path_checks of a run folder's flight.npz against the room's flight box (None if unreadable)."""
    try:
        with np.load(Path(folder) / "flight.npz") as z:
            p_w, v_w = z["p_w"], z["v_w"]
            p_est = z["p_est"] if "p_est" in z.files else None
    except (OSError, ValueError, KeyError):
        return None
    from phonepilot.experiments import GROUND_Z
    from sim.world import flight_box
    lo, hi = flight_box(room)
    return path_checks(p_w, v_w, p_est, lo, hi, GROUND_Z)


def flight_record(f: CampaignFlight, out: Path, result: JobResult | None) -> dict:
    """The summary's record of one flight (pending when result is None)."""
    status = "pending" if result is None else result.status
    metrics = None if result is None else result.metrics
    checks = flight_checks(Path(out) / f.job.name, f.job.config.room) if metrics is not None else None
    return {"name": f.job.name, "k": f.k, "seed": f.job.config.seed, "job_status": status,
            "error": None if result is None else (result.error or None), "metrics": metrics, "checks": checks,
            "faults": [d.get("kind") for d in f.faults], "sampled": f.sampled,
            "rerun": rerun_command(out, f.job.name), "wall_s": 0.0 if result is None else result.wall_s}


class Progress:
    """As each flight ends: one line on stderr (like compare's, with ok/FAILED and a time estimate) and the
    summary so far rewritten atomically (a killed campaign leaves an up-to-date campaign_summary.json)."""

    def __init__(self, flights: Sequence[CampaignFlight], out: Path, meta: dict, workers: int,
                 criteria: FailureCriteria, quiet: bool):
        self.by_name = {f.job.name: f for f in flights}
        self.records = {f.job.name: flight_record(f, out, None) for f in flights}
        self.out, self.meta, self.workers, self.criteria, self.quiet = Path(out), meta, workers, criteria, quiet
        self.t0 = time.perf_counter()
        self.flown = 0

    def __call__(self, r: JobResult, done: int, total: int) -> None:
        rec = flight_record(self.by_name[r.job.name], self.out, r)
        self.records[r.job.name] = rec
        o = flight_outcome(rec, self.criteria)
        if r.status != "skipped":
            self.flown += 1
        write_summary_json(self.out, self.summary("running"))
        if self.quiet:
            return
        left = total - done
        eta = ""
        if self.flown and left:
            eta = f", about {(time.perf_counter() - self.t0) / self.flown * left / 60:.1f} min left"
        took = f" ({r.wall_s:.0f} s)" if r.status == "done" else ""
        what = "ok" if o["ok"] else "FAILED " + "; ".join(o["reasons"])
        if o["ok"] and o["failsafe"]:
            what += f" (failsafe landed: {o['failsafe']})"
        sys.stderr.write(f"  [{done:3d}/{total}] {r.status:7s} {r.job.name}{took}: {what}{eta}\n")
        sys.stderr.flush()

    def summary(self, state: str) -> dict:
        return summarize(list(self.records.values()), self.criteria, {**self.meta, "state": state})


def run_campaign(flights: int, experiment: str, out: Path, camera: str = "landmarks",
                 estimator: str = "smoother", base_seed: int = 0, randomize: bool = False,
                 faults: str | Path | None = None, workers: int | None = None, ray: str | None = None,
                 quiet: bool = False, ranges: RandomizationRanges = RandomizationRanges(),
                 criteria: FailureCriteria = FailureCriteria(), command: Sequence[str] | None = None,
                 python: str = sys.executable) -> dict:
    """Fly what is not flown yet under ``out`` (locally, or as Ray tasks on the cluster at ``ray``:
    "auto" or an address), then write out/campaign_summary.json, out/report.md and out/campaign_plots.png;
    return the summary. out/campaign_config.json records the options, the ranges and the command."""
    templates = load_fault_templates(faults)
    plan = campaign_flights(flights, experiment, camera, estimator, base_seed, randomize, templates, ranges)
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    out = Path(out)
    check_jobs([f.job for f in plan], out)  # before anything is written: a foreign folder is refused as it is
    executor = None
    if ray is not None:
        from phonepilot.jobs import RayExecutor
        executor = RayExecutor(ray, cpus_per_job=1.0 if camera == "landmarks" else 2.0, quiet=quiet)
    try:
        if workers is None:  # a rendered flight keeps two render processes busy beside its own
            cores = os.cpu_count() or 1
            slots = executor.slots if executor is not None else (
                cores if camera == "landmarks" else max(1, cores // 2))
            workers = max(1, min(flights, slots))
        meta = {"experiment": experiment, "flights": flights, "camera": camera, "estimator": estimator,
                "base_seed": base_seed, "randomize": randomize,
                "faults_file": None if templates is None else str(faults), "workers": workers,
                "executor": "local" if ray is None else f"ray:{ray}", "out": str(out)}
        config = {**meta, "ranges": asdict(ranges) if randomize else None, "fault_templates": templates,
                  "criteria": asdict(criteria),
                  "command": list(command) if command is not None else None,
                  "sampling": "flight k: seed base_seed + k; values from np.random.default_rng([base_seed, k]) "
                              "(phonepilot/campaign.py)"}
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / CONFIG_FILE, json.dumps(config, indent=2) + "\n")
        if not quiet:
            where = "local processes" if ray is None else f"Ray tasks ({ray})"
            sys.stderr.write(f"phonepilot campaign: {flights} {experiment} flights ({camera} camera, {estimator}, "
                             f"seeds {base_seed}-{base_seed + flights - 1}{', randomised' if randomize else ''}"
                             f"{', faults ' + str(faults) if templates is not None else ''}) in {workers} "
                             f"{where} -> {out}\n")
        progress = Progress(plan, out, meta, workers, criteria, quiet)
        t0 = time.perf_counter()
        run_jobs([f.job for f in plan], out, workers=workers, progress=progress, python=python,
                 executor=executor)
    finally:
        if executor is not None:
            executor.close()
    summary = progress.summary("complete")
    summary["wall_s"] = time.perf_counter() - t0
    summary["flown_now"] = progress.flown
    write_campaign_report(out, summary)
    if not quiet:
        print(format_summary(summary))
        print(f"summary: {out / 'campaign_summary.json'}  report: {out / 'report.md'}  "
              f"({summary['wall_s']:.0f} s, {progress.flown} flown now)")
    return summary


def format_summary(s: dict) -> str:
    """A few lines for the terminal: counts, accuracy, the failures' re-run commands."""
    lines = [f"{s['ok']} ok, {s['failures']} failures of {s['flights']} flights "
             f"({s['failsafe_recovered']} failsafe landings)"]
    for k, label in (("tracking_rmse_m", "tracking RMSE"), ("vio_ate_m", "VIO ATE")):
        d = s["accuracy"][k]
        if d["n"]:
            lines.append(f"{label:14s} median {d['median'] * 1e3:.1f} mm, p90 {d['p90'] * 1e3:.1f} mm, "
                         f"max {d['max'] * 1e3:.1f} mm (n {d['n']})")
    for f in s["failed"]:
        lines.append(f"FAILED {f['name']} (seed {f['seed']}): {'; '.join(f['reasons'])}\n  re-run: {f['rerun']}")
    return "\n".join(lines)


def main_campaign(args, argv: Sequence[str]) -> int:
    """The CLI's ``campaign`` (argv: its command line, recorded): 0 when every flight passed, 3 when any
    failed."""
    out = args.out if args.out is not None else Path("runs") / f"campaign-{args.experiment}"
    try:
        s = run_campaign(args.flights, args.experiment, out, args.camera, args.estimator, args.seed,
                         args.randomize, args.faults, args.workers, args.ray, args.quiet,
                         command=["phonepilot", *argv])
    except KeyboardInterrupt:
        print(f"phonepilot: interrupted; the finished flights are kept in {out}: the same command resumes",
              file=sys.stderr)
        return 130
    return 0 if s["failures"] == 0 and s["pending"] == 0 else 3
