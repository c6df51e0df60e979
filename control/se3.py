"""Geometric tracking controller on SE(3), eqs. (3)-(4) (Lee, Leok, McClamroch), with flatness feed-forward.

The position part runs on the phone (200 Hz) and yields the commanded attitude R_c, body rate Omega_c (from
jerk), angular acceleration dOmega_c (from snap) and thrust tau. The attitude part (the moment law of eq. (3))
runs in the autopilot's loop. NED world, FRD body, thrust along -b3.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from control.design import load_default_gains
from control.flat import FlatOutput
from control.params import GRAVITY, QuadrotorParams
from control.so3 import cross, hat, vee

E3 = np.array([0.0, 0.0, 1.0])
_DESIGN = load_default_gains()  # control/default_gains.json, written by control.design.design_gains()


@dataclass(frozen=True)
class PositionGains:
    """Position-loop gains of eq. (3); k_x [N/m], k_v [N s/m], per axis (x, y, z). Defaults: the CasADi design
    shipped in control/default_gains.json (see control/design.py)."""

    k_x: tuple[float, float, float] = tuple(_DESIGN["position"]["k_x"])
    k_v: tuple[float, float, float] = tuple(_DESIGN["position"]["k_v"])
    max_tilt: float = math.radians(40.0)
    """Commanded tilt bound [rad]: the horizontal demand is scaled down beyond it."""
    max_position_error: float = 1.0
    """Per-axis clamp of e_x [m] so a raw step does not demand an extreme tilt."""
    feedback_derivatives: bool = True
    """Use the derivative of the feedback force (from e_v and e_a) in Omega_c, not only the jerk."""


@dataclass(frozen=True)
class AttitudeGains:
    """Attitude-loop gains of eq. (3): k_R [N m / rad], k_Omega [N m s / rad], per body axis. Defaults: the
    CasADi design shipped in control/default_gains.json."""

    k_R: tuple[float, float, float] = tuple(_DESIGN["attitude"]["k_R"])
    k_Omega: tuple[float, float, float] = tuple(_DESIGN["attitude"]["k_Omega"])


@dataclass
class AttitudeCommand:
    """Output of the position loop. R_c (3, 3); omega_c, omega_dot_c (3,) [rad/s, rad/s^2] in the commanded
    body frame; thrust [N]; acc_cmd_w (3,) the total commanded acceleration [m/s^2]."""

    R_c: np.ndarray
    omega_c: np.ndarray
    omega_dot_c: np.ndarray
    thrust: float
    acc_cmd_w: np.ndarray = field(default_factory=lambda: np.zeros(3))


def normalize_with_derivatives(x, dx, ddx):
    """u = x/|x| and its first two time derivatives, given those of x. Shapes (3,)."""
    n = math.sqrt(x @ x)
    u = x / n
    dn = (x @ dx) / n
    ddn = (dx @ dx + x @ ddx - dn * dn) / n
    du = dx / n - x * (dn / n**2)
    ddu = ddx / n - 2.0 * dx * (dn / n**2) - x * (ddn / n**2) + 2.0 * x * (dn * dn / n**3)
    return u, du, ddu


def attitude_from_force(F, dF, ddF, yaw, dyaw, ddyaw):
    """Commanded attitude and its body rate / acceleration from the desired force F = m (a - g e3)
    (world, NED) and yaw. Returns (R_c, Omega_c, dOmega_c)."""
    b3, db3, ddb3 = normalize_with_derivatives(-F, -dF, -ddF)
    cy, sy = math.cos(yaw), math.sin(yaw)
    b1d = np.array([cy, sy, 0.0])
    db1d = np.array([-sy, cy, 0.0]) * dyaw
    ddb1d = np.array([-cy, -sy, 0.0]) * dyaw**2 + np.array([-sy, cy, 0.0]) * ddyaw
    C = cross(b3, b1d)
    dC = cross(db3, b1d) + cross(b3, db1d)
    ddC = cross(ddb3, b1d) + 2.0 * cross(db3, db1d) + cross(b3, ddb1d)
    b2, db2, ddb2 = normalize_with_derivatives(C, dC, ddC)
    b1 = cross(b2, b3)
    db1 = cross(db2, b3) + cross(b2, db3)
    ddb1 = cross(ddb2, b3) + 2.0 * cross(db2, db3) + cross(b2, ddb3)
    R = np.column_stack((b1, b2, b3))
    dR = np.column_stack((db1, db2, db3))
    ddR = np.column_stack((ddb1, ddb2, ddb3))
    W = R.T @ dR
    omega = vee(W)
    domega = vee(R.T @ ddR - W @ W)
    return R, omega, domega


class PositionController:
    """Eq. (3), thrust and commanded attitude, with jerk/snap feed-forward."""

    def __init__(self, params: QuadrotorParams, gains: PositionGains = PositionGains()):
        self.params = params
        self.gains = gains
        self.k_x = np.array(gains.k_x)
        self.k_v = np.array(gains.k_v)
        self._tan_tilt = math.tan(gains.max_tilt)

    def compute(self, p_w: np.ndarray, v_w: np.ndarray, R_wb: np.ndarray, d: FlatOutput,
                a_w: np.ndarray | None = None) -> AttitudeCommand:
        """State (p_w [m], v_w [m/s], R_wb) and desired flat output -> AttitudeCommand.

        a_w: the vehicle's current acceleration [m/s^2] if known (for the feedback-derivative term)."""
        m, g = self.params.mass, GRAVITY
        e_x = np.clip(p_w - d.p_w, -self.gains.max_position_error, self.gains.max_position_error)
        e_v = v_w - d.v_w
        a_fb = -(self.k_x * e_x + self.k_v * e_v) / m
        a_cmd = d.a_w + a_fb
        # Bound the tilt: tan(tilt) = |a_h| / (g - a_z); keep a minimum upward thrust.
        a_cmd[2] = min(a_cmd[2], 0.7 * g)
        a_cmd[2] = max(a_cmd[2], g - 0.95 * self.params.thrust_max / m)
        h = math.hypot(a_cmd[0], a_cmd[1])
        h_max = self._tan_tilt * (g - a_cmd[2])
        saturated = h > h_max
        if saturated:
            a_cmd[0] *= h_max / h
            a_cmd[1] *= h_max / h
        F = m * (a_cmd - g * E3)
        dF = m * d.j_w
        if self.gains.feedback_derivatives and not saturated:
            e_a = (a_w - d.a_w) if a_w is not None else np.zeros(3)
            dF = dF - (self.k_x * e_v + self.k_v * e_a)
        ddF = m * d.s_w
        R_c, omega_c, domega_c = attitude_from_force(F, dF, ddF, d.yaw, d.yaw_rate, d.yaw_acc)
        thrust = float(-F @ R_wb[:, 2])
        return AttitudeCommand(R_c, omega_c, domega_c, max(thrust, 0.0), a_cmd)


