"""IMU samples into GTSAM at their mid-interval attitude (estimator/preintegration.py): samples made as the
simulator makes them (mean force in the mid-interval body frame) predict a rotating, accelerating body's velocity
exactly, where the plain Euler step is millimetres per second off."""
from __future__ import annotations

import gtsam
import numpy as np

from control import so3
from estimator.preintegration import integrate

G_W = np.array([0.0, 0.0, 9.81])


def _predict(samples, dt: float, mid: bool, R0: np.ndarray, v0: np.ndarray) -> np.ndarray:
    p = gtsam.PreintegrationParams.MakeSharedD(9.81)
    p.setAccelerometerCovariance(np.eye(3) * 1e-6)
    p.setGyroscopeCovariance(np.eye(3) * 1e-8)
    p.setIntegrationCovariance(np.eye(3) * 1e-10)
    pim = gtsam.PreintegratedImuMeasurements(p, gtsam.imuBias.ConstantBias())
    for a, w in samples:
        if mid:
            integrate(pim, a, w, dt)
        else:
            pim.integrateMeasurement(a, w, dt)
    nav = pim.predict(gtsam.NavState(gtsam.Rot3(R0), np.zeros(3), v0), gtsam.imuBias.ConstantBias())
    return nav.velocity()


def test_mid_interval_samples_predict_the_velocity():
    """A body turning at 1 rad/s about (1, 0.5, 0) while accelerating at (0.5, 1, -0.2) m/s^2 in the world,
    sampled at 200 Hz for 0.2 s: the corrected integration is exact to 1e-7 m/s; the plain one is off by
    omega x f dt / 2 per sample, about 5 mm/s here."""
    dt, n = 0.005, 40
    w_b = np.array([1.0, 0.5, 0.0]) / np.linalg.norm([1.0, 0.5, 0.0])
    a_w = np.array([0.5, 1.0, -0.2])
    R0, v0 = so3.exp(np.array([0.1, -0.2, 0.3])), np.array([1.0, -0.5, 0.2])
    samples = []
    for k in range(n):
        R_mid = R0 @ so3.exp((k + 0.5) * dt * w_b)
        samples.append((R_mid.T @ (a_w - G_W), w_b))
    v_true = v0 + a_w * n * dt
    e_mid = np.linalg.norm(_predict(samples, dt, True, R0, v0) - v_true)
    e_plain = np.linalg.norm(_predict(samples, dt, False, R0, v0) - v_true)
    assert e_mid < 1e-7, e_mid
    assert e_plain > 3e-3, e_plain
