"""A campaign's summary: from each flight's metrics.json (and a few numbers of its flown path) to counts,
failures with their seeds and re-run commands, accuracy distributions and per-fault outcomes; and its files
(``campaign_summary.json``, ``report.md``, ``campaign_plots.png``).

A flight **fails** (:func:`flight_outcome`) if its job failed (no run folder), it crashed, it left the room's
flight box (geofence breach), or it diverged without recovering: the divergence failsafe took over but the
vehicle was not on the ground at the end, or the controller's estimate was off the truth by more than
``max_estimate_error_m`` without the failsafe taking over. A flight that did not complete for another reason,
or did not end on the ground, fails too. A failsafe that held and landed inside the box is a *recovered*
divergence (counted, not a failure): that is what the failsafe is for.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from evaluation import plots
from evaluation.atomic import atomic_write_bytes, atomic_write_text

SUMMARY_FILE = "campaign_summary.json"
REPORT_FILE = "report.md"
PLOTS_FILE = "campaign_plots.png"
ACCURACY_KEYS = ("tracking_rmse_m", "vio_ate_m", "control_ate_m")


@dataclass(frozen=True)
class FailureCriteria:
    """Thresholds of :func:`flight_outcome` (defaults in brackets)."""

    geofence_tolerance_m: float = 0.0
    """How far the true position may leave the room's flight box before it is a breach [m] [0]."""
    max_estimate_error_m: float = 0.5
    """Largest |p_est - p_w| over the flight that is not a divergence [m] [0.5]."""
    landed_height_m: float = 0.05
    """At the end, the body's centre at most this far above its resting height counts as landed [m] [0.05]
    (as phonepilot fly's metrics "failsafe": "landed")."""
    landed_speed_mps: float = 0.5
    """... and at most this fast (a flight's log ends at touch-down, at touch-down speed) [m/s] [0.5]."""


def path_checks(p_w: np.ndarray, v_w: np.ndarray, p_est: np.ndarray | None, box_lo: np.ndarray,
                box_hi: np.ndarray, ground_z: float) -> dict[str, float]:
    """Numbers of a flown path that metrics.json does not hold. p_w, v_w, p_est (N, 3) NED [m], [m/s] (the
    truth and the controller's estimate; p_est None for a truth flight); box_lo, box_hi (3,) the flight box;
    ground_z: NED z of the body's centre at rest on the floor [m].

    Returns geofence_excursion_m (the farthest the truth went outside the box, 0 inside), estimate_error_max_m
    (max |p_est - p_w|, 0 without an estimate), final_height_m (above the resting height), final_speed_mps."""
    p_w, v_w = np.asarray(p_w, float), np.asarray(v_w, float)
    if p_w.ndim != 2 or p_w.shape[1] != 3 or not len(p_w) or v_w.shape != p_w.shape:
        raise ValueError(f"p_w and v_w must be (N, 3) with N >= 1, got {p_w.shape} and {v_w.shape}")
    lo, hi = np.asarray(box_lo, float), np.asarray(box_hi, float)
    out = np.maximum(lo - p_w, p_w - hi)  # > 0 where outside along that axis
    err = 0.0
    if p_est is not None:
        p_est = np.asarray(p_est, float)
        if p_est.shape != p_w.shape:
            raise ValueError(f"p_est must have the shape of p_w {p_w.shape}, got {p_est.shape}")
        e = np.linalg.norm(p_est - p_w, axis=1)
        err = float(np.max(np.where(np.isfinite(e), e, np.inf)))
    return {"geofence_excursion_m": float(max(0.0, np.max(out))), "estimate_error_max_m": err,
            "final_height_m": float(ground_z - p_w[-1, 2]), "final_speed_mps": float(np.linalg.norm(v_w[-1]))}


def failsafe_reason(metrics: dict) -> str | None:
    """Why a failsafe took over the flight, or None: metrics["failsafe"] is a reason string (or null), or
    fly's block {"fired", "landing", "reason", ...}: its reason, when it landed the vehicle or gave one."""
    f = metrics.get("failsafe")
    if isinstance(f, dict):
        if f.get("reason"):
            return str(f["reason"])
        return "failsafe landing" if f.get("landing") else None
    return str(f) if f else None


