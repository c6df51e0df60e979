"""A comparison folder (run folders of several pipelines on the same suite and seeds) -> ``comparison.json`` and
a self-contained ``report.html``: the paper's Tables I-III side by side with each pipeline's means over the
seeds, ATE, RPE, NEES, failures, per-component time and its share of the flight, and the estimate plots of
Figs. 6-10 with every pipeline's estimates. Each run folder keeps its own report.html (linked)."""
from __future__ import annotations

import html
import json
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from evaluation import plots
from evaluation.atomic import atomic_write_text
from evaluation.comparison import AXES, above_paper, compare, rpe_translation_rmse, run_entry

PIPELINE_NAMES = {"ekf": "EKF VIO + UKF", "smoother": "smoother + front", "truth": "true state"}
PIPELINE_COLOURS = {"ekf": "tab:orange", "smoother": "tab:green", "truth": "tab:blue"}
COMPONENTS = (("frontend_ms", "front end"), ("backend_frame_ms", "backend (30 Hz)"), ("front_us", "200 Hz"),
              ("front_update_us", "200 Hz pose updates"))


def _track_mask(f: dict[str, np.ndarray]) -> np.ndarray | None:
    names = [str(n) for n in f.get("phase_names", [])]
    if "track" not in names or "phase" not in f:
        return None
    return f["phase"] == names.index("track")


def flight_rpe(f: dict[str, np.ndarray]) -> float | None:
    """RPE (1 s, translation RMS [m]) of the 200 Hz state against the Vicon over the tracking phase."""
    m = _track_mask(f)
    if m is None or "p_est" not in f or not np.any(m):
        return None
    return rpe_translation_rmse(f["t"][m], f["vicon_p"][m], f["vicon_q"][m], f["p_est"][m], f["q_est"][m])


def load_entries(folders: Sequence[Path]) -> tuple[list[dict[str, Any]], dict[str, dict[str, np.ndarray]]]:
    """Entries (evaluation.comparison.run_entry) of the run folders that hold a metrics.json, and their flight
    arrays by folder name (for the plots)."""
    entries, flights = [], {}
    for d in folders:
        try:
            m = json.loads((Path(d) / "metrics.json").read_text())
        except (OSError, ValueError):
            continue
        f = None
        try:
            with np.load(Path(d) / "flight.npz") as z:
                f = {k: z[k] for k in z.files}
        except (OSError, ValueError):
            pass
        e = run_entry(m, flight_rpe(f) if f is not None else None)
        e["folder"] = Path(d).name
        entries.append(e)
        if f is not None:
            flights[Path(d).name] = f
    return entries, flights


def _n(v: Any, scale: float = 1.0, fmt: str = ".1f") -> str:
    if not isinstance(v, (int, float)) or not math.isfinite(v):
        return "-"
    return format(v * scale, fmt)


