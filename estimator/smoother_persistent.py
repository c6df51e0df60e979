"""Persistent landmarks: well-observed landmarks kept as variables of the smoother beyond the pose window, and
returning points re-identified against them.

Why: the room is small and the camera sees the same walls again and again. A landmark that leaves the fixed-lag
window is normally marginalised, and a returning point becomes a fresh landmark triangulated from the drifting
poses: the drift is a random walk. The prior map (smoother_map.py) keeps the point's position as a prior, but
without its correlation with the poses, so the covariance turns overconfident. Here the landmark itself stays in
the graph (its key is re-stamped at every keyframe, so the fixed lag never drops it): marginalising the old poses
leaves a dense prior that carries every correlation, and a re-identified return adds factors on the same key. The
cost is that prior's size, which ``capacity`` bounds (the paper's filter keeps its persistent features in the
state for the same reason).

Bookkeeping only (no GTSAM): which landmarks persist, which live track ids alias them, and the appearance
matching of new tracks against the free ones (:class:`smoother_map.LandmarkMap`).
"""
from __future__ import annotations

import numpy as np

from estimator.smoother_map import LandmarkMap


class PersistentLandmarks:
    """Up to ``capacity`` landmark ids kept in the smoother; live track ids that re-identified one of them."""

    def __init__(self, capacity: int, radius: float, max_hamming: int, ratio: float):
        self.capacity = int(capacity)
        self.points = LandmarkMap(radius, max_hamming, ratio, max_points=max(1, self.capacity))
        self.alias: dict[int, int] = {}  # live track id -> persistent landmark id
        self.last_seen: dict[int, float] = {}  # persistent landmark id -> time of its last observation [s]

    def __contains__(self, j: int) -> bool:
        return j in self.last_seen

    def __len__(self) -> int:
        return len(self.last_seen)

    def clear(self) -> None:
        self.points.points.clear()
        self.points.bound.clear()
        self.alias.clear()
        self.last_seen.clear()

    def translate(self, ids: np.ndarray) -> np.ndarray:
        """The frame's track ids (N,) with every aliased track replaced by its persistent landmark's id; aliases
        of tracks that ended are dropped (their landmark is free again)."""
        live = set(ids.tolist())
        for tid in [tid for tid in self.alias if tid not in live]:
            self.points.release(self.alias.pop(tid))
        if not self.alias:
            return ids
        return np.array([self.alias.get(j, j) for j in ids.tolist()], dtype=ids.dtype)

    def admit(self, j: int, p_w: np.ndarray, descriptor: np.ndarray | None, t: float,
              reference=None) -> int | None:
        """Keep landmark j (its estimate p_w (3,) [m], descriptor (32,) uint8 or None, the map search's reference
        patch or None) in the smoother; when full, the one seen longest ago makes room: its id is returned (the
        caller lets the window drop it)."""
        out = None
        if len(self.last_seen) >= self.capacity:
            out = min(self.last_seen, key=self.last_seen.get)
            self.drop(out)
        self.last_seen[j] = float(t)
        self.points.keep(j, p_w, np.zeros((3, 3)), descriptor, t, reference)
        return out

    def hold_busy(self, ids: list[int]) -> list[int]:
        """Mark the persistent landmarks among ids (observed by a track now) as taken, so that neither the
        appearance match nor the map search observes them twice; returns them for :meth:`release_busy`."""
        held = [j for j in ids if j in self.last_seen and j not in self.points.bound]
        for j in held:
            self.points.bound[j] = j
        return held

    def release_busy(self, held: list[int]) -> None:
        for j in held:
            self.points.bound.pop(j, None)

    def drop(self, j: int) -> None:
        """Landmark j no longer persists (evicted, or gone from the smoother)."""
        self.last_seen.pop(j, None)
        self.points.points.pop(j, None)
        for tid in [tid for tid, m in self.alias.items() if m == j]:
            del self.alias[tid]
        self.points.release(j)

    def seen(self, j: int, t: float, p_w: np.ndarray) -> None:
        """Landmark j was observed at t [s]; p_w (3,) its newest estimate."""
        self.last_seen[j] = float(t)
        self.points.points[j].p_w = np.asarray(p_w, float).copy()

    def refresh(self, positions: dict[int, np.ndarray]) -> None:
        """Move every persistent point to its newest estimate (for the re-identification's projections)."""
        for j, mp in self.points.points.items():
            if j in positions:
                mp.p_w = np.asarray(positions[j], float).copy()

    def match(self, R_wc: np.ndarray, p_wc: np.ndarray, tids: list[int], xy: np.ndarray, desc: np.ndarray,
              busy: set[int], min_depth: float, max_depth: float) -> dict[int, int]:
        """Re-identify new tracks tids (their xy (N, 2) normalised, desc (N, 32)) seen from the camera
        (R_wc, p_wc) with persistent landmarks not in ``busy`` (observed in this frame). Returns
        {track id: landmark id} and records the aliases."""
        if not tids or not self.last_seen:
            return {}
        held = self.hold_busy(list(busy))  # observed by their own track now: not free
        try:
            found = self.points.match(R_wc, p_wc, xy, desc, min_depth, max_depth)
        finally:
            self.release_busy(held)
        out = {}
        for row, mid in found:
            tid = tids[row]
            self.alias[tid] = mid
            self.points.bound[mid] = tid
            out[tid] = mid
        return out
