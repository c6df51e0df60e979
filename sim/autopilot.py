"""The simulated autopilot board: a MAVLink endpoint, an attitude estimator and the attitude loop of eq. (3)
on its own IMU, the saturating mixer of eq. (2), and motor-lag compensation. It is firmware, so it may use
control/ (the moment law and the mixer).

Setpoints (SET_ATTITUDE_TARGET, bridge/attitude_link.py): attitude + body-rate feed-forward + thrust, or body
rates + thrust (type_mask ATTITUDE_IGNORE: the rate loop alone). Failsafe: armed and no setpoint for
setpoint_timeout_s -> level attitude, a controlled descent on the autopilot's own vertical-speed estimate, and
disarm once landed (sim/failsafe_land.py). ``events`` collects status texts (failsafe start, landed) for a
telemetry layer to send; ``on_message(msg)``, if set, sees every received message that is not a setpoint or a
pose (commands, for instance).

Hostile input: a message whose handling raises is dropped and counted (``message_errors``; the loop goes on);
setpoints that decode() refuses (NaN, a non-unit quaternion, thrust outside [0, 1]) or whose body rates exceed
``max_body_rate``, and poses that decode() refuses or that lie more than ``max_pose_distance_m`` from the
origin never reach the controller (``refused_setpoints``, ``refused_poses``). Poses, like setpoints, keep time:
one stamped at or before the last pose fused is dropped, unless it is ``sender_reset_s`` older (the sender
restarted: accepted), so a single far-future stamp cannot lock the real poses out.

Signing (``signing``, a bridge.signing.MessageSigner): everything the autopilot sends is signed, and what it
receives unsigned (but HEARTBEAT and RADIO_STATUS), signed with another key, or replayed is dropped before it
can act, and counted by the signer (``endpoint.signing.counts()``). Signed, it also acts only on messages from
its own vehicle's system (the phone, system 1; ``own_system_only_when_signed``): with one key for both links
(``phonepilot stack --signing-key-file``), a packet captured on the ground link (system 255, a force-disarm
say) is correctly signed, and its stream is new here, so the signer alone would take it (``foreign_system``
counts those dropped).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from bridge.attitude_link import (AUTOPILOT_COMPONENT, AUTOPILOT_SYSTEM, AttitudeSetpoint, ExternalPose,
                                  decode)
from bridge.codec import MavEndpoint, Transport
from control import so3
from control.mixer import Mixer
from control.params import QuadrotorParams
from control.se3 import AttitudeController, AttitudeGains
from sim.attitude_estimator import AttitudeEstimator, AttitudeEstimatorOptions
from sim.failsafe_land import FailsafeLander, FailsafeLandOptions, VerticalEstimator
from sim.imu import ImuModel, ImuOptions

if TYPE_CHECKING:
    from bridge.signing import MessageSigner


@dataclass(frozen=True)
class AutopilotOptions:
    rate_hz: float = 500.0
    """Attitude loop and IMU rate [Hz]."""
    imu: ImuOptions = field(default_factory=ImuOptions.autopilot)
    attitude_gains: AttitudeGains = field(default_factory=AttitudeGains)
    estimator: AttitudeEstimatorOptions = field(default_factory=AttitudeEstimatorOptions)
    """The attitude estimator (gyro + the phone's ATT_POS_MOCAP, or gravity without it)."""
    setpoint_timeout_s: float = 0.5
    """No setpoint received for this long while armed -> failsafe: level attitude, slow descent [s]."""
    failsafe_land: FailsafeLandOptions = field(default_factory=FailsafeLandOptions)
    """The failsafe's descent and landed detection (sim/failsafe_land.py)."""
    motor_lag_compensation: bool = True
    """Invert the motors' first-order lag on the commanded forces."""
    compensated_time_constant: float = 0.006
    """Remaining lag after compensation [s] (smaller is more aggressive)."""
    angular_accel_feedforward: bool = True
    """Differentiate the received body rates to feed dOmega_c forward (SET_ATTITUDE_TARGET has no field)."""
    propagate_setpoint: bool = True
    """Between setpoints, advance R_c with Omega_c and Omega_c with dOmega_c instead of holding them."""
    propagation_horizon_s: float = 0.02
    """Propagate a setpoint at most this long after it arrived, then hold it [s]."""
    disarm_after_zero_thrust_s: float = 0.25
    """Zero-thrust setpoints received over this long disarm (motors off); a shorter run of them idles the
    motors and stays armed, so one bad packet in flight cannot switch the failsafe off [s]."""
    sender_reset_s: float = 1.0
    """A setpoint (or pose) stamped this much older than the newest one means the sender restarted: accept it
    [s]."""
    max_body_rate: float = 35.0
    """Body-rate setpoints beyond this (any axis) are refused (2000 deg/s, a gyro's range) [rad/s]."""
    max_pose_distance_m: float = 1000.0
    """Poses farther than this from the origin are refused [m]."""
    own_system_only_when_signed: bool = True
    """On a signed link, drop (but HEARTBEATs) what comes from another system than ours (see Signing)."""


class Autopilot:
    """Steps at ``rate_hz``: poll MAVLink, read the IMU, estimate attitude, run the moment law, mix."""

    def __init__(self, params: QuadrotorParams, transport: Transport, rng_imu: np.random.Generator,
                 options: AutopilotOptions = AutopilotOptions(), R0_wb: np.ndarray | None = None,
                 signing: "MessageSigner | None" = None):
        """signing: sign this link and check what arrives (None: unsigned)."""
        self.params = params
        self.options = options
        self.endpoint = MavEndpoint(transport, AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT, signing=signing)
        self.imu = ImuModel(options.imu, rng_imu)
        self.dt = 1.0 / options.rate_hz
        self.attitude = AttitudeController(params, options.attitude_gains)
        self.mixer = Mixer(params.arm_length, params.yaw_coefficient, params.motor_force_min,
                           params.motor_force_max)
        self.estimator = AttitudeEstimator(options.estimator, self.dt, R0_wb)
        self.setpoint: AttitudeSetpoint | None = None
        self.t_setpoint_rx = -math.inf  # when the setpoint arrived, on the autopilot's clock [s]
        self.omega_dot_c = np.zeros(3)
        self._R_c = np.eye(3)
        self.armed = False
        self.failsafe = False
        self._t_zero_thrust: float | None = None  # since when the setpoints ask for zero thrust
        self.t = 0.0
        self._f_model = [0.0] * 4
        tau_m = params.motor_time_constant
        self._beta = 1.0 - math.exp(-self.dt / tau_m) if tau_m > 0 else 1.0
        self._beta_target = 1.0 - math.exp(-self.dt / max(options.compensated_time_constant, 1e-6))
        self.vertical = VerticalEstimator(options.failsafe_land, self.dt)
        self.lander = FailsafeLander(options.failsafe_land, params.mass)
        self.last_imu = None
        """The last sample of the autopilot's own IMU (sim.imu.ImuSample), None before the first step."""
        self.omega_est = np.zeros(3)
        """The bias-corrected body rate of the last step [rad/s]."""
        self.events: deque[str] = deque(maxlen=32)
        """Status texts (failsafe started, landed and disarmed), oldest first, for telemetry to drain."""
        self.on_message: Callable | None = None
        """Called with each received message that is not a setpoint or pose (None: ignored)."""
        self.message_errors = 0
        """Received messages whose handling raised (dropped; ``last_error`` says the latest)."""
        self.last_error = ""
        self.refused_setpoints = 0
        self.refused_poses = 0
        self.foreign_system = 0
        self._t_pose_last = -math.inf  # the newest pose stamp fused [s, the sender's clock]

    @property
    def R_est(self) -> np.ndarray:
        """The autopilot's attitude estimate R_wb (3, 3)."""
        return self.estimator.R_wb

    # --- messages ---------------------------------------------------------------------------------------
    def _receive(self) -> None:
        for msg in self.endpoint.poll():
            try:
                self._handle(msg)
            except Exception as e:  # a hostile message must not stop the attitude loop
                self.message_errors += 1
                self.last_error = f"{msg.get_type()}: {type(e).__name__}: {e}"[:200]

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if (self.endpoint.signing is not None and self.options.own_system_only_when_signed
                and msg.get_srcSystem() != AUTOPILOT_SYSTEM and kind != "HEARTBEAT"):
            self.foreign_system += 1
            return
        item = decode(msg)
        if isinstance(item, AttitudeSetpoint):
            if np.max(np.abs(item.omega_c)) <= self.options.max_body_rate:
                self._accept_setpoint(item)
            else:
                self.refused_setpoints += 1
        elif isinstance(item, ExternalPose):
            if np.linalg.norm(item.p_w) <= self.options.max_pose_distance_m:
                self._accept_pose(item)
            else:
                self.refused_poses += 1
        elif kind == "SET_ATTITUDE_TARGET":
            self.refused_setpoints += 1
        elif kind == "ATT_POS_MOCAP":
            self.refused_poses += 1
        elif self.on_message is not None:
            self.on_message(msg)

    def _accept_pose(self, item: ExternalPose) -> None:
        last = self._t_pose_last
        if last - self.options.sender_reset_s < item.t <= last:
            return  # late or repeated
        if item.t <= last:  # stamped far older: the sender restarted (or the last stamp was garbage)
            self.estimator._t_meas_last = -math.inf  # its own "older than the last" check starts over too
        self._t_pose_last = item.t
        self.estimator.fuse_external(item.t, so3.quat_to_rot(item.q_wxyz), self.t)
        self.vertical.fuse_position(self.t, float(item.p_w[2]))

    def _accept_setpoint(self, item: AttitudeSetpoint) -> None:
        o = self.options
        prev = self.setpoint
        if prev is not None and prev.t - o.sender_reset_s < item.t <= prev.t:
            return  # late or repeated: a newer setpoint is already in force
        if prev is not None and o.angular_accel_feedforward and 0.0 < item.t - prev.t <= 0.05:
            self.omega_dot_c = (item.omega_c - prev.omega_c) / (item.t - prev.t)
        else:
            self.omega_dot_c = np.zeros(3)
        self.setpoint = item
        self.t_setpoint_rx = self.t
        self._R_c = so3.quat_to_rot(item.q_wxyz) if item.use_attitude else np.eye(3)
        if item.thrust_norm > 0.0:
            self.armed = True
            self._t_zero_thrust = None
        elif self._t_zero_thrust is None:
            self._t_zero_thrust = self.t
        elif self.t - self._t_zero_thrust >= self.options.disarm_after_zero_thrust_s:
            self.armed = False  # zero thrust asked for, packet after packet, long enough: landed, stop

    # --- loop --------------------------------------------------------------------------------------------
    def step(self, t: float, specific_force_b: np.ndarray, omega_b_true: np.ndarray) -> list[float]:
        """One loop at time t [s] given the true specific force and body rate (for the IMU model).
        Returns the commanded motor forces (4) [N]."""
        self.t = t
        self._receive()
        imu = self.imu.measure(t, specific_force_b, omega_b_true)
        # gravity from the accelerometer only while the motors are off (at rest on the pad)
        omega = self.estimator.propagate(t, imu.gyro_b, imu.accel_b, use_accel=not self.armed)
        self.last_imu, self.omega_est = imu, omega
        sp = self.setpoint
        self.vertical.propagate(t, self.R_est, imu.accel_b, self.armed and sp is not None, self.failsafe)
        if not self.armed or sp is None:
            self._f_model = [0.0] * 4
            return [0.0] * 4
        age = t - self.t_setpoint_rx
        if age > self.options.setpoint_timeout_s:
            if not self.failsafe:
                self.failsafe = True
                self.lander.start(t)
                self.events.append(f"failsafe: no setpoint for {age:.2f} s, landing")
            if self.lander.landed(t, self.vertical.vz):
                self.armed = self.failsafe = False
                self.lander.stop()
                self.events.append("failsafe: landed, disarmed")
                self._f_model = [0.0] * 4
                return [0.0] * 4
            yaw = so3.euler_zyx(self.R_est)[2]
            R_c, omega_c, domega_c = so3.from_euler_zyx(0.0, 0.0, yaw), np.zeros(3), np.zeros(3)
            thrust = self.lander.thrust(self.vertical.vz, self.R_est)
        else:
            if self.failsafe:
                self.lander.stop()
                self.events.append("failsafe: setpoints back, offboard control resumed")
            self.failsafe = False
            R_c, omega_c, domega_c = self._R_c, sp.omega_c, self.omega_dot_c
            if not sp.use_attitude:  # body rates only: the rate loop, no attitude error
                R_c = self.R_est
            elif self.options.propagate_setpoint and age > 0.0:
                h = min(age, self.options.propagation_horizon_s)
                R_c = R_c @ so3.exp((omega_c + 0.5 * domega_c * h) * h)
                omega_c = omega_c + domega_c * h
            thrust = sp.thrust_norm * self.params.thrust_max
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
