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
    k_i: tuple[float, float, float] = tuple(0.5 * k for k in _DESIGN["position"]["k_x"])
    """Integral gains [N/(m s)]: remove the slow position offset that a constant force error leaves (a tilt
    error of the attitude estimate the autopilot flies on, a thrust-map error). 0.5 k_x puts the integrator's
    zero at 0.5 rad/s, a fifth of the position loop's 2.6 rad/s bandwidth (stable: k_v k_x > m k_i)."""
    integral_zone: float = 0.1
    """An axis integrates only while its |e_x| is below this [m] (raw setpoint steps do not wind it up)."""
    integral_limit: float = 1.0
    """Bound of each axis's integral force |k_i int e_x| [N]."""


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


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b) -> tuple[float, float, float]:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def normalize_with_derivatives(x, dx, ddx):
    """u = x/|x| and its first two time derivatives, given those of x (3-vectors; tuples returned)."""
    n = math.sqrt(_dot(x, x))
    dn = _dot(x, dx) / n
    ddn = (_dot(dx, dx) + _dot(x, ddx) - dn * dn) / n
    a, b = 1.0 / n, -dn / n**2
    c, e = -2.0 * dn / n**2, -ddn / n**2 + 2.0 * dn * dn / n**3
    u = (a * x[0], a * x[1], a * x[2])
    du = (a * dx[0] + b * x[0], a * dx[1] + b * x[1], a * dx[2] + b * x[2])
    ddu = (a * ddx[0] + c * dx[0] + e * x[0], a * ddx[1] + c * dx[1] + e * x[1], a * ddx[2] + c * dx[2] + e * x[2])
    return u, du, ddu


def _cross_derivatives(a, da, dda, b, db, ddb):
    """a x b and its first two derivatives (Leibniz)."""
    c = _cross(a, b)
    p, q = _cross(da, b), _cross(a, db)
    dc = (p[0] + q[0], p[1] + q[1], p[2] + q[2])
    r, s, t = _cross(dda, b), _cross(da, db), _cross(a, ddb)
    ddc = (r[0] + 2.0 * s[0] + t[0], r[1] + 2.0 * s[1] + t[1], r[2] + 2.0 * s[2] + t[2])
    return c, dc, ddc


def attitude_from_force(F, dF, ddF, yaw, dyaw, ddyaw):
    """Commanded attitude and its body rate / acceleration from the desired force F = m (a - g e3)
    (world, NED) and yaw [rad] with its derivatives. Returns (R_c (3, 3), Omega_c (3,), dOmega_c (3,)).

    R_c = [b1 b2 b3] with b3 = -F/|F| (thrust along -b3) and b2 = b3 x b1d / |.|; the rates follow from
    Omega^ = R^T dR: Omega = (b3.db2, b1.db3, b2.db1), and dOmega by differentiating those dot products."""
    b3, db3, ddb3 = normalize_with_derivatives((-F[0], -F[1], -F[2]), (-dF[0], -dF[1], -dF[2]),
                                               (-ddF[0], -ddF[1], -ddF[2]))
    cy, sy = math.cos(yaw), math.sin(yaw)
    b1d = (cy, sy, 0.0)
    db1d = (-sy * dyaw, cy * dyaw, 0.0)
    ddb1d = (-cy * dyaw * dyaw - sy * ddyaw, -sy * dyaw * dyaw + cy * ddyaw, 0.0)
    b2, db2, ddb2 = normalize_with_derivatives(*_cross_derivatives(b3, db3, ddb3, b1d, db1d, ddb1d))
    b1, db1, ddb1 = _cross_derivatives(b2, db2, ddb2, b3, db3, ddb3)
    R = np.array([[b1[0], b2[0], b3[0]], [b1[1], b2[1], b3[1]], [b1[2], b2[2], b3[2]]])
    omega = np.array([_dot(b3, db2), _dot(b1, db3), _dot(b2, db1)])
    domega = np.array([_dot(db3, db2) + _dot(b3, ddb2), _dot(db1, db3) + _dot(b1, ddb3),
                       _dot(db2, db1) + _dot(b2, ddb1)])
    return R, omega, domega