def attitude_errors(R_wb, omega_b, R_c, omega_c):
    """e_R and e_Omega of eq. (4). Shapes (3,)."""
    e_R = 0.5 * vee(R_c.T @ R_wb - R_wb.T @ R_c)
    e_W = omega_b - R_wb.T @ R_c @ omega_c
    return e_R, e_W


class AttitudeController:
    """The moment law of eq. (3): M = -k_R e_R - k_W e_W + W x J W - J (W^ R^T R_c W_c - R^T R_c dW_c)."""

    def __init__(self, params: QuadrotorParams, gains: AttitudeGains = AttitudeGains()):
        self.J = params.J
        self._J_diag = np.array(params.inertia)
        self.k_R = np.array(gains.k_R)
        self.k_W = np.array(gains.k_Omega)

    def moment(self, R_wb, omega_b, R_c, omega_c, omega_dot_c) -> np.ndarray:
        """Body moment M (3,) [N m]."""
        RtRc = R_wb.T @ R_c
        E = RtRc.T - RtRc  # R_c^T R - R^T R_c
        e_R = 0.5 * np.array([E[2, 1], E[0, 2], E[1, 0]])
        w_c = RtRc @ omega_c
        e_W = omega_b - w_c
        Jd = self._J_diag  # J is diagonal (principal axes)
        return (-self.k_R * e_R - self.k_W * e_W + cross(omega_b, Jd * omega_b)
                - Jd * (cross(omega_b, w_c) - RtRc @ omega_dot_c))
