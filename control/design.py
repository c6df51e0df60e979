"""Controller-gain design with CasADi: the closed loop of eqs. (1) and (3) about hover, linearised by automatic
differentiation, and an NLP (ipopt) that picks k_x, k_v, k_R, k_Omega for a step-response spec.

The symbolic model is the controller we fly: the position law of :class:`control.se3.PositionController`
(clamp, tilt bound, feedback-derivative body rates), the moment law of :class:`control.se3.AttitudeController`,
the rigid body of eq. (1) (NED, thrust along -b3) and a first-order lag with the effective time constant on the
thrust tau and the moment M (the autopilot's motor-lag compensation leaves ``compensated_time_constant``;
without it the raw motor constant applies; a common lag on four motors is the same lag on (tau, M) through the
linear mixer of eq. (2)). Sampling (phone 200 Hz, autopilot 500 Hz) and the attitude estimator are not modelled.

State x (16,): p_w (3) [m], v_w (3) [m/s], phi (3) rotation vector of R_wb [rad], omega_b (3) [rad/s],
thrust tau (1) [N], moment M (3) [N m]. Desired flat output d (18,): p, v, a, j, s (3 each), yaw, yaw rate,
yaw acceleration. Gains k (12,): k_x (3), k_v (3), k_R (3), k_Omega (3).

The NLP (decision variables: k_x, k_v for xy and z, k_R, k_Omega for roll/pitch and yaw) simulates the linear
model's 1 m steps exactly (matrix exponential, 10 ms grid) and bounds: settling into the 10 % band, overshoot,
the peak commanded tilt and vertical acceleration, the isolated attitude loop's roll/pitch and yaw steps
(roll/pitch settles ``bandwidth_separation`` times faster than the position step) and its eigenvalues' damping
(rotated-matrix log-norm); objective: ITAE of the position steps plus a small attitude-gain effort. The full
16-state eigenvalues and -3 dB bandwidths are checked afterwards. ``python -m control.design`` rewrites
control/default_gains.json, from which control/se3.py takes its default gains.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from importlib import resources

import casadi as ca
import numpy as np

from control.params import GRAVITY, QuadrotorParams

N_X, N_D, N_K = 16, 18, 12
GAINS_FILE = "default_gains.json"


class DesignInfeasibleError(ValueError):
    """The spec cannot be met within the gain bounds (or the design violates it after solving)."""


@dataclass(frozen=True)
class ModelOptions:
    """What the symbolic closed loop includes (the flown defaults)."""

    time_constant: float = 0.006
    """Actuator lag on tau and M [s]: the autopilot's compensated_time_constant (0.03 = raw motors)."""
    max_tilt: float = math.radians(40.0)
    """PositionGains.max_tilt [rad]."""
    max_position_error: float = 1.0
    """PositionGains.max_position_error [m]."""
    feedback_derivatives: bool = True
    """PositionGains.feedback_derivatives."""
    omega_dot_feedforward: str = "derivative"
    """dOmega_c for the moment law: "derivative" (the autopilot differentiates the received Omega_c),
    "phone" (attitude_from_force's snap-based value) or "none"."""

    def __post_init__(self):
        if not self.time_constant > 0:
            raise ValueError(f"time_constant must be > 0 s (got {self.time_constant})")
        if self.omega_dot_feedforward not in ("derivative", "phone", "none"):
            raise ValueError(f"omega_dot_feedforward must be derivative, phone or none "
                             f"(got {self.omega_dot_feedforward!r})")


@dataclass(frozen=True)
class DesignSpec:
    """Step-response spec for the linear closed loop about hover, and the NLP's settings."""

    step: float = 1.0
    """Position step [m], horizontal (x) and vertical (z)."""
    settle_band: float = 0.1
    """Within this fraction of the step counts as reached (0.1: 10 cm for 1 m)."""
    settle_time: float = 1.1
    """Latest time to be (and stay) within the band [s] (the objective makes it as short as the tilt allows)."""
    max_overshoot: float = 0.05
    """Largest overshoot as a fraction of the step."""
    min_damping: float = 0.7
    """Smallest damping ratio of any closed-loop eigenvalue (checked on the full 16-state model)."""
    bandwidth_separation: float = 5.0
    """Attitude-loop / position-loop bandwidth ratio: the roll/pitch attitude step must settle this many times
    faster than the position step; the -3 dB bandwidths are checked after solving."""
    yaw_settle_time: float = 0.4
    """Settle-to-band time of a yaw attitude step [s]."""
    max_peak_tilt: float = math.radians(36.0)
    """Peak commanded tilt in the horizontal step [rad] (stays below max_tilt, where the demand saturates)."""
    max_vertical_accel: float = 0.65 * GRAVITY
    """Peak |commanded vertical acceleration| in the vertical step [m/s^2] (the controller clamps at 0.7 g)."""
    horizon: float = 3.0
    """Simulated time of the position steps [s]."""
    dt: float = 0.01
    """Grid of the position-step simulation [s] (exact discretisation by the matrix exponential)."""
    effort_weight: float = 0.05
    """Weight of the normalised attitude gains (k_R/J, k_Omega/J) in the objective."""
    model: ModelOptions = field(default_factory=ModelOptions)

    def __post_init__(self):
        for name in ("step", "settle_band", "settle_time", "max_overshoot", "min_damping", "bandwidth_separation",
                     "yaw_settle_time", "max_peak_tilt", "max_vertical_accel", "horizon", "dt"):
            if not getattr(self, name) > 0:
                raise ValueError(f"DesignSpec.{name} must be > 0 (got {getattr(self, name)})")
        if self.settle_time >= self.horizon:
            raise ValueError(f"settle_time {self.settle_time} s must be shorter than horizon {self.horizon} s")
        if self.max_peak_tilt >= self.model.max_tilt:
            raise ValueError("max_peak_tilt must stay below the controller's max_tilt")


