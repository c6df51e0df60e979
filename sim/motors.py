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
        self._f = [float(f0)] * 4
        self._u = [float(f0)] * 4

    @property
    def f(self) -> np.ndarray:
        """Thrust of each rotor now (4,) [N]."""
        return np.array(self._f)

    def command(self, u) -> None:
        """Set the commanded forces (4,) [N]; held until the next command."""
        lo, hi = self.f_min, self.f_max
        self._u = [min(max(float(x), lo), hi) for x in u]

    def step(self) -> list[float]:
        """Advance one physics step; return the four forces [N] over that step (plain floats: hot path)."""
        a = self.alpha
        f, u = self._f, self._u
        self._f = f = [f[0] + a * (u[0] - f[0]), f[1] + a * (u[1] - f[1]), f[2] + a * (u[2] - f[2]),
                       f[3] + a * (u[3] - f[3])]
        return f
