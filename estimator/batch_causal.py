"""Causal batch: the recorded graph as it stood after a keyframe's update, optimised at once and read at that
keyframe.

The batch reference (estimator/batch.py) smooths every keyframe with the whole flight's measurements, later ones
included, which no online estimator has. Cut the recording after the update of keyframe k and optimise that
prefix (Levenberg-Marquardt): its estimate of keyframe k is the best an online estimator can give at k on the
identical measurements and data association. Against the fixed-lag smoother's online estimate of the same
keyframes it measures what the fixed lag's marginalisation loses; against the full batch, what hindsight gains.
Each cut is a batch of its own, so sample the flight (``every_s``) rather than take every keyframe.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import gtsam

from estimator.batch import BatchError, optimize_batch
from estimator.types import NavEstimate

__all__ = ["RecordingPrefix", "prefix", "causal_estimates"]


@dataclass
class RecordingPrefix:
    """The part of a ``Recording`` (estimator/smoother.py) given up to one update: what
    :func:`estimator.batch.optimize_batch` reads (graph, keyframe_t, initial, latest, same_point)."""

    graph: gtsam.NonlinearFactorGraph
    keyframe_t: dict[int, float]
    initial: gtsam.Values
    latest: gtsam.Values
    same_point: dict[int, int] = field(default_factory=dict)


def _checkpoints(recording) -> list[tuple[float, int, int]]:
    cps = getattr(recording, "checkpoints", None)
    if not cps:
        raise BatchError("the recording has no checkpoints (record it with SmootherOptions(record_graph=True))")
    return cps


def prefix(recording, n_update: int) -> RecordingPrefix:
    """The recording as it stood after its update number n_update (0: the initialisation; index into
    ``recording.checkpoints``). Start values are the recording's (the latest estimate of each key), which only
    sets where the optimiser starts, not the optimum."""
    cps = _checkpoints(recording)
    if not 0 <= n_update < len(cps):
        raise BatchError(f"update {n_update} is outside the recording's 0..{len(cps) - 1}")
    t_cut, _, n_factors = cps[n_update]
    g = gtsam.NonlinearFactorGraph()
    for n in range(n_factors):
        f = recording.graph.at(n)
        if f is not None:
            g.add(f)
    keys = set(g.keyVector())
    kf_t = {k: t for k, t in recording.keyframe_t.items() if k in keys and t <= t_cut}
    same = {a: b for a, b in recording.same_point.items() if a in keys and b in keys}
    return RecordingPrefix(g, kf_t, recording.initial, recording.latest, same)


def causal_estimates(recording, every_s: float = 1.0, t_from: float = -float("inf"),
                     relative_tol: float = 1e-7) -> list[NavEstimate]:
    """The causal batch estimate of one keyframe per ``every_s`` seconds from t_from [s]: for each sampled
    update, the newest keyframe of :func:`prefix` optimised at once (no covariance). Sorted by time."""
    if not every_s > 0:
        raise BatchError(f"every_s must be > 0, got {every_s}")
    out: list[NavEstimate] = []
    t_next = t_from
    for n, (t, _, _) in enumerate(_checkpoints(recording)):
        if t < t_next:
            continue
        res = optimize_batch(prefix(recording, n), relative_tol=relative_tol)
        newest = [e for e in res.estimates if abs(e.t - t) < 1e-9]
        if newest:
            out.append(newest[-1])
            t_next = t + every_s
    return out