# --- symbolic helpers ------------------------------------------------------------------------------------
def _cross(a, b):
    return ca.vertcat(a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _hat(w):
    return ca.vertcat(ca.horzcat(0, -w[2], w[1]), ca.horzcat(w[2], 0, -w[0]), ca.horzcat(-w[1], w[0], 0))


def _vee(W):
    return 0.5 * ca.vertcat(W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1])


def _series(t2, coeffs):
    out = 0
    for c in reversed(coeffs):
        out = out * t2 + c
    return out


# Taylor series in theta^2 (to theta^12: error < 1e-13 for |phi| < 0.5 rad; the model is for near hover).
_SIN_C = [(-1) ** k / math.factorial(2 * k + 1) for k in range(7)]            # sin(t)/t
_COS_C = [(-1) ** k / math.factorial(2 * k + 2) for k in range(7)]            # (1 - cos t)/t^2
_BERN = [1 / 12, 1 / 720, 1 / 30240, 1 / 1209600, 1 / 47900160, 691 / 1307674368000]  # Jr^-1 coefficient


def _exp_so3(phi):
    t2 = ca.dot(phi, phi)
    K = _hat(phi)
    return ca.SX.eye(3) + _series(t2, _SIN_C) * K + _series(t2, _COS_C) * (K @ K)


def _jr_inv(phi):
    """Inverse right Jacobian: d(phi)/dt = Jr^-1(phi) omega_b for R = exp(phi)."""
    K = _hat(phi)
    return ca.SX.eye(3) + 0.5 * K + _series(ca.dot(phi, phi), _BERN) * (K @ K)


def _normalize_d(x, dx, ddx):
    n = ca.sqrt(ca.dot(x, x))
    u = x / n
    dn = ca.dot(x, dx) / n
    ddn = (ca.dot(dx, dx) + ca.dot(x, ddx) - dn * dn) / n
    du = dx / n - x * (dn / n**2)
    ddu = ddx / n - 2 * dx * (dn / n**2) - x * (ddn / n**2) + 2 * x * (dn * dn / n**3)
    return u, du, ddu


def _attitude_from_force(F, dF, ddF, yaw, dyaw, ddyaw):
    b3, db3, ddb3 = _normalize_d(-F, -dF, -ddF)
    cy, sy = ca.cos(yaw), ca.sin(yaw)
    b1d = ca.vertcat(cy, sy, 0)
    db1d = ca.vertcat(-sy, cy, 0) * dyaw
    ddb1d = ca.vertcat(-cy, -sy, 0) * dyaw**2 + ca.vertcat(-sy, cy, 0) * ddyaw
    C = _cross(b3, b1d)
    dC = _cross(db3, b1d) + _cross(b3, db1d)
    ddC = _cross(ddb3, b1d) + 2 * _cross(db3, db1d) + _cross(b3, ddb1d)
    b2, db2, ddb2 = _normalize_d(C, dC, ddC)
    b1 = _cross(b2, b3)
    db1 = _cross(db2, b3) + _cross(b2, db3)
    ddb1 = _cross(ddb2, b3) + 2 * _cross(db2, db3) + _cross(b2, ddb3)
    R = ca.horzcat(b1, b2, b3)
    W = R.T @ ca.horzcat(db1, db2, db3)
    return R, _vee(W), _vee(R.T @ ca.horzcat(ddb1, ddb2, ddb3) - W @ W)


