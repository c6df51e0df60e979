"""The simulated autopilot's MAVLink face to the onboard app: telemetry streams, status texts and the arming
command, on the autopilot's own endpoint (system 1, component 1; bridge/attitude_link.py).

Streams (defaults): HEARTBEAT 1 Hz, ATTITUDE 50 Hz (the autopilot's attitude estimate and bias-corrected
rates), HIGHRES_IMU 50 Hz (the latest sample of the autopilot's own IMU: accel [m/s^2], gyro [rad/s], body FRD;
fields_updated 0x3F), SYS_STATUS 1 Hz (gyro, accel, rate and attitude control, motor outputs; load = the loop's
busy share; battery unknown). Times: time_boot_ms / time_usec on the sim clock.

HEARTBEAT: type QUADROTOR, autopilot GENERIC, base_mode CUSTOM_MODE_ENABLED | SAFETY_ARMED when armed,
custom_mode 0 (offboard: setpoints in control) or 1 (failsafe landing), system_status STANDBY (disarmed),
ACTIVE (armed) or CRITICAL (failsafe). The autopilot's ``events`` go out as STATUSTEXT (failsafe: CRITICAL,
others NOTICE).

COMMAND_LONG COMPONENT_ARM_DISARM (answered by COMMAND_ACK): arm is ACCEPTED while setpoints arrive (the
autopilot arms on positive thrust setpoints anyway; a stream of zero-thrust ones disarms it again after
disarm_after_zero_thrust_s), DENIED without them; disarm is ACCEPTED when disarmed already, when the setpoint
asks for zero thrust, or with param2 = 21196 (force, also in flight), DENIED otherwise. Other commands addressed
to us get UNSUPPORTED.
"""
from __future__ import annotations

from dataclasses import dataclass

from bridge.attitude_link import AUTOPILOT_COMPONENT, AUTOPILOT_SYSTEM
from bridge.codec import MAV
from control import so3

CUSTOM_MODE_OFFBOARD, CUSTOM_MODE_FAILSAFE_LAND = 0, 1
FORCE_DISARM_MAGIC = 21196
_SENSORS = (MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO | MAV.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | MAV.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | MAV.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | MAV.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)


@dataclass(frozen=True)
class TelemetryRates:
    """Stream rates [Hz] (0: off)."""

    heartbeat: float = 1.0
    attitude: float = 50.0
    highres_imu: float = 50.0
    sys_status: float = 1.0


class AutopilotTelemetry:
    """Call :meth:`step` after each ``autopilot.step`` (same time t [s]); sends what is due."""

    def __init__(self, autopilot, rates: TelemetryRates = TelemetryRates()):
        for name in ("heartbeat", "attitude", "highres_imu", "sys_status"):
            if not getattr(rates, name) >= 0.0:
                raise ValueError(f"telemetry rate {name} must be >= 0 Hz, got {getattr(rates, name)}")
        self.ap = autopilot
        self.ep = autopilot.endpoint
        self.mav = self.ep.mav
        self.rates = rates
        self.load = 0.0
        """The loop's busy share in [0, 1], reported in SYS_STATUS (set by the owner)."""
        self._next = {name: 0.0 for name in ("heartbeat", "attitude", "highres_imu", "sys_status")}
        self.sent = 0
        self.commands = 0
        autopilot.on_message = self._on_message

    def step(self, t: float) -> None:
        while self.ap.events:
            self.status_text(self.ap.events.popleft())
        for name, make in (("heartbeat", self._heartbeat), ("attitude", self._attitude),
                           ("highres_imu", self._highres_imu), ("sys_status", self._sys_status)):
            rate = getattr(self.rates, name)
            if rate > 0.0 and t >= self._next[name] - 1e-9:
                self._next[name] = max(self._next[name] + 1.0 / rate, t)
                msg = make(t)
                if msg is not None:
                    self.ep.send(msg)
                    self.sent += 1

    def status_text(self, text: str, severity: int | None = None) -> None:
        """Send one STATUSTEXT (cut to 50 bytes). Default severity: CRITICAL for failsafe texts, else NOTICE."""
        if severity is None:
            severity = MAV.MAV_SEVERITY_CRITICAL if text.startswith("failsafe: no") else MAV.MAV_SEVERITY_NOTICE
        self.ep.send(self.mav.statustext_encode(severity, text.encode()[:50]))
        self.sent += 1

    # --- streams ----------------------------------------------------------------------------------------
    def _heartbeat(self, t: float):
        ap = self.ap
        base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV.MAV_MODE_FLAG_SAFETY_ARMED if ap.armed else 0)
        custom = CUSTOM_MODE_FAILSAFE_LAND if ap.failsafe else CUSTOM_MODE_OFFBOARD
        state = (MAV.MAV_STATE_CRITICAL if ap.failsafe else MAV.MAV_STATE_ACTIVE if ap.armed
                 else MAV.MAV_STATE_STANDBY)
        return self.mav.heartbeat_encode(MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_GENERIC, base, custom, state)

    def _attitude(self, t: float):
        roll, pitch, yaw = so3.euler_zyx(self.ap.R_est)
        w = self.ap.omega_est
        return self.mav.attitude_encode(_ms(t), roll, pitch, yaw, float(w[0]), float(w[1]), float(w[2]))

    def _highres_imu(self, t: float):
        imu = self.ap.last_imu
        if imu is None:
            return None
        a, g = imu.accel_b, imu.gyro_b
        return self.mav.highres_imu_encode(int(round(imu.t * 1e6)), float(a[0]), float(a[1]), float(a[2]),
                                           float(g[0]), float(g[1]), float(g[2]), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                                           25.0, 0x3F)

    def _sys_status(self, t: float):
        load = int(min(max(self.load, 0.0), 1.0) * 1000)
        errors = min(self.ep.bad_packets, 65535)
        return self.mav.sys_status_encode(_SENSORS, _SENSORS, _SENSORS, load, 65535, -1, -1, 0, errors, 0, 0, 0, 0)

    # --- commands ---------------------------------------------------------------------------------------
    def _on_message(self, msg) -> None:
        if msg.get_type() != "COMMAND_LONG":
            return
        if (msg.target_system, msg.target_component) not in ((AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT),
                                                            (AUTOPILOT_SYSTEM, 0), (0, 0)):
            return
        self.commands += 1
        if msg.command == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm_disarm(msg.param1, msg.param2)
        else:
            result = MAV.MAV_RESULT_UNSUPPORTED
        self.ep.send(self.mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                 msg.get_srcComponent()))
        self.sent += 1

    def _arm_disarm(self, param1: float, param2: float) -> int:
        ap = self.ap
        fresh = ap.setpoint is not None and ap.t - ap.t_setpoint_rx <= ap.options.setpoint_timeout_s
        if param1 == 1.0:
            if not fresh:
                return MAV.MAV_RESULT_DENIED
            ap.armed = True
            return MAV.MAV_RESULT_ACCEPTED
        if param1 == 0.0:
            zero_thrust = ap.setpoint is not None and ap.setpoint.thrust_norm == 0.0
            if not ap.armed or zero_thrust or param2 == FORCE_DISARM_MAGIC:  # (a NaN param2 is no force)
                if ap.armed:
                    ap.armed = ap.failsafe = False
                    ap.lander.stop()
                    ap.events.append("disarmed by command")
                return MAV.MAV_RESULT_ACCEPTED
            return MAV.MAV_RESULT_DENIED
        return MAV.MAV_RESULT_DENIED


def _ms(t: float) -> int:
    return int(round(t * 1000.0)) & 0xFFFFFFFF
