"""IMU model of eqs. (9)-(10): scale/misalignment, turn-on bias, bias random walk, white noise.

    y_a = A_a f_b + b_a + n_a,   f_b = R_wb^T (a_w - g e3)   (specific force, body FRD)
    y_g = A_g omega_b + b_g + n_g

Densities follow the Kalibr convention: white noise per sample = density / sqrt(dt),
bias random-walk step per sample = density * sqrt(dt).

:meth:`ImuModel.calibration` is what a user's one-time calibration measures of A_a, A_g (the estimator reads
it as ``estimator.imu_calibration.ImuCalibration``; sim/ does not import estimator/, so it returns plain arrays).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class ImuOptions:
    """Noise model of one IMU. Defaults: the phone's MPU-6500 class IMU (DESIGN.md)."""

    rate_hz: float = 200.0
    """Sample rate [Hz]."""
    gyro_noise_density: float = 1.7e-4
    """Gyroscope white noise [rad/s/sqrt(Hz)]."""
    accel_noise_density: float = 2.9e-3
    """Accelerometer white noise [m/s^2/sqrt(Hz)]."""
    gyro_bias_walk: float = 2e-5
    """Gyroscope bias random walk [rad/s^2/sqrt(Hz)]."""
    accel_bias_walk: float = 3e-3
    """Accelerometer bias random walk [m/s^3/sqrt(Hz)]."""
    gyro_turn_on_bias: float = 5e-3
    """Std of the gyroscope's turn-on bias, per axis [rad/s]."""
    accel_turn_on_bias: float = 0.05
    """Std of the accelerometer's turn-on bias, per axis [m/s^2]."""
    scale_misalignment: float = 5e-3
    """Std of each entry of A - I (scale on the diagonal, non-orthogonality off it) [-]."""

    @staticmethod
    def autopilot() -> "ImuOptions":
        """The autopilot board's IMU: 500 Hz, somewhat noisier, calibrated on the bench."""
        return ImuOptions(rate_hz=500.0, gyro_noise_density=3e-4, accel_noise_density=4e-3,
                          gyro_bias_walk=3e-5, accel_bias_walk=4e-3, gyro_turn_on_bias=1e-2,
                          accel_turn_on_bias=0.08, scale_misalignment=5e-3)

    def noise_scaled(self, k: float) -> "ImuOptions":
        """These options with the white noise densities and the bias random walks times k [-] (turn-on biases
        and scale/misalignment unchanged: the one-time calibration sees the same IMU)."""
        return replace(self, gyro_noise_density=k * self.gyro_noise_density,
                       accel_noise_density=k * self.accel_noise_density,
                       gyro_bias_walk=k * self.gyro_bias_walk, accel_bias_walk=k * self.accel_bias_walk)

    @staticmethod
    def ideal(rate_hz: float = 200.0) -> "ImuOptions":
        """No noise, no bias, no scale error."""
        return ImuOptions(rate_hz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


CALIBRATION_RESIDUAL_STD = 1e-3
"""Error per entry of a user's one-time calibration of A [-] (0.1 %): the conservative end of the 0.05-0.1 %
that a six-position accelerometer calibration on a table and a gyro calibration by known rotations leave on an
MPU-6500 class IMU, five times below the uncalibrated 0.5 % (ImuOptions.scale_misalignment)."""


@dataclass(frozen=True, eq=False)
class ImuCalibrationMeasurement:
    """A one-time calibration of the scale/misalignment matrices: M_a, M_g (3, 3) [-] are the measured A_a,
    A_g (y = M x + b + n), off the true ones by independent N(0, residual_std) errors per entry."""

    M_a: np.ndarray
    M_g: np.ndarray
    residual_std: float


@dataclass
class ImuSample:
    """One IMU reading. t [s] capture time; accel_b [m/s^2] specific force; gyro_b [rad/s]."""

    t: float
    accel_b: np.ndarray
    gyro_b: np.ndarray


class ImuModel:
    """Turns true specific force and body rate into measurements. One generator per IMU."""

    def __init__(self, options: ImuOptions, rng: np.random.Generator):
        self.options = options
        self.rng = rng
        o = options
        self.dt = 1.0 / o.rate_hz
        self.A_a = np.eye(3) + rng.normal(0.0, o.scale_misalignment, (3, 3))
        self.A_g = np.eye(3) + rng.normal(0.0, o.scale_misalignment, (3, 3))
        self.b_a = rng.normal(0.0, o.accel_turn_on_bias, 3)
        self.b_g = rng.normal(0.0, o.gyro_turn_on_bias, 3)
        self._sig_a = o.accel_noise_density / math.sqrt(self.dt)
        self._sig_g = o.gyro_noise_density / math.sqrt(self.dt)
        self._walk_a = o.accel_bias_walk * math.sqrt(self.dt)
        self._walk_g = o.gyro_bias_walk * math.sqrt(self.dt)
        self._extra_a = self._extra_g = np.empty((0, 3))
        self._k = 0

    def calibration(self, rng: np.random.Generator,
                    residual_std: float = CALIBRATION_RESIDUAL_STD) -> ImuCalibrationMeasurement:
        """What a user measures once of this IMU's A_a, A_g: the true matrices plus N(0, residual_std) per
        entry [-] (default CALIBRATION_RESIDUAL_STD, 0.1 %), drawn from ``rng`` (the calibration's own
        generator, so the IMU's noise stream does not move). residual_std = 0 gives the exact matrices."""
        if not (math.isfinite(residual_std) and residual_std >= 0):
            raise ValueError(f"residual_std must be a finite number >= 0, got {residual_std!r}")
        M_a = self.A_a + rng.normal(0.0, residual_std, (3, 3))
        M_g = self.A_g + rng.normal(0.0, residual_std, (3, 3))
        return ImuCalibrationMeasurement(M_a, M_g, float(residual_std))

    def _next_block(self, n: int = 512) -> None:
        """Draw the next n samples' noise at once: biases walk (cumulative sums), white noise on top."""
        z = self.rng.standard_normal((n, 12))
        b_a = self.b_a + self._walk_a * np.cumsum(z[:, 6:9], axis=0)
        b_g = self.b_g + self._walk_g * np.cumsum(z[:, 9:12], axis=0)
        self._extra_a = b_a + self._sig_a * z[:, 0:3]
        self._extra_g = b_g + self._sig_g * z[:, 3:6]
        self._bias_a, self._bias_g = b_a, b_g
        self._k = 0

    def measure(self, t: float, specific_force_b: np.ndarray, omega_b: np.ndarray) -> ImuSample:
        """Advance the biases one sample and return the reading at time t [s]."""
        if self._k == len(self._extra_a):
            self._next_block()
        k = self._k
        self._k += 1
        self.b_a, self.b_g = self._bias_a[k], self._bias_g[k]
        return ImuSample(t, self.A_a @ specific_force_b + self._extra_a[k], self.A_g @ omega_b + self._extra_g[k])