# --- the closed loop -------------------------------------------------------------------------------------
def _position_law(params: QuadrotorParams, opt: ModelOptions, x, d, k):
    """PositionController.compute in CasADi: (R_c, Omega_c, dOmega_c from snap, thrust, a_cmd)."""
    m, g = params.mass, GRAVITY
    p, v, phi, T = x[0:3], x[3:6], x[6:9], x[12]
    R = _exp_so3(phi)
    a_w = _acceleration(params, R, v, T)
    kx, kv = k[0:3], k[3:6]
    c = opt.max_position_error
    e_raw = p - d[0:3]
    e_x = ca.fmin(ca.fmax(e_raw, -c), c)
    e_v = v - d[3:6]
    a = d[6:9] - (kx * e_x + kv * e_v) / m
    az = ca.fmin(ca.fmax(a[2], g - 0.95 * params.thrust_max / m), 0.7 * g)
    z_free = a[2] == az  # the vertical clamp is not holding the demand
    h = ca.sqrt(a[0] ** 2 + a[1] ** 2)
    h_max = math.tan(opt.max_tilt) * (g - az)
    sat = h > h_max
    scale = ca.if_else(sat, h_max / ca.fmax(h, 1e-12), 1.0)
    a = ca.vertcat(a[0] * scale, a[1] * scale, az)
    F = m * (a - ca.vertcat(0, 0, g))
    dF = m * d[9:12]
    if opt.feedback_derivatives:
        e_a = a_w - d[6:9]
        dfb = kx * ca.if_else(ca.fabs(e_raw) < c, e_v, 0.0) + kv * e_a
        dfb = ca.vertcat(dfb[0], dfb[1], ca.if_else(z_free, dfb[2], 0.0))
        dF = dF - ca.if_else(sat, ca.DM.zeros(3), dfb)
    ddF = m * d[12:15]
    zmask = ca.vertcat(1.0, 1.0, ca.if_else(z_free, 1.0, 0.0))
    R_c, w_c, dw_c = _attitude_from_force(F, dF * zmask, ddF * zmask, d[15], d[16], d[17])
    thrust = ca.fmax(-ca.dot(F, R[:, 2]), 0.0)
    return R_c, w_c, dw_c, thrust, a


def _acceleration(params: QuadrotorParams, R, v, T):
    drag = ca.DM(params.linear_drag)
    return (ca.vertcat(0, 0, GRAVITY) - (T / params.mass) * R[:, 2]
            - (R @ (drag * (R.T @ v))) / params.mass)


def _moment_law(params: QuadrotorParams, R, w, R_c, w_c, dw_c, kR, kW):
    J = ca.DM(params.J)
    RtRc = R.T @ R_c
    e_R = 0.5 * _vee(R_c.T @ R - R.T @ R_c)
    e_W = w - RtRc @ w_c
    return (-kR * e_R - kW * e_W + _cross(w, J @ w) - J @ (_hat(w) @ RtRc @ w_c - RtRc @ dw_c))


def closed_loop(params: QuadrotorParams = QuadrotorParams(), options: ModelOptions = ModelOptions()) -> ca.Function:
    """CasADi Function f(x (16), d (18), k (12)) -> (xdot (16), a_cmd (3), tilt_c [rad]): the flown closed loop."""
    x, d, k = ca.SX.sym("x", N_X), ca.SX.sym("d", N_D), ca.SX.sym("k", N_K)
    tau = options.time_constant
    v, phi, w, T, M = x[3:6], x[6:9], x[9:12], x[12], x[13:16]
    R = _exp_so3(phi)
    R_c, w_c, dw_c_phone, thrust, a_cmd = _position_law(params, options, x, d, k)
    J = ca.DM(params.J)
    a_w = _acceleration(params, R, v, T)
    w_dot = ca.solve(J, M - _cross(w, J @ w))
    if options.omega_dot_feedforward == "derivative":
        # The autopilot differentiates the Omega_c it receives: dOmega_c/dt along the closed loop.
        # Omega_c depends on (p, v, phi, tau) and d only, so M's derivative (which needs dOmega_c) is not needed.
        xdot_part = ca.vertcat(v, a_w, _jr_inv(phi) @ w, w_dot, (thrust - T) / tau, ca.DM.zeros(3))
        d_dot = ca.vertcat(d[3:15], ca.DM.zeros(3), d[16], d[17], 0)
        dw_c = ca.jtimes(w_c, x, xdot_part) + ca.jtimes(w_c, d, d_dot)
    elif options.omega_dot_feedforward == "phone":
        dw_c = dw_c_phone
    else:
        dw_c = ca.DM.zeros(3)
    M_cmd = _moment_law(params, R, w, R_c, w_c, dw_c, k[6:9], k[9:12])
    xdot = ca.vertcat(v, a_w, _jr_inv(phi) @ w, w_dot, (thrust - T) / tau, (M_cmd - M) / tau)
    tilt_c = ca.acos(ca.fmin(R_c[2, 2], 1.0))
    return ca.Function("closed_loop", [x, d, k], [xdot, a_cmd, tilt_c], ["x", "d", "k"],
                       ["xdot", "a_cmd", "tilt_c"])


