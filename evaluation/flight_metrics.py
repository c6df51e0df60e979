"""The metric blocks of a run's ``metrics.json``, computed from a flight's arrays: pure functions, no I/O.

- :func:`tracking_metrics` -> ``"tracking"``: how well the true vehicle followed the setpoint,
- :func:`step_metrics` -> ``"step"``: rise time and overshoot of the step experiment,
- :func:`estimation_metrics` -> one entry of ``"estimation"``: an estimate against the ground truth, in the
  paper's terms (per-axis RMSE / STD of position and velocity, Psi RMSE / STD), ATE and position NEES,
- :func:`timing_metrics` -> ``"timing"``: medians and 99th percentiles of the estimator's per-call times.

Values are plain floats (or None) so that the dicts serialise to JSON as they are.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from evaluation.metrics import AXES, MetricsError, axis_stats, error_stats, psi_errors, angle_errors_deg
from evaluation.trajectory import PoseTrajectory, interpolate


def _vec(name: str, a: np.ndarray, n: int | None, cols: int | None) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    shape_ok = a.ndim == (1 if cols is None else 2) and (n is None or a.shape[0] == n) and (
        cols is None or a.shape[1] == cols)
    if not shape_ok:
        want = f"({n if n is not None else 'N'}{'' if cols is None else f', {cols}'})"
        raise MetricsError(f"{name} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise MetricsError(f"{name} contains non-finite values")
    return a


def tilt_deg(q_wxyz: np.ndarray) -> np.ndarray:
    """Tilt [deg] of body b3 from world e3 per sample, from R_wb[2, 2] = 1 - 2 (qx^2 + qy^2); (N, 4) -> (N,)."""
    q = np.asarray(q_wxyz, dtype=float)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    r22 = 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2)
    return np.degrees(np.arccos(np.clip(r22, -1.0, 1.0)))


def tracking_metrics(t: np.ndarray, p_w: np.ndarray, v_w: np.ndarray, q_wxyz: np.ndarray, p_d: np.ndarray,
                     v_d: np.ndarray, mask: np.ndarray | None = None) -> dict[str, Any]:
    """The ``"tracking"`` block: true state against the setpoint over the samples in ``mask``.

    t (N,) [s]; p_w, v_w (N, 3) true position [m] / velocity [m/s] in W; q_wxyz (N, 4) true attitude;
    p_d, v_d (N, 3) desired; mask (N,) bool, the tracking phase (None: all samples).
    Returns {"position_rmse_m": {"x","y","z","norm"}, "position_max_m", "tilt_max_deg",
    "velocity_rmse_mps": {"x","y","z","norm"}}; norm RMSE = sqrt(mean |e|^2).
    """
    t = _vec("t", t, None, None)
    n = t.shape[0]
    p_w, v_w = _vec("p_w", p_w, n, 3), _vec("v_w", v_w, n, 3)
    p_d, v_d = _vec("p_d", p_d, n, 3), _vec("v_d", v_d, n, 3)
    q = _vec("q_wxyz", q_wxyz, n, 4)
    m = np.ones(n, dtype=bool) if mask is None else np.asarray(mask)
    if m.shape != (n,) or m.dtype != bool:
        raise MetricsError(f"mask must be a boolean array of shape ({n},), got {m.dtype} {m.shape}")
    if not np.any(m):
        raise MetricsError("mask selects no samples: no tracking phase to evaluate")
    pos = axis_stats(p_w[m] - p_d[m])
    vel = axis_stats(v_w[m] - v_d[m])
    return {"position_rmse_m": pos.rmse_dict(), "position_max_m": pos.max_norm,
            "tilt_max_deg": float(np.max(tilt_deg(q[m]))), "velocity_rmse_mps": vel.rmse_dict()}


def _axis_index(a: str | int) -> int:
    if isinstance(a, str) and a in AXES:
        return AXES.index(a)
    if isinstance(a, (int, np.integer)) and 0 <= int(a) < 3:
        return int(a)
    raise MetricsError(f"step axis must be 'x', 'y', 'z' or 0..2, got {a!r}")


def step_metrics(t: np.ndarray, p_w: np.ndarray, step_times: Sequence[float], step_axes: Sequence[str | int],
                 step_size: float | Sequence[float], *, p_d: np.ndarray | None = None,
                 threshold_fraction: float = 0.1, baseline_window_s: float = 0.5) -> dict[str, Any]:
    """The ``"step"`` block: rise time and overshoot of each step.

    t (N,) [s]; p_w (N, 3) true position [m]; step k starts at ``step_times[k]`` [s] along
    ``step_axes[k]`` ('x' | 'y' | 'z') by ``step_size`` [m] (signed, NED: a 1 m climb is -1.0; one value
    or one per step). The old target is ``p_d`` just before the step when given, else the mean true
    position over ``baseline_window_s`` before it; the new target is old + step.
    Rise time [s]: from the step until |error| first drops below ``threshold_fraction`` * |step|
    (None if never within the window). Overshoot: largest excursion past the new target, along the step,
    divided by |step| (0 if none). The window of a step ends at the next step (or the end of data).
    Returns {"rise_time_s": {axis: float | None}, "overshoot": {axis: float}}.
    """
    t = _vec("t", t, None, None)
    n = t.shape[0]
    p_w = _vec("p_w", p_w, n, 3)
    if p_d is not None:
        p_d = _vec("p_d", p_d, n, 3)
    times = [float(s) for s in step_times]
    axes = [_axis_index(a) for a in step_axes]
    sizes = [float(step_size)] * len(times) if np.isscalar(step_size) else [float(s) for s in step_size]
    if not (len(times) == len(axes) == len(sizes)):
        raise MetricsError(f"step_times, step_axes and step_size differ in length: "
                           f"{len(times)}, {len(axes)}, {len(sizes)}")
    if len(set(axes)) != len(axes):
        raise MetricsError(f"each axis may step at most once (results are per axis), got {list(step_axes)}")
    if any(b <= a for a, b in zip(times, times[1:])):
        raise MetricsError(f"step_times must be increasing, got {times}")
    if times and (times[0] < t[0] or times[-1] >= t[-1]):
        raise MetricsError(f"step times {times} lie outside the data [{t[0]}, {t[-1]})")
    if any(abs(s) == 0.0 for s in sizes):
        raise MetricsError("step_size must be non-zero")
    rise: dict[str, float | None] = {}
    over: dict[str, float] = {}
    for k, (t0, ax, size) in enumerate(zip(times, axes, sizes)):
        t1 = times[k + 1] if k + 1 < len(times) else np.inf
        i0 = int(np.searchsorted(t, t0, side="left"))
        if p_d is not None:
            base = float(p_d[max(i0 - 1, 0), ax])
        else:
            before = (t >= t0 - baseline_window_s) & (t < t0)
            base = float(np.mean(p_w[before, ax])) if np.any(before) else float(p_w[i0, ax])
        target = base + size
        win = (t >= t0) & (t < t1)
        e = p_w[win, ax] - target
        inside = np.nonzero(np.abs(e) < threshold_fraction * abs(size))[0]
        name = AXES[ax]
        rise[name] = float(t[win][inside[0]] - t0) if len(inside) else None
        over[name] = float(max(0.0, np.max(np.sign(size) * e)) / abs(size))
    return {"rise_time_s": rise, "overshoot": over}


def position_covariance_world(R_wb: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Position covariances rotated into W: P_w = R_wb P_b R_wb^T, (N, 3, 3).

    R_wb (N, 3, 3) the estimate's attitudes; cov (N, 9, 9) ordered [rotation (body), position (body frame, as
    GTSAM's Pose3, whose retraction moves p by R_wb dp), velocity] as ``estimator.types.NavEstimate.cov``.
    Rows of cov that are all NaN (a sample without covariance) stay NaN.
    """
    R = np.asarray(R_wb, dtype=float)
    C = np.asarray(cov, dtype=float)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise MetricsError(f"R_wb must have shape (N, 3, 3), got {R.shape}")
    if C.shape != (R.shape[0], 9, 9):
        raise MetricsError(f"cov must have shape ({R.shape[0]}, 9, 9), got {C.shape}")
    P_b = C[:, 3:6, 3:6]
    return np.einsum("nij,njk,nlk->nil", R, P_b, R)


