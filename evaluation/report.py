"""A run folder -> a self-contained ``report.html`` (plots embedded as base64 PNG), and the CLI's plain-text
summary.

Run folder (written by the flight runner):
  config.json, metrics.json (required); groundtruth.tum, setpoint.tum, estimate_vio.tum,
  estimate_control.tum, flight.npz (optional: what is missing is noted in the report).
``metrics["estimation"]``, when present, maps an estimate name ("vio": the smoother's keyframes, "control": the
200 Hz state the controller flew on) to a block of :func:`evaluation.flight_metrics.estimation_metrics`
("control" fills the paper's UKF column), plus "batch_ate_m" / "batch" (the batch reference);
``metrics["timing"]`` the estimator's timing (:func:`evaluation.flight_metrics.timing_metrics`). Older run
folders (Psi as "psi_rmse", no vio block) and truth runs (no estimation block) are reported as well.
flight.npz may hold the VIO keyframes as ``vio_*`` arrays (their own length, ``vio_t``), with covariances.
"""
from __future__ import annotations

import html
import json
import math
import numbers
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evaluation import paper, plots
from evaluation.atomic import atomic_write_text
from evaluation.flight_metrics import (estimation_metrics, position_covariance_world, step_metrics, tilt_deg,
                                       tracking_metrics)
from evaluation.trajectory import PoseTrajectory, read_tum

__all__ = ["ReportError", "RunData", "load_run", "write_report", "format_summary_table",
           "tracking_metrics", "step_metrics", "estimation_metrics"]

SCHEMA_VERSION = 1
AXES = ("x", "y", "z")


class ReportError(ValueError):
    """The run folder cannot be reported on (missing or malformed file); the message names the file."""


@dataclass(frozen=True)
class RunData:
    """Everything read from a run folder. Optional parts are None when their file is absent."""

    run_dir: Path
    config: dict[str, Any]
    metrics: dict[str, Any]
    flight: dict[str, np.ndarray] | None = None
    groundtruth: PoseTrajectory | None = None
    setpoint: PoseTrajectory | None = None
    estimates: dict[str, PoseTrajectory] = field(default_factory=dict)
    notes: tuple[str, ...] = ()


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ReportError(f"{path}: missing")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ReportError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise ReportError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


FLIGHT_REQUIRED = ("t", "p_w", "v_w", "q_wxyz", "p_d", "v_d")