def flight_outcome(record: dict, criteria: FailureCriteria = FailureCriteria()) -> dict:
    """{"ok", "reasons" (each "<class>: <detail>", class one of job, crash, geofence, divergence, incomplete,
    landing), "failsafe" (reason or None), "recovered" (a failsafe that landed safely)} of one flight record
    (see :func:`summarize`). A pending record (not flown yet) is neither ok nor failed: ok None."""
    status = record.get("job_status")
    if status == "pending":
        return {"ok": None, "reasons": [], "failsafe": None, "recovered": False}
    m, c = record.get("metrics"), record.get("checks")
    if status == "failed" or m is None:
        first = (record.get("error") or "no metrics.json").strip().splitlines()
        return {"ok": False, "reasons": [f"job: {first[0] if first else 'failed'}"], "failsafe": None,
                "recovered": False}
    reasons = []
    fs = failsafe_reason(m)
    if m.get("crashed"):
        st = str(m.get("status", ""))
        reasons.append(f"crash: {st.split(':', 1)[1].strip() if ':' in st else st or 'crashed'}")
    landed = None
    if c is not None:
        if c["geofence_excursion_m"] > criteria.geofence_tolerance_m:
            reasons.append(f"geofence: {c['geofence_excursion_m']:.3f} m outside the flight box")
        landed = (c["final_height_m"] <= criteria.landed_height_m
                  and c["final_speed_mps"] <= criteria.landed_speed_mps)
        if fs is None and c["estimate_error_max_m"] > criteria.max_estimate_error_m:
            reasons.append(f"divergence: estimate {c['estimate_error_max_m']:.2f} m off the truth, no failsafe")
    if not m.get("crashed"):
        if fs is not None and landed is False:
            reasons.append(f"divergence: failsafe ({fs}) did not land by the end of the flight")
        elif fs is None and not m.get("completed"):
            reasons.append(f"incomplete: {m.get('status', 'incomplete')}")
        elif fs is None and landed is False:
            reasons.append(f"landing: ended {c['final_height_m']:.2f} m above the floor at "
                           f"{c['final_speed_mps']:.2f} m/s")
    ok = not reasons
    return {"ok": ok, "reasons": reasons, "failsafe": fs, "recovered": ok and fs is not None}


def distribution(values: Sequence[float | None]) -> dict[str, Any]:
    """n, median, p90, max, mean of the finite values (None each when there are none)."""
    v = np.array([x for x in values if x is not None and math.isfinite(x)], float)
    if not v.size:
        return {"n": 0, "median": None, "p90": None, "max": None, "mean": None}
    return {"n": int(v.size), "median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
            "max": float(np.max(v)), "mean": float(np.mean(v))}


def accuracy_of(metrics: dict | None) -> dict[str, float | None]:
    """tracking_rmse_m (position RMSE against the setpoint, tracking phase), vio_ate_m (keyframe estimates),
    control_ate_m (the 200 Hz state flown on) of a metrics.json; None where absent."""
    m = metrics or {}
    tr = ((m.get("tracking") or {}).get("position_rmse_m") or {}).get("norm")
    est = m.get("estimation") or {}
    vio = (est.get("vio") or {}).get("ate_m")
    ctl = (est.get("control") or {}).get("ate_m")
    return {"tracking_rmse_m": tr, "vio_ate_m": vio, "control_ate_m": ctl}


def summarize(records: Sequence[dict], criteria: FailureCriteria = FailureCriteria(),
              meta: dict | None = None) -> dict:
    """The campaign summary of flight records, one per flight in campaign order. A record: name, k, seed,
    job_status (done, skipped, failed or pending), error (the job's log tail when failed), metrics (the
    flight's metrics.json or None), checks (:func:`path_checks` or None), faults (the injected fault kinds),
    sampled (the randomised values), rerun (the command that flies it alone)."""
    rows, failed = [], []
    by_reason: dict[str, int] = {}
    per_fault: dict[str, dict[str, int]] = {}
    counts = {"flights": len(records), "finished": 0, "pending": 0, "ok": 0, "failures": 0,
              "failsafe_recovered": 0}
    for r in records:
        o = flight_outcome(r, criteria)
        acc = accuracy_of(r.get("metrics"))
        row = {"name": r["name"], "k": r.get("k"), "seed": r.get("seed"), "job_status": r.get("job_status"),
               "ok": o["ok"], "reasons": o["reasons"], "failsafe": o["failsafe"], "recovered": o["recovered"],
               "status": (r.get("metrics") or {}).get("status"), **acc,
               "checks": r.get("checks"), "faults": list(r.get("faults") or []), "sampled": r.get("sampled"),
               "rerun": r.get("rerun")}
        rows.append(row)
        if o["ok"] is None:
            counts["pending"] += 1
            continue
        counts["finished"] += 1
        counts["ok" if o["ok"] else "failures"] += 1
        counts["failsafe_recovered"] += int(o["recovered"])
        for reason in o["reasons"]:
            cls = reason.split(":", 1)[0]
            by_reason[cls] = by_reason.get(cls, 0) + 1
        if not o["ok"]:
            failed.append({k: row[k] for k in ("name", "k", "seed", "reasons", "status", "rerun")})
        for kind in sorted(set(row["faults"])) or ["none"]:
            f = per_fault.setdefault(kind, {"flights": 0, "failures": 0, "failsafe": 0})
            f["flights"] += 1
            f["failures"] += int(not o["ok"])
            f["failsafe"] += int(o["failsafe"] is not None)
    done = [row for row in rows if row["ok"] is not None]
    accuracy = {k: distribution([row[k] for row in done]) for k in ACCURACY_KEYS}
    return {**(meta or {}), **counts, "by_reason": by_reason, "failed": failed, "accuracy": accuracy,
            "faults": per_fault, "criteria": asdict(criteria), "flights_table": rows}


