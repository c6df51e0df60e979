"""The phone -> autopilot messages: SET_ATTITUDE_TARGET (attitude, body rates, thrust) and ATT_POS_MOCAP
(the phone's pose estimate, which the autopilot fuses with its gyro)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bridge.codec import MAV, MavEndpoint

AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT = 1, 1
PHONE_SYSTEM, PHONE_COMPONENT = 1, 191  # onboard computer, same vehicle

_USE_ATTITUDE_AND_RATES = 0  # type_mask: nothing ignored


@dataclass
class AttitudeSetpoint:
    """Decoded SET_ATTITUDE_TARGET. t [s] (from time_boot_ms); q_wxyz (4,) R_wc; omega_c (3,) [rad/s];
    thrust_norm in [0, 1] (fraction of the vehicle's maximum total thrust)."""

    t: float
    q_wxyz: np.ndarray
    omega_c: np.ndarray
    thrust_norm: float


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


def send_external_pose(ep: MavEndpoint, t: float, q_wxyz, p_w) -> bytes:
    msg = ep.mav.att_pos_mocap_encode(int(round(t * 1e6)), [float(x) for x in q_wxyz],
                                      float(p_w[0]), float(p_w[1]), float(p_w[2]))
    return ep.send(msg)


def decode(msg) -> AttitudeSetpoint | ExternalPose | None:
    """Turn a received message into a setpoint or pose; None for anything else, for a setpoint addressed to
    another system/component, or for invalid content (non-finite numbers, a quaternion far from unit norm,
    thrust outside [0, 1])."""
    kind = msg.get_type()
    if kind == "SET_ATTITUDE_TARGET":
        if (msg.target_system, msg.target_component) not in ((AUTOPILOT_SYSTEM, AUTOPILOT_COMPONENT),
                                                            (AUTOPILOT_SYSTEM, 0), (0, 0)):
            return None  # addressed to another vehicle or component
        q = np.array(msg.q, dtype=float)
        w = np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate], dtype=float)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(w)) and np.isfinite(msg.thrust)):
            return None
        n = np.linalg.norm(q)
        if abs(n - 1.0) > 1e-2 or not (0.0 <= msg.thrust <= 1.0):
            return None
        return AttitudeSetpoint(msg.time_boot_ms * 1e-3, q / n, w, float(msg.thrust))
    if kind == "ATT_POS_MOCAP":
        q = np.array(msg.q, dtype=float)
        p = np.array([msg.x, msg.y, msg.z], dtype=float)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(p))) or abs(np.linalg.norm(q) - 1.0) > 1e-2:
            return None
        return ExternalPose(msg.time_usec * 1e-6, q / np.linalg.norm(q), p)
    return None
