"""Pixel noise of the EKF's normalised observations: the front end measures distorted pixels with isotropic
noise sigma_px, the filter gets undistorted normalised coordinates xy, whose noise is sigma_px times the inverse
of the distortion's Jacobian d uv / d xy. With OpenCV radial-tangential distortion (k1 = -0.28, the simulator's
lens) a point near the image corner is twice as noisy in xy as one at the centre; a constant sigma makes the
filter overconfident there (measured: a third of the MSCKF tracks failed the chi-square gate).

Whitening: W = (d uv / d xy) / sigma_px (2, 2) per observation, so that W (xy - h) has unit covariance.
"""
from __future__ import annotations

import numpy as np

from estimator.frontend import CameraIntrinsics


def distortion_jacobian(cam: CameraIntrinsics, xy: np.ndarray) -> np.ndarray:
    """d uv / d xy (n, 2, 2) [px] of the OpenCV pinhole-radtan projection at normalised points xy (n, 2)."""
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (cam.k1 + cam.k2 * r2)
    dr = 2.0 * (cam.k1 + 2.0 * cam.k2 * r2)  # d radial / d(r2) times 2
    J = np.empty((len(xy), 2, 2))
    J[:, 0, 0] = cam.fx * (radial + x * x * dr + 2.0 * cam.p1 * y + 6.0 * cam.p2 * x)
    J[:, 0, 1] = cam.fx * (x * y * dr + 2.0 * cam.p1 * x + 2.0 * cam.p2 * y)
    J[:, 1, 0] = cam.fy * (x * y * dr + 2.0 * cam.p1 * x + 2.0 * cam.p2 * y)
    J[:, 1, 1] = cam.fy * (radial + y * y * dr + 6.0 * cam.p1 * y + 2.0 * cam.p2 * x)
    return J


def whitening(cam: CameraIntrinsics | None, xy: np.ndarray, pixel_sigma: float) -> np.ndarray:
    """W (n, 2, 2) per observation: (d uv / d xy) / (pixel_sigma fx) with the intrinsics, I / pixel_sigma without
    (pixel_sigma in normalised units, sigma_px / fx)."""
    if cam is None:
        return np.broadcast_to(np.eye(2) / pixel_sigma, (len(xy), 2, 2)).copy()
    return distortion_jacobian(cam, xy) / (pixel_sigma * cam.fx)


def inflate(W: np.ndarray, s: float) -> np.ndarray:
    """The whitening (n, 2, 2) of the noise W^-1 W^-T + s^2 I (extra isotropic noise s in normalised units)."""
    if s <= 0:
        return W
    Wi = np.linalg.inv(W)
    C = Wi @ np.swapaxes(Wi, 1, 2)
    C[:, 0, 0] += s * s
    C[:, 1, 1] += s * s
    return np.linalg.inv(np.linalg.cholesky(C))


def drift_whitening(W_white: np.ndarray, W: np.ndarray, walk: np.ndarray) -> np.ndarray:
    """Whitening (2n, 2n) of a track's window of n observations whose noise is white, with whitening W_white
    (n, 2, 2) per observation, plus a random walk from a reference observation: walk (n,) [-] the walk's variance
    at each observation (0 at the reference, all observations on one side of it) in units of the pixel noise of
    W (n, 2, 2), so that the walk's covariance between observations i and j is min(walk_i, walk_j) W_i^-1 W_j^-T."""
    n = len(W)
    Wi = np.linalg.inv(W_white)
    B = np.linalg.inv(W)  # (n, 2, 2)
    m = np.minimum.outer(walk, walk).astype(float)  # (n, n)
    R = np.einsum("ij,iab,jcb->iajc", m, B, B).reshape(2 * n, 2 * n)
    idx = np.arange(n)
    R4 = R.reshape(n, 2, n, 2)
    R4[idx, :, idx, :] += Wi @ np.swapaxes(Wi, 1, 2)
    L = np.linalg.cholesky(R)
    return np.linalg.solve(L, np.eye(2 * n))


def drift_variance(xy: np.ndarray, frames: np.ndarray, sigma_frame: float, sigma_motion: float) -> np.ndarray:
    """The drift's variance (n,) at each of a track's observations xy (n, 2) (normalised, frames (n,) [-] their
    frame numbers, in time order) counted back from the newest: each step from one observation to the next adds
    sigma_frame^2 per frame plus sigma_motion^2 per unit of its image path |xy_k+1 - xy_k| (normalised units)."""
    steps = sigma_frame ** 2 * np.diff(frames) + sigma_motion ** 2 * np.linalg.norm(np.diff(xy, axis=0), axis=1)
    return np.r_[np.cumsum(steps[::-1])[::-1], 0.0]
