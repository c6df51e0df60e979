"""Feature-track bookkeeping and landmark triangulation for the smoother (explicit landmarks).

A track collects its observations (keyframe index, normalised undistorted xy in the camera optical frame) until
it has enough parallax to be triangulated; from then on it is a landmark in the graph and each new observation
is one projection factor. Pure numpy: no GTSAM here.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Track:
    """One persistent track id: observations (keyframe index, xy (2,)) still inside the window, and whether
    its landmark is in the graph."""

    obs: list[tuple[int, np.ndarray]] = field(default_factory=list)
    in_graph: bool = False
    descriptor: np.ndarray | None = None
    """Appearance descriptor (32,) uint8 from the front end, if it gives one."""
    rejected: bool = False
    """An observation failed the innovation gate: the track left its point; it is ignored from then on."""


def bearing_w(R_wc: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Unit ray (3,) in the world of the normalised point xy (2,) seen by a camera with rotation R_wc (3, 3)."""
    r = R_wc @ np.array([xy[0], xy[1], 1.0])
    return r / np.linalg.norm(r)


def parallax_deg(R_wc0: np.ndarray, xy0: np.ndarray, R_wc1: np.ndarray, xy1: np.ndarray) -> float:
    """Angle between the two world rays of a track [deg] (rotation-compensated parallax)."""
    c = float(np.clip(bearing_w(R_wc0, xy0) @ bearing_w(R_wc1, xy1), -1.0, 1.0))
    return float(np.degrees(np.arccos(c)))


def reprojection_error(p_w: np.ndarray, R_wc: np.ndarray, p_wc: np.ndarray, xy: np.ndarray) -> float:
    """Distance (normalised units) between the projection of p_w (3,) and the observation xy (2,); inf behind
    the camera."""
    q = R_wc.T @ (p_w - p_wc)
    if q[2] <= 1e-6:
        return float("inf")
    return float(np.hypot(q[0] / q[2] - xy[0], q[1] / q[2] - xy[1]))


def triangulate(R_wc: list[np.ndarray], p_wc: list[np.ndarray], xy: list[np.ndarray]) -> np.ndarray:
    """Linear (DLT) triangulation of one point from n >= 2 cameras (R_wc (3, 3), p_wc (3,)) and their
    normalised observations xy (2,). Returns p_w (3,) [m]."""
    rows = []
    for R, p, m in zip(R_wc, p_wc, xy):
        R_cw = R.T
        P = np.hstack([R_cw, (-R_cw @ p)[:, None]])  # 3 x 4 normalised projection matrix
        rows.append(m[0] * P[2] - P[0])
        rows.append(m[1] * P[2] - P[1])
    A = np.asarray(rows)
    _, _, vt = np.linalg.svd(A)
    X = vt[-1]
    return X[:3] / X[3]


def reprojection_ok(p_w: np.ndarray, R_wc: list[np.ndarray], p_wc: list[np.ndarray], xy: list[np.ndarray],
                    max_err: float, min_depth: float, max_depth: float) -> bool:
    """True when p_w (3,) lies at a depth in [min_depth, max_depth] [m] in front of every camera and reprojects
    within max_err (normalised units) of every observation."""
    if not np.all(np.isfinite(p_w)):
        return False
    for R, p, m in zip(R_wc, p_wc, xy):
        q = R.T @ (p_w - p)
        if not min_depth <= q[2] <= max_depth:
            return False
        if np.hypot(q[0] / q[2] - m[0], q[1] / q[2] - m[1]) > max_err:
            return False
    return True
