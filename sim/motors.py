"""Four motors with first-order thrust lag and limits."""
from __future__ import annotations

import math

import numpy as np


class Motors:
    """tau_m df/dt + f = u, u clipped to [f_min, f_max]; integrated exactly over each physics step.

    f (4,) [N] is the thrust each rotor produces now.
    """

    def __init__(self, time_constant: float, f_min: float, f_max: float, dt: float, f0: float = 0.0):
        self.f_min, self.f_max = f_min, f_max
        self.alpha = 1.0 - math.exp(-dt / time_constant) if time_constant > 0 else 1.0
        self.f = np.full(4, f0)
        self.u = np.full(4, f0)

    def command(self, u: np.ndarray) -> None:
        """Set the commanded forces (4,) [N]; held until the next command."""
        self.u = np.clip(u, self.f_min, self.f_max)

    def step(self) -> np.ndarray:
        """Advance one physics step; return the forces (4,) [N] over that step."""
        self.f = self.f + self.alpha * (self.u - self.f)
        return self.f
