"""Batch reference: the smoother's whole recorded graph optimised at once (Levenberg-Marquardt).

The fixed-lag smoother (estimator/smoother.py, ``SmootherOptions(record_graph=True)``) keeps every factor it was
given and each key's initial guess (``Smoother.recorded``, a ``Recording``). Optimising that graph in one piece
gives the accuracy the fixed-lag smoother can at best approach on the identical measurements and data
association (issue 3, "Optimality": fixed-lag ATE <= 1.15 x batch ATE + 3 mm). The robust (Huber) noise is
inside the factors, so the graph error here is the same robust cost the smoother minimised.

Keys: X(i) pose, V(i) velocity, B(i) bias of keyframe i; L(j) landmark of track id j (as in the smoother);
with the smoother's calibration options also e0 (the extrinsic T_bc), d0 (the time offset t_d) and W(i) (the
camera pose of keyframe i), estimator/smoother_calib.py: the batch estimates them with everything else.

Re-identified landmarks: when the smoother's landmark map re-identifies a returning point, the new landmark L(j)
gets a prior at the map point, a summary of the earlier landmark's observations, which are in the graph too.
The same data association in one batch means L(j) *is* the earlier landmark: given the association
(``same_point``: L(j) key -> key of the landmark it re-identifies) the batch re-keys L(j)'s factors onto that
landmark and drops the prior, so no measurement counts twice. Without it the priors stay (``map_priors`` > 0).
"""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np

from estimator.types import NavEstimate

__all__ = ["BatchError", "BatchResult", "optimize_batch", "merge_reidentified", "batch_ate", "position_ate",
           "keyframe_estimates"]


class BatchError(ValueError):
    """A recording or argument the batch reference cannot work with (no keyframes, missing keys, ...)."""


@dataclass(frozen=True)
class BatchResult:
    """The batch optimum of a recording.

    estimates: one NavEstimate per keyframe, sorted by time (cov only on the last one, if asked for: the joint
    marginal (9, 9) [rotation (body), position (body, as Pose3), velocity (body)] as the smoother gives it);
    error_before / error_after: graph error (0.5 x the sum of squared whitened, robust residuals) at the start
    values and at the optimum; iterations: LM iterations; landmarks (after merging), keyframes: key counts;
    merged: re-identified landmarks merged into the landmark they re-identify; map_priors: landmark priors left
    in the graph; graph: the graph optimised (the recorded one, merged); values: the optimum; T_bc (4, 4) and
    t_d [s]: the batch's calibration estimates when the recording holds them (else None).
    """

    estimates: list[NavEstimate]
    error_before: float
    error_after: float
    iterations: int
    landmarks: int
    keyframes: int
    merged: int
    map_priors: int
    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    T_bc: np.ndarray | None = None
    t_d: float | None = None


_ACCESSORS = {"x": "atPose3", "v": "atVector", "b": "atConstantBias", "l": "atPoint3", "e": "atPose3",
              "w": "atPose3", "d": "atVector"}
_E, _D = gtsam.symbol("e", 0), gtsam.symbol("d", 0)


def _copy_key(dst: gtsam.Values, src: gtsam.Values, key: int) -> None:
    c = chr(gtsam.Symbol(key).chr())
    if c not in _ACCESSORS:
        raise BatchError(f"key {gtsam.DefaultKeyFormatter(key)} has an unknown symbol {c!r}")
    dst.insert(key, getattr(src, _ACCESSORS[c])(key))


def merge_reidentified(graph: gtsam.NonlinearFactorGraph, same_point: Mapping[int, int]
                       ) -> tuple[gtsam.NonlinearFactorGraph, int]:
    """The graph with each landmark key of ``same_point`` (L(j) -> key of the landmark L(j) re-identifies;
    chains followed to the first landmark) replaced by that landmark, and the priors (PriorFactorPoint3) on
    the merged keys dropped. Associations whose target is not in the graph are ignored.
    Returns (graph, number of keys merged)."""
    keys = set(graph.keyVector())

    def root(k: int) -> int:
        seen = {k}
        while k in same_point and same_point[k] in keys:
            k = same_point[k]
            if k in seen:
                raise BatchError(f"same_point has a cycle through {gtsam.DefaultKeyFormatter(k)}")
            seen.add(k)
        return k

    to = {k: r for k in same_point if k in keys and (r := root(k)) != k}
    if not to:
        return graph, 0
    out = gtsam.NonlinearFactorGraph()
    for n in range(graph.size()):
        f = graph.at(n)
        if f is None:
            continue
        fk = list(f.keys())
        if any(k in to for k in fk):
            if isinstance(f, gtsam.PriorFactorPoint3):
                continue  # the map prior: the merged landmark's own observations carry its information
            f = f.rekey([to.get(k, k) for k in fk])
        out.add(f)
    return out, len(to)