def hover_state(params: QuadrotorParams = QuadrotorParams(), p_w=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Equilibrium x (16,) at p_w, level, thrust = weight."""
    x = np.zeros(N_X)
    x[0:3] = p_w
    x[12] = params.weight
    return x


def linearize(params: QuadrotorParams = QuadrotorParams(), options: ModelOptions = ModelOptions()) -> ca.Function:
    """CasADi Function k (12) -> (A (16, 16), B (16, 3)) at hover: xdot ~ A (x - x_h) + B dp_d, by ca.jacobian."""
    f = closed_loop(params, options)
    x, d, k = ca.SX.sym("x", N_X), ca.SX.sym("d", N_D), ca.SX.sym("k", N_K)
    xdot = f(x, d, k)[0]
    subs = [ca.DM(hover_state(params)), ca.DM.zeros(N_D)]
    A = ca.substitute(ca.jacobian(xdot, x), ca.vertcat(x, d), ca.vertcat(*subs))
    B = ca.substitute(ca.jacobian(xdot, d[0:3]), ca.vertcat(x, d), ca.vertcat(*subs))
    return ca.Function("linearize", [k], [A, B], ["k"], ["A", "B"])


def attitude_loop(params: QuadrotorParams = QuadrotorParams(), options: ModelOptions = ModelOptions()) -> ca.Function:
    """The attitude loop alone about level: k (12) -> (A (9, 9), B (9, 3)) for the state (phi, omega_b, M) and
    a constant commanded attitude R_c = exp(phi_c) (Omega_c = 0); used for the attitude steps and bandwidths."""
    z, phi_c, k = ca.SX.sym("z", 9), ca.SX.sym("phi_c", 3), ca.SX.sym("k", N_K)
    phi, w, M = z[0:3], z[3:6], z[6:9]
    J = ca.DM(params.J)
    M_cmd = _moment_law(params, _exp_so3(phi), w, _exp_so3(phi_c), ca.DM.zeros(3), ca.DM.zeros(3), k[6:9], k[9:12])
    zdot = ca.vertcat(_jr_inv(phi) @ w, ca.solve(J, M - _cross(w, J @ w)), (M_cmd - M) / options.time_constant)
    zero = ca.DM.zeros(12)
    A = ca.substitute(ca.jacobian(zdot, z), ca.vertcat(z, phi_c), zero)
    B = ca.substitute(ca.jacobian(zdot, phi_c), ca.vertcat(z, phi_c), zero)
    return ca.Function("attitude_loop", [k], [A, B], ["k"], ["A", "B"])


def _expm_sym(M, squarings: int = 8, order: int = 10):
    """exp(M) for a symbolic square matrix: Taylor series of M / 2^s, squared s times (accurate for
    |M| up to about 2^s / 2)."""
    n = M.shape[0]
    X = M / 2.0**squarings
    E, term = ca.SX.eye(n), ca.SX.eye(n)
    for i in range(1, order + 1):
        term = term @ X / i
        E = E + term
    for _ in range(squarings):
        E = E @ E
    return E


def _log_norm_expm(M, squarings: int = 12, order: int = 8):
    """log |exp(M)|_F without overflow: each squaring renormalises and accumulates the log scale."""
    n = M.shape[0]
    X = M / 2.0**squarings
    E, term = ca.SX.eye(n), ca.SX.eye(n)
    for i in range(1, order + 1):
        term = term @ X / i
        E = E + term
    log_scale = 0
    for _ in range(squarings):
        E = E @ E
        nrm = ca.sqrt(ca.sumsqr(E))
        E = E / nrm
        log_scale = 2 * log_scale + ca.log(nrm)
    return log_scale


# --- the design ------------------------------------------------------------------------------------------
# Decision variables z (8,) scale these reference gains: k_x (xy, z), k_v (xy, z), k_R (rp, yaw), k_Omega (rp, yaw).
_REF = np.array([5.0, 5.0, 3.0, 3.0, 1.0, 1.0, 0.1, 0.1])
_Z_BOUNDS = (0.02, 20.0)


def _initial_guess(params: QuadrotorParams, spec: DesignSpec) -> np.ndarray:
    """z (8,) from second-order pole placement: the position loops at 95 % of the tilt/acceleration limit with
    damping 0.8, the attitude loops from their settle times (natural frequency 4.5 / t_settle), lag ignored."""
    m, (jx, _, jz) = params.mass, params.inertia
    w_h = math.sqrt(0.95 * GRAVITY * math.tan(spec.max_peak_tilt) / spec.step)
    w_z = math.sqrt(0.95 * spec.max_vertical_accel / spec.step)
    w_a = 4.5 * spec.bandwidth_separation / spec.settle_time
    w_y = 4.5 / spec.yaw_settle_time
    k = [m * w_h**2, m * w_z**2, 1.6 * m * w_h, 1.6 * m * w_z, jx * w_a**2, jz * w_y**2, 1.6 * jx * w_a, 1.8 * jz * w_y]
    return np.clip(np.array(k) / _REF, *_Z_BOUNDS)


def _gains_from_z(z):
    g = [z[i] * _REF[i] for i in range(8)]
    return ca.vertcat(g[0], g[0], g[1], g[2], g[2], g[3], g[4], g[4], g[5], g[6], g[6], g[7])


def gain_vector(position_gains, attitude_gains) -> np.ndarray:
    """k (12,) from PositionGains and AttitudeGains."""
    return np.concatenate([position_gains.k_x, position_gains.k_v, attitude_gains.k_R, attitude_gains.k_Omega])


def _unit(i: int, n: int, value: float) -> np.ndarray:
    e = np.zeros(n)
    e[i] = value
    return e


def _step_sim(Phi, x0, n: int):
    xs, x = [], x0
    for _ in range(n):
        x = Phi @ x
        xs.append(x)
    return xs


def _pruned(lin: ca.Function, k):
    """A(k) without the entries that vanish identically at hover (structural zeros keep the expm sparse)."""
    rng = np.random.default_rng(0)
    mask = sum(np.abs(np.array(lin(_REF[[0, 0, 1, 2, 2, 3, 4, 4, 5, 6, 6, 7]] * rng.uniform(0.5, 2.0, N_K))[0]))
               for _ in range(3))
    return ca.times(lin(k)[0], ca.sparsify(ca.DM((mask > 0) * 1.0)))


def _build_nlp(params: QuadrotorParams, spec: DesignSpec, overshoot: float):
    """The NLP in z (8,) with every step's overshoot bounded by ``overshoot`` (fraction): (nlp, lbg, ubg)."""
    z = ca.SX.sym("z", 8)
    k = _gains_from_z(z)
    m, s = params.mass, spec.step
    A = _pruned(linearize(params, spec.model), k)
    n = int(round(spec.horizon / spec.dt))
    Phi = _expm_sym(A * spec.dt)
    band, over = spec.settle_band * s, overshoot * s
    t = spec.dt * np.arange(1, n + 1)
    g, lbg, ubg = [], [], []
    J = 0

    def add(expr, lo, hi):
        g.append(expr)
        lbg.append(lo)
        ubg.append(hi)

    def smooth_abs(e):
        return ca.sqrt(e * e + (1e-3 * s) ** 2)

    for axis, (i_p, i_v) in (("horizontal", (0, 3)), ("vertical", (2, 5))):
        xs = _step_sim(Phi, ca.DM(_unit(i_p, N_X, s)), n)
        kx, kv = (k[0], k[3]) if axis == "horizontal" else (k[2], k[5])
        # Commanded acceleration at t = 0 too (the largest demand is at the step).
        acc = [kx * s / m] + [(kx * x[i_p] + kv * x[i_v]) / m for x in xs]
        lim = GRAVITY * math.tan(spec.max_peak_tilt) if axis == "horizontal" else spec.max_vertical_accel
        for a in acc:
            add(a * a, -ca.inf, lim**2)
        for tk, x in zip(t, xs):
            e = x[i_p]
            # The band applies from one grid step early, so the fine-grid settle time stays within spec.
            add(e, -over, band if tk >= spec.settle_time - spec.dt - 1e-9 else ca.inf)
            J = J + tk * smooth_abs(e) * spec.dt / s
    # Attitude steps (the attitude loop alone): roll/pitch settles sep times faster than the position step.
    Aa, Ba = attitude_loop(params, spec.model)(k)
    dt_a = spec.dt / 10.0
    n_a = int(round(1.5 * max(spec.yaw_settle_time, spec.settle_time / spec.bandwidth_separation) / dt_a)) + 1
    Phi_a = _expm_sym(Aa * dt_a)
    Ainv_B = ca.solve(Aa, Ba)  # steady state of z is -A^-1 B phi_c
    for axis, t_settle in ((0, spec.settle_time / spec.bandwidth_separation), (2, spec.yaw_settle_time)):
        z_ss = -Ainv_B @ _unit(axis, 3, 1.0)
        zs = _step_sim(Phi_a, -z_ss, n_a)  # deviation from the new equilibrium: starts at phi - phi_c = -1
        for i, zk in enumerate(zs):
            tk = (i + 1) * dt_a
            add(zk[axis], -spec.settle_band if tk >= t_settle - dt_a - 1e-9 else -ca.inf, overshoot)
    # The attitude loop's eigenvalues within the damping sector: e^{+-i gamma} A_a Hurwitz with
    # gamma = pi/2 - acos(min_damping); sufficient: log |exp(A_rot T)|_F < 0 (spectral radius <= norm).
    gam = 0.5 * math.pi - math.acos(spec.min_damping)
    A_rot = ca.vertcat(ca.horzcat(math.cos(gam) * Aa, -math.sin(gam) * Aa),
                       ca.horzcat(math.sin(gam) * Aa, math.cos(gam) * Aa))
    add(_log_norm_expm(A_rot * (4.0 * spec.yaw_settle_time)), -ca.inf, 0.0)
    # Effort: normalised attitude gains (noise and saturation grow with them).
    Jn = np.diag(params.J)
    J = J + spec.effort_weight * ((k[6] / Jn[0] / 300) ** 2 + (k[9] / Jn[0] / 30) ** 2
                                  + (k[8] / Jn[2] / 300) ** 2 + (k[11] / Jn[2] / 30) ** 2)
    nlp = {"x": z, "f": J, "g": ca.vertcat(*g)}
    return nlp, np.array(lbg, float), np.array(ubg, float)


# --- metrics of the linear closed loop (numpy) -----------------------------------------------------------
def _step_metrics(t, e, band):
    """e (n,) normalised error from 1 toward 0 -> reach time, settle time [s], overshoot (fraction)."""
    outside = np.abs(e) > band
    reach = float(t[np.argmax(~outside)]) if (~outside).any() else math.inf
    settle = float(t[np.nonzero(outside)[0][-1] + 1]) if outside.any() and outside.nonzero()[0][-1] + 1 < len(t) \
        else (0.0 if not outside.any() else math.inf)
    return reach, settle, float(max(0.0, -e.min()))


def _bandwidth(A, b, c) -> float:
    """-3 dB frequency [rad/s] of c (sI - A)^-1 b, normalised by its DC gain."""
    n = A.shape[0]
    dc = c @ np.linalg.solve(-A, b)
    gain = lambda w: abs(c @ np.linalg.solve(1j * w * np.eye(n) - A, b) / dc)  # noqa: E731
    ws = np.logspace(-2, 4, 600)
    idx = next(i for i, w in enumerate(ws) if gain(w) < 2**-0.5)
    lo, hi = ws[idx - 1], ws[idx]
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if gain(mid) >= 2**-0.5 else (lo, mid)
    return float(math.sqrt(lo * hi))


def linear_metrics(k, params: QuadrotorParams = QuadrotorParams(), spec: DesignSpec = DesignSpec(),
                   dt: float = 1e-3) -> dict:
    """Metrics of the linear closed loop about hover for the gain vector k (12,), on a fine grid dt [s]."""
    from scipy.linalg import expm

    k = np.asarray(k, float)
    A, B = (np.array(M) for M in linearize(params, spec.model)(k))
    s, n = spec.step, int(round(spec.horizon / dt))
    t = dt * np.arange(n + 1)
    Phi = expm(A * dt)
    f = closed_loop(params, spec.model)
    out = {}
    for axis, i_p in (("horizontal", 0), ("vertical", 2)):
        xs = np.empty((n + 1, N_X))
        xs[0] = _unit(i_p, N_X, s)
        for i in range(n):
            xs[i + 1] = Phi @ xs[i]
        reach, settle, over = _step_metrics(t, xs[:, i_p] / s, spec.settle_band)
        # The controller's own commanded tilt and acceleration along the step (clamp and bounds included).
        X = (xs + hover_state(params)).T
        _, a_cmd, tilt = f.map(n + 1)(X, ca.DM.zeros(N_D, n + 1), ca.repmat(ca.DM(k), 1, n + 1))
        out[axis] = {"reach_time_s": reach, "settle_time_s": settle, "overshoot": over,
                     "peak_tilt_deg": math.degrees(float(ca.mmax(tilt))),
                     "peak_vertical_accel_mps2": float(ca.mmax(ca.fabs(a_cmd[2, :]))),
                     "bandwidth_radps": _bandwidth(A, B[:, i_p], _unit(i_p, N_X, 1.0))}
    Aa, Ba = (np.array(M) for M in attitude_loop(params, spec.model)(k))
    n_a = int(round(2.0 * spec.yaw_settle_time / dt * 2))
    t_a = dt * np.arange(n_a + 1)
    Phi_a = expm(Aa * dt)
    for axis, i in (("roll_pitch", 0), ("yaw", 2)):
        z = np.linalg.solve(Aa, Ba[:, i])  # = -(steady state)
        zs = np.empty((n_a + 1, 9))
        zs[0] = z
        for j in range(n_a):
            zs[j + 1] = Phi_a @ zs[j]
        reach, settle, over = _step_metrics(t_a, -zs[:, i], spec.settle_band)
        out[axis] = {"reach_time_s": reach, "settle_time_s": settle, "overshoot": over,
                     "bandwidth_radps": _bandwidth(Aa, Ba[:, i], _unit(i, 9, 1.0))}
    ev = np.linalg.eigvals(A)
    ev = ev[np.lexsort((ev.imag, ev.real))]
    damping = np.where(np.abs(ev.imag) > 1e-9, -ev.real / np.abs(ev), np.where(ev.real < 0, 1.0, -1.0))
    out["eigenvalues"] = [[float(e.real), float(e.imag)] for e in ev]
    out["min_damping"] = float(damping.min())
    out["bandwidth_separation"] = out["roll_pitch"]["bandwidth_radps"] / out["horizontal"]["bandwidth_radps"]
    return out


def spec_violations(metrics: dict, spec: DesignSpec) -> list[str]:
    """The spec items the metrics miss (empty when all are met); times get 1 ms of grid slack."""
    bad = []
    for axis in ("horizontal", "vertical"):
        m = metrics[axis]
        if m["settle_time_s"] > spec.settle_time + 1e-3:
            bad.append(f"{axis} settle time {m['settle_time_s']:.3f} s > {spec.settle_time} s")
        if m["overshoot"] > spec.max_overshoot + 1e-4:
            bad.append(f"{axis} overshoot {m['overshoot']:.3f} > {spec.max_overshoot}")
    if metrics["horizontal"]["peak_tilt_deg"] > math.degrees(spec.max_peak_tilt) + 1e-3:
        bad.append(f"peak tilt {metrics['horizontal']['peak_tilt_deg']:.2f} deg > "
                   f"{math.degrees(spec.max_peak_tilt):.2f} deg")
    if metrics["vertical"]["peak_vertical_accel_mps2"] > spec.max_vertical_accel + 1e-3:
        bad.append(f"peak vertical acceleration {metrics['vertical']['peak_vertical_accel_mps2']:.2f} m/s^2 > "
                   f"{spec.max_vertical_accel:.2f}")
    if metrics["min_damping"] < spec.min_damping - 1e-4:
        bad.append(f"min damping {metrics['min_damping']:.3f} < {spec.min_damping}")
    if metrics["bandwidth_separation"] < spec.bandwidth_separation - 1e-3:
        bad.append(f"bandwidth separation {metrics['bandwidth_separation']:.2f} < {spec.bandwidth_separation}")
    if metrics["yaw"]["settle_time_s"] > spec.yaw_settle_time + 1e-3:
        bad.append(f"yaw settle time {metrics['yaw']['settle_time_s']:.3f} s > {spec.yaw_settle_time} s")
    for axis in ("roll_pitch", "yaw"):
        if metrics[axis]["overshoot"] > spec.max_overshoot + 1e-4:
            bad.append(f"{axis} attitude overshoot {metrics[axis]['overshoot']:.3f} > {spec.max_overshoot}")
    return bad


# --- public API ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DesignResult:
    """Designed gains, the linear-model metrics they achieve, and how the NLP ended."""

    position_gains: object
    """control.se3.PositionGains (k_x, k_v designed; the rest from spec.model)."""
    attitude_gains: object
    """control.se3.AttitudeGains."""
    metrics: dict
    spec: DesignSpec
    params: QuadrotorParams
    solver: dict

    def to_dict(self) -> dict:
        pg, ag = self.position_gains, self.attitude_gains
        spec = asdict(self.spec)
        return {"position": {"k_x": list(pg.k_x), "k_v": list(pg.k_v), "max_tilt": pg.max_tilt,
                             "max_position_error": pg.max_position_error},
                "attitude": {"k_R": list(ag.k_R), "k_Omega": list(ag.k_Omega)},
                "spec": spec, "params": self.params.to_dict(), "metrics": self.metrics, "solver": self.solver}


def design_gains(params: QuadrotorParams = QuadrotorParams(), spec: DesignSpec = DesignSpec()) -> DesignResult:
    """Solve the gain-design NLP (ipopt) for spec; raise DesignInfeasibleError if the spec cannot be met."""
    from control.se3 import AttitudeGains, PositionGains

    # Damping: the attitude loop's eigenvalues are held in the sector by the log-norm constraint; the position
    # loops' damping enters through the steps: a second-order loop with damping zeta overshoots
    # exp(-pi zeta / sqrt(1 - zeta^2)) (4.6 % at 0.7), so every step's overshoot is bounded by the smaller of
    # that (times 0.9) and max_overshoot. The exact eigenvalue damping of the full 16-state loop is checked after
    # each solve and the bound tightened by 0.8 (at most 4 rounds) until it holds. Deterministic.
    zeta = spec.min_damping
    over = min(spec.max_overshoot, 0.9 * math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta**2)) if zeta < 1 else 1e-3)
    z0 = _initial_guess(params, spec)
    rounds = []
    for _ in range(4):
        nlp, lbg, ubg = _build_nlp(params, spec, over)
        solver = ca.nlpsol("gain_design", "ipopt", nlp, {
            "print_time": False, "error_on_fail": False,
            "ipopt": {"print_level": 0, "sb": "yes", "max_iter": 300, "tol": 1e-10}})
        sol = solver(x0=z0, lbx=_Z_BOUNDS[0], ubx=_Z_BOUNDS[1], lbg=lbg, ubg=ubg)
        stats = solver.stats()
        status = stats["return_status"]
        if not stats["success"]:
            raise DesignInfeasibleError(
                f"gain design failed ({status}, overshoot bound {over:.3f}): the spec cannot be met within the "
                f"gain bounds (settle_time={spec.settle_time} s, max_peak_tilt="
                f"{math.degrees(spec.max_peak_tilt):.1f} deg, max_vertical_accel={spec.max_vertical_accel:.2f} "
                f"m/s^2, yaw_settle_time={spec.yaw_settle_time} s); relax it")
        z = np.array(sol["x"]).ravel()
        k = np.array(_gains_from_z(z)).ravel()
        metrics = linear_metrics(k, params, spec)
        rounds.append({"overshoot_bound": over, "iterations": int(stats["iter_count"]),
                       "min_damping": metrics["min_damping"]})
        if metrics["min_damping"] >= spec.min_damping:
            break
        over, z0 = 0.8 * over, z
    bad = spec_violations(metrics, spec)
    if bad:
        raise DesignInfeasibleError("the solved gains miss the spec: " + "; ".join(bad))
    pg = PositionGains(k_x=tuple(map(float, k[0:3])), k_v=tuple(map(float, k[3:6])), max_tilt=spec.model.max_tilt,
                       max_position_error=spec.model.max_position_error,
                       feedback_derivatives=spec.model.feedback_derivatives)
    ag = AttitudeGains(k_R=tuple(map(float, k[6:9])), k_Omega=tuple(map(float, k[9:12])))
    return DesignResult(pg, ag, metrics, spec, params,
                        {"status": status, "iterations": sum(r["iterations"] for r in rounds),
                         "objective": float(sol["f"]), "rounds": rounds})


