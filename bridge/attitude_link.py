"""The phone -> autopilot messages: SET_ATTITUDE_TARGET (attitude, body rates, thrust) and ATT_POS_MOCAP
(the phone's pose estimate, which the autopilot fuses with its gyro).

SET_ATTITUDE_TARGET type_mask bits honoured: 1, 2, 4 (body roll / pitch / yaw rate ignored: that rate is taken
as 0), 128 (attitude ignored: a body-rate setpoint, flown by the rate loop alone; the quaternion is not
checked). Bit 64 (thrust ignored) is not supported: such a setpoint is dropped (decode returns None).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bridge.codec import MAV, MavEndpoint

AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT = 1, 1
PHONE_SYSTEM, PHONE_COMPONENT = 1, 191  # onboard computer, same vehicle

_USE_ATTITUDE_AND_RATES = 0  # type_mask: nothing ignored
RATES_IGNORE = (1, 2, 4)  # type_mask bits: body roll, pitch, yaw rate ignored
THRUST_IGNORE = 64
ATTITUDE_IGNORE = 128


@dataclass
class AttitudeSetpoint:
    """Decoded SET_ATTITUDE_TARGET. t [s] (from time_boot_ms); q_wxyz (4,) R_wc; omega_c (3,) [rad/s];
    thrust_norm in [0, 1] (fraction of the vehicle's maximum total thrust); use_attitude False: a body-rate
    setpoint (q_wxyz is then the identity and means nothing)."""

    t: float
    q_wxyz: np.ndarray
    omega_c: np.ndarray
    thrust_norm: float
    use_attitude: bool = True


@dataclass
class ExternalPose:
    """Decoded ATT_POS_MOCAP: t [s], q_wxyz (4,) R_wb, p_w (3,) [m]."""

    t: float
    q_wxyz: np.ndarray
    p_w: np.ndarray


def send_attitude_target(ep: MavEndpoint, t: float, q_wxyz, omega_c, thrust_norm: float) -> bytes:
    msg = ep.mav.set_attitude_target_encode(
        int(round(t * 1000.0)) & 0xFFFFFFFF, AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT, _USE_ATTITUDE_AND_RATES,
        [float(x) for x in q_wxyz], float(omega_c[0]), float(omega_c[1]), float(omega_c[2]),
        float(min(max(thrust_norm, 0.0), 1.0)))
    return ep.send(msg)


def send_rate_target(ep: MavEndpoint, t: float, omega_c, thrust_norm: float) -> bytes:
    """A body-rate setpoint: omega_c (3,) [rad/s] FRD, thrust_norm in [0, 1] (attitude ignored)."""
    msg = ep.mav.set_attitude_target_encode(
        int(round(t * 1000.0)) & 0xFFFFFFFF, AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT, ATTITUDE_IGNORE,
        [1.0, 0.0, 0.0, 0.0], float(omega_c[0]), float(omega_c[1]), float(omega_c[2]),
        float(min(max(thrust_norm, 0.0), 1.0)))
    return ep.send(msg)


def send_external_pose(ep: MavEndpoint, t: float, q_wxyz, p_w) -> bytes:
    msg = ep.mav.att_pos_mocap_encode(int(round(t * 1e6)), [float(x) for x in q_wxyz],
                                      float(p_w[0]), float(p_w[1]), float(p_w[2]))
    return ep.send(msg)


def decode(msg) -> AttitudeSetpoint | ExternalPose | None:
    """Turn a received message into a setpoint or pose; None for anything else, for a setpoint addressed to
    another system/component, or for invalid content (non-finite numbers, a quaternion far from unit norm,
    thrust outside [0, 1], thrust ignored by type_mask)."""
    kind = msg.get_type()
    if kind == "SET_ATTITUDE_TARGET":
        if (msg.target_system, msg.target_component) not in ((AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT),
                                                            (AUTOPILOT_SYSTEM, 0), (0, 0)):
            return None  # addressed to another vehicle or component
        mask = int(msg.type_mask)
        if mask & THRUST_IGNORE:
            return None
        w = np.array([0.0 if mask & bit else r for bit, r in
                      zip(RATES_IGNORE, (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate))], dtype=float)
        if not (np.all(np.isfinite(w)) and np.isfinite(msg.thrust) and 0.0 <= msg.thrust <= 1.0):
            return None
        if mask & ATTITUDE_IGNORE:
            return AttitudeSetpoint(msg.time_boot_ms * 1e-3, np.array([1.0, 0.0, 0.0, 0.0]), w, float(msg.thrust),
                                    use_attitude=False)
        q = np.array(msg.q, dtype=float)
        if not np.all(np.isfinite(q)):
            return None
        n = np.linalg.norm(q)
        if abs(n - 1.0) > 1e-2:
            return None
        return AttitudeSetpoint(msg.time_boot_ms * 1e-3, q / n, w, float(msg.thrust))
    if kind == "ATT_POS_MOCAP":
        q = np.array(msg.q, dtype=float)
        p = np.array([msg.x, msg.y, msg.z], dtype=float)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(p))) or abs(np.linalg.norm(q) - 1.0) > 1e-2:
            return None
        return ExternalPose(msg.time_usec * 1e-6, q / np.linalg.norm(q), p)
    return None