def _start_values(graph: gtsam.NonlinearFactorGraph, recording, initial: str) -> gtsam.Values:
    """Values for every key of the graph: from ``recording.latest`` (falling back to the insertion guess for a
    key the smoother never estimated, e.g. the state of a final reset) or from ``recording.initial``."""
    if initial not in ("latest", "initial"):
        raise BatchError(f"initial must be 'latest' or 'initial', got {initial!r}")
    out = gtsam.Values()
    sources = (recording.latest, recording.initial) if initial == "latest" else (recording.initial,)
    for k in graph.keyVector():
        for src in sources:
            if src.exists(k):
                _copy_key(out, src, k)
                break
        else:
            raise BatchError(f"key {gtsam.DefaultKeyFormatter(k)} of the recorded graph has no {initial} value")
    return out


def keyframe_estimates(values: gtsam.Values, keyframe_t: dict[int, float]) -> list[NavEstimate]:
    """NavEstimate (no cov) of each keyframe pose key in ``keyframe_t`` (pose key -> t [s]) that ``values``
    holds with its velocity and bias, sorted by time."""
    out = []
    for kx, t in sorted(keyframe_t.items(), key=lambda kv: kv[1]):
        i = gtsam.Symbol(kx).index()
        kv, kb = gtsam.symbol("v", i), gtsam.symbol("b", i)
        if not (values.exists(kx) and values.exists(kv) and values.exists(kb)):
            continue
        pose, b = values.atPose3(kx), values.atConstantBias(kb)
        out.append(NavEstimate(float(t), pose.rotation().matrix(), np.asarray(pose.translation(), float),
                               np.asarray(values.atVector(kv), float), np.asarray(b.accelerometer(), float),
                               np.asarray(b.gyroscope(), float)))
    return out


def _last_covariance(graph, values, est: NavEstimate, i: int) -> np.ndarray | None:
    """Joint marginal (9, 9) of X(i), V(i) at the optimum, velocity rotated into the body (as the smoother);
    None if GTSAM cannot compute it."""
    try:
        J = gtsam.Marginals(graph, values).jointMarginalCovariance(
            [gtsam.symbol("x", i), gtsam.symbol("v", i)]).fullMatrix()
    except RuntimeError:
        return None
    T = np.eye(9)
    T[6:, 6:] = est.R_wb.T
    return T @ J @ T.T


def optimize_batch(recording, max_iterations: int = 100, initial: Literal["latest", "initial"] = "latest",
                   relative_tol: float = 1e-7, covariance: bool = False,
                   same_point: Mapping[int, int] | None = None) -> BatchResult:
    """Optimise the recorded graph at once with Levenberg-Marquardt.

    recording: a ``Recording`` (``Smoother.recorded``); initial: start from the smoother's newest estimate of
    every key ("latest", the natural start) or from the guesses at insertion ("initial"); relative_tol: LM stops
    when the error decreases by less than this fraction (1e-7: measured on a 63 s flight, 8 iterations and
    keyframes within 9 um of a 1e-8 run, which took 76 iterations on a flat tail of two-view landmarks);
    covariance: add the marginal covariance of the last keyframe; same_point: re-identifications to merge
    (landmark key -> key of the landmark it re-identifies), default ``recording.same_point`` if the recording
    has one, else none ({} keeps the map priors). Raises BatchError for a recording without keyframes or
    factors, or with keys lacking a value."""
    if recording is None:
        raise BatchError("no recording: run the smoother with SmootherOptions(record_graph=True)")
    if not recording.keyframe_t:
        raise BatchError("the recording holds no keyframes (was the smoother initialised and fed?)")
    if recording.graph.size() == 0:
        raise BatchError("the recording holds no factors")
    if max_iterations < 1:
        raise BatchError(f"max_iterations must be >= 1, got {max_iterations}")
    if same_point is None:
        same_point = getattr(recording, "same_point", None) or {}
    graph, n_merged = merge_reidentified(recording.graph, same_point)
    start = _start_values(graph, recording, initial)
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(int(max_iterations))
    p.setRelativeErrorTol(relative_tol)
    p.setAbsoluteErrorTol(0.0)
    p.setDiagonalDamping(True)  # poses, biases and landmarks are scaled very differently
    p.setVerbosityLM("SILENT")
    opt = gtsam.LevenbergMarquardtOptimizer(graph, start, p)
    error_before = graph.error(start)
    try:
        values = opt.optimize()
    except RuntimeError as e:  # an indeterminate system: a graph the smoother could not have solved either
        raise BatchError(f"LM failed on the recorded graph: {e}") from e
    ests = keyframe_estimates(values, recording.keyframe_t)
    if not ests:
        raise BatchError("no keyframe of the recording has pose, velocity and bias values")
    if covariance:
        last_key = max(recording.keyframe_t, key=recording.keyframe_t.get)
        e = ests[-1]
        cov = _last_covariance(graph, values, e, gtsam.Symbol(last_key).index())
        ests[-1] = NavEstimate(e.t, e.R_wb, e.p_w, e.v_w, e.b_a, e.b_g, cov)
    n_lm = sum(1 for k in values.keys() if gtsam.Symbol(k).chr() == ord("l"))
    n_priors = sum(1 for n in range(graph.size()) if isinstance(graph.at(n), gtsam.PriorFactorPoint3))
    T_bc = values.atPose3(_E).matrix() if values.exists(_E) else None
    t_d = float(values.atVector(_D)[0]) if values.exists(_D) else None
    return BatchResult(ests, float(error_before), float(graph.error(values)), int(opt.iterations()), n_lm,
                       len(ests), n_merged, n_priors, graph, values, T_bc, t_d)


