"""One IMU sample piece into a GTSAM preintegration, at the sample's mid-interval attitude.

An ``ImuSample`` holds the mean specific force over its interval, which for a rotating body is the force in the
body frame of mid-interval (sim/phone_imu_sampler.py makes them so; a real IMU's averaged sample is the same to
first order). GTSAM's ``integrateMeasurement`` applies a measurement in the frame at the start of the step, an
Euler step whose error is omega x f dt / 2 per step. Rotating the force by exp(omega dt / 2) first puts it in
that start frame: with an ideal IMU in the 2.3 m/s figure-8 the velocity predicted over 0.17 s from the true
state was off by 1.2 / 1.9 / 0.4 mm/s RMS (x / y / z) without it and by under 1e-3 mm/s with it. The EKF and UKF
integrate at the mid-step attitude already. The bias is left out of the rotation (b_g dt / 2 rad, negligible).
"""
from __future__ import annotations

import numpy as np

from control import so3


def integrate(pim, accel_b: np.ndarray, gyro_b: np.ndarray, dt: float) -> None:
    """Add dt [s] of the sample (accel_b (3,) [m/s^2], gyro_b (3,) [rad/s]) to ``pim`` (any GTSAM
    preintegration), the force rotated to the step's start frame."""
    a = np.asarray(accel_b, float)
    w = np.asarray(gyro_b, float)
    pim.integrateMeasurement(so3.exp(0.5 * dt * w) @ a, w, dt)
