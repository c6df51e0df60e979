"""The position loop's integral term: it removes the offset a constant force error leaves, stays stable, and does
not wind up on raw setpoint steps."""
from dataclasses import replace

import numpy as np

from control.flat import FlatOutput
from control.params import QuadrotorParams
from control.se3 import PositionController, PositionGains

P = QuadrotorParams()


def _hover_with_force_error(gains: PositionGains, f_err: np.ndarray, seconds: float = 30.0) -> np.ndarray:
    """A point mass flown by the position loop, the realised force off by f_err [N] (as a tilt error of the
    attitude the autopilot flies on would make it); returns the position error at the end [m]."""
    c = PositionController(P, gains)
    d = FlatOutput(p_w=np.array([0.0, 0.0, -1.0]))
    p, v, dt = d.p_w.copy(), np.zeros(3), 0.005
    for k in range(int(seconds / dt)):
        cmd = c.compute(p, v, np.eye(3), d, t=k * dt)
        a = cmd.acc_cmd_w + f_err / P.mass
        v = v + a * dt
        p = p + v * dt
    return p - d.p_w


def test_a_constant_force_error_leaves_no_offset_with_the_integral_and_f_over_k_without():
    f_err = np.array([0.1, -0.08, 0.2])  # about a 0.8 degree tilt error and 2.7 % of the weight
    g = PositionGains()
    e_i = _hover_with_force_error(g, f_err)
    e_p = _hover_with_force_error(replace(g, k_i=(0.0, 0.0, 0.0)), f_err)
    assert np.allclose(e_p, f_err / np.array(g.k_x), rtol=0.02)  # P-D: the offset F/k_x
    assert np.all(np.abs(e_i) < 1e-3 * np.abs(e_p) + 1e-6)


def test_the_default_gains_are_stable_with_margin():
    """m s^3 + k_v s^2 + k_x s + k_i (per axis): Routh-Hurwitz k_v k_x > m k_i, and every root well left."""
    g = PositionGains()
    for kx, kv, ki in zip(g.k_x, g.k_v, g.k_i):
        assert kv * kx > 3.0 * P.mass * ki
        roots = np.roots([P.mass, kv, kx, ki])
        assert np.all(roots.real < -0.3)


def test_no_integration_outside_the_zone_nor_without_time():
    c = PositionController(P)
    d = FlatOutput(p_w=np.array([1.0, 0.0, -1.0]))  # a raw 1 m step in x
    for k in range(400):
        c.compute(np.array([0.0, 0.0, -1.0]), np.zeros(3), np.eye(3), d, t=0.005 * k)
    assert c.f_int[0] == 0.0
    c2 = PositionController(P)
    for _ in range(10):
        c2.compute(np.array([0.05, 0.0, -1.0]), np.zeros(3), np.eye(3), d)  # no t: no integration
    assert not c2.f_int.any()


def test_the_integral_is_bounded_and_restarts_after_a_gap():
    g = PositionGains()
    c = PositionController(P, g)
    d = FlatOutput(p_w=np.array([0.0, 0.0, -1.0]))
    p = np.array([0.09, -0.09, -1.0])  # inside the zone, held there
    for k in range(20000):
        c.compute(p, np.zeros(3), np.eye(3), d, t=0.005 * k)
    assert np.allclose(np.abs(c.f_int[:2]), g.integral_limit)
    c.compute(p, np.zeros(3), np.eye(3), d, t=0.005 * 20000 + 1.0)  # 1 s later: a new flight
    assert not c.f_int.any()


def test_the_feedback_derivative_includes_the_integral_rate():
    """Omega_c follows the commanded attitude's derivative with the integral running (finite difference)."""
    c = PositionController(P)
    d = FlatOutput(p_w=np.array([0.0, 0.0, -1.0]))
    p, v, dt = np.array([0.05, -0.03, -0.98]), np.zeros(3), 0.005
    for k in range(200):
        c.compute(p, v, np.eye(3), d, np.zeros(3), t=k * dt)
    cmd0 = c.compute(p, v, np.eye(3), d, np.zeros(3), t=200 * dt)
    cmd1 = c.compute(p, v, np.eye(3), d, np.zeros(3), t=201 * dt)
    dR = cmd0.R_c.T @ (cmd1.R_c - cmd0.R_c) / dt
    w_fd = np.array([dR[2, 1], dR[0, 2], dR[1, 0]])
    assert np.allclose(w_fd, cmd0.omega_c, atol=2e-4)
    assert np.linalg.norm(cmd0.omega_c) > 1e-3  # only the integral moves the command here: a real check
