"""Timestamped data passed between estimator stages (frames in the names, SI units)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class FeatureFrame:
    """The feature tracks of one camera frame, as the visual front end hands them to a backend.

    Row i of every array belongs to track ``track_ids[i]``; a track id is never reused, so the same id in two
    frames is the same physical point.
    """

    t: float
    """Capture time of the frame [s]."""
    track_ids: np.ndarray
    """Persistent track ids (N,) int64."""
    uv: np.ndarray
    """Distorted pixel coordinates (N, 2) float64 [px] (OpenCV convention: (0, 0) is the top-left pixel centre)."""
    xy: np.ndarray
    """Undistorted normalised image coordinates (N, 2) float64 (x/z, y/z in the optical camera frame)."""
    stats: dict = field(default_factory=dict)
    """Front-end bookkeeping for this frame: n_tracked, n_new, n_fb_rejected, n_ransac_rejected,
    ransac_ran (bool), ms (processing time [ms]) and a few more, see ``estimator.frontend``."""
    descriptors: np.ndarray | None = None
    """Optional binary appearance descriptors (N, 32) uint8 (256 bits, e.g. ORB), one per track, constant over
    the track's life: the smoother re-identifies returning points against its landmark map with them."""

    def __post_init__(self) -> None:
        n = len(self.track_ids)
        if self.uv.shape != (n, 2) or self.xy.shape != (n, 2):
            raise ValueError(f"FeatureFrame: track_ids {self.track_ids.shape}, uv {self.uv.shape} and "
                             f"xy {self.xy.shape} must be (N,), (N, 2), (N, 2)")
        d = self.descriptors
        if d is not None and (not isinstance(d, np.ndarray) or d.dtype != np.uint8 or d.shape != (n, 32)):
            raise ValueError(f"FeatureFrame: descriptors must be uint8 with shape ({n}, 32), got "
                             f"{getattr(d, 'dtype', type(d))} {getattr(d, 'shape', '')}")

    def __len__(self) -> int:
        return len(self.track_ids)


@dataclass(frozen=True)
class ImuSample:
    """One IMU reading stamped t [s]: accel_b (3,) specific force [m/s^2] and gyro_b (3,) rate [rad/s], the
    means over the interval that ends at t."""

    t: float
    accel_b: np.ndarray
    gyro_b: np.ndarray


@dataclass(frozen=True)
class NavEstimate:
    """A navigation state at time t [s]: R_wb (3, 3), p_w (3,) [m], v_w (3,) [m/s], IMU biases
    b_a (3,) [m/s^2] and b_g (3,) [rad/s]; cov (9, 9) or None, ordered [rotation (body), position, velocity]
    as GTSAM's NavState."""

    t: float
    R_wb: np.ndarray
    p_w: np.ndarray
    v_w: np.ndarray
    b_a: np.ndarray = field(default_factory=lambda: np.zeros(3))
    b_g: np.ndarray = field(default_factory=lambda: np.zeros(3))
    cov: np.ndarray | None = None
