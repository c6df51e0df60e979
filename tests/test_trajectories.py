"""control.trajectories and control.planner: the paper's missions, phases, room margins, limits."""
from __future__ import annotations

import math

import numpy as np
import pytest

from control import trajectories as tj
from control.minsnap import TrajectoryError, trajectory_maxima
from control.planner import PHASES, Hold, MissionBuilder, MissionOptions, StepSequence

G = 9.81
SPEEDS = (0.5, 0.9, 1.8, 2.3)


@pytest.fixture(scope="module")
def eights():
    return {v: tj.figure8(v) for v in SPEEDS}


def _dense(mission, n=20_000):
    return mission.sample_many(np.linspace(0.0, mission.duration, n))


def _in_room(P_w, margin=0.5):
    return (np.all(np.abs(P_w[:, 0]) <= 2.5 - margin) and np.all(np.abs(P_w[:, 1]) <= 2.0 - margin)
            and np.all(-P_w[:, 2] <= 5.0 - margin) and np.all(P_w[:, 2] <= 1e-9))


@pytest.mark.parametrize("v", SPEEDS)
def test_figure8_peak_speed_is_exact_and_limits_hold(eights, v):
    m = eights[v]
    track = m.polynomials(("track",))[0][1]
    mx = trajectory_maxima(track)
    assert mx["speed"] == pytest.approx(v, rel=1e-6)
    assert mx["acc"] <= tj.FIG8_LIMITS_ACC and mx["tilt"] <= tj.FIG8_LIMITS_TILT
    t0, t1 = m.phase_window("track")
    S = m.sample_many(np.linspace(t0, t1, 10_000))
    assert np.linalg.norm(S.v_w, axis=1).max() <= v * (1 + 1e-9)
    assert m.metadata["peak_speed_mps"] == pytest.approx(v, rel=1e-6)


def test_figure8_tilt_near_30_deg_at_2p3(eights):
    assert 27.0 <= eights[2.3].metadata["peak_tilt_deg"] <= 33.0


def test_figure8_geometry_is_the_same_at_every_speed(eights):
    ref = None
    for v in SPEEDS:
        track = eights[v].polynomials(("track",))[0][1]
        P = track.sample_many(np.linspace(0, 1, 500) * track.duration).p_w
        if ref is None:
            ref = P
        assert np.max(np.abs(P - ref)) < 1e-6


def test_figure8_altitudes_and_climb_without_hover(eights):
    m = eights[0.9]
    track = m.polynomials(("track",))[0][1]
    kt = track.knot_times
    P = np.array([track.sample(t).p_w for t in kt])
    assert np.allclose(P[:9, 2], -0.7) and np.allclose(P[12:, 2], -1.2)
    inner = track.sample_many(np.linspace(0.02, 0.98, 2000) * track.duration)
    assert np.linalg.norm(inner.v_w, axis=1).min() > 0.05  # never stops during the 8s and the climb
    assert _in_room(track.sample_many(np.linspace(0, track.duration, 5000)).p_w)


def test_figure8_takeoff_window_and_phases(eights):
    m = eights[2.3]
    names = [p[0] for p in m.phases]
    assert names == ["ground", "takeoff", "hover", "track", "hover", "land"]
    assert m.phase_window("takeoff") == pytest.approx((3.0, 7.0))
    assert m.phase_window("track")[0] == pytest.approx(10.0)
    assert m.phase_at(-1.0) == "ground" and m.phase_at(m.duration + 1) == "done"
    assert m.phase_at(5.0) == "takeoff" and m.phase_at(20.0) == "track"
    assert m.sample(0.0).p_w[2] == 0.0 and m.sample(m.duration).p_w[2] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("bad", [0.0, -1.0, 3.01, math.nan, math.inf, "fast"])
def test_figure8_bad_speed(bad):
    with pytest.raises(TrajectoryError, match="max_speed"):
        tj.figure8(bad)


