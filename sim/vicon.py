"""Motion-capture ("Vicon") ground truth: pose at 200 Hz with small noise, from its own generator."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control import so3


@dataclass(frozen=True)
class ViconOptions:
    rate_hz: float = 200.0
    """Sample rate [Hz]."""
    position_noise: float = 1e-3
    """Position noise std per axis [m]."""
    attitude_noise: float = 1e-3
    """Attitude noise std per axis (rotation vector) [rad]."""


@dataclass
class ViconSample:
    """t [s]; p_wb (3,) [m]; q_wb_wxyz (4,)."""

    t: float
    p_wb: np.ndarray
    q_wb_wxyz: np.ndarray


class Vicon:
    def __init__(self, options: ViconOptions, rng: np.random.Generator):
        self.options = options
        self.rng = rng

    def measure_batch(self, p_wb: np.ndarray, R_wb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Noisy poses for a whole recording: p_wb (N, 3), R_wb (N, 3, 3) -> (p (N, 3), q_wxyz (N, 4))."""
        from scipy.spatial.transform import Rotation
        n = self.rng.standard_normal((len(p_wb), 6))
        p = p_wb + self.options.position_noise * n[:, :3]
        R = Rotation.from_matrix(R_wb) * Rotation.from_rotvec(self.options.attitude_noise * n[:, 3:])
        q_xyzw = R.as_quat()
        q = np.column_stack((q_xyzw[:, 3], q_xyzw[:, :3]))
        return p, q * np.where(q[:, :1] < 0, -1.0, 1.0)

    def measure(self, t: float, p_wb: np.ndarray, R_wb: np.ndarray) -> ViconSample:
        n = self.rng.standard_normal(6)
        p = p_wb + self.options.position_noise * n[:3]
        R = R_wb @ so3.exp(self.options.attitude_noise * n[3:])
        return ViconSample(t, p, so3.rot_to_quat(R))
