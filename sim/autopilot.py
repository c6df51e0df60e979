"""The simulated autopilot board: a MAVLink endpoint, an attitude estimator and the attitude loop of eq. (3)
on its own IMU, the saturating mixer of eq. (2), and motor-lag compensation. It is firmware, so it may use
control/ (the moment law and the mixer)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bridge.attitude_link import (AUTOPILOT_COMPONENT, AUTOPILOT_SYSTEM, AttitudeSetpoint, ExternalPose,
                                  decode)
from bridge.codec import MavEndpoint, Transport
from control import so3
from control.mixer import Mixer
from control.params import QuadrotorParams
from control.se3 import AttitudeController, AttitudeGains
from sim.imu import ImuModel, ImuOptions


@dataclass(frozen=True)
class AutopilotOptions:
    rate_hz: float = 500.0
    """Attitude loop and IMU rate [Hz]."""
    imu: ImuOptions = field(default_factory=ImuOptions.autopilot)
    attitude_gains: AttitudeGains = field(default_factory=AttitudeGains)
    k_external: float = 4.0
    """Complementary-filter gain toward the phone's attitude (ATT_POS_MOCAP) [1/s]."""
    k_accel: float = 0.3
    """Gain toward gravity from the accelerometer when no external attitude arrives [1/s]."""
    k_bias: float = 0.5
    """Integral gain of the gyro-bias estimate [1/s^2]."""
    external_timeout_s: float = 0.2
    """External attitude older than this is ignored [s]."""
    setpoint_timeout_s: float = 0.5
    """No setpoint for this long while armed -> failsafe: level attitude, slow descent [s]."""
    motor_lag_compensation: bool = True
    """Invert the motors' first-order lag on the commanded forces."""
    compensated_time_constant: float = 0.006
    """Remaining lag after compensation [s] (smaller is more aggressive)."""
    angular_accel_feedforward: bool = True
    """Differentiate the received body rates to feed dOmega_c forward (SET_ATTITUDE_TARGET has no field)."""


class Autopilot:
    """Steps at ``rate_hz``: poll MAVLink, read the IMU, estimate attitude, run the moment law, mix."""

    def __init__(self, params: QuadrotorParams, transport: Transport, rng_imu: np.random.Generator,
                 options: AutopilotOptions = AutopilotOptions(), R0_wb: np.ndarray | None = None):
        self.params = params
        self.options = options
        self.endpoint = MavEndpoint(transport, AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT)
        self.imu = ImuModel(options.imu, rng_imu)
        self.dt = 1.0 / options.rate_hz
        self.attitude = AttitudeController(params, options.attitude_gains)
        self.mixer = Mixer(params.arm_length, params.yaw_coefficient, params.motor_force_min,
                           params.motor_force_max)
        self.R_est = np.eye(3) if R0_wb is None else np.array(R0_wb, float)
        self.b_gyro = np.zeros(3)
        self.setpoint: AttitudeSetpoint | None = None
        self.omega_dot_c = np.zeros(3)
        self.external: ExternalPose | None = None
        self._R_ext = np.eye(3)
        self._n_est = 0
        self.armed = False
        self.failsafe = False
        self.t = 0.0
        self._f_model = [0.0] * 4
        tau_m = params.motor_time_constant
        self._beta = 1.0 - math.exp(-self.dt / tau_m) if tau_m > 0 else 1.0
        self._beta_target = 1.0 - math.exp(-self.dt / max(options.compensated_time_constant, 1e-6))

    # --- messages ---------------------------------------------------------------------------------------
    def _receive(self) -> None:
        for msg in self.endpoint.poll():
            item = decode(msg)
            if isinstance(item, AttitudeSetpoint):
                prev = self.setpoint
                if prev is not None and self.options.angular_accel_feedforward:
                    dt = item.t - prev.t
                    self.omega_dot_c = (item.omega_c - prev.omega_c) / dt if 1e-3 <= dt <= 0.05 else np.zeros(3)
                self.setpoint = item
                self._R_c = so3.quat_to_rot(item.q_wxyz)
                if item.thrust_norm > 0.0:
                    self.armed = True
            elif isinstance(item, ExternalPose):
                self.external = item
                self._R_ext = so3.quat_to_rot(item.q_wxyz)

    # --- attitude estimator -----------------------------------------------------------------------------
    def _estimate(self, gyro_b: np.ndarray, accel_b: np.ndarray) -> np.ndarray:
        o = self.options
        R = self.R_est
        ext = self.external
        if ext is not None and self.t - ext.t <= o.external_timeout_s:
            E = R.T @ self._R_ext
            e = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
            k = o.k_external
        else:
            n = np.linalg.norm(accel_b)
            # Accelerometer: specific force points along -gravity, i.e. -e3 in the world.
            if 0.5 * 9.81 < n < 1.5 * 9.81:
                # At rest the specific force is -g R^T e3: its negative is world "down" seen in the body.
                down_meas = -accel_b / n
                down_est = R.T @ np.array([0.0, 0.0, 1.0])
                e = so3.cross(down_meas, down_est)
            else:
                e = np.zeros(3)
            k = o.k_accel
        self.b_gyro = self.b_gyro - o.k_bias * e * self.dt
        omega = gyro_b - self.b_gyro
        R = R @ so3.exp((omega + k * e) * self.dt)
        self._n_est += 1
        self.R_est = so3.orthonormalize(R) if self._n_est % 16 == 0 else R
        return omega

    # --- loop --------------------------------------------------------------------------------------------
    def step(self, t: float, specific_force_b: np.ndarray, omega_b_true: np.ndarray) -> np.ndarray:
        """One loop at time t [s] given the true specific force and body rate (for the IMU model).
        Returns the commanded motor forces (4) [N]."""
        self.t = t
        self._receive()
        imu = self.imu.measure(t, specific_force_b, omega_b_true)
        omega = self._estimate(imu.gyro_b, imu.accel_b)
        sp = self.setpoint
        if not self.armed or sp is None:
            self._f_model = [0.0] * 4
            return np.zeros(4)
        if t - sp.t > self.options.setpoint_timeout_s:
            self.failsafe = True
            yaw = so3.euler_zyx(self.R_est)[2]
            R_c, omega_c, domega_c = so3.from_euler_zyx(0.0, 0.0, yaw), np.zeros(3), np.zeros(3)
            thrust = 0.85 * self.params.weight
        else:
            self.failsafe = False
            R_c, omega_c, domega_c = self._R_c, sp.omega_c, self.omega_dot_c
            thrust = sp.thrust_norm * self.params.thrust_max
            if sp.thrust_norm <= 0.0:
                self._f_model = [0.0] * 4
                return np.zeros(4)
        M = self.attitude.moment(self.R_est, omega, R_c, omega_c, domega_c)
        f_des = self.mixer.mix(thrust, M)
        return self._compensate_lag(f_des)

    def _compensate_lag(self, f_des) -> list[float]:
        """Command u so that the modelled motor state moves toward f_des at the compensated time constant."""
        gain = self._beta_target / self._beta if self.options.motor_lag_compensation else None
        hi, beta = self.params.motor_force_max, self._beta
        u = []
        model = []
        for fm, fd in zip(self._f_model, f_des):
            ui = fd if gain is None else fm + (fd - fm) * gain
            ui = min(max(ui, 0.0), hi)
            u.append(ui)
            model.append(fm + beta * (ui - fm))
        self._f_model = model
        return u
