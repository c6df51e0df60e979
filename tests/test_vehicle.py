"""The simulated rigid body obeys eq. (1) at the NED interface; motors obey their lag and limits."""
import math

import numpy as np
import pytest

from control import so3
from control.params import GRAVITY, QuadrotorParams
from sim.motors import Motors
from sim.vehicle import Vehicle, close_physics_client, new_physics_client

P = QuadrotorParams()


@pytest.fixture
def client():
    c = new_physics_client()
    yield c
    close_physics_client(c)


def fly_steps(veh, n, u):
    veh.command_motors(u)
    for _ in range(n):
        s = veh.step(True)
    return s


def test_free_fall_reads_zero_specific_force(client):
    veh = Vehicle(client, P, p0_w=(0, 0, -50.0), motor_lag=False)
    s = fly_steps(veh, 100, np.zeros(4))
    assert np.allclose(s.a_w, [0, 0, GRAVITY], atol=1e-6)
    assert np.allclose(s.specific_force_b, 0.0, atol=1e-6)


def test_thrust_accelerates_along_minus_b3_as_eq1(client):
    R0 = so3.from_euler_zyx(0.3, -0.2, 1.0)
    veh = Vehicle(client, P, p0_w=(0, 0, -50.0), motor_lag=False)
    veh.reset((0, 0, -50.0), R0)
    f = np.full(4, 2.0)  # equal forces: no moment
    s = fly_steps(veh, 50, f)
    tau = f.sum()
    expected = -R0[:, 2] * tau / P.mass + np.array([0, 0, GRAVITY])
    assert np.allclose(s.a_w, expected, atol=1e-4)
    assert np.allclose(s.specific_force_b, [0, 0, -tau / P.mass], atol=1e-4)
    assert so3.angle_between(s.R_wb, R0) < 1e-9


def test_moments_follow_eq2_signs_and_euler_equation(client):
    veh = Vehicle(client, P, p0_w=(0, 0, -50.0), motor_lag=False)
    base = P.weight / 4
    # more thrust on motor 4 (left) rolls right: positive roll about b1 (FRD), M1 = d (f4 - f2)
    s = fly_steps(veh, 20, np.array([base, base, base, base + 0.2]))
    M = np.array([P.arm_length * 0.2, 0.0, P.yaw_coefficient * 0.2])
    # Euler's equation J dw/dt = M - w x J w, integrated finely for the same 20 ms
    J = np.array(P.inertia)
    w = np.zeros(3)
    for _ in range(2000):
        w = w + 1e-5 * (M - np.cross(w, J * w)) / J
    assert np.allclose(s.omega_b, w, rtol=1e-3, atol=1e-6)  # the gyroscopic cross term is ~5e-6 rad/s here
    assert s.omega_b[0] > 0 and s.omega_b[2] > 0


def test_linear_drag_decays_velocity_at_rate_c_over_m(client):
    p = QuadrotorParams(linear_drag=(0.3, 0.3, 0.3))
    veh = Vehicle(client, p, p0_w=(0, 0, -80.0), motor_lag=False)
    veh.reset((0, 0, -80.0), np.eye(3), v_w=(2.0, 0.0, 0.0))
    s = fly_steps(veh, 1000, np.zeros(4))
    assert np.isclose(s.v_w[0], 2.0 * math.exp(-0.3 / p.mass * 1.0), rtol=2e-3)


def test_motor_lag_is_first_order_and_limited():
    m = Motors(0.03, 0.0, 3.68, 1e-3)
    m.command([10.0, 1.0, -5.0, 2.0])
    for _ in range(30):  # one time constant
        f = m.step()
    assert np.isclose(f[1], 1.0 * (1 - math.exp(-1.0)), rtol=1e-9)
    assert np.isclose(f[0], 3.68 * (1 - math.exp(-1.0)), rtol=1e-9)  # clipped at the limit
    assert f[2] == 0.0
