"""The smoother's side of the active map search (estimator/map_search.py): references for new landmarks, and the
map points searched at a keyframe as extra observation rows.

A map point found by search is observed under its own synthetic track id, ``SEARCH_ID_BASE + map id``, so the
smoother treats it as any track: a landmark with the map prior the first time, a continued landmark while it
stays in the window; when the search loses it, the landmark stays until the lag marginalises it and the map point
is free again. Search ids never collide with a front end's (they count up from 0).
"""
from __future__ import annotations

import numpy as np

from estimator.frontend import CameraIntrinsics
from estimator.map_search import PatchReference, PatchSearchOptions, make_reference, search
from estimator.smoother_map import LandmarkMap

SEARCH_ID_BASE = 1 << 40
"""Track id of the search observations of map point m: SEARCH_ID_BASE + m."""


def is_search_id(j: int) -> bool:
    return j >= SEARCH_ID_BASE


class MapSearcher:
    """Active search of map points in keyframe images. cam: the camera the images come from; max_points: most
    map points searched per keyframe [-]."""

    def __init__(self, cam: CameraIntrinsics, options: PatchSearchOptions = PatchSearchOptions(),
                 max_points: int = 40):
        self.cam, self.options, self.max_points = cam, options, int(max_points)
        self.searched = 0
        self.found = 0

    def reference(self, image: np.ndarray, uv: np.ndarray, p_w: np.ndarray, R_wc: np.ndarray,
                  p_wc: np.ndarray) -> PatchReference | None:
        """The reference of a landmark at p_w (3,) observed at pixel uv (2,) in ``image`` from (R_wc, p_wc)."""
        return make_reference(image, uv, (np.asarray(p_w, float) - p_wc) @ R_wc, R_wc, self.cam, self.options)

    def observe(self, image: np.ndarray, lmap: LandmarkMap, R_wc: np.ndarray, p_wc: np.ndarray,
                min_depth: float, max_depth: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Search the map points with a reference that are free or held by their own search track, predicted in
        front of the camera (R_wc, p_wc) and inside the image; the ones held first, then the nearest to the image
        centre, at most ``max_points``. Returns (track ids (M,) int64, uv (M, 2) [px], xy (M, 2) normalised)."""
        cand, P = [], []
        for mid, mp in lmap.points.items():
            if mp.reference is None:
                continue
            holder = lmap.bound.get(mid)
            if holder is not None and holder != SEARCH_ID_BASE + mid:
                continue  # held by a front-end track that was re-identified with it
            cand.append((holder is None, mid))
            P.append(mp.p_w)
        if not cand:
            return np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2))
        P = np.asarray(P)
        q = (P - p_wc) @ R_wc
        ok = (q[:, 2] > min_depth) & (q[:, 2] < max_depth)
        uv = np.full((len(P), 2), np.inf)
        uv[ok] = self.cam.distort_to_pixels(q[ok, :2] / q[ok, 2:3])
        b = self.options.border_px
        ok &= (uv[:, 0] >= b) & (uv[:, 0] <= self.cam.width - 1 - b) & (uv[:, 1] >= b) & \
              (uv[:, 1] <= self.cam.height - 1 - b)
        centre = np.array([(self.cam.width - 1) / 2.0, (self.cam.height - 1) / 2.0])
        r = np.where(ok, np.linalg.norm(uv - centre, axis=1), np.inf)
        order = sorted(np.flatnonzero(ok).tolist(), key=lambda k: (cand[k][0], r[k]))[:self.max_points]
        if not order:
            return np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2))
        mids = [cand[k][1] for k in order]
        refs = [lmap.points[m].reference for m in mids]
        found_uv, _, found = search(image, refs, P[order], R_wc, p_wc, self.cam, self.options, min_depth)
        self.searched += len(order)
        self.found += int(found.sum())
        ids = np.array([SEARCH_ID_BASE + m for m, f in zip(mids, found) if f], np.int64)
        uv_f = found_uv[found]
        return ids, uv_f, self.cam.undistort(uv_f) if len(uv_f) else np.zeros((0, 2))
