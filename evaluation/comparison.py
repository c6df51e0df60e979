"""Side-by-side comparison of estimation pipelines over a suite of flights: pure math on metrics.json contents
and flight arrays, no I/O (evaluation/comparison_report.py reads the run folders and writes the report).

A *row* is one experiment at one speed (the paper's table rows); each pipeline's entry in it is the mean over
the seeds that completed, and the runs that did not complete are listed as failures.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np

from evaluation import paper
from evaluation.metrics import rpe
from evaluation.trajectory import PoseTrajectory

AXES = ("x", "y", "z")
RPE_DELTA_S = 1.0


@dataclass(frozen=True)
class RowKey:
    """One row: experiment and peak speed [m/s] (None for the step)."""

    experiment: str
    speed: float | None

    @property
    def label(self) -> str:
        return self.experiment if self.speed is None else f"{self.experiment} {self.speed:g} m/s"


def row_key(metrics: dict[str, Any]) -> RowKey:
    s = metrics.get("speed")
    return RowKey(metrics["experiment"], None if s is None else float(s))


def rpe_translation_rmse(t: np.ndarray, p_gt: np.ndarray, q_gt: np.ndarray, p_est: np.ndarray,
                         q_est: np.ndarray, delta_s: float = RPE_DELTA_S) -> float | None:
    """RMS translation part [m] of the relative pose error over delta_s [s] windows (every sample pair
    delta_s apart) of an estimate associated sample by sample with the ground truth: t (N,) [s], p (N, 3) [m],
    q (N, 4) wxyz. None if the span is shorter than delta_s."""
    t = np.asarray(t, float)
    if len(t) < 3:
        return None
    dt = float(np.median(np.diff(t)))
    d = int(round(delta_s / dt)) if dt > 0 else 0
    if d < 1 or d >= len(t):
        return None
    r = rpe(PoseTrajectory(t, p_gt, q_gt), PoseTrajectory(t, p_est, q_est), delta=d, all_pairs=True)
    return float(r.translation_stats.rmse)


def _get(d: Any, *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def run_entry(metrics: dict[str, Any], rpe_m: float | None = None) -> dict[str, Any]:
    """The numbers of one flight the comparison uses (None where the flight has none)."""
    est = metrics.get("estimation") or {}
    vio, ctl = est.get("vio") or {}, est.get("control") or {}
    timing = metrics.get("timing") or {}
    dur = metrics.get("sim_duration_s") or 0.0
    share = {}
    for k, v in (_get(timing, "total_s") or {}).items():
        share[k] = v / dur if dur > 0 and v is not None else None
    return {
        "experiment": metrics.get("experiment"), "speed": metrics.get("speed"), "seed": metrics.get("seed"),
        "estimator": metrics.get("estimator"), "camera": metrics.get("camera"),
        "status": metrics.get("status"), "completed": bool(metrics.get("completed")),
        "ate_m": vio.get("ate_m"), "ate_control_m": ctl.get("ate_m"), "rpe_1s_m": rpe_m,
        "position_rmse_vio_m": vio.get("position_rmse_m"), "position_rmse_control_m": ctl.get("position_rmse_m"),
        "position_std_vio_m": vio.get("position_std_m"), "position_std_control_m": ctl.get("position_std_m"),
        "velocity_rmse_mps": ctl.get("velocity_rmse_mps"), "velocity_std_mps": ctl.get("velocity_std_mps"),
        "psi_rmse_vio": vio.get("orientation_psi_rmse"), "psi_rmse_control": ctl.get("orientation_psi_rmse"),
        "psi_std_vio": vio.get("orientation_psi_std"), "psi_std_control": ctl.get("orientation_psi_std"),
        "orientation_rms_deg_vio": vio.get("orientation_rms_deg"), "nees_position_mean": vio.get("nees_position_mean"),
        "tracking_rmse_m": _get(metrics, "tracking", "position_rmse_m", "norm"),
        "timing": {k: timing.get(k) for k in ("frontend_ms", "backend_keyframe_ms", "front_us",
                                              "backend_ms_per_frame_mean")},
        "cpu_share": share, "realtime_factor": metrics.get("realtime_factor"),
    }


def _mean(xs: Iterable[Any]) -> float | None:
    v = [float(x) for x in xs if isinstance(x, (int, float)) and math.isfinite(x)]
    return float(np.mean(v)) if v else None


def _mean_axes(entries: Sequence[dict], key: str) -> dict[str, float | None] | None:
    if not any(isinstance(e.get(key), dict) for e in entries):
        return None
    return {a: _mean(_get(e, key, a) for e in entries) for a in AXES}


def pipeline_cell(entries: Sequence[dict]) -> dict[str, Any]:
    """One pipeline's entry of a row: means over the completed flights; failures: the others' seeds and
    statuses."""
    ok = [e for e in entries if e["completed"]]
    out: dict[str, Any] = {"flights": len(entries), "completed": len(ok),
                           "failures": [{"seed": e["seed"], "status": e["status"]} for e in entries
                                        if not e["completed"]]}
    for k in ("ate_m", "ate_control_m", "rpe_1s_m", "psi_rmse_vio", "psi_rmse_control", "psi_std_vio",
              "psi_std_control", "orientation_rms_deg_vio", "nees_position_mean", "tracking_rmse_m",
              "realtime_factor"):
        out[k] = _mean(e[k] for e in ok)
    for k in ("position_rmse_vio_m", "position_rmse_control_m", "position_std_vio_m", "position_std_control_m",
              "velocity_rmse_mps", "velocity_std_mps"):
        out[k] = _mean_axes(ok, k)
    comps = sorted({c for e in ok for c in (e.get("cpu_share") or {})})
    out["cpu_share"] = {c: _mean(_get(e, "cpu_share", c) for e in ok) for c in comps}
    out["timing_median"] = {k: _mean(_get(e, "timing", k, "median") for e in ok)
                            for k in ("frontend_ms", "backend_keyframe_ms", "front_us")}
    return out


def paper_cell(key: RowKey) -> dict[str, Any] | None:
    """The paper's numbers for the row (Tables I-III), None if the paper has no such row."""
    tab = paper.table_for(key.experiment, key.speed)
    if tab is None:
        return None
    out: dict[str, Any] = {
        "position_rmse_vio_m": {a: tab.rows[a].rmse_vio_m for a in AXES},
        "position_rmse_control_m": {a: tab.rows[a].rmse_ukf_m for a in AXES},
        "velocity_rmse_mps": {a: tab.rows[a].rmse_velocity_mps for a in AXES},
        "position_std_vio_m": {a: tab.rows[a].std_vio_m for a in AXES},
        "position_std_control_m": {a: tab.rows[a].std_ukf_m for a in AXES},
        "velocity_std_mps": {a: tab.rows[a].std_velocity_mps for a in AXES},
        "psi_rmse_vio": None, "psi_rmse_control": None,
    }
    if key.experiment == "figure8" and key.speed is not None:
        try:
            r = paper.table_iii_row(key.speed)
            out.update(psi_rmse_vio=r.rmse_vio, psi_rmse_control=r.rmse_ukf, psi_std_vio=r.std_vio,
                       psi_std_control=r.std_ukf)
        except paper.PaperDataError:
            pass
    return out


