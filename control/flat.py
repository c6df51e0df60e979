"""Flat outputs of a quadrotor: position, yaw and their derivatives, and the trajectory protocol."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


def _zeros() -> np.ndarray:
    return np.zeros(3)


@dataclass
class FlatOutput:
    """Desired flat output at one instant, world frame W (NED).

    p_w [m], v_w [m/s], a_w [m/s^2], j_w [m/s^3], s_w [m/s^4]: shape (3,) each.
    yaw [rad], yaw_rate [rad/s], yaw_acc [rad/s^2].
    """

    p_w: np.ndarray = field(default_factory=_zeros)
    v_w: np.ndarray = field(default_factory=_zeros)
    a_w: np.ndarray = field(default_factory=_zeros)
    j_w: np.ndarray = field(default_factory=_zeros)
    s_w: np.ndarray = field(default_factory=_zeros)
    yaw: float = 0.0
    yaw_rate: float = 0.0
    yaw_acc: float = 0.0


class Trajectory(Protocol):
    """Anything that can be sampled in time. ``duration`` [s]; ``sample(t)`` for t in [0, duration]
    (clamped outside: before 0 it holds the start, after ``duration`` the end at rest)."""

    duration: float

    def sample(self, t: float) -> FlatOutput: ...