def print_design(result: DesignResult) -> str:
    """A readable text block of the gains and metrics (also printed)."""
    pg, ag, m, s = result.position_gains, result.attitude_gains, result.metrics, result.spec
    f3 = lambda v: "(" + ", ".join(f"{x:.4g}" for x in v) + ")"  # noqa: E731
    lines = [
        f"gain design ({result.solver['status']}, {result.solver['iterations']} iterations, "
        f"actuator lag {s.model.time_constant * 1e3:.1f} ms)",
        f"  k_x     = {f3(pg.k_x)} N/m        k_v     = {f3(pg.k_v)} N s/m",
        f"  k_R     = {f3(ag.k_R)} N m/rad    k_Omega = {f3(ag.k_Omega)} N m s/rad",
        f"  max_position_error = {pg.max_position_error} m, max_tilt = {math.degrees(pg.max_tilt):.1f} deg",
        f"  {'step':<11}{'reach':>8}{'settle':>8}{'overshoot':>11}{'-3dB':>9}   spec: settle <= {s.settle_time} s, "
        f"overshoot <= {s.max_overshoot:.0%}",
    ]
    for axis in ("horizontal", "vertical", "roll_pitch", "yaw"):
        a = m[axis]
        lines.append(f"  {axis:<11}{a['reach_time_s']:>7.3f}s{a['settle_time_s']:>7.3f}s{a['overshoot']:>10.1%}"
                     f"{a['bandwidth_radps']:>7.2f}/s")
    lines += [
        f"  peak commanded tilt {m['horizontal']['peak_tilt_deg']:.1f} deg (<= {math.degrees(s.max_peak_tilt):.1f}), "
        f"peak vertical accel {m['vertical']['peak_vertical_accel_mps2']:.2f} m/s^2 (<= {s.max_vertical_accel:.2f})",
        f"  min damping {m['min_damping']:.3f} (>= {s.min_damping}), bandwidth separation "
        f"{m['bandwidth_separation']:.1f}x (>= {s.bandwidth_separation})",
        "  eigenvalues: " + ", ".join(f"{re:.2f}{im:+.2f}j" for re, im in m["eigenvalues"]),
    ]
    text = "\n".join(lines)
    print(text)
    return text


def load_default_gains() -> dict:
    """The shipped design (control/default_gains.json): {"position": {...}, "attitude": {...}, "spec", ...}."""
    return json.loads(resources.files("control").joinpath(GAINS_FILE).read_text())


def write_default_gains(result: DesignResult, path=None) -> None:
    """Write result.to_dict() as JSON (default: control/default_gains.json next to this module)."""
    from pathlib import Path

    path = Path(__file__).with_name(GAINS_FILE) if path is None else Path(path)
    path.write_text(json.dumps(result.to_dict(), indent=2) + "\n")


if __name__ == "__main__":
    res = design_gains()
    print_design(res)
    write_default_gains(res)
