"""The smoother's persistent landmark map: landmarks that left the fixed-lag window, kept with their world
position, covariance and appearance descriptor, so that returning points are re-identified against them.

Why: the room is small and the camera sees the same walls again and again, but a front end gives a returning
point a new track id. Without a map each return is a fresh landmark, triangulated from the drifting poses, and
the drift is a random walk; re-identified against the map, the new landmark starts with a prior at its old
position and the drift is bounded by the map's accuracy (the role of the paper's persistent features).

Re-identification: a new track (no landmark yet) whose observation lies within ``radius`` of a map point's
projection from the predicted camera pose, with a descriptor Hamming distance at most ``max_hamming`` and
clearly better than the next candidate (``ratio``), takes that map point. Map points with a reference patch
are also searched for actively in keyframe images (estimator/smoother_search.py). Each map point serves one
track at a time. Pure numpy: no GTSAM here.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], np.uint8)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances between descriptors a (N, 32) and b (M, 32) uint8 -> (N, M) int."""
    x = np.bitwise_xor(a[:, None, :], b[None, :, :])
    return _POPCOUNT[x].sum(axis=2, dtype=np.int64)


@dataclass
class MapPoint:
    """One kept landmark: p_w (3,) [m], cov_w (3, 3) [m^2] in the world, descriptor (32,) uint8 or None, t_last
    [s] (when it last left the window), returns (how often it was re-identified), reference (a
    map_search.PatchReference for the active search, or None)."""

    p_w: np.ndarray
    cov_w: np.ndarray
    descriptor: np.ndarray | None
    t_last: float
    returns: int = 0
    reference: object | None = None


class LandmarkMap:
    """Map points keyed by an int id (the track id of the landmark that first made them)."""

    def __init__(self, radius: float, max_hamming: int, ratio: float, max_points: int):
        self.radius, self.max_hamming, self.ratio, self.max_points = radius, max_hamming, ratio, max_points
        self.points: dict[int, MapPoint] = {}
        self.bound: dict[int, int] = {}  # map id -> the track id that uses it now

    def __len__(self) -> int:
        return len(self.points)

    def keep(self, mid: int, p_w: np.ndarray, cov_w: np.ndarray, descriptor: np.ndarray | None, t: float,
             reference=None) -> None:
        """Add (or refresh, for a re-identified point) map point mid; frees its binding. A refreshed point keeps
        its first descriptor and reference. When full, the point left longest ago makes room."""
        old = self.points.get(mid)
        if old is None:
            desc = None if descriptor is None else np.asarray(descriptor, np.uint8).copy()
            self.points[mid] = MapPoint(np.asarray(p_w, float).copy(), np.asarray(cov_w, float).copy(), desc,
                                        float(t), 0, reference)
        else:
            self.points[mid] = MapPoint(np.asarray(p_w, float).copy(), np.asarray(cov_w, float).copy(),
                                        old.descriptor, float(t), old.returns, old.reference)
        self.bound.pop(mid, None)
        if len(self.points) > self.max_points:
            free = [k for k in self.points if k not in self.bound]
            del self.points[min(free, key=lambda k: self.points[k].t_last)]

    def release(self, mid: int) -> None:
        self.bound.pop(mid, None)

    def match(self, R_wc: np.ndarray, p_wc: np.ndarray, xy: np.ndarray, desc: np.ndarray,
              min_depth: float, max_depth: float) -> list[tuple[int, int]]:
        """Re-identify observations xy (N, 2) (normalised, undistorted) with descriptors desc (N, 32) seen from
        the camera (R_wc, p_wc). Returns [(row, map id)], each map id at most once, free map points only."""
        ids = [k for k, mp in self.points.items() if k not in self.bound and mp.descriptor is not None]
        if not ids or len(xy) == 0:
            return []
        P = np.array([self.points[k].p_w for k in ids])
        q = (P - p_wc) @ R_wc  # camera-frame points (M, 3)
        front = (q[:, 2] > min_depth) & (q[:, 2] < max_depth)
        if not front.any():
            return []
        ids = [k for k, f in zip(ids, front) if f]
        proj = q[front, :2] / q[front, 2:3]
        D = hamming(desc, np.array([self.points[k].descriptor for k in ids]))
        d2 = ((xy[:, None, :] - proj[None, :, :]) ** 2).sum(axis=2)
        D = np.where(d2 <= self.radius ** 2, D, 10 ** 6)
        out, taken = [], set()
        for row in np.argsort(D.min(axis=1), kind="stable"):
            order = np.argsort(D[row], kind="stable")
            best = int(order[0])
            if D[row, best] > self.max_hamming:
                break  # rows are sorted by their best distance
            second = D[row, order[1]] if len(order) > 1 else 10 ** 6
            if best in taken or D[row, best] > self.ratio * second:
                continue
            taken.add(best)
            out.append((int(row), ids[best]))
        for _, mid in out:
            self.points[mid].returns += 1
        return out


def point_information(p_w: np.ndarray, R_wc: np.ndarray, p_wc: np.ndarray, sigma: float) -> np.ndarray:
    """Information (3, 3) [1/m^2] about a point p_w (3,) from one normalised observation of noise sigma by the
    camera (R_wc, p_wc) held fixed: J^T J / sigma^2 with J the projection's Jacobian in the point."""
    q = R_wc.T @ (p_w - p_wc)
    z = max(q[2], 1e-6)
    J = np.array([[1.0 / z, 0.0, -q[0] / z ** 2], [0.0, 1.0 / z, -q[1] / z ** 2]]) @ R_wc.T
    return J.T @ J / sigma ** 2
