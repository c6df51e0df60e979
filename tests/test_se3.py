import math

import numpy as np
import pybullet as pb

from bridge.attitude_link import send_attitude_target, send_external_pose
from bridge.codec import MavEndpoint
from bridge.pipe import pipe_pair
from control import so3
from control.flat import FlatOutput
from control.params import QuadrotorParams
from control.se3 import PositionController, attitude_from_force
from sim.autopilot import Autopilot
from sim.vehicle import Vehicle, new_physics_client

P = QuadrotorParams()


def smooth_force(t):
    m = P.mass
    F = m * np.array([math.sin(t), 0.5 * math.cos(2 * t), -9.81 + 0.3 * math.sin(3 * t)])
    dF = m * np.array([math.cos(t), -math.sin(2 * t), 0.9 * math.cos(3 * t)])
    ddF = m * np.array([-math.sin(t), -2 * math.cos(2 * t), -2.7 * math.sin(3 * t)])
    yaw = (0.3 * t * t, 0.6 * t, 0.6)
    return F, dF, ddF, yaw


def test_feedforward_rates_are_the_derivatives_of_the_commanded_attitude():
    h = 1e-5
    for t in (0.1, 0.7, 2.3):
        F, dF, ddF, yaw = smooth_force(t)
        R, w, dw = attitude_from_force(F, dF, ddF, *yaw)
        Rp, wp, _ = attitude_from_force(*smooth_force(t + h)[:3], *smooth_force(t + h)[3])
        Rm, wm, _ = attitude_from_force(*smooth_force(t - h)[:3], *smooth_force(t - h)[3])
        assert np.allclose(so3.vee(R.T @ (Rp - Rm) / (2 * h)), w, atol=1e-6)
        assert np.allclose((wp - wm) / (2 * h), dw, atol=1e-5)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.allclose(-R[:, 2], F / np.linalg.norm(F))  # thrust along -b3


def test_hover_command_is_level_with_weight_thrust():
    c = PositionController(P)
    d = FlatOutput(p_w=np.array([0.0, 0.0, -1.0]), yaw=0.4)
    cmd = c.compute(d.p_w, np.zeros(3), so3.from_euler_zyx(0, 0, 0.4), d)
    assert np.isclose(cmd.thrust, P.weight)
    assert so3.angle_between(cmd.R_c, so3.from_euler_zyx(0, 0, 0.4)) < 1e-12
    assert np.allclose(cmd.omega_c, 0) and np.allclose(cmd.omega_dot_c, 0)


def test_commanded_tilt_is_bounded_for_a_large_error():
    c = PositionController(P)
    d = FlatOutput(p_w=np.array([5.0, 0.0, -1.0]))
    cmd = c.compute(np.array([0.0, 0.0, -1.0]), np.zeros(3), np.eye(3), d)
    assert so3.tilt(cmd.R_c) <= c.gains.max_tilt + 1e-9
    assert cmd.R_c[0, 2] < 0  # b3 (down) leans backward: the thrust (-b3) points toward +x


def test_attitude_loop_recovers_from_170_degrees():
    """The almost-global property: from 170 deg of attitude error the loop returns to the command."""
    client = new_physics_client()
    try:
        R0 = so3.exp(math.radians(170.0) * np.array([1.0, 1.0, 0.0]) / math.sqrt(2))
        veh = Vehicle(client, P, p0_w=(0.0, 0.0, -100.0))
        veh.reset((0.0, 0.0, -100.0), R0)
        a, b = pipe_pair()
        ap = Autopilot(P, b, np.random.default_rng(0), R0_wb=R0)
        phone = MavEndpoint(a, 1, 191)
        errors = []
        state = veh.state
        for k in range(3000):  # 3 s at 1 kHz
            t = k * 1e-3
            if k % 5 == 0:
                send_attitude_target(phone, t, [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.5)
                send_external_pose(phone, t, so3.rot_to_quat(state.R_wb), state.p_w)
                errors.append(math.degrees(so3.angle_between(state.R_wb, np.eye(3))))
            if k % 2 == 0:
                veh.command_motors(ap.step(t, state.specific_force_b, state.omega_b))
            veh.apply_forces()
            pb.stepSimulation(physicsClientId=client)
            state = veh.after_step()
        assert errors[0] > 169.0
        assert max(errors[-40:]) < 2.0  # settled within 2 deg for the last 0.2 s
        first_below_10 = next(i for i, e in enumerate(errors) if e < 10.0)
        assert first_below_10 * 5e-3 < 2.0  # under 10 deg within 2 s
    finally:
        pb.disconnect(client)