@pytest.mark.parametrize("name", ["step", "figure8", "ces"])
def test_missions_are_continuous_and_stay_in_the_room(name, eights):
    m = eights[2.3] if name == "figure8" else tj.make(name)
    S = _dense(m)
    assert _in_room(S.p_w)
    # position continuity everywhere except the step jumps of the step test
    jumps = np.linalg.norm(np.diff(S.p_w, axis=0), axis=1)
    big = np.flatnonzero(jumps > 0.01)
    if name == "step":
        assert len(big) == 3 and np.allclose(jumps[big], 1.0, atol=1e-9)
    else:
        assert len(big) == 0
    assert set(p[0] for p in m.phases) <= set(PHASES)
    assert m.phases[0][1] == 0.0 and m.phases[-1][2] == pytest.approx(m.duration)
    for (a, _, e), (b, s, _) in zip(m.phases, m.phases[1:]):
        assert e == pytest.approx(s) and a != b


def test_step_setpoints_are_raw_jumps():
    m = tj.step()
    t0, t1 = m.phase_window("track")
    assert t1 - t0 == pytest.approx(33.0)
    p = lambda t: m.sample(t0 + t).p_w
    base = p(1.0)
    assert base[2] == pytest.approx(-1.0)
    eps = 1e-9
    assert np.allclose(p(3.0 - 1e-6), base) and np.allclose(p(3.0 + eps), base + [0, 0, -1])
    assert np.allclose(p(13.0 + eps), base + [1, 0, -1]) and np.allclose(p(23.0 + eps), base + [1, 1, -1])
    o = m.sample(t0 + 3.0 + eps)
    assert np.all(o.v_w == 0) and np.all(o.a_w == 0) and np.all(o.j_w == 0)
    assert m.metadata["step_times_in_track_s"] == [3.0, 13.0, 23.0]


def test_ces_in_box_and_limits():
    m = tj.ces()
    t0, t1 = m.phase_window("track")
    S = m.sample_many(np.linspace(t0, t1, 5000))
    assert np.all(S.p_w >= tj.CES_BOX_MIN) and np.all(S.p_w <= tj.CES_BOX_MAX)
    mx = m.maxima(("track",))
    assert mx["speed"] == pytest.approx(1.0, rel=1e-6) and mx["tilt"] <= math.radians(25.0) * (1 + 1e-9)
    assert np.ptp(S.yaw) > 0.5  # it looks around


def test_landing_touches_down_slowly():
    opts = MissionOptions(ground_z=-0.05, touchdown_speed=0.25)
    m = tj.figure8(1.8, options=opts)
    t0, t1 = m.phase_window("land")
    assert m.sample(t1).p_w[2] == pytest.approx(-0.05, abs=1e-9)
    assert m.sample(t1 - 0.1).v_w[2] == pytest.approx(0.25)
    assert m.sample(0.0).p_w[2] == -0.05
    S = m.sample_many(np.linspace(t0, t1, 3000))
    assert np.all(S.v_w[:, 2] >= -1e-9) and np.linalg.norm(S.v_w, axis=1).max() <= 0.5 * (1 + 1e-9)
    assert np.all(m.sample(t1 + 1.0).v_w == 0)


def test_mission_sample_many_matches_sample(eights):
    m = eights[1.8]
    ts = np.concatenate(([-1.0], np.linspace(0, m.duration, 301), [m.duration + 1.0]))
    S = m.sample_many(ts)
    for i, t in enumerate(ts):
        o = m.sample(float(t))
        assert np.allclose(S.p_w[i], o.p_w, atol=1e-9) and np.allclose(S.a_w[i], o.a_w, atol=1e-9)
        assert np.allclose(S.yaw[i], o.yaw)


def test_builder_rejects_a_piece_that_does_not_join():
    b = MissionBuilder([0.0, 0.0, 0.0]).ground(1.0).takeoff(1.0)
    with pytest.raises(TrajectoryError, match="starts at"):
        b.track(Hold([1.0, 0.0, -1.0], 0.0, 2.0))
    with pytest.raises(TrajectoryError, match="altitude"):
        MissionBuilder([0.0, 0.0, 0.0]).takeoff(-1.0)
    with pytest.raises(TrajectoryError, match="flare"):
        MissionBuilder([0.0, 0.0, 0.0]).land()
    with pytest.raises(TrajectoryError, match="times"):
        StepSequence([0.0, 2.0, 1.0], np.zeros((3, 3)), np.zeros(3), 5.0)


def test_from_air_missions_start_in_hover():
    m = tj.figure8(0.9, from_ground=False)
    assert m.phases[0][0] == "hover" and m.sample(0.0).p_w[2] == pytest.approx(-0.7)