def _row_table(rows: list[dict], pipelines: Sequence[str], key: str, title: str, scale: float, unit: str) -> str:
    cols = ["paper"] + list(pipelines)
    head = "<tr><th rowspan=2>row</th><th rowspan=2>axis</th>" + "".join(
        f"<th colspan=2>{html.escape(PIPELINE_NAMES.get(c, c))}</th>" for c in cols) + "</tr><tr>" + \
        "<th>30 Hz</th><th>200 Hz</th>" * len(cols) + "</tr>"
    body = []
    for r in rows:
        if key == "velocity" and r["paper"] is None and not any(r[p]["velocity_rmse_mps"] for p in pipelines):
            continue
        for i, a in enumerate(AXES):
            cells = []
            for c in cols:
                cell = r[c] or {}
                if key == "position":
                    cells += [_n((cell.get("position_rmse_vio_m") or {}).get(a), scale),
                              _n((cell.get("position_rmse_control_m") or {}).get(a), scale)]
                else:
                    cells += ["", _n((cell.get("velocity_rmse_mps") or {}).get(a), scale)]
            label = f"<td rowspan=3>{html.escape(r['label'])}</td>" if i == 0 else ""
            body.append(f"<tr>{label}<td>{a}</td>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    return (f"<h3>{html.escape(title)} [{unit}]</h3><table>{head}{''.join(body)}</table>")


def _psi_table(rows: list[dict], pipelines: Sequence[str]) -> str:
    cols = ["paper"] + list(pipelines)
    head = "<tr><th>row</th>" + "".join(
        f"<th>{html.escape(PIPELINE_NAMES.get(c, c))} 30 Hz</th><th>200 Hz</th>" for c in cols) + "</tr>"
    body = []
    for r in rows:
        cells = []
        for c in cols:
            cell = r[c] or {}
            cells += [_n(cell.get("psi_rmse_vio"), 1e4, ".2f"), _n(cell.get("psi_rmse_control"), 1e4, ".2f")]
        body.append(f"<tr><td>{html.escape(r['label'])}</td>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    return ("<h3>Table III: orientation error Psi RMSE [1e-4] (paper's figure-8 rows)</h3>"
            f"<table>{head}{''.join(body)}</table>")


def _summary_table(rows: list[dict], pipelines: Sequence[str]) -> str:
    head = "<tr><th>row</th>" + "".join(
        f"<th>{html.escape(PIPELINE_NAMES.get(p, p))}: ATE [mm]</th><th>RPE 1 s [mm]</th><th>NEES</th>"
        f"<th>orientation [deg]</th><th>tracking [mm]</th><th>done</th>" for p in pipelines) + "</tr>"
    body = []
    for r in rows:
        cells = []
        for p in pipelines:
            c = r[p]
            cells += [_n(c["ate_m"], 1e3), _n(c["rpe_1s_m"], 1e3), _n(c["nees_position_mean"], 1, ".2f"),
                      _n(c["orientation_rms_deg_vio"], 1, ".2f"), _n(c["tracking_rmse_m"], 1e3),
                      f"{c['completed']}/{c['flights']}"]
        body.append(f"<tr><td>{html.escape(r['label'])}</td>" + "".join(f"<td>{x}</td>" for x in cells) + "</tr>")
    return f"<table>{head}{''.join(body)}</table>"


def _timing_table(rows: list[dict], pipelines: Sequence[str]) -> str:
    head = "<tr><th>row</th>" + "".join(
        f"<th>{html.escape(PIPELINE_NAMES.get(p, p))}: {name} [% of flight]</th>" for p in pipelines
        for _, name in COMPONENTS) + "</tr>"
    body = []
    for r in rows:
        cells = [_n(r[p]["cpu_share"].get(k), 100, ".1f") for p in pipelines for k, _ in COMPONENTS]
        body.append(f"<tr><td>{html.escape(r['label'])}</td>" + "".join(f"<td>{x}</td>" for x in cells) + "</tr>")
    return f"<table>{head}{''.join(body)}</table>"


def _row_figure(row: dict, entries: list[dict], flights: dict, pipelines: Sequence[str]) -> bytes | None:
    """Position error of the 200 Hz state (lines) and of the 30 Hz estimates... per pipeline, lowest seed."""
    series = []
    span = None
    for p in pipelines:
        mine = sorted((e for e in entries if e["estimator"] == p and e["experiment"] == row["experiment"]
                       and (e["speed"] if e["speed"] is None else float(e["speed"])) == row["speed"]
                       and e["folder"] in flights), key=lambda e: e["seed"])
        if not mine:
            continue
        f = flights[mine[0]["folder"]]
        if "p_est" not in f:
            continue
        m = _track_mask(f)
        if m is not None and np.any(m) and span is None:
            span = (float(f["t"][m][0]), float(f["t"][m][-1]))
        series.append((f["t"], f["p_est"] - f["vicon_p"], f"{PIPELINE_NAMES.get(p, p)} (seed {mine[0]['seed']})",
                       PIPELINE_COLOURS.get(p, "tab:gray")))
    if not series:
        return None
    fig = plots.error_per_axis(series, "position", "m", None, span)
    fig.suptitle(f"{row['label']}: 200 Hz position estimate - Vicon (cf. Figs. 6 and 9)")
    return plots.to_png(fig)


def build_comparison(folders: Sequence[Path], pipelines: Sequence[str], meta: dict[str, Any]
                     ) -> tuple[dict[str, Any], list[dict], dict]:
    entries, flights = load_entries(folders)
    result = compare(entries, pipelines)
    result = {"schema_version": 1, **meta, "pipeline_names": {p: PIPELINE_NAMES.get(p, p) for p in pipelines},
              **result, "runs": entries}
    return result, entries, flights


def write_comparison(root: Path, folders: Sequence[Path], pipelines: Sequence[str], meta: dict[str, Any]
                     ) -> dict[str, Any]:
    """Write root/comparison.json and root/report.html (each atomically); return the comparison."""
    root = Path(root)
    result, entries, flights = build_comparison(folders, pipelines, meta)
    atomic_write_text(root / "comparison.json", json.dumps(result, indent=2, default=_json_default) + "\n")
    atomic_write_text(root / "report.html", render_html(result, entries, flights, pipelines))
    return result


def render_html(result: dict, entries: list[dict], flights: dict, pipelines: Sequence[str]) -> str:
    rows, s = result["rows"], result["summary"]
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>phonepilot comparison</title>",
             "<style>body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse;"
             "margin:8px 0}td,th{border:1px solid #bbb;padding:2px 6px;text-align:right}th{background:#eee}"
             "</style></head><body>",
             f"<h1>phonepilot comparison: suite {html.escape(str(result.get('suite')))}, seeds "
             f"{html.escape(str(result.get('seeds')))}, camera {html.escape(str(result.get('camera')))}</h1>"]
    lines = []
    for p in pipelines:
        ps = s.get(p, {})
        lines.append(f"<li>{html.escape(PIPELINE_NAMES.get(p, p))}: ATE mean {_n(ps.get('ate_mean_m'), 1e3)} mm, "
                     f"position NEES mean {_n(ps.get('nees_position_mean'), 1, '.2f')}, "
                     f"{ps.get('completed')}/{ps.get('flights')} flights complete"
                     + (f"; failures: {html.escape('; '.join(ps['failures']))}" if ps.get("failures") else "")
                     + "</li>")
    if s.get("ate_ratio") is not None:
        lines.append(f"<li>ATE ratio smoother / EKF+UKF over {s['paired_flights']} paired flights: "
                     f"{s['ate_ratio']:.2f}; rows where the smoother is not better: "
                     f"{html.escape(', '.join(s['rows_candidate_not_better']) or 'none')}</li>")
        lines.append("<li>rows where the EKF+UKF's position RMSE exceeds the paper's: "
                     f"{html.escape(', '.join(s['rows_baseline_above_paper']) or 'none')}</li>")
    for p, cl in (s.get("closed_loop") or {}).items():
        misses = [f"{f['experiment']} {f['speed'] or ''} seed {f['seed']} ({f['ratio']:.2f})" for f in cl["runs"]
                  if not f["met"]]
        lines.append(f"<li>{html.escape(PIPELINE_NAMES.get(p, p))} closed loop: tracking within 1.2 x "
                     f"sqrt(truth tracking^2 + ATE^2) on {cl['met']} of {cl['flights']} flights"
                     + (f"; not on {html.escape(', '.join(misses))}" if misses else "") + "</li>")
    parts.append("<h2>Summary</h2><ul>" + "".join(lines) + "</ul>")
    parts.append("<p>Errors against the Vicon without alignment over the tracking phase, means over the seeds "
                 "that completed. 30 Hz: the VIO backend's estimates (paper: VIO); 200 Hz: the state the "
                 "controller flew on (paper: UKF). ATE: 30 Hz position RMS; RPE: 200 Hz, 1 s windows.</p>")
    parts.append(_summary_table(rows, pipelines))
    parts.append("<h2>The paper's tables</h2>")
    parts.append(_row_table(rows, pipelines, "position", "Tables I-II: position RMSE", 1e2, "cm"))
    parts.append(_row_table(rows, pipelines, "velocity", "Tables I-II: velocity RMSE", 1e2, "cm/s"))
    parts.append(_psi_table(rows, pipelines))
    parts.append("<h2>Time per component (wall time of its calls over the flight's duration)</h2>")
    parts.append(_timing_table(rows, pipelines))
    parts.append("<h2>Estimate errors</h2>")
    for r in rows:
        png = _row_figure(r, entries, flights, pipelines)
        if png is not None:
            parts.append(f"<h3>{html.escape(r['label'])}</h3><img src='{plots.png_data_uri(png)}'>")
    parts.append("<h2>Flights</h2><ul>" + "".join(
        f"<li><a href='{html.escape(e['folder'])}/report.html'>{html.escape(e['folder'])}</a>: "
        f"{html.escape(str(e['status']))}, ATE {_n(e['ate_m'], 1e3)} mm</li>" for e in entries) + "</ul>")
    parts.append("</body></html>")
    return "\n".join(parts)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


__all__ = ["write_comparison", "build_comparison", "load_entries", "flight_rpe", "above_paper"]