# ---- files ----------------------------------------------------------------------------------------------


def write_summary_json(out: Path, summary: dict) -> Path:
    """out/campaign_summary.json, written atomically (a reader never sees half of it)."""
    text = json.dumps(_finite(summary), indent=2, default=_json_default, allow_nan=False)
    return atomic_write_text(Path(out) / SUMMARY_FILE, text + "\n")


def _mm(x: float | None) -> str:
    return "-" if x is None else f"{x * 1e3:.1f}"


def report_markdown(summary: dict) -> str:
    """report.md: the headline counts, the failures with their re-run commands, the accuracy table, the
    per-fault outcomes, the plots."""
    s = summary
    lines = [f"# Campaign: {s.get('flights')} {s.get('experiment', '')} flights", ""]
    what = ", ".join(f"{k} {s[k]}" for k in ("camera", "estimator", "base_seed", "randomize", "faults_file")
                     if k in s)
    if what:
        lines += [what, ""]
    lines += [f"**{s['ok']} ok, {s['failures']} failures** of {s['finished']} finished flights "
              f"({s['pending']} not flown); {s['failsafe_recovered']} divergences caught and landed by the "
              f"failsafe.", ""]
    if s["by_reason"]:
        lines += ["Failure reasons: " + ", ".join(f"{k} {v}" for k, v in sorted(s["by_reason"].items())), ""]
    if s["failed"]:
        lines += ["## Failures", "", "| flight | seed | reasons | re-run alone |", "| --- | --- | --- | --- |"]
        for f in s["failed"]:
            lines.append(f"| {f['name']} | {f['seed']} | {'; '.join(f['reasons'])} | `{f['rerun']}` |")
        lines.append("")
    lines += ["## Accuracy [mm]", "", "| quantity | n | median | p90 | max | mean |",
              "| --- | --- | --- | --- | --- | --- |"]
    for k in ACCURACY_KEYS:
        d = s["accuracy"][k]
        lines.append(f"| {k.removesuffix('_m')} | {d['n']} | {_mm(d['median'])} | {_mm(d['p90'])} | "
                     f"{_mm(d['max'])} | {_mm(d['mean'])} |")
    lines += ["", "## Faults", "", "| fault | flights | failures | failsafe |", "| --- | --- | --- | --- |"]
    for kind, f in sorted(s["faults"].items()):
        lines.append(f"| {kind} | {f['flights']} | {f['failures']} | {f['failsafe']} |")
    lines += ["", f"![accuracy distributions]({PLOTS_FILE})", ""]
    return "\n".join(lines)


def plot_campaign(summary: dict):
    """A figure: histograms of the tracking RMSE and the VIO ATE [mm], and the VIO ATE against each flight's
    sensor noise scale and speed (failures in red)."""
    from matplotlib.figure import Figure
    rows = [r for r in summary["flights_table"] if r["ok"] is not None]
    fig = Figure(figsize=(10, 6.5))
    axs = fig.subplots(2, 2)
    for ax, key, colour in ((axs[0, 0], "tracking_rmse_m", plots.TRUE), (axs[0, 1], "vio_ate_m", plots.VIO)):
        v = [r[key] * 1e3 for r in rows if r[key] is not None]
        if v:
            ax.hist(v, bins=min(30, max(5, len(v) // 4)), color=colour, alpha=0.8)
        ax.set_xlabel(f"{key.removesuffix('_m')} [mm]")
        ax.set_ylabel("flights")
        ax.grid(True, alpha=0.3)
    for ax, key, label in ((axs[1, 0], "noise_scale", "sensor noise scale [-]"),
                           (axs[1, 1], "speed", "peak speed [m/s]")):
        for ok, colour in ((True, plots.CONTROL), (False, "tab:red")):
            pts = [((r["sampled"] or {}).get(key), r["vio_ate_m"]) for r in rows if r["ok"] is ok]
            pts = [(x, y * 1e3) for x, y in pts if x is not None and y is not None]
            if pts:
                x, y = zip(*pts)
                ax.scatter(x, y, s=10, color=colour, label="ok" if ok else "failed")
        ax.set_xlabel(label)
        ax.set_ylabel("VIO ATE [mm]")
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(f"campaign: {summary['ok']} ok, {summary['failures']} failed of {summary['finished']}")
    return fig


def write_campaign_report(out: Path, summary: dict) -> dict[str, Path]:
    """campaign_summary.json, report.md and campaign_plots.png in out, each written atomically."""
    out = Path(out)
    paths = {"summary": write_summary_json(out, summary)}
    paths["plots"] = atomic_write_bytes(out / PLOTS_FILE, plots.to_png(plot_campaign(summary)))
    paths["report"] = atomic_write_text(out / REPORT_FILE, report_markdown(summary))
    return paths


def _finite(o):
    """o with every non-finite float replaced by None (JSON has no NaN or infinity)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
