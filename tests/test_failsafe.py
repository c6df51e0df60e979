"""The divergence failsafe: its health checks, the hold-then-land mission, and closed-loop flights on the
smoother in which the camera goes blind (1 s: ridden out; for good: the vehicle holds, lands, the run says why)."""
from __future__ import annotations

from functools import partial

import numpy as np
import pytest

from control.planner import MissionOptions
from phonepilot.config import FlightConfig
from phonepilot.estimators import SmootherStateSource
from phonepilot.experiments import GROUND_Z, build_mission
from phonepilot.failsafe import DivergenceMonitor, hold_and_land
from phonepilot.runner import PHASES, LockstepFlight
from sim.camera import CameraModel
from sim.camera_sources import LandmarkSource
from sim.world import build_room


def test_monitor_rides_out_a_short_blackout_and_latches_a_long_one():
    m = DivergenceMonitor(0.0)
    p, v = np.zeros(3), np.zeros(3)
    m.on_keyframe(1.0, 30, 0, None)
    assert m.check(2.4, p, v) is None  # 1.4 s blind
    m.on_keyframe(2.5, 30, 0, None)
    assert m.check(3.9, p, v) is None
    m.on_keyframe(3.0, 2, 0, None)  # a keyframe that sees too little does not count
    assert "no keyframe" in m.check(4.1, p, v)
    m.on_keyframe(4.2, 30, 0, None)
    assert "no keyframe" in m.check(4.3, p, v)  # latched


@pytest.mark.parametrize("bad, words", [
    ({"p": np.array([0.0, np.nan, 0.0])}, "non-finite"),
    ({"v": np.array([9.0, 0.0, 0.0])}, "speed"),
    ({"cov": np.diag([1e-6] * 3 + [0.16, 1e-4, 1e-4] + [1e-4] * 3)}, "uncertainty"),
    ({"resets": 3}, "reset 3 times"),
])
def test_monitor_checks(bad, words):
    m = DivergenceMonitor(0.0)
    m.on_keyframe(0.1, 30, bad.get("resets", 0), bad.get("cov"))
    assert words in (m.check(0.2, bad.get("p", np.zeros(3)), bad.get("v", np.zeros(3))) or "")
    healthy = DivergenceMonitor(0.0)
    healthy.on_keyframe(0.1, 30, 2, np.eye(9) * 0.01)  # 0.1 m sigma, two resets: fine
    assert healthy.check(0.2, np.zeros(3), np.ones(3)) is None


@pytest.mark.parametrize("altitude", [1.0, 0.2])
def test_hold_and_land_holds_then_reaches_the_floor_slowly(altitude):
    o = MissionOptions(ground_z=GROUND_Z)
    p = np.array([0.5, -0.3, GROUND_Z - altitude])
    m = hold_and_land(20.0, p, np.eye(3), o)
    assert m.phase_at(20.5) == "hover" and np.allclose(m.sample(20.5).p_w, p)
    ts = np.linspace(20.0, m.duration, 2000)
    z = np.array([m.sample(t).p_w[2] for t in ts])
    vz = np.array([m.sample(t).v_w[2] for t in ts])
    assert z[-1] == pytest.approx(GROUND_Z, abs=1e-6) and np.all(np.diff(z) >= -1e-9)  # only down
    assert vz[-1] <= o.touchdown_speed + 1e-9 and m.phase_at(m.duration + 0.1) == "done"
    assert np.allclose([m.sample(t).p_w[:2] for t in ts], p[:2])  # straight below


class _BlindCamera(LandmarkSource):
    """The landmark camera, delivering no frame captured within [t0, t1)."""

    def __init__(self, *a, blind: tuple[float, float], **kw):
        super().__init__(*a, **kw)
        self.blind = blind

    def deliver(self, t):
        return [f for f in super().deliver(t) if not self.blind[0] <= f.t_capture < self.blind[1]]


