"""Fast camera mode: project the room's landmark map instead of rendering, with a front end's track ids.

A landmark is observed when it is in front of the camera, inside the image, seen at less than a grazing angle and
not occluded by room geometry (a pybullet ray from the camera centre must hit within ``surface_tolerance`` of it).
Track ids behave like a real KLT front end: an id lives while its landmark stays visible in consecutive frames;
a landmark that leaves the view and comes back gets a new id (no free loop closure).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

from sim.camera import CameraModel
from sim.frames import D
from sim.world import RAY_GROUP, RoomInfo


class LandmarkCameraError(ValueError):
    """Bad landmark-camera options or inputs."""


@dataclass(frozen=True, eq=False)
class CameraObservation:
    """Feature observations of one frame (sim side; the estimator has its own types).

    t_capture [s]; track_ids (N,) int64; uv (N, 2) float64 distorted pixels; landmark_index (N,) int64 into
    RoomInfo.landmarks_w (ground-truth association, for debugging only); descriptors (N, 32) uint8: each
    track's appearance descriptor (256 bits), drawn when the track starts (see LandmarkCameraOptions).
    """

    t_capture: float
    track_ids: np.ndarray
    uv: np.ndarray
    landmark_index: np.ndarray
    descriptors: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.track_ids.shape[0])


@dataclass(frozen=True)
class LandmarkCameraOptions:
    """Options of the landmark camera (defaults in brackets)."""

    noise_sigma_px: float = 0.5
    """Gaussian pixel noise per coordinate [px] [0.5]."""
    border_px: float = 2.0
    """Features closer than this to the image edge are not detected [px] [2.0]."""
    min_depth: float = 0.1
    """Minimum depth along the optical axis [m] [0.1]."""
    max_depth: float = 15.0
    """Maximum depth [m] [15.0]."""
    max_incidence_deg: float = 80.0
    """Maximum angle between the surface normal and the direction to the camera [deg] [80]."""
    surface_tolerance: float = 0.03
    """A ray that hits within this distance of the landmark counts as seeing it [m] [0.03]."""
    max_features: int | None = None
    """Cap on features per frame; existing tracks are kept first, new ones are drawn at random [None: no cap]."""
    descriptor_bit_flip: float = 0.1
    """Appearance model: every landmark has a random 256-bit descriptor; a track's descriptor is that code with
    each bit flipped with this probability when the track starts (a real descriptor changes with the view:
    ORB's Hamming distance between two views of one point is typically 10-30 % of the bits, of two different
    points about 50 %) [0.1]."""


class LandmarkCamera:
    """Projects ``room.landmarks_w`` through ``model`` (with distortion) into per-frame observations."""

    def __init__(self, room: RoomInfo, model: CameraModel, options: LandmarkCameraOptions = LandmarkCameraOptions(),
                 seed: int | None = 0, client_id: int | None = None) -> None:
        if options.noise_sigma_px < 0 or options.surface_tolerance <= 0 or options.min_depth <= 0:
            raise LandmarkCameraError(f"bad options {options}")
        if options.max_features is not None and options.max_features < 1:
            raise LandmarkCameraError(f"max_features must be >= 1 or None, got {options.max_features}")
        self.room = room
        self.model = model
        self.options = options
        self.client_id = room.client_id if client_id is None else int(client_id)
        self.rng = np.random.default_rng(seed)
        self._landmarks_p = room.landmarks_w @ D  # pybullet coordinates (D symmetric)
        self._active: dict[int, int] = {}  # landmark index -> track id, for the previous frame
        self._next_id = 0
        n = len(room.landmarks_w)
        code_rng = np.random.default_rng(np.random.SeedSequence([0 if seed is None else int(seed), 31]))
        self._codes = code_rng.integers(0, 256, (n, 32), dtype=np.uint8)
        self._track_desc: dict[int, np.ndarray] = {}  # track id -> its descriptor, while it is active

    def reset_tracks(self) -> None:
        """Forget all tracks (the next frame starts fresh ids)."""
        self._active = {}

    def visible(self, R_wc: np.ndarray, p_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free visibility: (landmark indices (K,), distorted pixels (K, 2)) seen from (R_wc, p_wc)."""
        o, m = self.options, self.model
        R_wc, p_wc = np.asarray(R_wc, float), np.asarray(p_wc, float)
        lm = self.room.landmarks_w
        z = (lm - p_wc) @ R_wc[:, 2]  # depth along the optical axis, before projecting anything
        front = np.flatnonzero((z > o.min_depth) & (z < o.max_depth))
        to_cam = p_wc - lm[front]
        dist = np.linalg.norm(to_cam, axis=1)
        cos_inc = np.einsum("ij,ij->i", to_cam, self.room.landmark_normals_w[front]) / np.maximum(dist, 1e-9)
        front = front[cos_inc > np.cos(np.radians(o.max_incidence_deg))]
        uv = np.zeros((len(lm), 2))
        uv[front] = m.project_world(lm[front], R_wc, p_wc)[0]
        idx = front[m.in_image(uv[front], o.border_px)]
        if idx.size == 0:
            return idx.astype(np.int64), np.zeros((0, 2))
        # Occlusion. The room's shell is convex, so only its props (room.obstacles) can hide a landmark:
        # rays are cast (pybullet) only for sight lines that pass through a prop's box.
        maybe = _segments_hit_boxes(p_wc, lm[idx], self.room.obstacles, o.surface_tolerance)
        clear = idx[~maybe]
        idx_test = idx[maybe]
        if idx_test.size == 0:
            return clear, uv[clear]
        seen = self._ray_visible(p_wc, idx_test)
        keep = np.sort(np.concatenate([clear, idx_test[seen]]))
        return keep, uv[keep]

    def _ray_visible(self, p_wc: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """pybullet rays from the camera centre to a little beyond each landmark: True where the first hit
        is the landmark's own surface."""
        o = self.options
        eye_p = D @ p_wc
        targets = self._landmarks_p[idx]
        d = targets - eye_p
        length = np.linalg.norm(d, axis=1)
        ext = (length + 2.0 * o.surface_tolerance) / length
        ends = eye_p + d * ext[:, None]
        hits = p.rayTestBatch(eye_p[None, :].repeat(idx.size, 0).tolist(), ends.tolist(),
                              collisionFilterMask=RAY_GROUP, physicsClientId=self.client_id)
        frac = np.array([h[2] if h[0] >= 0 else 2.0 for h in hits])
        hit_dist = frac * length * ext
        return np.abs(hit_dist - length) < o.surface_tolerance

    def observe(self, t_capture: float, R_wc: np.ndarray, p_wc: np.ndarray) -> CameraObservation:
        """One frame captured at t_capture [s] from the camera pose (R_wc (3, 3), p_wc (3,)) in NED."""
        o, m = self.options, self.model
        idx, uv = self.visible(R_wc, p_wc)
        if o.noise_sigma_px > 0:
            uv = uv + self.rng.normal(0.0, o.noise_sigma_px, uv.shape)
            inside = m.in_image(uv)
            idx, uv = idx[inside], uv[inside]
        old = np.array([i in self._active for i in idx.tolist()], dtype=bool)
        if o.max_features is not None and idx.size > o.max_features:
            keep_old = np.flatnonzero(old)
            keep_old = keep_old[np.argsort([self._active[int(i)] for i in idx[keep_old]], kind="stable")]
            keep_old = keep_old[:o.max_features]
            new = np.flatnonzero(~old)
            n_new = o.max_features - keep_old.size
            new = self.rng.permutation(new)[:n_new] if n_new > 0 else new[:0]
            sel = np.sort(np.concatenate([keep_old, new]))
            idx, uv, old = idx[sel], uv[sel], old[sel]
        active: dict[int, int] = {}
        ids = np.empty(idx.size, dtype=np.int64)
        desc = np.empty((idx.size, 32), np.uint8)
        track_desc: dict[int, np.ndarray] = {}
        for k, (i, was) in enumerate(zip(idx.tolist(), old.tolist())):
            if was:
                ids[k] = self._active[i]
                d = self._track_desc[int(ids[k])]
            else:
                ids[k] = self._next_id
                self._next_id += 1
                flips = np.packbits(self.rng.random(256) < o.descriptor_bit_flip)
                d = self._codes[i] ^ flips
            active[i] = int(ids[k])
            track_desc[int(ids[k])] = desc[k] = d
        self._active = active
        self._track_desc = track_desc
        order = np.argsort(ids, kind="stable")
        return CameraObservation(float(t_capture), ids[order], np.ascontiguousarray(uv[order], dtype=np.float64),
                                 idx[order].astype(np.int64), desc[order])


def _segments_hit_boxes(p0: np.ndarray, p1: np.ndarray, boxes, pad: float) -> np.ndarray:
    """For segments p0 (3,) -> p1 (N, 3): True where a segment meets any axis-aligned box (lo, hi) grown by
    ``pad`` [m] (slab test, vectorised)."""
    hit = np.zeros(len(p1), dtype=bool)
    d = p1 - p0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        for lo, hi in boxes:
            t0 = (np.asarray(lo) - pad - p0) * inv
            t1 = (np.asarray(hi) + pad - p0) * inv
            t_near = np.nanmax(np.minimum(t0, t1), axis=1)
            t_far = np.nanmin(np.maximum(t0, t1), axis=1)
            hit |= (t_near <= t_far) & (t_far >= 0.0) & (t_near <= 1.0)
    return hit
