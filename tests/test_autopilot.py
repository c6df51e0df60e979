"""The simulated autopilot: arming, failsafe, stale and repeated packets, delayed-pose fusion."""
import math

import numpy as np

from bridge.attitude_link import send_attitude_target, send_external_pose
from bridge.codec import MavEndpoint
from bridge.pipe import pipe_pair
from control import so3
from control.params import QuadrotorParams
from sim.attitude_estimator import AttitudeEstimator, AttitudeEstimatorOptions
from sim.autopilot import Autopilot
from sim.imu import ImuOptions

P = QuadrotorParams()
HOVER_F = np.array([0.0, 0.0, -9.81])


def make():
    a, b = pipe_pair()
    from sim.autopilot import AutopilotOptions
    ap = Autopilot(P, b, np.random.default_rng(0), AutopilotOptions(imu=ImuOptions.ideal(500.0)))
    return ap, MavEndpoint(a, 1, 191)


def run(ap, t0, t1, phone=None, thrust=None):
    out = None
    for k in range(int(round(t0 * 500)), int(round(t1 * 500))):
        t = k / 500
        if phone is not None and k % 5 == 0 and thrust is not None:
            send_attitude_target(phone, t, [1, 0, 0, 0], [0, 0, 0], thrust)
        out = ap.step(t, HOVER_F, np.zeros(3))
    return out


def test_motors_stay_off_until_a_positive_thrust_arrives_and_stop_on_zero():
    ap, phone = make()
    assert run(ap, 0.0, 0.5) == [0.0] * 4
    f = run(ap, 0.5, 1.0, phone, 0.5)
    assert ap.armed and sum(f) > 0.4 * P.thrust_max
    f = run(ap, 1.0, 1.1, phone, 0.0)
    assert ap.armed and max(f) <= P.motor_force_min + 1e-9  # a short zero-thrust demand idles the motors
    f = run(ap, 1.1, 1.4, phone, 0.0)
    assert not ap.armed and f == [0.0] * 4  # held for 0.25 s: disarmed


def test_link_loss_in_flight_gives_the_failsafe_but_not_after_landing():
    ap, phone = make()
    run(ap, 0.0, 0.5, phone, 0.5)
    run(ap, 0.5, 1.2)  # silence for 0.7 s while flying
    assert ap.failsafe and ap.armed
    ap2, phone2 = make()
    run(ap2, 0.0, 0.5, phone2, 0.5)
    run(ap2, 0.5, 0.9, phone2, 0.0)  # landed: thrust 0 for 0.4 s disarms
    f = run(ap2, 0.9, 2.0)  # then the link goes quiet
    assert not ap2.failsafe and f == [0.0] * 4


def test_one_zero_thrust_packet_in_flight_then_silence_still_gets_the_failsafe():
    ap, phone = make()
    run(ap, 0.0, 0.5, phone, 0.5)
    send_attitude_target(phone, 0.5, [1, 0, 0, 0], [0, 0, 0], 0.0)
    f = run(ap, 0.5, 1.3)
    assert ap.armed and ap.failsafe and sum(f) > 0.5 * P.weight


def test_a_restarted_sender_is_accepted():
    ap, phone = make()
    run(ap, 0.0, 3.0, phone, 0.5)
    send_attitude_target(phone, 0.01, [1, 0, 0, 0], [0, 0, 0], 0.3)  # its clock restarted
    ap.step(3.0, HOVER_F, np.zeros(3))
    assert math.isclose(ap.setpoint.thrust_norm, 0.3, rel_tol=1e-6)


def test_old_or_out_of_order_poses_are_dropped():
    est = AttitudeEstimator(AttitudeEstimatorOptions(), 2e-3)
    for k in range(100):
        est.propagate(k * 2e-3, np.zeros(3), HOVER_F)
    off = so3.exp(np.array([0.0, 0.0, 0.3]))
    assert est.fuse_external(0.19, np.eye(3), 0.2)
    assert not est.fuse_external(0.18, off, 0.2)  # older than the last one fused
    assert not est.fuse_external(0.05, off, 0.2)  # older than the history
    assert so3.angle_between(est.R_wb, np.eye(3)) < 1e-9


def test_a_late_or_repeated_setpoint_does_not_replace_a_newer_one():
    ap, phone = make()
    send_attitude_target(phone, 0.010, [1, 0, 0, 0], [0, 0, 0], 0.6)
    send_attitude_target(phone, 0.005, [1, 0, 0, 0], [0, 0, 0], 0.2)  # older, arrives later
    ap.step(0.010, HOVER_F, np.zeros(3))
    assert math.isclose(ap.setpoint.thrust_norm, 0.6, rel_tol=1e-6)


def test_a_delayed_pose_is_compared_with_the_estimate_of_its_time():
    """Spinning at 2 rad/s, a correct pose 20 ms old must not pull the estimate back by 40 mrad."""
    dt = 2e-3
    est = AttitudeEstimator(AttitudeEstimatorOptions(), dt)
    w = np.array([0.0, 0.0, 2.0])
    truth = {}
    R = np.eye(3)
    for k in range(200):
        t = k * dt
        est.propagate(t, w, HOVER_F)
        R = R @ so3.exp(w * dt)
        truth[round(t + dt, 6)] = R
    t_now = 200 * dt
    assert est.fuse_external(t_now - 0.020, truth[round(t_now - 0.020, 6)], t_now)
    assert so3.angle_between(est.R_wb, truth[round(t_now, 6)]) < 1e-6


def test_a_stream_of_late_poses_converges_and_stays_a_rotation():
    """Poses at 50 Hz, each 0-50 ms old on arrival (latency plus jitter, as over a lossy radio link): the estimate
    started 0.6 deg off converges to the truth and stays orthonormal for 10 s (before, 20 ms-old poses made it
    lose orthogonality tenfold every 20 ms and diverge within a second)."""
    dt = 2e-3
    rng = np.random.default_rng(4)
    for latency, jitter in [(0.02, 0.0), (0.02, 0.03), (0.05, 0.0)]:
        est = AttitudeEstimator(AttitudeEstimatorOptions(), dt, so3.exp(np.array([0.01, -0.005, 0.0])))
        queue = []
        for k in range(5000):
            t = k * dt
            est.propagate(t, np.zeros(3), HOVER_F, use_accel=False)
            if k % 10 == 0:
                queue.append((t + latency + rng.uniform(0.0, jitter), t))
            for due, tm in [q for q in queue if q[0] <= t]:
                queue.remove((due, tm))
                est.fuse_external(tm, np.eye(3), t)
            assert np.abs(est.R_wb.T @ est.R_wb - np.eye(3)).max() < 1e-9, (latency, jitter, t)
        assert so3.angle_between(est.R_wb, np.eye(3)) < 1e-3, (latency, jitter)  # from 11 mrad
