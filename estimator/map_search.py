"""Active search for persistent map points in a new image: the map point's own reference patch, warped into the
predicted view, matched by normalised cross-correlation (ZNCC) in a small window around the predicted projection.

Why: on rendered texture the ORB descriptors of one point seen twice differ by ~80 of 256 bits (measured on the
0.5 m/s figure-8: median 80, so descriptor matching re-identified 5 % of the returning points). The map point's
position is known, and from the predicted camera pose so is where it should appear; the reference patch is the
map point's own (not the previous frame's), so repeated observations do not drift as KLT tracks do.

The warp is the affine map of a fronto-parallel patch at the point (scale, rotation about the ray, the lens
distortion's local stretch); oblique walls seen from a different angle correlate less and are refused by
``min_zncc``. Pure numpy and OpenCV: no GTSAM here.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from estimator.frontend import CameraIntrinsics


@dataclass(frozen=True)
class PatchSearchOptions:
    """Options of :func:`make_reference` and :func:`search` (defaults for a 320 x 240 camera)."""

    patch_px: int = 11
    """Template side in the new image [px] (odd) [11]."""
    reference_px: int = 25
    """Side of the stored reference patch [px] (odd) [25]: the template may sample a reference region up to
    this wide, so views up to ~2x farther than the reference's are searchable."""
    radius_px: int = 12
    """Search radius around the predicted projection [px] [12] (the measured prediction error of returning
    points at 0.5 m/s: median 5 px, 90th percentile 15 px)."""
    min_zncc: float = 0.85
    """Least normalised cross-correlation of an accepted match [-] [0.85]."""
    min_peak_margin: float = 0.1
    """The best score must exceed the best one more than 2 px away by this much [-] [0.1] (repeated texture)."""
    min_patch_std: float = 4.0
    """Least grey-level standard deviation of the template (a flat patch matches anything) [0-255] [4.0]."""
    max_scale_change: float = 2.0
    """Largest apparent scale change from the reference view, either way [-] [2.0]."""
    border_px: int = 8
    """Predictions closer than this to the image edge are not searched [px] [8]."""

    def __post_init__(self) -> None:
        if self.patch_px < 5 or self.patch_px % 2 == 0 or self.reference_px < self.patch_px or \
                self.reference_px % 2 == 0:
            raise ValueError(f"patch_px (odd >= 5) and reference_px (odd >= patch_px) invalid: "
                             f"{self.patch_px}, {self.reference_px}")
        if self.radius_px < 1 or not 0.0 < self.min_zncc < 1.0 or self.max_scale_change < 1.0:
            raise ValueError("radius_px must be >= 1, min_zncc in (0, 1), max_scale_change >= 1")


@dataclass(frozen=True, eq=False)
class PatchReference:
    """A map point's appearance: patch (S, S) float32 grey levels centred on the point (sub-pixel), and E_w (3, 2)
    [m/px], the world displacement on the fronto-parallel plane through the point for +1 px in u and in v of the
    reference image."""

    patch: np.ndarray
    E_w: np.ndarray


