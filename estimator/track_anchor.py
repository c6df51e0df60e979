"""Anchored tracks: each track's position refined against the patch it had when its anchor was taken.

Why: frame-to-frame KLT adds a small error at every frame, and a track's error is then a random walk off its
point. A KLT translation alone is also biased as the patch's view changes (its scale under forward motion, its
shear under sideways motion past an oblique wall). Measured with benchmarks/bench_track_drift.py on rendered
images of a figure-8-like motion, median / p90 error after 160 frames: KLT 0.43 / 1.0 px; the anchor aligned by
a translation 0.41 / 1.0 px (the view change, not the walk, dominates); aligned by an affine warp on every 5th
frame (the smoother's keyframes) 0.08 / 0.3 px.
The smoother cannot model either error per track, so its pixel sigma had to take them.

The alignment is inverse-compositional Gauss-Newton (Baker and Matthews) on an affine warp of the anchor patch,
with the patch mean removed (a uniform brightness change does nothing), started from KLT's position and the
track's last linear part, vectorised over the tracks. When the patch's view has changed too much (the residual
passes a fraction of the anchor's contrast, or the warp's scale leaves a band) the front end retakes the anchor
at the refined position: the error then steps once per anchor, not once per frame. Pure numpy and
``cv2.remap``; the front end keeps the :class:`Anchors` of its tracks.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


def _grid(half: int) -> tuple[np.ndarray, np.ndarray]:
    """Patch coordinates (P*P,) x and y [px] relative to the centre, row-major, P = 2 half + 1."""
    g = np.arange(-half, half + 1, dtype=np.float32)
    gy, gx = np.meshgrid(g, g, indexing="ij")
    return gx.ravel(), gy.ravel()


@dataclass
class Anchors:
    """The anchor patches of N tracks (P = 2 half + 1) and their current affine warps."""

    template: np.ndarray  # (N, P*P) float32 grey levels, mean removed
    du: np.ndarray  # (N, P*P) float32 template gradient d/du [grey levels / px]
    dv: np.ndarray  # (N, P*P) float32 ... d/dv
    h_inv: np.ndarray  # (N, 6, 6) inverse Gauss-Newton Hessian of the affine warp (zeros: untextured)
    contrast: np.ndarray  # (N,) RMS of the template [grey levels]
    linear: np.ndarray  # (N, 2, 2) the warp's linear part (patch -> image; identity when taken)
    taken: np.ndarray  # (N,) bool: False for a track whose anchor is still to be taken (zero template, h_inv)

    _FIELDS = ("template", "du", "dv", "h_inv", "contrast", "linear", "taken")

    def __len__(self) -> int:
        return len(self.template)

    def take(self, idx: np.ndarray) -> "Anchors":
        return Anchors(*(getattr(self, f)[idx] for f in self._FIELDS))

    @staticmethod
    def concat(a: "Anchors", b: "Anchors") -> "Anchors":
        return Anchors(*(np.concatenate([getattr(a, f), getattr(b, f)]) for f in Anchors._FIELDS))

    @staticmethod
    def pending(n: int, half: int) -> "Anchors":
        """n tracks whose anchors are not taken yet."""
        p2 = (2 * half + 1) ** 2
        return Anchors(np.zeros((n, p2), np.float32), np.zeros((n, p2), np.float32), np.zeros((n, p2), np.float32),
                       np.zeros((n, 6, 6)), np.zeros(n), np.repeat(np.eye(2)[None], n, axis=0), np.zeros(n, bool))

    def replace(self, mask: np.ndarray, new: "Anchors") -> None:
        """Rows where mask (N,) is True take new's rows (new has mask.sum() rows)."""
        for f in self._FIELDS:
            getattr(self, f)[mask] = getattr(new, f)