def nees(err: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared e^T P^-1 e per sample, (N, 3) x (N, 3, 3) -> (N,).

    For errors drawn from N(0, P) it is chi-square distributed with 3 degrees of freedom (mean 3). Every P must
    be symmetric positive definite (checked with a Cholesky factorisation)."""
    e = np.asarray(err, dtype=float)
    P = np.asarray(P, dtype=float)
    if e.ndim != 2 or e.shape[1] != 3 or P.shape != (e.shape[0], 3, 3):
        raise MetricsError(f"NEES needs errors (N, 3) and covariances (N, 3, 3), got {e.shape} and {P.shape}")
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(P))):
        raise MetricsError("NEES input contains non-finite values")
    Ps = 0.5 * (P + np.swapaxes(P, 1, 2))
    try:
        Lc = np.linalg.cholesky(Ps)
    except np.linalg.LinAlgError:
        raise MetricsError("a position covariance is not positive definite") from None
    y = np.linalg.solve(Lc, e[:, :, None])[:, :, 0]  # L y = e  ->  e^T P^-1 e = |y|^2
    return np.sum(y * y, axis=1)


def estimation_metrics(gt: PoseTrajectory, est: PoseTrajectory, position_cov_w: np.ndarray | None = None,
                       nees_reference: PoseTrajectory | None = None) -> dict[str, Any]:
    """One ``"estimation"`` entry: an estimate against the ground truth, no alignment (both in W, whose frame
    is fixed at take-off, as the paper does).

    The ground truth is interpolated at the estimate's times (estimate samples outside its span are
    dropped). position_cov_w (N, 3, 3), one per estimate sample, is the position covariance in W (see
    :func:`position_covariance_world`); samples without one are all-NaN. The NEES is computed against
    ``nees_reference`` (default gt): pass the simulator's true trajectory, since the motion capture's own
    noise is no part of the estimator's covariance.

    Returns {"n_samples", "position_rmse_m": {"x","y","z","norm"}, "position_std_m": {"x","y","z"},
    "velocity_rmse_mps": {"x","y","z","norm"}, "velocity_std_mps" (both None when either lacks velocity),
    "orientation_psi_rmse", "orientation_psi_std" (Psi(R_est, R_gt) = 0.5 tr(I - R_gt^T R_est),
    dimensionless), "orientation_rms_deg", "orientation_std_deg" (geodesic angle error), "ate_m" (RMS of
    |p_est - p_gt|, no alignment), "nees_position_mean" (mean position NEES over the samples with a
    covariance, None without any), "nees_samples"}. STD is the error's standard deviation (population).
    """
    if len(gt) < 2 or len(est) == 0:
        raise MetricsError(f"need >= 2 ground-truth and >= 1 estimate samples, got {len(gt)} and {len(est)}")
    if position_cov_w is not None:
        position_cov_w = np.asarray(position_cov_w, dtype=float)
        if position_cov_w.shape != (len(est), 3, 3):
            raise MetricsError(f"position_cov_w must have shape ({len(est)}, 3, 3), got {position_cov_w.shape}")
    keep = (est.t >= gt.t[0]) & (est.t <= gt.t[-1])
    if not np.any(keep):
        raise MetricsError(f"estimate times [{est.t[0]}, {est.t[-1]}] do not overlap the ground truth's "
                           f"[{gt.t[0]}, {gt.t[-1]}]")
    e = est.select(keep)
    ref = interpolate(gt, e.t)
    pos = axis_stats(e.p_w - ref.p_w)
    out: dict[str, Any] = {"n_samples": len(e), "position_rmse_m": pos.rmse_dict(),
                           "position_std_m": pos.std_dict(), "velocity_rmse_mps": None, "velocity_std_mps": None}
    if e.v_w is not None and ref.v_w is not None:
        vel = axis_stats(e.v_w - ref.v_w)
        out["velocity_rmse_mps"] = vel.rmse_dict()
        out["velocity_std_mps"] = vel.std_dict()
    R_e, R_g = e.R_wb, ref.R_wb
    ps = error_stats(psi_errors(R_e, R_g))
    an = error_stats(angle_errors_deg(R_e, R_g))
    out.update(orientation_psi_rmse=ps.rmse, orientation_psi_std=ps.std, orientation_rms_deg=an.rmse,
               orientation_std_deg=an.std, ate_m=pos.rmse_norm, nees_position_mean=None, nees_samples=0)
    if position_cov_w is not None:
        P = position_cov_w[keep]
        has = np.all(np.isfinite(P.reshape(len(P), -1)), axis=1)
        if np.any(has):
            p_ref = ref.p_w[has] if nees_reference is None else _reference_at(nees_reference, e.t[has]).p_w
            out["nees_position_mean"] = float(np.mean(nees(e.p_w[has] - p_ref, P[has])))
            out["nees_samples"] = int(np.count_nonzero(has))
    return out


def _reference_at(ref: PoseTrajectory, t: np.ndarray) -> PoseTrajectory:
    if t[0] < ref.t[0] or t[-1] > ref.t[-1]:
        raise MetricsError(f"the NEES reference [{ref.t[0]}, {ref.t[-1]}] does not cover the estimate's "
                           f"times [{t[0]}, {t[-1]}]")
    return interpolate(ref, t)


def percentile_stats(x: Sequence[float]) -> dict[str, float | None]:
    """{"median", "p99"} of a series (finite values only; None for an empty one)."""
    a = np.asarray(list(x), dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"median": None, "p99": None}
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99))}


def timing_metrics(timing: dict[str, Sequence[float]]) -> dict[str, Any]:
    """The ``"timing"`` block from the estimator's per-call wall times: {"frontend_ms", "backend_keyframe_ms",
    "front_us"} each {"median", "p99"} (None when a series is empty, e.g. no front end with the landmark
    camera), "backend_ms_per_frame_mean" (mean of "backend_frame_ms", every camera frame's smoother call),
    the sample counts "n": {series: count} and "total_s": {series: sum [s]} of the series in ms or us
(their share of the flight's duration is the component's CPU share)."""
    out: dict[str, Any] = {k: percentile_stats(timing.get(k, ())) for k in
                           ("frontend_ms", "backend_keyframe_ms", "front_us")}
    per_frame = np.asarray(list(timing.get("backend_frame_ms", ())), dtype=float)
    per_frame = per_frame[np.isfinite(per_frame)]
    out["backend_ms_per_frame_mean"] = float(np.mean(per_frame)) if per_frame.size else None
    out["n"] = {k: len(v) for k, v in timing.items()}
    unit = {"ms": 1e-3, "us": 1e-6}
    out["total_s"] = {k: float(np.nansum(np.asarray(list(v), float))) * unit[k.rsplit("_", 1)[-1]]
                      for k, v in timing.items() if k.rsplit("_", 1)[-1] in unit}
    return out