def _pixel_jacobian(cam: CameraIntrinsics, xy: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """d pixels / d normalised coordinates at xy (N, 2) -> (N, 2, 2), by central differences."""
    J = np.empty((len(xy), 2, 2))
    for a in range(2):
        d = np.zeros(2)
        d[a] = eps
        J[:, :, a] = (cam.distort_to_pixels(xy + d) - cam.distort_to_pixels(xy - d)) / (2 * eps)
    return J


def make_reference(image: np.ndarray, uv: np.ndarray, p_c: np.ndarray, R_wc: np.ndarray,
                   cam: CameraIntrinsics, options: PatchSearchOptions = PatchSearchOptions()
                   ) -> PatchReference | None:
    """The reference of a point observed at pixel uv (2,) in ``image`` (H, W) uint8 or float32, whose position in
    that camera is p_c (3,) [m] (camera rotation R_wc (3, 3)); None if the patch leaves the image."""
    uv = np.asarray(uv, float)
    h = options.reference_px // 2
    if not (h <= uv[0] <= cam.width - 1 - h and h <= uv[1] <= cam.height - 1 - h) or p_c[2] <= 0:
        return None
    img = np.asarray(image, np.float32)
    patch = cv2.getRectSubPix(img, (options.reference_px, options.reference_px), (float(uv[0]), float(uv[1])))
    xy = np.asarray(p_c[:2], float)[None] / p_c[2]
    J = _pixel_jacobian(cam, xy)[0]
    E_c = p_c[2] * np.linalg.inv(J)  # normalised offset per pixel, times depth: metres per pixel (x, y rows)
    return PatchReference(patch, np.asarray(R_wc, float)[:, :2] @ E_c)


def _project(cam: CameraIntrinsics, P_w: np.ndarray, R_wc: np.ndarray, p_wc: np.ndarray):
    q = (P_w - p_wc) @ R_wc
    z = q[:, 2]
    safe = np.where(z > 1e-6, z, 1.0)
    return cam.distort_to_pixels(q[:, :2] / safe[:, None]), z


def search(image: np.ndarray, refs: list[PatchReference], P_w: np.ndarray, R_wc: np.ndarray, p_wc: np.ndarray,
           cam: CameraIntrinsics, options: PatchSearchOptions = PatchSearchOptions(), min_depth: float = 0.1
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Find the points P_w (K, 3) [m] with references ``refs`` in ``image`` (H, W) seen from the camera
    (R_wc (3, 3), p_wc (3,)). Returns (uv (K, 2) [px] found positions, score (K,) ZNCC, found (K,) bool)."""
    P_w = np.asarray(P_w, float).reshape(-1, 3)
    K = len(P_w)
    uv_out, score, found = np.full((K, 2), np.nan), np.zeros(K), np.zeros(K, bool)
    if K == 0:
        return uv_out, score, found
    o = options
    img = np.asarray(image, np.float32)
    uv0, z = _project(cam, P_w, R_wc, p_wc)
    E = np.stack([r.E_w for r in refs])  # (K, 3, 2)
    step = 2.0
    uvu, zu = _project(cam, P_w + step * E[:, :, 0], R_wc, p_wc)
    uvv, zv = _project(cam, P_w + step * E[:, :, 1], R_wc, p_wc)
    A = np.stack([(uvu - uv0) / step, (uvv - uv0) / step], axis=2)  # (K, 2, 2): reference px -> new px
    b = o.border_px + o.radius_px
    S, R = o.patch_px, o.radius_px
    c_ref = (o.reference_px - 1) / 2.0
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * (S - 1) / 2.0
    for k in range(K):
        u, v = uv0[k]
        if min(z[k], zu[k], zv[k]) < min_depth or not (b <= u <= cam.width - 1 - b and b <= v <= cam.height - 1 - b):
            continue
        det = float(np.linalg.det(A[k]))
        if not np.isfinite(det) or det <= 0:
            continue
        scale = np.sqrt(det)
        if not 1.0 / o.max_scale_change <= scale <= o.max_scale_change:
            continue
        Ainv = np.linalg.inv(A[k])
        if np.max(np.abs(corners @ Ainv.T)) > c_ref - 1.0:  # the template must sample inside the reference
            continue
        c_dst = (S - 1) / 2.0
        M = np.hstack([Ainv, (np.array([c_ref, c_ref]) - Ainv @ np.array([c_dst, c_dst]))[:, None]])
        templ = cv2.warpAffine(refs[k].patch, M, (S, S), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REPLICATE)
        if float(templ.std()) < o.min_patch_std:
            continue
        region = cv2.getRectSubPix(img, (S + 2 * R, S + 2 * R), (float(u), float(v)))
        res = cv2.matchTemplate(region, templ, cv2.TM_CCOEFF_NORMED)  # (2R+1, 2R+1), centre = prediction
        i, j = np.unravel_index(int(np.argmax(res)), res.shape)
        best = float(res[i, j])
        if best < o.min_zncc or i in (0, 2 * R) or j in (0, 2 * R):
            continue
        masked = res.copy()
        masked[max(0, i - 2):i + 3, max(0, j - 2):j + 3] = -1.0
        if best - float(masked.max()) < o.min_peak_margin:
            continue
        dj = _parabola(res[i, j - 1], best, res[i, j + 1])
        di = _parabola(res[i - 1, j], best, res[i + 1, j])
        uv_out[k] = (u + (j - R) + dj, v + (i - R) + di)
        score[k] = best
        found[k] = True
    return uv_out, score, found


def _parabola(a: float, b: float, c: float) -> float:
    """Sub-sample offset of the peak of a parabola through (-1, a), (0, b), (1, c), in [-0.5, 0.5]."""
    den = a - 2.0 * b + c
    return 0.0 if den >= 0 else float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
