"""The 200 Hz preintegration front: propagation accuracy against the simulator, re-anchoring, bad input."""
import numpy as np
import pytest

from control import so3
from estimator.front import FrontError, FrontOptions, PreintegrationFront
from estimator.types import ImuSample, NavEstimate
from phonepilot.config import FlightConfig
from phonepilot.experiments import build_mission
from phonepilot.runner import LockstepFlight
from sim.imu import ImuOptions
from sim.world import build_room


@pytest.fixture(scope="module")
def flight():
    """12 s of the 2.3 m/s figure-8 (take-off and the start of the 8) with an ideal phone IMU."""
    mission = build_mission(FlightConfig(experiment="figure8", speed=2.3))
    f = LockstepFlight(mission, 0, room_builder=lambda c, s: build_room(c, "grasp_lab", s),
                       phone_imu=ImuOptions.ideal())
    try:
        return f.run(duration=12.0).log
    finally:
        f.close()


def truth_at(L, k):
    return NavEstimate(float(L["t"][k]), so3.quat_to_rot(L["q_wxyz"][k]), L["p_w"][k], L["v_w"][k])


def samples(L):
    return [ImuSample(float(t), a, g) for t, a, g in zip(L["t"], L["imu_accel_b"], L["imu_gyro_b"])]


def test_propagation_from_a_delayed_anchor_follows_the_truth(flight):
    """Anchors every 33 ms at the truth of 50 ms earlier (a VIO latency): the front's state now stays within
    millimetres of the truth through a 30-degree-tilt figure-8."""
    L = flight
    front = PreintegrationFront()
    errs, ang = [], []
    imu = samples(L)
    anchor_every, delay = 7, 10  # samples (35 ms, 50 ms)
    for k, s in enumerate(imu):
        out = front.add_imu(s)
        if k >= delay and k % anchor_every == 0:
            out = front.set_anchor(truth_at(L, k - delay))
        if out is not None and L["t"][k] > 10.0:
            errs.append(np.linalg.norm(out.p_w - L["p_w"][k]))
            ang.append(so3.angle_between(out.R_wb, so3.quat_to_rot(L["q_wxyz"][k])))
    assert len(errs) > 300
    # 0.26 mm measured: pybullet's semi-implicit Euler moves the position with end-of-step velocities, which
    # exact preintegration of the mean acceleration cannot know
    assert max(errs) < 5e-4 and np.degrees(max(ang)) < 1e-3, (max(errs), np.degrees(max(ang)))


def test_the_state_before_an_anchor_is_none_and_samples_must_increase(flight):
    L = flight
    front = PreintegrationFront()
    imu = samples(L)
    assert front.add_imu(imu[0]) is None
    with pytest.raises(FrontError, match="not after"):
        front.add_imu(imu[0])  # duplicate
    front.add_imu(imu[1])
    front.set_anchor(truth_at(L, 1))
    before = front.state()
    with pytest.raises(FrontError, match="non-finite"):
        front.add_imu(ImuSample(imu[2].t, np.array([np.nan, 0, 0]), imu[2].gyro_b))
    with pytest.raises(FrontError, match="ahead of the latest"):
        front.set_anchor(truth_at(L, 50))
    after = front.state()
    assert after.t == before.t and np.array_equal(after.p_w, before.p_w)  # refused input changed nothing
    assert front.add_imu(imu[2]) is not None


def test_reanchoring_on_the_same_state_changes_nothing(flight):
    L = flight
    front = PreintegrationFront()
    imu = samples(L)
    for s in imu[:400]:
        front.add_imu(s)
    front.set_anchor(truth_at(L, 380))
    a = front.state()
    b = front.set_anchor(truth_at(L, 380))
    assert np.allclose(a.p_w, b.p_w, atol=1e-12) and np.allclose(a.R_wb, b.R_wb, atol=1e-12)
