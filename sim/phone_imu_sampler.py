"""The phone IMU's samples from the true state, as a preintegrating consumer expects them.

Each sample holds the mean acceleration and the mean body rate (the rotation increment) over its own interval,
expressed in the body frame of mid-interval; the IMU model (sim/imu.py) adds its errors on top. Shared by the
lockstep runner and the real-time sim so both produce the same samples from the same states.
"""
from __future__ import annotations

import numpy as np

from control import so3
from control.params import GRAVITY
from sim.imu import ImuModel, ImuSample

GRAVITY_W = np.array([0.0, 0.0, GRAVITY])


class PhoneImuSampler:
    """Samples ``imu`` every ``interval_s`` [s] from states (needs p/v/R of the state at each sample time).

    v0_w (3,) [m/s] and R0_wb (3, 3) are the state at the first sample (whose rate is the state's omega_b)."""

    def __init__(self, imu: ImuModel, interval_s: float, v0_w: np.ndarray, R0_wb: np.ndarray):
        if not interval_s > 0.0:
            raise ValueError(f"interval_s must be > 0, got {interval_s}")
        self.imu = imu
        self.interval_s = interval_s
        self._v_prev = v0_w
        self._R_prev = R0_wb
        self._first = True

    def sample(self, t: float, state) -> ImuSample:
        """The reading at time t [s] from ``state`` (v_w, R_wb, omega_b), integrating since the last sample."""
        T = self.interval_s
        a_w = (state.v_w - self._v_prev) / T
        w_b = state.omega_b if self._first else so3.log(self._R_prev.T @ state.R_wb) / T
        R_mid = self._R_prev @ so3.exp(0.5 * T * w_b)  # the body frame in mid-interval
        self._v_prev, self._R_prev, self._first = state.v_w, state.R_wb, False
        return self.imu.measure(t, R_mid.T @ (a_w - GRAVITY_W), w_b)