def above_paper(row: dict[str, Any], pipeline: str) -> bool:
    """Whether the pipeline's position RMSE on the row exceeds the paper's on some axis, for the 30 Hz VIO
    (the paper's VIO column) or the 200 Hz state (its UKF column); False for a row the paper has not."""
    ref = row.get("paper")
    if ref is None:
        return False
    for ours, theirs in (("position_rmse_vio_m", "position_rmse_vio_m"),
                         ("position_rmse_control_m", "position_rmse_control_m")):
        got = row[pipeline].get(ours) or {}
        if any(got.get(a) is None or got[a] > ref[theirs][a] for a in AXES):
            return True
    return False


def compare(entries: Sequence[dict[str, Any]], pipelines: Sequence[str], baseline: str = "ekf",
            candidate: str = "smoother") -> dict[str, Any]:
    """Rows (one per experiment and speed, in first-seen order) with the paper's cell and one cell per
    pipeline, and the summary: each pipeline's ATE averaged over the suite and seeds, the candidate/baseline
    ratio of those averages (on the flights both completed), the rows where the candidate is not better,
    the NEES means and every failure."""
    keys: list[RowKey] = []
    for e in entries:
        k = RowKey(e["experiment"], None if e["speed"] is None else float(e["speed"]))
        if k not in keys:
            keys.append(k)
    rows = []
    for k in keys:
        mine = [e for e in entries if e["experiment"] == k.experiment and
                (e["speed"] is None if k.speed is None else e["speed"] is not None and float(e["speed"]) == k.speed)]
        cells = {p: pipeline_cell([e for e in mine if e["estimator"] == p]) for p in pipelines}
        rows.append({"experiment": k.experiment, "speed": k.speed, "label": k.label, "paper": paper_cell(k),
                     **cells})
    summary: dict[str, Any] = {"pipelines": list(pipelines)}
    done = {(e["experiment"], e["speed"], e["seed"], e["estimator"]): e for e in entries if e["completed"]}
    for p in pipelines:
        mine = [e for e in entries if e["estimator"] == p]
        summary[p] = {"ate_mean_m": _mean(e["ate_m"] for e in mine if e["completed"]),
                      "nees_position_mean": _mean(e["nees_position_mean"] for e in mine if e["completed"]),
                      "flights": len(mine), "completed": sum(e["completed"] for e in mine),
                      "failures": [f"{e['experiment']} {e['speed']} seed {e['seed']}: {e['status']}"
                                   for e in mine if not e["completed"]]}
    if baseline in pipelines and candidate in pipelines:
        both = [(done[(x, s, n, baseline)], done[(x, s, n, candidate)]) for (x, s, n, p) in done
                if p == baseline and (x, s, n, candidate) in done]
        a_b = _mean(b["ate_m"] for b, _ in both)
        a_c = _mean(c["ate_m"] for _, c in both)
        summary["paired_flights"] = len(both)
        summary["ate_ratio"] = a_c / a_b if a_b and a_c is not None else None
        not_better = []
        for r in rows:  # on the row's paired flights
            pairs = [(b, c) for b, c in both if b["experiment"] == r["experiment"] and b["speed"] == r["speed"]]
            r["paired_ate_m"] = {baseline: _mean(b["ate_m"] for b, _ in pairs),
                                 candidate: _mean(c["ate_m"] for _, c in pairs)}
            a_b, a_c = r["paired_ate_m"][baseline], r["paired_ate_m"][candidate]
            if a_b is None or a_c is None or a_c >= a_b:
                not_better.append(r["label"])
        summary["rows_candidate_not_better"] = not_better
        summary["rows_baseline_above_paper"] = [r["label"] for r in rows if above_paper(r, baseline)]
    if "truth" in pipelines:
        summary["closed_loop"] = {p: closed_loop(done, p) for p in pipelines if p != "truth"}
    return {"rows": rows, "summary": summary}