def position_ate(estimates: list[NavEstimate], truth_t: np.ndarray, truth_p: np.ndarray) -> float:
    """Position ATE [m]: RMS over the estimates of |p_w - p_true(t)|, the truth (N,) times [s] and (N, 3)
    positions interpolated linearly at each estimate's time; no alignment (both in the world NED)."""
    tt, tp = np.asarray(truth_t, float), np.asarray(truth_p, float)
    if tt.ndim != 1 or tp.shape != (len(tt), 3) or len(tt) < 2:
        raise BatchError(f"truth_t (N,) and truth_p (N, 3) with N >= 2 expected, got {tt.shape}, {tp.shape}")
    if not np.all(np.diff(tt) > 0):
        raise BatchError("truth_t must be strictly increasing")
    if not estimates:
        raise BatchError("no estimates to evaluate")
    t = np.array([e.t for e in estimates])
    if t.min() < tt[0] - 1e-9 or t.max() > tt[-1] + 1e-9:
        raise BatchError(f"estimate times [{t.min()}, {t.max()}] s leave the truth's [{tt[0]}, {tt[-1]}] s")
    p_true = np.stack([np.interp(t, tt, tp[:, a]) for a in range(3)], axis=1)
    e = np.array([est.p_w for est in estimates]) - p_true
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))


def batch_ate(recording, truth_t: np.ndarray, truth_p: np.ndarray, fixed_lag: list[NavEstimate] | None = None,
              batch: BatchResult | None = None, match_tol_s: float = 1e-6) -> dict:
    """Fixed-lag and batch position ATE [m] against the truth at the same keyframe times (no alignment).

    fixed_lag: the smoother's online keyframe estimates (what ``add_frame`` returned at keyframes, e.g.
    ``SmootherStateSource.vio_estimates``); None: the final fixed-lag values of the recording
    (``recording.latest``). Only keyframes present on both sides (times within match_tol_s) count. batch: a
    result of :func:`optimize_batch` to reuse (default: optimise from "latest" now).
    Returns {"fixed_lag_ate_m", "batch_ate_m", "keyframes" (matched count)}."""
    res = batch if batch is not None else optimize_batch(recording)
    if fixed_lag is None:
        fixed_lag = keyframe_estimates(recording.latest, recording.keyframe_t)
    b_t = np.array([e.t for e in res.estimates])
    fl, bt = [], []
    for e in sorted(fixed_lag, key=lambda e: e.t):
        k = int(np.argmin(np.abs(b_t - e.t)))
        if abs(b_t[k] - e.t) <= match_tol_s:
            fl.append(e)
            bt.append(res.estimates[k])
    if not fl:
        raise BatchError("no fixed-lag estimate falls on a keyframe time of the recording")
    return {"fixed_lag_ate_m": position_ate(fl, truth_t, truth_p),
            "batch_ate_m": position_ate(bt, truth_t, truth_p), "keyframes": len(fl)}