def _patches(image: np.ndarray, xy: np.ndarray, p: int) -> np.ndarray:
    """Bilinear samples (N, P*P) of image (H, W) float32 at xy (N, 2, P*P) [px] (OpenCV's convention: integer
    coordinates are pixel centres; the edge is replicated outside)."""
    n = len(xy)
    out = np.zeros((n, p * p), np.float32)
    xy = np.clip(xy, -1e4, 1e4).astype(np.float32)  # a diverging warp stays finite in float32
    step = max(1, 30000 // p)  # cv2.remap's map sides must stay below SHRT_MAX rows
    for k in range(0, n, step):
        c = xy[k:k + step]
        out[k:k + step] = cv2.remap(image, c[:, 0].reshape(-1, p), c[:, 1].reshape(-1, p), cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REPLICATE).reshape(len(c), p * p)
    return out


def make_anchors(image: np.ndarray, uv: np.ndarray, half: int) -> Anchors:
    """Anchors of the patches centred at uv (N, 2) [px] in image (H, W) float32."""
    n, p = len(uv), 2 * half + 1
    gx, gy = _grid(half + 1)  # one pixel more on each side for the central differences
    xy = np.asarray(uv, np.float64)[:, :, None] + np.stack([gx, gy])[None]
    big = _patches(image, xy, p + 2).reshape(n, p + 2, p + 2)
    t = big[:, 1:-1, 1:-1].reshape(n, p * p)
    du = 0.5 * (big[:, 1:-1, 2:] - big[:, 1:-1, :-2]).reshape(n, p * p)
    dv = 0.5 * (big[:, 2:, 1:-1] - big[:, :-2, 1:-1]).reshape(n, p * p)
    t = t - t.mean(axis=1, keepdims=True)
    x, y = _grid(half)
    sd = np.stack([du * x, dv * x, du * y, dv * y, du, dv], axis=2)
    sd -= sd.mean(axis=1, keepdims=True)  # the residual's mean is removed, so is its derivative's
    hess = (np.swapaxes(sd, 1, 2) @ sd).astype(np.float64)
    h_inv = np.zeros_like(hess)
    if n:
        w = np.linalg.eigvalsh(hess)
        ok = w[:, 0] > 1e-6 * np.maximum(w[:, -1], 1e-30)
        h_inv[ok] = np.linalg.inv(hess[ok])
    return Anchors(t.astype(np.float32), du.astype(np.float32), dv.astype(np.float32), h_inv,
                   np.sqrt(np.mean(t ** 2, axis=1)), np.repeat(np.eye(2)[None], n, axis=0), np.ones(n, bool))


def singular_values_2x2(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest and largest singular values (N,), (N,) of 2 x 2 matrices m (N, 2, 2), in closed form."""
    a, b, c, d = m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1]
    s1 = np.hypot(a + d, c - b)
    s2 = np.hypot(a - d, c + b)
    return 0.5 * np.abs(s1 - s2), 0.5 * (s1 + s2)


def align(image: np.ndarray, uv: np.ndarray, anchors: Anchors, half: int, iterations: int = 3,
          epsilon: float = 0.01, max_step: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Refine the anchors' warps in image (H, W) float32, started at positions uv (N, 2) [px] and the anchors'
    linear parts (``anchors.linear`` is replaced by the refined ones). Warp parameters a1..a6 as Baker and
    Matthews: x' = (1 + a1) x + a3 y + a5, y' = a2 x + (1 + a4) y + a6. The iterations stop when the
    translation step is under epsilon [px].

    Returns (positions (N, 2) [px], residual (N,): RMS grey-level difference at the last warp evaluated). Tracks
    whose anchor is untextured (singular Hessian) stay at uv with residual inf; a track whose step exceeds
    max_step [px], or whose linear part's determinant leaves (0.1, 10), has diverged (position NaN, residual
    inf)."""
    n, p = len(uv), 2 * half + 1
    warp = np.concatenate([anchors.linear, np.asarray(uv, np.float64)[:, :, None]], axis=2)  # (N, 2, 3)
    x, y = _grid(half)
    pts = np.stack([x, y, np.ones_like(x)]).astype(np.float64)  # (3, P*P)
    residual = np.full(n, np.inf)
    active = np.flatnonzero(np.any(anchors.h_inv != 0.0, axis=(1, 2)))
    for it in range(iterations + 1):
        if len(active) == 0:
            break
        img = _patches(image, warp[active] @ pts, p)
        e = (img - img.mean(axis=1, keepdims=True)) - anchors.template[active]
        residual[active] = np.sqrt(np.mean(e ** 2, axis=1))
        if it == iterations:
            break
        ue, ve = anchors.du[active] * e, anchors.dv[active] * e
        b = np.stack([ue @ x, ve @ x, ue @ y, ve @ y, ue.sum(1), ve.sum(1)], axis=1)  # (e has zero mean)
        d = (anchors.h_inv[active] @ b[:, :, None].astype(np.float64))[:, :, 0]
        # compose with the inverse of the increment: W <- W o W(d)^-1
        a, bb, c, dd = 1 + d[:, 0], d[:, 2], d[:, 1], 1 + d[:, 3]
        det = a * dd - bb * c
        inv_lin = np.stack([np.stack([dd, -bb], 1), np.stack([-c, a], 1)], 1) / det[:, None, None]
        inv_t = -(inv_lin @ d[:, 4:, None])[:, :, 0]
        w = warp[active]
        warp[active] = np.concatenate([w[:, :, :2] @ inv_lin, (w[:, :, :2] @ inv_t[:, :, None]) + w[:, :, 2:]],
                                      axis=2)
        step = np.max(np.abs(d[:, 4:]), axis=1)
        lin = warp[active, :, :2]
        det_lin = lin[:, 0, 0] * lin[:, 1, 1] - lin[:, 0, 1] * lin[:, 1, 0]
        diverged = ~((step <= max_step) & (det_lin > 0.1) & (det_lin < 10.0))  # NaN too
        warp[active[diverged], :, 2] = np.nan
        residual[active[diverged]] = np.inf
        active = active[(step >= epsilon) & ~diverged]
    anchors.linear = warp[:, :, :2].copy()
    return warp[:, :, 2].copy(), residual