CLOSED_LOOP_FACTOR = 1.2
"""Issue 3's closed-loop criterion: a VIO flight's tracking RMSE is at most this times the quadrature sum of
the truth-flown tracking RMSE and the VIO's ATE, on the same experiment and seed."""


def closed_loop(done: dict[tuple, dict[str, Any]], pipeline: str) -> dict[str, Any]:
    """Each completed ``pipeline`` flight against the truth-flown one of its experiment and seed: tracking
    [m] / sqrt(truth tracking^2 + ATE^2), met when at most CLOSED_LOOP_FACTOR. done: (experiment, speed, seed,
    estimator) -> entry, completed flights only."""
    flights = []
    for (x, s, n, p), e in done.items():
        t = done.get((x, s, n, "truth"))
        if p != pipeline or t is None or None in (e["tracking_rmse_m"], e["ate_m"], t["tracking_rmse_m"]):
            continue
        bound = math.hypot(t["tracking_rmse_m"], e["ate_m"])
        ratio = e["tracking_rmse_m"] / bound if bound > 0 else math.inf
        flights.append({"experiment": x, "speed": s, "seed": n, "tracking_m": e["tracking_rmse_m"],
                        "truth_tracking_m": t["tracking_rmse_m"], "ate_m": e["ate_m"], "ratio": ratio,
                        "met": ratio <= CLOSED_LOOP_FACTOR})
    return {"flights": len(flights), "met": sum(f["met"] for f in flights), "runs": flights}