class PositionController:
    """Eq. (3), thrust and commanded attitude, with jerk/snap feed-forward."""

    def __init__(self, params: QuadrotorParams, gains: PositionGains = PositionGains()):
        self.params = params
        self.gains = gains
        self.k_x = np.array(gains.k_x)
        self.k_v = np.array(gains.k_v)
        self.k_i = np.array(gains.k_i)
        self._tan_tilt = math.tan(gains.max_tilt)
        self.f_int = np.zeros(3)  # the integral force k_i int e_x [N]
        self._f_int_rate = np.zeros(3)  # its time derivative [N/s]
        self._t_last: float | None = None

    def reset_integral(self) -> None:
        """Forget the integral (on the ground, before a take-off)."""
        self.f_int = np.zeros(3)
        self._f_int_rate = np.zeros(3)
        self._t_last = None

    def _integrate(self, t: float | None, e_raw: np.ndarray) -> None:
        """Advance the integral force to time t [s]; a gap over 0.1 s or time going back restarts it at 0."""
        if t is None or not self.k_i.any():
            return
        last, self._t_last = self._t_last, t
        if last is None or not 0.0 <= t - last <= 0.1:
            self.f_int = np.zeros(3)
            return
        inside = np.abs(e_raw) < self.gains.integral_zone
        lim = self.gains.integral_limit
        self.f_int = np.clip(self.f_int + np.where(inside, self.k_i * e_raw * (t - last), 0.0), -lim, lim)
        self._f_int_rate = np.where(inside & (np.abs(self.f_int) < lim), self.k_i * e_raw, 0.0)

    def compute(self, p_w: np.ndarray, v_w: np.ndarray, R_wb: np.ndarray, d: FlatOutput,
                a_w: np.ndarray | None = None, t: float | None = None) -> AttitudeCommand:
        """State (p_w [m], v_w [m/s], R_wb) and desired flat output -> AttitudeCommand.

        a_w: the vehicle's current acceleration [m/s^2] if known (for the feedback-derivative term); t: the
        state's time [s], which runs the integral term (None: no integration, the last integral force held)."""
        m, g = self.params.mass, GRAVITY
        e_max = self.gains.max_position_error
        e_raw = p_w - d.p_w
        e_x = np.clip(e_raw, -e_max, e_max)
        e_v = v_w - d.v_w
        self._integrate(t, e_raw)
        a_fb = -(self.k_x * e_x + self.k_v * e_v + self.f_int) / m
        a_cmd = d.a_w + a_fb
        # Bound the tilt: tan(tilt) = |a_h| / (g - a_z); keep a minimum upward thrust.
        a_z = a_cmd[2]
        a_cmd[2] = min(max(a_z, g - 0.95 * self.params.thrust_max / m), 0.7 * g)
        z_clamped = a_cmd[2] != a_z
        h = math.hypot(a_cmd[0], a_cmd[1])
        h_max = self._tan_tilt * (g - a_cmd[2])
        saturated = h > h_max
        if saturated:
            a_cmd[0] *= h_max / h
            a_cmd[1] *= h_max / h
        F = m * (a_cmd - g * E3)
        dF = m * d.j_w
        if self.gains.feedback_derivatives and not saturated:
            # the derivative of the feedback force, where no clamp holds it constant
            e_a = (a_w - d.a_w) if a_w is not None else np.zeros(3)
            dfb = self.k_x * np.where(np.abs(e_raw) < e_max, e_v, 0.0) + self.k_v * e_a + self._f_int_rate
            if z_clamped:
                dfb[2] = 0.0
            dF = dF - dfb
        ddF = m * d.s_w
        if z_clamped:  # the vertical demand is held at its bound: it does not change
            dF[2] = ddF[2] = 0.0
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