def _read_flight(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            flight = {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
        raise ReportError(f"{path}: cannot read ({e})") from None
    missing = [k for k in FLIGHT_REQUIRED if k not in flight]
    if missing:
        raise ReportError(f"{path}: missing arrays {missing}")
    n = flight["t"].shape[0]
    n_vio = flight["vio_t"].shape[0] if "vio_t" in flight else None
    for k, a in flight.items():
        if k.startswith("vio_"):  # the keyframe rows
            if n_vio is None:
                raise ReportError(f"{path}: array {k!r} without vio_t")
            if a.shape[:1] != (n_vio,):
                raise ReportError(f"{path}: array {k!r} has {a.shape[:1]} rows, vio_t has {n_vio}")
        elif k != "phase_names" and a.shape[:1] != (n,):
            raise ReportError(f"{path}: array {k!r} has {a.shape[:1]} rows, t has {n}")
    return flight


def load_run(run_dir: str | os.PathLike[str]) -> RunData:
    """Read a run folder (see the module doc). Raises :class:`ReportError` naming the bad file."""
    d = Path(run_dir)
    if not d.is_dir():
        raise ReportError(f"{d}: not a run folder")
    metrics = _read_json(d / "metrics.json")
    if metrics.get("schema_version") != SCHEMA_VERSION:
        raise ReportError(f"{d / 'metrics.json'}: schema_version {metrics.get('schema_version')!r}, "
                          f"this report reads {SCHEMA_VERSION}")
    config = _read_json(d / "config.json")
    notes: list[str] = []
    flight = _read_flight(d / "flight.npz") if (d / "flight.npz").is_file() else None
    if flight is None:
        notes.append("flight.npz is missing: no time plots.")
    tum: dict[str, PoseTrajectory | None] = {}
    for name in ("groundtruth", "setpoint", "estimate_vio", "estimate_control"):
        p = d / f"{name}.tum"
        tum[name] = read_tum(p) if p.is_file() else None
    estimates = {k.removeprefix("estimate_"): v for k, v in tum.items() if k.startswith("estimate_") and v}
    if flight is not None and {"vio_t", "vio_p_w", "vio_q_wxyz"} <= set(flight):  # with velocities
        try:
            estimates["vio"] = PoseTrajectory(flight["vio_t"], flight["vio_p_w"], flight["vio_q_wxyz"],
                                              flight.get("vio_v_w"))
        except ValueError as e:
            raise ReportError(f"{d / 'flight.npz'}: bad VIO keyframe arrays ({e})") from None
    return RunData(d, config, metrics, flight, tum["groundtruth"], tum["setpoint"], estimates, tuple(notes))


# ------------------------------------------------------------------------------------------------ formatting

def _num(v: Any, fmt: str = ".4f") -> str:
    """A number formatted, or "n/a" for None / non-numbers / non-finite values."""
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, numbers.Real) and math.isfinite(float(v)):
        return format(float(v), fmt)
    return "n/a"


def _get(d: Any, *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _speed(metrics: dict[str, Any]) -> float | None:
    try:
        return None if metrics.get("speed") is None else float(metrics["speed"])
    except (TypeError, ValueError):
        return None


def format_summary_table(metrics: dict[str, Any]) -> str:
    """A plain-text summary of ``metrics.json`` for the terminal."""
    m = metrics
    tr = m.get("tracking") or {}
    rows = [
        ("experiment", f"{m.get('experiment', 'n/a')} @ {_num(_speed(m), 'g')} m/s"),
        ("estimator", f"{m.get('estimator', 'n/a')}   camera {m.get('camera', 'n/a')}   seed {m.get('seed', 'n/a')}"),
        ("status", f"{m.get('status', 'n/a')}   completed {m.get('completed', 'n/a')}   "
                   f"crashed {m.get('crashed', 'n/a')}"),
        ("sim time", f"{_num(m.get('sim_duration_s'), '.2f')} s   wall {_num(m.get('wall_s'), '.2f')} s   "
                     f"realtime x{_num(m.get('realtime_factor'), '.2f')}"),
        ("pos max", f"{_num(tr.get('position_max_m'))} m   tilt max {_num(tr.get('tilt_max_deg'), '.1f')} deg"),
    ]
    est_names = [f"est {k}" for k, v in (m.get("estimation") or {}).items()
                 if isinstance(v, dict) and "position_rmse_m" in v] + ["batch ATE"]
    w = max(len(k) for k in [r[0] for r in rows] + est_names)
    out = [f"{k.ljust(w)}  {v}" for k, v in rows]
    head = f"{''.ljust(w)}  " + "".join(c.rjust(9) for c in ("x", "y", "z", "norm"))
    out.append(head)
    for label, key, unit in (("pos RMSE", "position_rmse_m", "m"), ("vel RMSE", "velocity_rmse_mps", "m/s")):
        vals = tr.get(key) or {}
        out.append(f"{label.ljust(w)}  " + "".join(_num(vals.get(c)).rjust(9) for c in ("x", "y", "z", "norm"))
                   + f"  {unit}")
    step = m.get("step")
    if isinstance(step, dict):
        for label, key, fmt in (("rise [s]", "rise_time_s", ".2f"), ("overshoot", "overshoot", ".3f")):
            vals = step.get(key) or {}
            out.append(f"{label.ljust(w)}  " + "".join(_num(vals.get(c), fmt).rjust(9) for c in AXES))
    for name, est in (m.get("estimation") or {}).items():
        if isinstance(est, dict) and "position_rmse_m" in est:
            pos = est.get("position_rmse_m") or {}
            nees = est.get("nees_position_mean")
            out.append(f"{('est ' + name).ljust(w)}  " + "".join(_num(pos.get(c)).rjust(9) for c in
                                                                  ("x", "y", "z", "norm"))
                       + f"  m   psi RMSE {_num(_psi(est, 'rmse'), '.3e')}"
                       + ("" if nees is None else f"   NEES {_num(nees, '.2f')}"))
    batch = _get(m, "estimation", "batch_ate_m")
    if batch is not None:
        out.append(f"{'batch ATE'.ljust(w)}  {_num(batch)} m   (fixed-lag {_num(_get(m, 'estimation', 'vio', 'ate_m'))} m)")
    tm = m.get("timing")
    if isinstance(tm, dict):
        out.append(f"{'timing'.ljust(w)}  front end {_num(_get(tm, 'frontend_ms', 'median'), '.2f')} ms   "
                   f"keyframe {_num(_get(tm, 'backend_keyframe_ms', 'median'), '.1f')} / "
                   f"p99 {_num(_get(tm, 'backend_keyframe_ms', 'p99'), '.1f')} ms   "
                   f"per frame {_num(tm.get('backend_ms_per_frame_mean'), '.2f')} ms   "
                   f"front {_num(_get(tm, 'front_us', 'median'), '.1f')} us  (medians)")
    return "\n".join(out)


def _psi(est: dict[str, Any], stat: str) -> Any:
    """Psi RMSE / STD of an estimation block (older run folders call it psi_rmse / psi_std)."""
    v = est.get(f"orientation_psi_{stat}")
    return est.get(f"psi_{stat}") if v is None else v


def _angle_rms(est: dict[str, Any]) -> Any:
    v = est.get("orientation_rms_deg")
    return est.get("angle_rmse_deg") if v is None else v


def _table(header: list[str] | list[list[tuple[str, int]]], rows: list[list[str]], caption: str) -> str:
    """An HTML table; header is one row of strings or several rows of (label, colspan)."""
    hrows = [header] if header and isinstance(header[0], str) else header
    h = "".join("<tr>" + "".join(
        f"<th colspan={c[1]}>{html.escape(c[0])}</th>" if isinstance(c, tuple) else f"<th>{html.escape(c)}</th>"
        for c in r) + "</tr>" for r in hrows)  # type: ignore[union-attr]
    b = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><caption>{html.escape(caption)}</caption><thead>{h}</thead><tbody>{b}</tbody></table>"


def _summary_html(run: RunData) -> str:
    m = run.metrics
    tr = m.get("tracking") or {}
    items = [("status", str(m.get("status", "n/a"))), ("experiment", str(m.get("experiment", "n/a"))),
             ("speed [m/s]", _num(_speed(m), "g")), ("estimator", str(m.get("estimator", "n/a"))),
             ("camera", str(m.get("camera", "n/a"))), ("seed", str(m.get("seed", "n/a"))),
             ("completed", str(m.get("completed", "n/a"))), ("crashed", str(m.get("crashed", "n/a"))),
             ("position RMSE norm [m]", _num(_get(tr, "position_rmse_m", "norm"))),
             ("position error max [m]", _num(tr.get("position_max_m"))),
             ("tilt max [deg]", _num(tr.get("tilt_max_deg"), ".1f")),
             ("sim duration [s]", _num(m.get("sim_duration_s"), ".2f")), ("wall [s]", _num(m.get("wall_s"), ".2f")),
             ("realtime factor", _num(m.get("realtime_factor"), ".2f"))]
    ok = m.get("completed") is True and m.get("crashed") is not True
    cells = "".join(f"<div class=kv><span>{html.escape(k)}</span><b>{html.escape(v)}</b></div>" for k, v in items)
    return f"<section class='summary {'ok' if ok else 'bad'}'>{cells}</section>"


def _tracking_html(m: dict[str, Any]) -> str:
    tr = m.get("tracking") or {}
    rows = [[c, _num(_get(tr, "position_rmse_m", c)), _num(_get(tr, "velocity_rmse_mps", c))]
            for c in ("x", "y", "z", "norm")]
    return _table(["Cartesian component", "position RMSE (m)", "velocity RMSE (m/s)"], rows,
                  "Tracking: true state against the setpoint (tracking phase)")


def _pv_html(m: dict[str, Any]) -> str:
    """Table I / II layout: our estimate errors beside the paper's."""
    ref = paper.table_for(str(m.get("experiment")), _speed(m))
    est = m.get("estimation") or {}
    vio, ctl = est.get("vio") or {}, est.get("control") or {}
    vel_src = ctl if ctl.get("velocity_rmse_mps") else vio  # the paper's velocity column is the UKF's
    cols = [("RMSE VIO (m)", vio, "position_rmse_m", "rmse_vio_m"),
            ("RMSE UKF / control (m)", ctl, "position_rmse_m", "rmse_ukf_m"),
            ("RMSE velocity UKF / control (m/s)", vel_src, "velocity_rmse_mps", "rmse_velocity_mps"),
            ("STD position VIO (m)", vio, "position_std_m", "std_vio_m"),
            ("STD position UKF / control (m)", ctl, "position_std_m", "std_ukf_m"),
            ("STD velocity UKF / control (m/s)", vel_src, "velocity_std_mps", "std_velocity_mps")]
    header = [[("Cartesian component", 1)] + [(c[0], 2) for c in cols],
              [("", 1)] + [("ours", 1), ("paper", 1)] * len(cols)]
    rows = []
    for a in AXES:
        r = [a]
        for _, src, key, pkey in cols:
            r.append(_num(_get(src, key, a)))
            r.append(_num(getattr(ref.rows[a], pkey)) if ref is not None else "—")
        rows.append(r)
    title = ref.title if ref is not None else "no matching table in the paper"
    note = "" if est else " (ours n/a: this run has no estimator; see the tracking table)"
    what = ("ours: VIO = the smoother's keyframes, control = the 200 Hz state the controller flew on, against "
            "Vicon in the tracking phase, no alignment; paper: VIO and UKF")
    return _table(header, rows, f"Estimates against ground truth, ours beside the paper's {title} ({what})"
                  f"{note}")  # type: ignore[arg-type]


def _psi_html(m: dict[str, Any]) -> str:
    """Table III layout: Psi RMSE / STD, ours at this run's speed beside the paper's rows."""
    est = m.get("estimation") or {}
    vio, ctl = est.get("vio") or {}, est.get("control") or {}
    header = ["max velocity norm (m/s)", "", "RMSE VIO", "RMSE UKF / control", "STD VIO", "STD UKF / control"]
    speed = _num(_speed(m), "g") if m.get("experiment") == "figure8" else f"{m.get('experiment', 'n/a')} run"
    rows = [[speed, "ours", _num(_psi(vio, "rmse"), ".4e"), _num(_psi(ctl, "rmse"), ".4e"),
             _num(_psi(vio, "std"), ".4e"), _num(_psi(ctl, "std"), ".4e")]]
    for r in paper.table_iii():
        rows.append([_num(r.max_speed_mps, "g"), "paper", _num(r.rmse_vio, ".4e"), _num(r.rmse_ukf, ".4e"),
                     _num(r.std_vio, ".4e"), _num(r.std_ukf, ".4e")])
    return _table(header, rows, "Orientation error Psi(R, R_d) = 0.5 tr(I - R_d^T R), layout of Table III "
                                "(paper: figure-8 runs)")


def _estimation_html(m: dict[str, Any]) -> str:
    """Our further estimation numbers: ATE, orientation angle, NEES, the batch reference."""
    est = m.get("estimation") or {}
    if not isinstance(est, dict) or not est:
        return ""
    names = [k for k in ("vio", "control") if isinstance(est.get(k), dict)]
    if not names:
        return ""
    label = {"vio": "VIO keyframes", "control": "control (200 Hz)"}
    rows = [[label[k], str(est[k].get("n_samples", "n/a")), _num(est[k].get("ate_m")),
             _num(_angle_rms(est[k]), ".3f"), _num(est[k].get("nees_position_mean"), ".2f")] for k in names]
    out = _table(["estimate", "samples", "ATE (m)", "orientation error RMS (deg)", "position NEES mean (3 = consistent)"],
                 rows, "Estimation: ATE without alignment, orientation angle, position NEES (covariance rotated "
                       "into the world, against the simulator's truth)")
    batch = est.get("batch") if isinstance(est.get("batch"), dict) else {}
    if est.get("batch_ate_m") is not None or batch:
        rows = [["against Vicon", _num(batch.get("fixed_lag_ate_m", _get(est, "vio", "ate_m"))),
                 _num(est.get("batch_ate_m"))],
                ["against the truth", _num(batch.get("fixed_lag_ate_true_m")), _num(batch.get("batch_ate_true_m"))],
                ["smoothed (each keyframe as it left the window), against Vicon",
                 _num(batch.get("fixed_lag_smoothed_ate_m")), _num(est.get("batch_ate_m"))]]
        note = f" ({batch['error']})" if batch.get("error") else ""
        out += _table(["ATE at the tracking-phase keyframes", "fixed-lag (m)", "batch (m)"], rows,
                      f"Optimality: the fixed-lag smoother against the whole recorded graph optimised at once{note}")
    return out


def _timing_html(m: dict[str, Any]) -> str:
    tm = m.get("timing")
    if not isinstance(tm, dict):
        return ""
    rows = [[name, _num(_get(tm, key, "median"), ".2f"), _num(_get(tm, key, "p99"), ".2f")]
            for name, key in (("front end per frame (ms)", "frontend_ms"),
                              ("smoother per keyframe, covariance included (ms)", "backend_keyframe_ms"),
                              ("200 Hz front per IMU sample (us)", "front_us"))]
    rows.append(["smoother per camera frame, mean (ms)", _num(tm.get("backend_ms_per_frame_mean"), ".2f"), ""])
    return _table(["stage", "median", "p99"], rows, "Estimator timing (wall clock, this run)")


def _step_html(m: dict[str, Any]) -> str:
    step = m.get("step") or {}
    rows = [[a, _num(_get(step, "rise_time_s", a), ".2f"), _num(_get(step, "overshoot", a), ".3f")] for a in AXES]
    return _table(["axis", "rise time (s)", "overshoot (fraction of step)"], rows,
                  "Step response (paper: about 1 s to reach the new value)")


# --------------------------------------------------------------------------------------------------- figures

def _figures(run: RunData) -> list[tuple[str, bytes]]:
    f = run.flight
    if f is None:
        return []
    t = f["t"]
    pos_extra: list[plots.Series] = []
    vel_extra: list[plots.Series] = []
    if "p_est" in f:
        pos_extra.append((t, f["p_est"], "200 Hz estimate", plots.CONTROL))
    elif "control" in run.estimates:
        e = run.estimates["control"]
        pos_extra.append((e.t, e.p_w, "200 Hz estimate", plots.CONTROL))
    if "v_est" in f:
        vel_extra.append((t, f["v_est"], "200 Hz estimate", plots.CONTROL))
    vio = run.estimates.get("vio")
    if vio is not None:
        pos_extra.append((vio.t, vio.p_w, "VIO keyframes", plots.VIO, "."))
        if vio.v_w is not None:
            vel_extra.append((vio.t, vio.v_w, "VIO keyframes", plots.VIO, "."))
    phase = f.get("phase")
    names = [str(s) for s in f["phase_names"]] if "phase_names" in f else None
    figs = [
        ("Position per axis: truth, setpoint and estimates (cf. Figs. 6 and 9)",
         plots.per_axis(t, f["p_w"], f["p_d"], pos_extra, "position", "m")),
        ("Velocity per axis: truth, setpoint and estimates (cf. Figs. 7 and 10)",
         plots.per_axis(t, f["v_w"], f["v_d"], vel_extra, "velocity", "m/s")),
        ("3-D path (cf. Fig. 8)", plots.path_3d(f["p_w"], f["p_d"])),
        ("Tracking error with phases", plots.error_over_time(
            t, np.linalg.norm(f["p_w"] - f["p_d"], axis=1), phase, names,
            f["tilt_deg"] if "tilt_deg" in f else tilt_deg(f["q_wxyz"]))),
    ]
    figs += _error_figures(run)
    return [(title, plots.to_png(fig)) for title, fig in figs]


def _error_figures(run: RunData) -> list[tuple[str, Any]]:
    """Estimate minus ground truth per axis (VIO keyframes as points with their 3 sigma band, the 200 Hz state
    as a line): position against the Vicon (the truth where the run has no Vicon), velocity against the truth."""
    f = run.flight
    assert f is not None
    t = f["t"]
    gt_p = f["vicon_p"] if "vicon_p" in f else f["p_w"]
    gt_name = "Vicon" if "vicon_p" in f else "truth"
    vio = run.estimates.get("vio")
    ctl_p = f.get("p_est")
    if ctl_p is None and "control" in run.estimates:
        c = run.estimates["control"]
        ctl_p = np.stack([np.interp(t, c.t, c.p_w[:, a]) for a in range(3)], axis=1)
    if vio is None and ctl_p is None:
        return []
    inside = (vio.t >= t[0]) & (vio.t <= t[-1]) if vio is not None else None

    def at(tq, y):  # the ground truth (N, 3) at times tq
        return np.stack([np.interp(tq, t, y[:, a]) for a in range(3)], axis=1)

    span = None
    if "phase" in f and "phase_names" in f and "track" in [str(n) for n in f["phase_names"]]:
        tr = f["phase"] == [str(n) for n in f["phase_names"]].index("track")
        span = (float(t[tr][0]), float(t[tr][-1])) if np.any(tr) else None
    out = []
    pos: list[plots.Series] = []
    band = None
    if ctl_p is not None:
        pos.append((t, ctl_p - gt_p, "200 Hz estimate", plots.CONTROL))
    if vio is not None and np.any(inside):
        tv = vio.t[inside]
        pos.append((tv, vio.p_w[inside] - at(tv, gt_p), "VIO keyframes", plots.VIO, "."))
        if "vio_cov" in f:
            cov = np.asarray(f["vio_cov"], float)[inside]
            ok = np.all(np.isfinite(cov.reshape(len(cov), -1)), axis=1)
            if np.any(ok):
                P_w = position_covariance_world(vio.R_wb[inside][ok], cov[ok])
                band = (tv[ok], 3.0 * np.sqrt(np.clip(np.diagonal(P_w, axis1=1, axis2=2), 0.0, None)),
                        "VIO 3 sigma")
    out.append((f"Position estimate error against {gt_name} per axis (cf. Figs. 6 and 9; dotted: the tracking "
                "phase the tables cover)", plots.error_per_axis(pos, "position", "m", band, span)))
    vel: list[plots.Series] = []
    if "v_est" in f:
        vel.append((t, f["v_est"] - f["v_w"], "200 Hz estimate", plots.CONTROL))
    if vio is not None and vio.v_w is not None and np.any(inside):
        tv = vio.t[inside]
        vel.append((tv, vio.v_w[inside] - at(tv, f["v_w"]), "VIO keyframes", plots.VIO, "."))
    if vel:
        out.append(("Velocity estimate error against the truth per axis (cf. Figs. 7 and 10)",
                    plots.error_per_axis(vel, "velocity", "m/s", None, span)))
    return out


CSS = """
body{font-family:system-ui,sans-serif;margin:1.5em auto;max-width:1100px;color:#222}
h1{font-size:1.4em} h2{font-size:1.1em;margin-top:1.6em}
.summary{display:grid;grid-template-columns:repeat(auto-fill,minmax(200px,1fr));gap:.4em;padding:.8em;
border-radius:6px} .summary.ok{background:#eef7ee} .summary.bad{background:#fbeaea}
.kv span{display:block;font-size:.8em;color:#555}
table{border-collapse:collapse;margin:.8em 0;font-size:.9em} caption{text-align:left;font-weight:600;padding:.3em 0}
td,th{border:1px solid #ccc;padding:.25em .6em;text-align:right} th{background:#f3f3f3}
td:first-child{text-align:left} img{max-width:100%} .note{color:#a50} pre{background:#f7f7f7;padding:.6em;overflow:auto}
"""


def render_html(run: RunData) -> str:
    """The report page of a loaded run."""
    m = run.metrics
    title = f"phonepilot run: {m.get('experiment', '?')} @ {_num(_speed(m), 'g')} m/s, {m.get('estimator', '?')}"
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
             f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>", _summary_html(run)]
    parts += [f"<p class=note>{html.escape(n)}</p>" for n in run.notes]
    parts.append("<h2>Tables</h2>")
    parts.append(_tracking_html(m))
    if m.get("experiment") == "step" or isinstance(m.get("step"), dict):
        parts.append(_step_html(m))
    parts.append(_pv_html(m))
    parts.append(_psi_html(m))
    parts.append(_estimation_html(m))
    parts.append(_timing_html(m))
    figs = _figures(run)
    if figs:
        parts.append("<h2>Figures</h2>")
        for cap, png in figs:
            parts.append(f"<figure><img alt='{html.escape(cap)}' src='{plots.png_data_uri(png)}'>"
                         f"<figcaption>{html.escape(cap)}</figcaption></figure>")
    parts.append("<h2>Configuration</h2><details><summary>config.json</summary><pre>"
                 + html.escape(json.dumps(run.config, indent=2, sort_keys=True, default=str)) + "</pre></details>")
    parts.append("<details><summary>metrics.json</summary><pre>"
                 + html.escape(json.dumps(m, indent=2, sort_keys=True, default=str)) + "</pre></details>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(run_dir: str | os.PathLike[str]) -> Path:
    """Build ``report.html`` in ``run_dir`` (atomically) and return its path."""
    run = load_run(run_dir)
    return atomic_write_text(run.run_dir / "report.html", render_html(run))
