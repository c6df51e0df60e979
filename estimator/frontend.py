"""The visual front end: Shi-Tomasi corners in a grid, pyramidal KLT with a forward-backward check, RANSAC.

One :class:`Frontend` per camera. ``process(t, image, R_c1c0)`` takes one grayscale frame and returns a
:class:`~estimator.types.FeatureFrame` of the tracks that survived every check, plus the new corners detected to top
the set up to the budget. Per frame:

1. KLT (``cv2.calcOpticalFlowPyrLK``) tracks the previous frame's features forward, then back again. Tracks whose
   round trip misses the start by more than ``fb_threshold_px``, whose KLT photometric error is high, whose patch
   has too little texture (``klt_min_eig``) or that leave the image are dropped.
2. If a gyro rotation prior ``R_c1c0`` (previous camera -> current camera) is given, it predicts where each feature
   lands (the rotation-only flow), which seeds KLT; the backward pass is seeded symmetrically.
3. Anchored tracks (``anchor``, estimator/track_anchor.py): on the frames the caller asks for (``process(...,
   anchor=True)``, the smoother's keyframes), every track's KLT position is refined by aligning the patch it had
   when its anchor was taken with an affine warp, so the frame-to-frame errors do not add up along the track;
   tracks the alignment moves more than ``anchor_max_shift_px`` are dropped.
4. Outliers are rejected by RANSAC on undistorted normalised coordinates: with a rotation prior, a 2-point RANSAC
   on the translation direction (the rotation is known, so two tracks fix the epipolar geometry; works from 3
   tracks and has no pure-rotation degeneracy); without one, the 5-point essential matrix
   (``cv2.findEssentialMat``, identity K). With fewer tracks than a method needs RANSAC is skipped and
   ``stats['ransac_ran']`` is False; if RANSAC keeps too small a fraction, every continued track is dropped
   (a failed consensus means no track can be trusted) and only fresh corners are returned.
5. New Shi-Tomasi corners (an absolute minimum-eigenvalue floor, so line-only scenes yield few, not weak, corners)
   fill grid cells that have room, strongest first, up to the budget. A corner must also be unique in its
   neighbourhood (no look-alike patch within ``distinct_radius_px``): on a repeated pattern KLT's coarse pyramid
   levels can hop to a neighbouring copy, a wrong match that the forward-backward check and the epipolar RANSAC
   cannot see when the pattern runs along the epipolar lines. Track ids are int64, monotonic, never reused.

Known limit: without a rotation prior, a small baseline in front of a (near) planar scene leaves the essential
matrix ill-determined, and a few tracks of a coherent, wrong local motion (an 80 px patch shifted by 6 px) can fit
the 5-point consensus. With the gyro prior (2-point) they are rejected: pass R_c1c0 whenever a gyro is available.

Bad input raises :class:`FrontendError` (a ValueError) before any state changes, so the next good frame continues
the tracks. This module imports neither ``sim`` nor ``bridge``.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from estimator import track_anchor
from estimator.types import FeatureFrame


class FrontendError(ValueError):
    """Bad front-end input or options."""


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics with OpenCV radial-tangential distortion (k1, k2, p1, p2)."""

    fx: float
    """Focal length x [px]."""
    fy: float
    """Focal length y [px]."""
    cx: float
    """Principal point x [px] (OpenCV convention: (0, 0) is the top-left pixel centre)."""
    cy: float
    """Principal point y [px]."""
    width: int
    """Image width [px]."""
    height: int
    """Image height [px]."""
    k1: float = 0.0
    """Radial distortion coefficient (r^2)."""
    k2: float = 0.0
    """Radial distortion coefficient (r^4)."""
    p1: float = 0.0
    """Tangential distortion coefficient."""
    p2: float = 0.0
    """Tangential distortion coefficient."""

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy, self.k1, self.k2, self.p1, self.p2)
        if not all(math.isfinite(float(v)) for v in vals):
            raise FrontendError(f"camera intrinsics must be finite, got {vals}")
        if self.fx <= 0 or self.fy <= 0:
            raise FrontendError(f"fx and fy must be > 0, got {self.fx}, {self.fy}")
        if not (int(self.width) == self.width and int(self.height) == self.height
                and self.width >= 16 and self.height >= 16):
            raise FrontendError(f"width and height must be integers >= 16, got {self.width} x {self.height}")

    @property
    def K(self) -> np.ndarray:
        """Camera matrix (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        """OpenCV distortion vector (k1, k2, p1, p2), shape (4,)."""
        return np.array([self.k1, self.k2, self.p1, self.p2], dtype=float)

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) -> undistorted normalised coordinates (N, 2), iterated to convergence."""
        uv = np.ascontiguousarray(np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2))
        if len(uv) == 0:
            return np.zeros((0, 2))
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
        xy = cv2.undistortPoints(uv, self.K, self.dist_coeffs, None, None, None, crit)
        return xy.reshape(-1, 2)

    def distort_to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates (N, 2) -> distorted pixels (N, 2) (the OpenCV projection model)."""
        xy = np.asarray(xy, dtype=np.float64)
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + self.k2 * r2)
        xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        return np.column_stack([self.fx * xd + self.cx, self.fy * yd + self.cy])


@dataclass(frozen=True)
class FrontendOptions:
    """Front-end options; defaults (in brackets) suit a 320 x 240 camera at 30 Hz."""

    max_features: int = 150
    """Feature budget: most tracks per frame [150]."""
    grid_cols: int = 8
    """Bucketing grid columns [8]."""
    grid_rows: int = 6
    """Bucketing grid rows [6]."""
    max_per_cell: int = 4
    """Most new corners a cell may hold (counting its tracks) [4]; 8 x 6 x 4 = 192 >= the budget."""
    min_distance_px: float = 8.0
    """Minimum distance of a new corner from any other corner or track [px] [8]."""
    block_size: int = 5
    """Shi-Tomasi structure-tensor window [px] [5]."""
    quality_level: float = 0.01
    """Shi-Tomasi relative quality (fraction of the image's best corner) [0.01]."""
    min_eigenvalue: float = 0.003
    """Absolute Shi-Tomasi floor: a corner's minimum structure-tensor eigenvalue (cv2.cornerMinEigenVal units,
    8-bit image) [0.003]. Rejects the weak corners of line-only scenes however weak the image's best is."""
    distinct_radius_px: int = 32
    """Uniqueness test of new corners: search radius for look-alike patches [px] [32]; 0 disables the test."""
    distinct_patch_px: int = 11
    """Uniqueness test patch side [px] [11] (odd)."""
    min_distinctiveness: float = 0.3
    """A new corner is kept only if every patch 4..radius px away differs from it by at least this fraction
    of the patch's own energy (SSD / sum of squared deviations from its mean) [0.3]. Repeated patterns (the
    CES backdrop's stripe ends) score ~0.02-0.2 and would let KLT lock onto a neighbour; textured walls
    score ~0.5-1."""
    distinct_max_tests: int = 100
    """Most uniqueness tests per frame (each ~0.04 ms); so the first frame may hold fewer than the budget and fill up over the next [100]."""
    distinct_max_failures: int = 40
    """... and testing stops for the frame once this many candidates have failed [40]. Measured with
    bench_frontend: on the CES backdrop, where most candidates fail, the uniqueness tests took about 4 of its
    9.7 ms a frame; textured walls, where most pass, are unaffected."""
    border_px: float = 4.0
    """Tracks and corners closer than this to the image edge are dropped [px] [4]."""
    klt_window: int = 15
    """KLT window side [px] [15]."""
    klt_levels: int = 3
    """KLT pyramid levels above the base image without a rotation prior [3] (15 px window: ~100 px of flow)."""
    klt_levels_with_prior: int = 2
    """... and with the gyro's rotation prior seeding the flow [2]: only the translation's flow is left to
    find. Measured on the bench_frontend sequence: 5.8 -> 5.1 ms CPU, epipolar error unchanged."""
    klt_levels_backward: int = 1
    """Levels of the backward (forward-backward check) pass, which starts at the expected position [1]."""
    klt_iterations: int = 20
    """KLT iterations per level [20]."""
    klt_epsilon: float = 0.02
    """KLT convergence step [px] [0.02]."""
    klt_min_eig: float = 1e-3
    """KLT minimum eigenvalue of the patch gradient matrix / window area (OpenCV's minEigThreshold) [1e-3]:
    patches along a single straight line fail it (the aperture problem)."""
    klt_max_error: float = 40.0
    """Most mean absolute grey-level difference between the tracked patches (the 99th percentile of good tracks on noisy rendered texture is ~39) [40]."""
    fb_threshold_px: float = 0.5
    """Forward-backward check: most distance between a feature and its round-trip position [px] [0.5]."""
    ransac_threshold_px: float = 0.5
    """RANSAC inlier threshold: distance to the epipolar line, given in pixels and divided by fx for the
    normalised coordinates [px] [0.5]."""
    ransac_confidence: float = 0.999
    """RANSAC confidence [0.999]."""
    ransac_min_tracks_5pt: int = 8
    """Fewest tracks for the 5-point RANSAC; below it RANSAC is skipped [8]."""
    ransac_min_tracks_2pt: int = 4
    """Fewest tracks for the gyro-aided 2-point RANSAC; below it RANSAC is skipped [4]."""
    ransac_iterations_2pt: int = 100
    """Hypotheses of the 2-point RANSAC [100]."""
    min_inlier_fraction: float = 0.3
    """If RANSAC keeps less than this fraction of the tracks, every continued track is dropped [0.3]."""
    anchor: bool = True
    """On the frames ``process`` is asked to (``anchor=True``), refine the tracked positions by aligning each
    track's anchor patch with an affine warp (estimator/track_anchor.py), so that the frame-to-frame KLT error
    does not add up along the track; a track born since the last such frame gets its anchor there [True]."""
    anchor_half: int = 7
    """Anchor patch half side [px] [7] (15 x 15, KLT's window)."""
    anchor_max_shift_px: float = 0.5
    """A track whose anchored position is further than this from KLT's is dropped (the track slipped, or the
    anchor no longer matches) [px] [0.5]."""
    anchor_retake: float = 0.35
    """The anchor is retaken at the refined position once the alignment residual (RMS) exceeds this fraction of
    the anchor's own contrast (RMS about its mean): the view of the patch has changed [0.35]."""
    anchor_max_deformation: float = 0.5
    """The anchor is also retaken once its affine warp's linear part has a singular value outside
    [1 / (1 + this), 1 + this] [0.5]."""
    anchor_iterations: int = 3
    """Most Gauss-Newton steps of the anchor alignment (started from KLT, it moves < 0.01 px after 2-3) [3]."""
    use_rotation_prior: bool = True
    """Use a given R_c1c0 to seed KLT and for the 2-point RANSAC [True]."""
    seed: int = 0
    """Seed of the 2-point RANSAC's sampler (deterministic results) [0]."""
    opencv_threads: int | None = 1
    """OpenCV worker threads of the whole process (``cv2.setNumThreads``), set when a Frontend is built; None
    leaves OpenCV's choice [1]. Measured (bench_frontend, 2 cores): OpenCV's pool costs ~50 % more CPU per
    frame (8.4 against 5.6 ms) for ~10 % less wall time, and in a flight the render processes hold the cores."""

    def __post_init__(self) -> None:
        ints = dict(max_features=self.max_features, grid_cols=self.grid_cols, grid_rows=self.grid_rows,
                    max_per_cell=self.max_per_cell, klt_levels=self.klt_levels + 1,
                    klt_levels_with_prior=self.klt_levels_with_prior + 1,
                    klt_levels_backward=self.klt_levels_backward + 1,
                    klt_iterations=self.klt_iterations, ransac_iterations_2pt=self.ransac_iterations_2pt,
                    distinct_max_failures=self.distinct_max_failures)
        bad = [k for k, v in ints.items() if int(v) != v or v < 1]
        if bad:
            raise FrontendError(f"options {bad} must be positive integers")
        if self.klt_window < 5 or self.klt_window % 2 == 0 or self.block_size < 3 or self.block_size % 2 == 0:
            raise FrontendError(f"klt_window (>= 5) and block_size (>= 3) must be odd, got {self.klt_window}, "
                                f"{self.block_size}")
        pos = dict(fb_threshold_px=self.fb_threshold_px, ransac_threshold_px=self.ransac_threshold_px,
                   klt_max_error=self.klt_max_error, klt_epsilon=self.klt_epsilon)
        bad = [k for k, v in pos.items() if not v > 0]
        if bad:
            raise FrontendError(f"options {bad} must be > 0")
        if self.distinct_patch_px < 3 or self.distinct_patch_px % 2 == 0 or self.distinct_radius_px < 0:
            raise FrontendError("distinct_patch_px must be odd >= 3 and distinct_radius_px >= 0")
        if not 0.0 < self.ransac_confidence < 1.0 or not 0.0 <= self.min_inlier_fraction <= 1.0:
            raise FrontendError("ransac_confidence must be in (0, 1) and min_inlier_fraction in [0, 1]")
        if self.ransac_min_tracks_5pt < 5 or self.ransac_min_tracks_2pt < 2:
            raise FrontendError("ransac_min_tracks_5pt must be >= 5 and ransac_min_tracks_2pt >= 2")
        if not (isinstance(self.anchor_half, int) and self.anchor_half >= 2
                and isinstance(self.anchor_iterations, int) and self.anchor_iterations >= 1):
            raise FrontendError(f"anchor_half must be an int >= 2 and anchor_iterations an int >= 1, got "
                                f"{self.anchor_half!r}, {self.anchor_iterations!r}")
        anchor_pos = dict(anchor_max_shift_px=self.anchor_max_shift_px, anchor_retake=self.anchor_retake,
                          anchor_max_deformation=self.anchor_max_deformation)
        bad = [k for k, v in anchor_pos.items() if not (math.isfinite(v) and v > 0)]
        if bad:
            raise FrontendError(f"options {bad} must be finite and > 0")


@dataclass
class _State:
    """What the front end carries from one frame to the next."""

    t: float
    pyramid: np.ndarray  # the previous image (H, W) uint8
    ids: np.ndarray  # (N,) int64
    uv: np.ndarray  # (N, 2) float32 distorted pixels
    xy: np.ndarray  # (N, 2) float64 undistorted normalised
    anchors: track_anchor.Anchors | None  # (N) with options.anchor


def _homog(xy: np.ndarray) -> np.ndarray:
    return np.column_stack([xy, np.ones(len(xy))])


def epipolar_distance(xy0: np.ndarray, xy1: np.ndarray, R_c1c0: np.ndarray, t_c1: np.ndarray) -> np.ndarray:
    """Distance (N,) of each xy1 to the epipolar line of xy0 in the current image (normalised units).

    The model is x1 ~ R_c1c0 x0 + t_c1 (t_c1 any scale); xy0, xy1 are (N, 2) normalised coordinates.
    """
    lines = np.cross(np.asarray(t_c1, float), _homog(xy0) @ np.asarray(R_c1c0, float).T)
    num = np.abs(np.sum(_homog(xy1) * lines, axis=1))
    return num / np.maximum(np.hypot(lines[:, 0], lines[:, 1]), 1e-300)


_ORB_PATCH = 31  # ORB patch side [px]; the image is padded by it, so corners near the edge get a descriptor too


class Frontend:
    """Visual front end for one camera; see the module docstring."""

    def __init__(self, intrinsics: CameraIntrinsics, options: FrontendOptions = FrontendOptions()) -> None:
        if not isinstance(intrinsics, CameraIntrinsics):
            raise FrontendError(f"intrinsics must be a CameraIntrinsics, got {type(intrinsics).__name__}")
        self.intrinsics = intrinsics
        self.options = options
        self._state: _State | None = None
        self._next_id = 0
        self._rng = np.random.default_rng(options.seed)
        o = options
        self._win = (o.klt_window, o.klt_window)
        self._criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, o.klt_iterations, o.klt_epsilon)
        if o.opencv_threads is not None:
            cv2.setNumThreads(int(o.opencv_threads))
        w, h = intrinsics.width, intrinsics.height
        self._cell_w, self._cell_h = w / o.grid_cols, h / o.grid_rows
        self._orb = cv2.ORB_create(edgeThreshold=_ORB_PATCH, patchSize=_ORB_PATCH)
        self._desc: dict[int, np.ndarray] = {}  # track id -> ORB descriptor (32,) uint8, computed at its birth

    # public -----------------------------------------------------------------------------------------------
    @property
    def n_tracks(self) -> int:
        """Number of features carried into the next frame."""
        return 0 if self._state is None else len(self._state.ids)

    @property
    def last_t(self) -> float | None:
        """Time of the last accepted frame [s] (None before the first)."""
        return None if self._state is None else self._state.t

    def reset(self) -> None:
        """Forget all tracks (ids keep counting up: they are never reused)."""
        self._state = None

    def cell_of(self, uv: np.ndarray) -> np.ndarray:
        """Grid cell index (N,) of distorted pixels (N, 2) (row-major, grid_cols per row)."""
        o = self.options
        col = np.clip((np.asarray(uv)[:, 0] + 0.5) // self._cell_w, 0, o.grid_cols - 1).astype(int)
        row = np.clip((np.asarray(uv)[:, 1] + 0.5) // self._cell_h, 0, o.grid_rows - 1).astype(int)
        return row * o.grid_cols + col

    def process(self, t: float, image: np.ndarray, R_c1c0: np.ndarray | None = None,
                anchor: bool = True) -> FeatureFrame:
        """Track, check and top up features on one frame.

        t: capture time [s], strictly increasing; image: (height, width) uint8 grayscale; R_c1c0: optional (3, 3)
        rotation from the previous camera frame to this one (a gyro prior); anchor: with options.anchor, refine
        the tracks against their anchors on this frame (a backend that uses only its keyframes' tracks passes
        False for the other frames: their positions are then KLT's from the last refined ones, and the anchors of
        the tracks born meanwhile are taken at the next refined frame). Returns the frame's FeatureFrame.
        Raises FrontendError (state unchanged) on bad input.
        """
        start = time.perf_counter()
        t, R = self._validate(t, image, R_c1c0)
        pyramid = image.copy()  # the Python binding takes images (it builds the pyramids itself)
        stats = dict(n_tracked=0, n_new=0, n_lost=0, n_fb_rejected=0, n_error_rejected=0, n_ransac_rejected=0,
                     n_anchor_rejected=0, n_anchor_retaken=0,
                     ransac_ran=False, ransac_method="none", consensus_failed=False)
        ids = np.zeros(0, np.int64)
        uv = np.zeros((0, 2), np.float32)
        xy = np.zeros((0, 2))
        s = self._state
        o = self.options
        refine = o.anchor and anchor
        image_f = image.astype(np.float32) if refine else None
        anchors = None
        if s is not None and len(s.ids) > 0:
            ids, uv, xy, anchors = self._track(s, pyramid, R, stats, image_f)
        new_uv = self._detect(image, uv)
        n_new = len(new_uv)
        new_ids = np.arange(self._next_id, self._next_id + n_new, dtype=np.int64)
        # --- commit (nothing above touched the state) ---
        self._next_id += n_new
        ids = np.concatenate([ids, new_ids])
        uv = np.concatenate([uv, new_uv.astype(np.float32)])
        xy = np.concatenate([xy, self.intrinsics.undistort(new_uv)])
        if o.anchor:
            fresh = (track_anchor.make_anchors(image_f, new_uv, o.anchor_half) if refine
                     else track_anchor.Anchors.pending(n_new, o.anchor_half))
            anchors = fresh if anchors is None else track_anchor.Anchors.concat(anchors, fresh)
        self._state = _State(t, pyramid, ids, uv, xy, anchors)
        new_desc = self._describe(image, new_uv)
        self._desc = {j: self._desc[j] for j in ids[:len(ids) - n_new].tolist()}
        self._desc.update(zip(new_ids.tolist(), new_desc))
        desc = np.stack([self._desc[j] for j in ids.tolist()]) if len(ids) else np.zeros((0, 32), np.uint8)
        stats["n_tracked"] = len(ids) - n_new
        stats["n_new"] = n_new
        stats["ms"] = (time.perf_counter() - start) * 1e3
        return FeatureFrame(t=t, track_ids=ids.copy(), uv=uv.astype(np.float64), xy=xy.copy(), stats=stats,
                            descriptors=desc)

    # steps ------------------------------------------------------------------------------------------------
    def _describe(self, image: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Upright ORB descriptors (M, 32) uint8 of new corners uv (M, 2) (the phone barely rolls, and an
        upright descriptor is more distinctive)."""
        if len(uv) == 0:
            return np.zeros((0, 32), np.uint8)
        m = _ORB_PATCH + 1
        pad = cv2.copyMakeBorder(image, m, m, m, m, cv2.BORDER_REFLECT_101)
        kps = [cv2.KeyPoint(float(x) + m, float(y) + m, _ORB_PATCH, 0.0) for x, y in uv]
        kps_out, desc = self._orb.compute(pad, kps)
        if desc is None or len(kps_out) != len(kps):
            raise RuntimeError("ORB dropped a padded keypoint")  # cannot happen with the padding
        return desc

    def _validate(self, t, image, R_c1c0) -> tuple[float, np.ndarray | None]:
        cam = self.intrinsics
        try:
            t = float(t)
        except (TypeError, ValueError):
            raise FrontendError(f"timestamp t must be a number, got {t!r}") from None
        if not math.isfinite(t):
            raise FrontendError(f"timestamp t must be finite, got {t}")
        if self._state is not None and not t > self._state.t:
            raise FrontendError(f"timestamps must increase: got t={t} after t={self._state.t}")
        if not isinstance(image, np.ndarray):
            raise FrontendError(f"image must be a numpy array, got {type(image).__name__}")
        if image.dtype != np.uint8:
            raise FrontendError(f"image dtype must be uint8, got {image.dtype}")
        if image.shape != (cam.height, cam.width):
            raise FrontendError(f"image shape must be (height, width) = ({cam.height}, {cam.width}) grayscale, "
                                f"got {image.shape}")
        if R_c1c0 is None:
            return t, None
        R = np.asarray(R_c1c0, dtype=float)
        if R.shape != (3, 3):
            raise FrontendError(f"R_c1c0 must have shape (3, 3), got {R.shape}")
        if not np.all(np.isfinite(R)):
            raise FrontendError("R_c1c0 contains NaN or inf")
        if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-3 or np.linalg.det(R) < 0:
            raise FrontendError("R_c1c0 is not a rotation matrix (R^T R != I or det < 0)")
        return t, (R if self.options.use_rotation_prior else None)

    def _track(self, s: _State, pyramid, R: np.ndarray | None, stats: dict, image_f: np.ndarray | None):
        """KLT forward/backward, border and error checks, the anchor refinement, then RANSAC. Returns (ids,
        uv float32, xy, anchors or None)."""
        o, cam = self.options, self.intrinsics
        p0 = s.uv.reshape(-1, 1, 2)
        pred = p0.copy()
        flags, levels = 0, o.klt_levels
        if R is not None:
            rays = _homog(s.xy) @ R.T
            ahead = rays[:, 2] > 0.2
            pix = cam.distort_to_pixels(rays[ahead, :2] / rays[ahead, 2:3])
            pred[ahead, 0] = pix.astype(np.float32)
            flags, levels = cv2.OPTFLOW_USE_INITIAL_FLOW, o.klt_levels_with_prior
        p1, st1, err = cv2.calcOpticalFlowPyrLK(
            s.pyramid, pyramid, p0, pred.copy(), winSize=self._win, maxLevel=levels,
            criteria=self._criteria, flags=flags, minEigThreshold=o.klt_min_eig)
        back_init = (p1 + (p0 - pred)).astype(np.float32)
        p0b, st0, _ = cv2.calcOpticalFlowPyrLK(
            pyramid, s.pyramid, p1, back_init, winSize=self._win, maxLevel=o.klt_levels_backward,
            criteria=self._criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, minEigThreshold=o.klt_min_eig)
        p1 = p1.reshape(-1, 2)
        b = o.border_px
        inside = ((p1[:, 0] >= b - 0.5) & (p1[:, 0] <= cam.width - 0.5 - b)
                  & (p1[:, 1] >= b - 0.5) & (p1[:, 1] <= cam.height - 0.5 - b))
        ok = (st1.ravel() == 1) & (st0.ravel() == 1) & inside & np.all(np.isfinite(p1), axis=1)
        stats["n_lost"] = int(np.sum(~ok))
        fb = np.linalg.norm(p0b.reshape(-1, 2) - s.uv, axis=1)
        fb_bad = ok & ~(fb <= o.fb_threshold_px)
        stats["n_fb_rejected"] = int(np.sum(fb_bad))
        ok &= ~fb_bad
        err_bad = ok & ~(err.ravel() <= o.klt_max_error)
        stats["n_error_rejected"] = int(np.sum(err_bad))
        ok &= ~err_bad
        idx = np.flatnonzero(ok)
        anchors = None
        if self.options.anchor:  # (pending anchors if the state has none: options.anchor was switched on)
            anchors = (s.anchors.take(idx) if s.anchors is not None
                       else track_anchor.Anchors.pending(len(idx), self.options.anchor_half))
        if image_f is not None and anchors is not None:
            idx, p_idx, anchors = self._anchor(anchors, idx, p1[idx], image_f, stats)
        else:
            p_idx = p1[idx]
        xy1 = cam.undistort(p_idx)
        keep = self._ransac(s.xy[idx], xy1, R, stats)
        return (s.ids[idx[keep]], p_idx[keep].astype(np.float32), xy1[keep],
                None if anchors is None else anchors.take(keep))

    def _anchor(self, anchors: track_anchor.Anchors, idx: np.ndarray, uv: np.ndarray, image_f: np.ndarray,
                stats: dict):
        """Refine the KLT positions uv (M, 2) of the tracks idx (M,) against their anchors; drop those that
        moved more than anchor_max_shift_px and retake the anchors whose view changed. Returns (idx, uv,
        anchors)."""
        o = self.options
        ref, res = track_anchor.align(image_f, uv, anchors, o.anchor_half, o.anchor_iterations)
        pending = ~anchors.taken
        ref[pending], res[pending] = uv[pending], 0.0
        good = np.linalg.norm(ref - uv, axis=1) <= o.anchor_max_shift_px
        stats["n_anchor_rejected"] = int(np.sum(~good))
        anchors, ref, res = anchors.take(good), ref[good], res[good]
        lo, hi = track_anchor.singular_values_2x2(anchors.linear)
        limit = 1.0 + o.anchor_max_deformation
        retake = (res > o.anchor_retake * anchors.contrast) | (hi > limit) | (lo < 1.0 / limit)
        stats["n_anchor_retaken"] = int(np.sum(retake & anchors.taken))
        retake |= ~anchors.taken
        if retake.any():
            anchors.replace(retake, track_anchor.make_anchors(image_f, ref[retake], o.anchor_half))
        return idx[good], ref, anchors

    def _ransac(self, xy0: np.ndarray, xy1: np.ndarray, R: np.ndarray | None, stats: dict) -> np.ndarray:
        """Inlier mask (N,) of the tracks xy0 -> xy1 (normalised); fills the RANSAC entries of stats."""
        o = self.options
        n = len(xy0)
        thr = o.ransac_threshold_px / self.intrinsics.fx
        if R is not None and n >= o.ransac_min_tracks_2pt:
            mask = self._ransac_2pt(xy0, xy1, R, thr)
            stats["ransac_method"] = "2pt-gyro"
        elif R is None and n >= o.ransac_min_tracks_5pt:
            try:
                _, m = cv2.findEssentialMat(xy0.reshape(-1, 1, 2), xy1.reshape(-1, 1, 2), np.eye(3),
                                            method=cv2.RANSAC, prob=o.ransac_confidence, threshold=thr)
                mask = np.zeros(n, bool) if m is None else m.ravel().astype(bool)
            except cv2.error:  # noise-free data without translation (no motion, or a pure rotation): OpenCV's
                return np.ones(n, bool)  # 5-point solver asserts on its degenerate polynomial; skipped, as when
                #                          there are too few tracks (stats["ransac_ran"] stays False)
            stats["ransac_method"] = "5pt"
        else:
            return np.ones(n, bool)
        stats["ransac_ran"] = True
        if mask.sum() < o.min_inlier_fraction * n:
            stats["consensus_failed"] = True
            mask[:] = False
        stats["n_ransac_rejected"] = int(n - mask.sum())
        return mask

    def _ransac_2pt(self, xy0: np.ndarray, xy1: np.ndarray, R: np.ndarray, thr: float) -> np.ndarray:
        """Gyro-aided RANSAC on the translation direction: x1 . (t x R x0) = 0, i.e. t . (R x0 x x1) = 0.

        Each track gives a constraint normal n_i = R x0_i x x1_i; two tracks give t = n_i x n_j. The best
        hypothesis is refined by least squares (smallest eigenvector of the inliers' normal matrix) and the inliers
        are recounted. A (near) pure rotation leaves every n_i ~ 0: every consistent track passes, as it should.
        """
        n = len(xy0)
        a = _homog(xy0) @ R.T
        b = _homog(xy1)
        normals = np.cross(a, b)
        k = self.options.ransac_iterations_2pt
        i = self._rng.integers(0, n, k)
        j = (i + self._rng.integers(1, n, k)) % n
        ts = np.cross(normals[i], normals[j])  # (k, 3) hypotheses
        norms = np.linalg.norm(ts, axis=1)
        ts = ts[norms > 1e-12] / norms[norms > 1e-12, None]
        if len(ts) == 0:  # every pair parallel (or zero flow): judge by the rotation-only residual
            return np.linalg.norm(a[:, :2] / a[:, 2:3] - xy1, axis=1) <= thr
        # distances of every track to every hypothesis' epipolar lines: lines = t x a
        lines = np.cross(ts[:, None, :], a[None, :, :])  # (k, n, 3)
        dist = np.abs(np.einsum("knc,nc->kn", lines, b)) / np.maximum(np.hypot(lines[..., 0], lines[..., 1]),
                                                                        1e-300)
        best = int(np.argmax(np.sum(dist <= thr, axis=1)))
        mask = dist[best] <= thr
        if mask.sum() >= 3:
            nm = normals[mask]
            t = np.linalg.eigh(nm.T @ nm)[1][:, 0]  # least-squares t: smallest eigenvector (3 x 3, no threads)
            mask = epipolar_distance(xy0, xy1, R, t) <= thr
        return mask

    def _detect(self, image: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """New corners (M, 2) float64: in cells with room, away from the tracks, strongest first, up to budget."""
        o = self.options
        room = o.max_features - len(uv)
        if room <= 0:
            return np.zeros((0, 2))
        n_cells = o.grid_cols * o.grid_rows
        counts = np.bincount(self.cell_of(uv), minlength=n_cells) if len(uv) else np.zeros(n_cells, int)
        mask = np.zeros(image.shape, np.uint8)
        for c in np.flatnonzero(counts < o.max_per_cell):
            r, q = divmod(int(c), o.grid_cols)
            x0, x1 = int(round(q * self._cell_w)), int(round((q + 1) * self._cell_w))
            y0, y1 = int(round(r * self._cell_h)), int(round((r + 1) * self._cell_h))
            mask[y0:y1, x0:x1] = 255
        bi = int(math.ceil(o.border_px))
        mask[:bi, :] = 0
        mask[-bi:, :] = 0
        mask[:, :bi] = 0
        mask[:, -bi:] = 0
        rad = int(math.ceil(o.min_distance_px))
        for x, y in np.rint(uv).astype(int):
            cv2.circle(mask, (int(x), int(y)), rad, 0, -1)
        if not mask.any():
            return np.zeros((0, 2))
        corners, quality = cv2.goodFeaturesToTrackWithQuality(
            image, min(3 * o.max_features, 1000), o.quality_level, o.min_distance_px, mask,
            blockSize=o.block_size, gradientSize=3, useHarrisDetector=False)
        if corners is None or len(corners) == 0:
            return np.zeros((0, 2))
        cand = corners.reshape(-1, 2).astype(np.float64)
        cand = cand[quality.ravel() >= o.min_eigenvalue]
        if len(cand) == 0:
            return np.zeros((0, 2))
        # bucketing: rank of each candidate within its cell (candidates come strongest first)
        cells = self.cell_of(cand)
        order = np.argsort(cells, kind="stable")
        sorted_cells = cells[order]
        first = np.searchsorted(sorted_cells, sorted_cells, side="left")
        rank = np.empty(len(cand), int)
        rank[order] = np.arange(len(cand)) - first
        accept = cand[rank < (o.max_per_cell - counts[cells])]
        if o.distinct_radius_px <= 0:
            return accept[:room]
        return self._distinct(image, accept, room)

    def _distinct(self, image: np.ndarray, cand: np.ndarray, room: int) -> np.ndarray:
        """The first ``room`` candidates (M, 2) that pass the uniqueness test (see min_distinctiveness)."""
        o = self.options
        half, rad = o.distinct_patch_px // 2, int(o.distinct_radius_px)
        m = half + rad
        pad = cv2.copyMakeBorder(image, m, m, m, m, cv2.BORDER_REFLECT_101).astype(np.float32)
        yy, xx = np.mgrid[-rad:rad + 1, -rad:rad + 1]
        far = (np.abs(yy) > 3) | (np.abs(xx) > 3)
        keep, failed = [], 0
        for k, (x, y) in enumerate(np.rint(cand[:o.distinct_max_tests]).astype(int)):
            cx, cy = x + m, y + m
            patch = pad[cy - half:cy + half + 1, cx - half:cx + half + 1]
            energy = float(np.sum((patch - patch.mean()) ** 2))
            region = pad[cy - m:cy + m + 1, cx - m:cx + m + 1]
            ssd = cv2.matchTemplate(region, patch, cv2.TM_SQDIFF)
            if energy > 0 and ssd[far].min() >= o.min_distinctiveness * energy:
                keep.append(k)
                if len(keep) >= room:
                    break
            else:
                failed += 1
                if failed >= o.distinct_max_failures:
                    break
        return cand[keep]
