"""The autopilot's attitude estimator: gyro integration with a complementary correction and gyro-bias estimate.

The correction comes from the phone's pose estimate (ATT_POS_MOCAP) when it arrives, fused once per message
against the estimate *at the pose's own time* (a short history is kept), or, without it, from the
accelerometer's gravity direction (only near 1 g: in flight the specific force says little about attitude).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from control import so3

_E3 = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class AttitudeEstimatorOptions:
    k_external: float = 4.0
    """Complementary-filter gain toward the external attitude [1/s]."""
    k_accel: float = 0.3
    """Gain toward gravity from the accelerometer when no external attitude arrives [1/s]."""
    k_bias: float = 0.5
    """Integral gain of the gyro-bias estimate [1/s^2]."""
    external_timeout_s: float = 0.2
    """Without an external pose for this long, fall back to the accelerometer [s]."""
    history_s: float = 0.1
    """How far back the estimate is kept to compare delayed poses with [s]."""


def _rotation_error(R: np.ndarray, R_target: np.ndarray) -> np.ndarray:
    """e (3,) with R_target ~ R exp(hat(e)) for small errors: 0.5 vee(R^T R_t - R_t^T R)."""
    E = R.T @ R_target
    return 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])


class AttitudeEstimator:
    """R_wb and the gyro bias from gyro samples at ``dt`` [s], corrected by external or gravity attitude."""

    def __init__(self, options: AttitudeEstimatorOptions, dt: float, R0_wb: np.ndarray | None = None):
        self.options = options
        self.dt = dt
        self.R_wb = np.eye(3) if R0_wb is None else np.array(R0_wb, float)
        self.b_gyro = np.zeros(3)
        self.t = 0.0
        self.t_external = -math.inf  # when the last external pose arrived, on our clock [s]
        self._t_meas_last = -math.inf  # its timestamp, on the sender's clock [s]
        self._history: deque = deque(maxlen=max(2, int(options.history_s / dt) + 1))
        self._n = 0

    def propagate(self, t: float, gyro_b: np.ndarray, accel_b: np.ndarray, use_accel: bool = True) -> np.ndarray:
        """Advance the estimate from t to t + dt [s] with the IMU sample taken at t; returns the bias-corrected
        body rate (3,) [rad/s]. use_accel False: no gravity correction even without external poses (in flight a
        rotor-thrust vehicle's specific force points along its own b3 whatever its tilt: the correction would
        only feed the accelerometer's bias and misalignment into the attitude and the gyro bias)."""
        o = self.options
        self.t = t
        R = self.R_wb
        if use_accel and t - self.t_external > o.external_timeout_s:
            n = math.sqrt(accel_b @ accel_b)
            if 0.5 * 9.81 < n < 1.5 * 9.81:
                # At rest the specific force is -g R^T e3: its negative is world "down" seen in the body.
                e = so3.cross(-accel_b / n, R.T @ _E3)
                self.b_gyro = self.b_gyro - o.k_bias * self.dt * e
                R = R @ so3.exp(o.k_accel * self.dt * e)
        omega = gyro_b - self.b_gyro
        R = R @ so3.exp(omega * self.dt)
        self._n += 1
        self.R_wb = so3.orthonormalize(R) if self._n % 16 == 0 else R
        self._history.append((t + self.dt, self.R_wb))
        return omega

    def fuse_external(self, t_meas: float, R_meas: np.ndarray, t_rx: float) -> bool:
        """Fuse an attitude measured at t_meas [s] on the sender's clock, received at t_rx on ours.

        The error is taken against our estimate of t_meas (the pose may be milliseconds old) and applied, as
        a world-frame correction with the gain of the interval since the last pose, to the estimate and to
        the history after t_meas (so a later pose is not corrected twice). A pose older than the last one
        fused, or older than the history, is dropped (returns False)."""
        o = self.options
        if t_meas <= self._t_meas_last:
            return False
        R_then, i_then = None, -1
        for i in range(len(self._history) - 1, -1, -1):
            if self._history[i][0] <= t_meas + 1e-9:
                R_then, i_then = self._history[i][1], i
                break
        if R_then is None:
            return False
        # orthonormal first: C = R X R^T is a rotation only for a rotation R, and a delayed pose corrects the
        # history it is compared with again and again (the drift from orthogonality grew tenfold every 20 ms
        # with 20 ms-old poses and diverged within a second)
        R_then = so3.orthonormalize(R_then)
        e = _rotation_error(R_then, R_meas)
        interval = min(max(t_rx - self.t_external, self.dt), o.external_timeout_s)
        gain = min(o.k_external * interval, 1.0)
        C = R_then @ so3.exp(gain * e) @ R_then.T  # the body-frame correction of that time, in the world
        self.R_wb = so3.orthonormalize(C @ self.R_wb)
        for i in range(i_then, len(self._history)):
            t_h, R_h = self._history[i]
            self._history[i] = (t_h, so3.orthonormalize(C @ R_h))
        self.b_gyro = self.b_gyro - o.k_bias * interval * e
        self.t_external = t_rx
        self._t_meas_last = t_meas
        return True
