"""The "+" frame mixer of eq. (2): total thrust and moments <-> the four motor forces.

    [tau, M1, M2, M3]^T = A f,   A = [[1, 1, 1, 1], [0, -d, 0, d], [d, 0, -d, 0], [-c, c, -c, c]]

Motors: 1 front, 2 right, 3 back, 4 left (FRD body). tau [N] along -b3; M [N m] in the body frame.
"""
from __future__ import annotations

import numpy as np


def allocation_matrix(d: float, c: float) -> np.ndarray:
    """A of eq. (2), shape (4, 4): arm length d [m], yaw coefficient c [m]."""
    return np.array([[1.0, 1.0, 1.0, 1.0], [0.0, -d, 0.0, d], [d, 0.0, -d, 0.0], [-c, c, -c, c]])


class Mixer:
    """Eq. (2) and its inverse with saturation.

    When the motor limits cannot deliver everything, yaw goes first, then collective thrust moves within
    what roll/pitch leave; roll/pitch are scaled down only if they alone exceed the motors' range.
    """

    def __init__(self, d: float, c: float, f_min: float, f_max: float):
        if not (d > 0 and c > 0 and 0 <= f_min < f_max):
            raise ValueError(f"mixer needs d > 0, c > 0, 0 <= f_min < f_max (got d={d}, c={c}, "
                             f"f_min={f_min}, f_max={f_max})")
        self.d, self.c, self.f_min, self.f_max = d, c, f_min, f_max
        self.A = allocation_matrix(d, c)
        self.A_inv = np.linalg.inv(self.A)

    def forward(self, f: np.ndarray) -> tuple[float, np.ndarray]:
        """Motor forces (4,) [N] -> (tau [N], M (3,) [N m])."""
        w = self.A @ f
        return float(w[0]), w[1:]

    def inverse(self, tau: float, M: np.ndarray) -> np.ndarray:
        """Exact inverse of eq. (2) without limits: (tau, M) -> f (4,) [N]."""
        return self.A_inv @ np.array([tau, M[0], M[1], M[2]])

    def mix(self, tau: float, M: np.ndarray) -> np.ndarray:
        """Motor forces (4,) within [f_min, f_max] that keep thrust and roll/pitch before yaw."""
        lo, hi = self.f_min, self.f_max
        # Roll/pitch differential parts (motors 2/4 for M1, 1/3 for M2) and the yaw part (-, +, -, +).
        m1, m2 = float(M[0]) / (2 * self.d), float(M[1]) / (2 * self.d)
        rp = [m2, -m1, -m2, m1]
        y = float(M[2]) / (4 * self.c)
        rp_min, rp_max = min(rp), max(rp)
        spread = rp_max - rp_min
        if spread > hi - lo:  # roll/pitch alone exceed the range: scale them, thrust at mid-range
            s = (hi - lo) / spread
            rp = [r * s for r in rp]
            base = 0.5 * (lo + hi) - 0.5 * (rp_max + rp_min) * s
        else:
            base = min(max(tau / 4.0, lo - rp_min), hi - rp_max)
        f = [base + r for r in rp]
        # Largest share of yaw in [0, 1] that keeps every motor within limits.
        k = 1.0
        if y != 0.0:
            for i, sign in enumerate((-1.0, 1.0, -1.0, 1.0)):
                yi = sign * y
                k = min(k, (hi - f[i]) / yi if yi > 0 else (lo - f[i]) / yi)
        k = max(k, 0.0)
        ky = k * y
        return np.array([min(max(f[0] - ky, lo), hi), min(max(f[1] + ky, lo), hi),
                         min(max(f[2] - ky, lo), hi), min(max(f[3] + ky, lo), hi)])