def _fly(blind: tuple[float, float], duration: float):
    model = CameraModel()
    mission = build_mission(FlightConfig(experiment="figure8", speed=0.9))
    flight = LockstepFlight(
        mission, 0, room_builder=lambda c, s: build_room(c, "grasp_lab", s),
        camera_factory=lambda c, room, s: _BlindCamera(room, model, 7, blind=blind),
        state_source_factory=partial(SmootherStateSource, camera_model=model,
                                     start_time=mission.phase_window("takeoff")[0]))
    try:
        return flight.run(duration=duration)
    finally:
        flight.close()


def test_a_one_second_blackout_is_ridden_out():
    r = _fly((12.0, 13.0), 16.0)
    assert not r.crashed and r.failsafe == ""
    err = np.linalg.norm(r.log["p_est"] - r.log["p_w"], axis=1)
    assert err[r.log["t"] > 13.5].max() < 0.05  # re-joined its map


def test_a_camera_that_dies_makes_the_vehicle_hold_and_land():
    r = _fly((12.0, 1e9), 22.0)
    assert not r.crashed and not r.completed
    assert r.failsafe.startswith("no keyframe with 5 or more feature tracks")
    t_fail = float(r.failsafe.rsplit("t = ", 1)[1].split(" s")[0])
    assert 13.3 < t_fail < 13.55  # 1.5 s after the last keyframe (one per 1/6 s) before the blackout
    L = r.log
    assert PHASES[L["phase"][-1]] == "done" and L["thrust"][-1] == 0.0  # landed, motors off
    assert L["p_w"][-1, 2] == pytest.approx(GROUND_Z, abs=0.02)
    assert np.abs(L["v_w"][L["t"] > t_fail, 2]).max() < 1.0  # a slow descent, not a fall


def test_static_initialisation_takes_tilt_from_gravity_and_yaw_from_the_pad():
    """On the pad the estimator's own roll and pitch come from the accelerometer, the yaw is the pad's; of the
    accelerometer bias only the part along gravity is known at rest (the rest reads as a tilt); the gyro bias is
    the mean rate."""
    from control import so3
    from estimator.types import ImuSample, NavEstimate
    from phonepilot.estimators import SmootherStateSource
    from sim.camera import CameraModel
    R_true = so3.from_euler_zyx(0.03, -0.02, 0.7)
    b_a = np.array([0.03, -0.02, 0.06])
    f_b = R_true.T @ np.array([0.0, 0.0, -9.81]) + b_a
    b_g = np.array([0.004, -0.003, 0.002])
    pad = NavEstimate(0.0, so3.from_euler_zyx(0.0, 0.0, 0.7), np.array([0.5, -0.2, -0.1]), np.zeros(3))
    src = SmootherStateSource(pad, CameraModel(), start_time=1.0)
    for k in range(201):
        src.on_imu(ImuSample(k / 200, f_b, b_g))
    init = src._initial
    roll, pitch, yaw = so3.euler_zyx(init.R_wb)
    assert yaw == pytest.approx(0.7, abs=1e-12)
    # the bias across gravity tilts the estimate by about |b_perp| / g; along gravity it is measured
    up = f_b / np.linalg.norm(f_b)
    b_perp = b_a - up * (up @ b_a)
    assert (roll, pitch) == pytest.approx((0.03, -0.02), abs=1.5 * np.linalg.norm(b_perp) / 9.81)
    assert abs(roll - 0.03) + abs(pitch + 0.02) > 1e-3  # ... and does tilt it
    np.testing.assert_allclose(init.b_a, up * (up @ b_a), atol=2e-4)
    np.testing.assert_allclose(init.R_wb.T @ np.array([0.0, 0.0, -9.81]) + init.b_a, f_b, atol=1e-9)
    np.testing.assert_allclose(init.b_g, b_g, atol=1e-12)
    np.testing.assert_allclose(init.p_w, pad.p_w)
    assert src.smoother.initialized
