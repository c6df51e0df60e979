"""Faults (sim/faults.py): parsing and validation, each transform's properties, the wind's force, the failsafe
policy's bookkeeping, the issue-6 flight options (pad, yaw, noise, textures) and the --faults argument."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from control.params import QuadrotorParams
from phonepilot.config import ConfigError, FlightConfig, faults_from_arg
from phonepilot.experiments import GROUND_Z, build_mission
from phonepilot.failsafe import DivergenceMonitor, FailsafeOptions, ImuGate
from sim.faults import (KINDS, PRESETS, STANDARD_GRAVITY, FaultError, FaultSchedule, blank_frame, fault_dict,
                        parse_fault, parse_faults, worst_setting)
from sim.imu import ImuOptions, ImuSample
from sim.landmarks import CameraObservation


@dataclass(frozen=True)
class Frame:
    """A stand-in camera frame: what the transforms touch is t_capture (and its identity)."""

    frame_index: int
    t_capture: float


def _stream(schedule: FaultSchedule, n: int = 300, rate: float = 30.0, latency: float = 0.02):
    """Deliver n frames (one per capture, at capture + latency) through the schedule at 200 Hz control steps;
    returns (input frames, output frames in delivery order)."""
    frames = [Frame(i, i / rate) for i in range(n)]
    out, k = [], 0
    for step in range(int((n / rate + 1.0) * 200)):
        t = step / 200
        ready = []
        while k < n and frames[k].t_capture + latency <= t + 1e-9:
            ready.append(frames[k])
            k += 1
        out += schedule.frames(t, ready)
    return frames, out


def _schedule(*dicts, seed: int = 0, **kw) -> FaultSchedule:
    return FaultSchedule(parse_faults(list(dicts)), np.random.default_rng(seed), **kw)


def _imu_run(schedule: FaultSchedule, T: float = 5.0):
    rng = np.random.default_rng(3)
    ins = [ImuSample(k / 200, rng.normal(0, 1, 3) + [0, 0, -9.81], rng.normal(0, 2.0, 3)) for k in range(int(T * 200))]
    return ins, [schedule.imu(s) for s in ins]


# ---------------------------------------------------------------------------------------------- parsing
def test_every_kind_has_a_worst_setting_that_parses_and_round_trips():
    assert set(PRESETS) == {"none", *KINDS}
    for kind in KINDS:
        f = parse_fault(worst_setting(kind))
        assert f.kind == kind and parse_fault(fault_dict(f)) == f
        assert json.loads(json.dumps(fault_dict(f))) == fault_dict(f)


@pytest.mark.parametrize("faults, words", [
    ([{"kind": "camera_blackout", "t_start": 1.0}], "faults[0].duration: required"),
    ([{"kind": "meteor"}], "faults[0].kind: unknown fault kind 'meteor'"),
    ([worst_setting("imu_dropout"), {"kind": "frame_drop", "t_start": 1, "duration": 2, "rate": 1.5}],
     "faults[1].rate: must be in [0, 1]"),
    ([{"kind": "camera_blackout", "t_start": 1, "duration": 0.0}], "faults[0].duration: must be in (0, 30]"),
    ([{"kind": "frame_reorder", "t_start": 1, "duration": 2, "window": 2.5}], "faults[0].window: must be a whole"),
    ([{"kind": "imu_spike", "t_start": True}], "faults[0].t_start: must be a finite number"),
    ([{"kind": "imu_spike", "t_start": float("nan")}], "faults[0].t_start: must be a finite number"),
    ([{"kind": "camera_blackout", "t_start": 1, "duration": 1, "mode": "grey"}], "faults[0].mode: must be one of"),
    ([{"kind": "frame_duplicate", "t_start": 1, "duration": 1, "restamp": 1}], "faults[0].restamp: must be true"),
    ([{"kind": "wind_gust", "t_start": 1, "duration": 1, "speed_mps": 3, "gust": 1}], "faults[0]: unknown field"),
    ([{"kind": "camera_imu_offset", "offset_s": None}], "faults[0].offset_s: must not be null"),
    ([3], "faults[0]: must be an object"),
    ({"kind": "imu_dropout"}, "faults must be a list"),
])
def test_bad_faults_name_the_index_and_the_field(faults, words):
    with pytest.raises(FaultError) as e:
        parse_faults(faults)
    assert words in str(e.value)
    with pytest.raises(ConfigError, match=r"faults"):  # the flight's config says the same
        FlightConfig.from_dict({"faults": faults})


def test_integers_given_as_floats_and_optional_nulls_are_accepted():
    f = parse_fault({"kind": "frame_reorder", "t_start": 2, "duration": 3, "window": 4.0})
    assert f.window == 4 and isinstance(f.window, int) and f.t_start == 2.0
    assert parse_fault({"kind": "imu_saturation", "duration": None}).duration is None


# ---------------------------------------------------------------------------------------------- camera
def test_blackout_removes_exactly_the_frames_captured_in_its_window():
    fin, out = _stream(_schedule({"kind": "camera_blackout", "t_start": 2.0, "duration": 1.0}))
    assert out == [f for f in fin if not 2.0 <= f.t_capture < 3.0]


def test_black_frames_keep_their_stamps_and_lose_their_content():
    obs = CameraObservation(1.0, np.arange(4), np.ones((4, 2)), np.arange(4), np.ones((4, 32), np.uint8))
    b = blank_frame(obs)
    assert len(b) == 0 and b.uv.shape == (0, 2) and b.descriptors.shape == (0, 32) and b.t_capture == 1.0
    from sim.camera import CameraImage
    img = blank_frame(CameraImage(3, 1.0, np.full((4, 5), 200, np.uint8)))
    assert img.gray.shape == (4, 5) and not img.gray.any() and img.frame_index == 3
    s = _schedule({"kind": "camera_blackout", "t_start": 0.9, "duration": 0.2, "mode": "black"})
    assert len(s.frames(1.05, [obs])[0]) == 0 and len(s.frames(1.5, [replace(obs, t_capture=1.2)])[0]) == 4


@pytest.mark.parametrize("rate", [0.0, 0.3, 1.0])
def test_drop_removes_only_frames_of_its_window(rate):
    fin, out = _stream(_schedule({"kind": "frame_drop", "t_start": 2.0, "duration": 4.0, "rate": rate}))
    lost = [f for f in fin if f not in out]
    assert all(2.0 <= f.t_capture < 6.0 for f in lost)
    assert out == [f for f in fin if f not in lost]  # order kept
    n_window = sum(2.0 <= f.t_capture < 6.0 for f in fin)
    assert len(lost) == round(rate * n_window) if rate in (0.0, 1.0) else 0.15 * n_window < len(lost) < 0.45 * n_window


def test_a_faults_draws_are_its_own_and_reproducible():
    drop = {"kind": "frame_drop", "t_start": 2.0, "duration": 4.0, "rate": 0.5}
    _, a = _stream(_schedule(drop, seed=5))
    _, b = _stream(_schedule(drop, seed=5))
    _, c = _stream(_schedule(drop, {"kind": "frame_time_error", "t_start": 0, "duration": 9, "rate": 1}, seed=5))
    _, d = _stream(_schedule(drop, seed=6))
    assert a == b and [f.frame_index for f in c] == [f.frame_index for f in a] and a != d


def test_duplicates_repeat_a_frame_at_once_or_replace_the_next_under_its_stamp():
    fin, out = _stream(_schedule({"kind": "frame_duplicate", "t_start": 2.0, "duration": 2.0, "rate": 0.4}))
    dup = [f for i, f in enumerate(out[1:]) if f == out[i]]
    assert dup and all(2.0 <= f.t_capture < 4.0 for f in dup) and sorted(set(out), key=fin.index) == fin
    fin, out = _stream(_schedule({"kind": "frame_duplicate", "t_start": 2.0, "duration": 2.0, "rate": 0.4,
                                  "restamp": True}))
    assert len(out) == len(fin) and [f.t_capture for f in out] == [f.t_capture for f in fin]  # stamps as sent
    stale = [(i, f) for i, f in enumerate(out) if f.frame_index != fin[i].frame_index]
    assert stale and all(f.frame_index == i - 1 and 2.0 <= fin[i - 1].t_capture < 4.0 for i, f in stale)


def test_reorder_permutes_only_within_its_window():
    w = 4
    fin, out = _stream(_schedule({"kind": "frame_reorder", "t_start": 2.0, "duration": 3.0, "window": w}))
    inside = [f for f in fin if 2.0 <= f.t_capture < 5.0]
    assert sorted(out, key=lambda f: f.frame_index) == fin  # nothing lost, nothing added
    pos = {f.frame_index: i for i, f in enumerate(out)}
    assert [f for f in out if f not in inside] == [f for f in fin if f not in inside]
    first, last = min(pos[f.frame_index] for f in inside), max(pos[f.frame_index] for f in inside)
    assert out[first:last + 1] == [f for f in out if f in inside]  # the window's frames stay together
    groups = [inside[k:k + w] for k in range(0, len(inside), w)]
    for g in groups:  # each group is delivered as a block, in an order other than its own
        block = sorted(g, key=lambda f: pos[f.frame_index])
        idx = sorted(pos[f.frame_index] for f in g)
        assert idx == list(range(idx[0], idx[0] + len(g)))
        if len(g) > 1:
            assert block != g


def test_time_error_and_offset_change_stamps_as_documented():
    fin, out = _stream(_schedule({"kind": "frame_time_error", "t_start": 2.0, "duration": 2.0, "rate": 0.5,
                                  "max_error_s": 0.04}))
    err = np.array([o.t_capture - f.t_capture for f, o in zip(fin, out)])
    t = np.array([f.t_capture for f in fin])
    assert [o.frame_index for o in out] == [f.frame_index for f in fin]
    assert np.all(err[(t < 2.0) | (t >= 4.0)] == 0) and np.all(np.abs(err) <= 0.04)
    assert 0.3 < np.mean(err[(t >= 2.0) & (t < 4.0)] != 0) < 0.7
    fin, out = _stream(_schedule({"kind": "camera_imu_offset", "offset_s": -0.03, "t_start": 1.0}))
    err = np.array([o.t_capture - f.t_capture for f, o in zip(fin, out)])
    t = np.array([f.t_capture for f in fin])
    assert np.all(err[t < 1.0] == 0) and np.allclose(err[t >= 1.0], -0.03, atol=1e-12)


def test_applied_counts_and_times_are_recorded():
    s = _schedule({"kind": "camera_blackout", "t_start": 2.0, "duration": 1.0},
                  {"kind": "imu_dropout", "t_start": 50.0, "duration": 1.0})
    _stream(s)
    a = s.applied()
    assert a[0]["count"] == 30 and 2.0 < a[0]["first_s"] < a[0]["last_s"] < 3.1 and a[0]["duration"] == 1.0
    assert a[1]["count"] == 0 and a[1]["first_s"] is None  # never reached
    assert {e["action"] for e in s.events} == {"lost"} and len(s.events) == 30


# ---------------------------------------------------------------------------------------------- IMU
def test_dropout_removes_exactly_the_samples_in_its_window():
    ins, outs = _imu_run(_schedule({"kind": "imu_dropout", "t_start": 1.0, "duration": 0.5}))
    for s, o in zip(ins, outs):
        if 1.0 <= s.t < 1.5 - 1e-9:
            assert o is None
        else:
            assert o is not None and o.t == s.t and np.array_equal(o.accel_b, s.accel_b)
            assert np.array_equal(o.gyro_b, s.gyro_b)
    assert sum(o is None for o in outs) == 100


def test_a_spike_changes_only_its_samples_by_its_size():
    ins, outs = _imu_run(_schedule({"kind": "imu_spike", "t_start": 2.001, "samples": 3, "accel_mps2": 80.0,
                                    "gyro_radps": 7.0}))
    changed = [k for k, (s, o) in enumerate(zip(ins, outs)) if not np.array_equal(s.accel_b, o.accel_b)]
    assert changed == [401, 402, 403]  # the first three samples from 2.001 s (stamped 2.005, ...)
    for k in changed:
        assert np.linalg.norm(outs[k].accel_b - ins[k].accel_b) == pytest.approx(80.0)
        assert np.linalg.norm(outs[k].gyro_b - ins[k].gyro_b) == pytest.approx(7.0)
    d = [outs[k].accel_b - ins[k].accel_b for k in changed]
    assert np.allclose(d[0], d[2])  # one direction per fault
    assert all(np.array_equal(s.gyro_b, o.gyro_b) for k, (s, o) in enumerate(zip(ins, outs)) if k not in changed)


def test_saturation_bounds_the_readings_within_its_window_only():
    ins, outs = _imu_run(_schedule({"kind": "imu_saturation", "accel_range_g": 1.0, "gyro_range_dps": 100.0,
                                    "t_start": 1.0, "duration": 2.0}))
    ra, rg = STANDARD_GRAVITY, math.radians(100.0)
    for s, o in zip(ins, outs):
        if 1.0 <= s.t < 3.0 - 1e-9:
            assert np.all(np.abs(o.accel_b) <= ra) and np.all(np.abs(o.gyro_b) <= rg)
            keep = np.abs(s.accel_b) <= ra
            assert np.array_equal(o.accel_b[keep], s.accel_b[keep])  # inside the range: untouched
            assert np.allclose(np.abs(o.accel_b[~keep]), ra)
        else:
            assert np.array_equal(o.accel_b, s.accel_b) and np.array_equal(o.gyro_b, s.gyro_b)
    assert any(np.any(np.abs(s.accel_b) > ra) for s in ins if 1.0 <= s.t < 3.0)  # the test can fail


def test_the_imu_gate_replaces_a_spike_by_the_last_good_sample_and_accepts_a_new_level():
    gate = ImuGate(FailsafeOptions(imu_max_held=3))
    a0, g0 = np.array([0.0, 0.0, -9.81]), np.zeros(3)
    assert gate(0.0, a0, g0)[0] is a0
    spike = gate(0.005, a0 + [60.0, 0, 0], g0)
    assert np.array_equal(spike[0], a0) and len(gate.actions) == 1 and gate.actions[0]["action"] == "reject_imu"
    assert np.array_equal(gate(0.010, a0 + 0.5, g0)[0], a0 + 0.5)  # back to normal: used
    level = [gate(0.015 + 0.005 * k, a0 + [0, 0, -30.0], g0)[0] for k in range(5)]
    assert [bool(np.array_equal(x, a0 + 0.5)) for x in level] == [True, True, True, False, False]
    assert len(gate.actions) == 2 and gate.rejected == 4
    landing = gate(0.05, a0 + [0, 0, -50.0], g0, active=False)[0]  # near the floor: an impact is taken as it is
    assert np.array_equal(landing, a0 + [0, 0, -50.0]) and gate.rejected == 4


# ---------------------------------------------------------------------------------------------- wind
def test_a_gust_rises_and_falls_as_one_minus_cosine_toward_its_direction():
    s = _schedule({"kind": "wind_gust", "t_start": 1.0, "duration": 2.0, "speed_mps": 4.0, "direction_deg": 90.0},
                  steady_wind_w=np.array([1.0, 0.0, 0.0]))
    assert s.has_wind and np.allclose(s.wind_w(0.5), [1, 0, 0]) and np.allclose(s.wind_w(3.5), [1, 0, 0])
    assert np.allclose(s.wind_w(2.0), [1, 4, 0]) and np.allclose(s.wind_w(1.5), [1, 2, 0])
    assert s.applied()[0]["peak_speed_reached_mps"] == pytest.approx(4.0)
    r = _schedule({"kind": "wind_gust", "t_start": 1.0, "duration": 2.0, "speed_mps": 4.0})
    assert np.linalg.norm(r.wind_w(2.0)) == pytest.approx(4.0) and r.wind_w(2.0)[2] == 0.0
    assert not FaultSchedule() and not FaultSchedule().has_wind


def test_wind_pushes_the_vehicle_with_the_documented_force():
    from sim.vehicle import WIND_DRAG_KG_PER_M, Vehicle, close_physics_client, new_physics_client
    c = new_physics_client(1e-3)
    try:
        P = QuadrotorParams()
        v = Vehicle(c, P, (0.0, 0.0, -2.0), 0.0, 1e-3)
        w = np.array([3.0, -4.0, 0.0])  # 5 m/s
        v.set_wind(w)
        for _ in range(100):  # 0.1 s of free fall in the wind
            s = v.step()
        a_h = s.v_w[:2] / 0.1
        expected = WIND_DRAG_KG_PER_M * 5.0 * w[:2] / P.mass  # at rest: k |w| w / m (the speed gained is small)
        np.testing.assert_allclose(a_h, expected, rtol=0.05)
        assert abs(s.v_w[2] - 9.81 * 0.1) < 0.01  # gravity as before
        v.set_wind(np.zeros(3))  # still air: no force
        v.reset((0.0, 0.0, -2.0), np.eye(3))
        for _ in range(50):
            s = v.step()
        assert np.allclose(s.v_w[:2], 0.0, atol=1e-9)
    finally:
        close_physics_client(c)


# ---------------------------------------------------------------------------------------------- failsafe log
def test_the_monitor_logs_hold_resume_reinitialise_and_land_with_their_causes():
    m = DivergenceMonitor(0.0)
    p = v = np.zeros(3)
    m.on_keyframe(0.2, 30, 0, None)
    assert m.check(0.6, p, v) is None and not m.actions
    assert m.check(0.75, p, v) is None and m.holding and m.actions[-1]["action"] == "hold_imu"
    m.on_keyframe(0.9, 40, 0, None)
    assert not m.holding and m.actions[-1]["action"] == "resume" and "40 of 40" in m.actions[-1]["cause"]
    assert m.actions[-1]["t_s"] == 0.9
    m.on_keyframe(1.0, 40, 1, None, "IndeterminateLinearSystemException")
    assert m.actions[-1]["action"] == "reinitialise" and "Indeterminate" in m.actions[-1]["cause"]
    m.reinitialised(1.1, "no IMU sample for 0.30 s")
    m.on_keyframe(1.2, 40, 2, None)  # the smoother counted that restart: not logged again
    assert [a["action"] for a in m.actions].count("reinitialise") == 2
    m.on_keyframe(1.3, 40, 3, None)
    assert m.reason.startswith("estimator reset 3 times") and m.actions[-1]["action"] == "land"
    assert [a["t_s"] for a in m.actions] == sorted(a["t_s"] for a in m.actions)


def test_a_view_the_estimator_rejects_holds_then_lands_it():
    m = DivergenceMonitor(0.0)
    p = v = np.zeros(3)
    m.on_keyframe(0.2, 40, 0, None, landmarks_used=0)  # the take-off: nothing used yet, the tracks count
    m.on_keyframe(0.4, 40, 0, None, landmarks_used=2)
    assert m.check(0.8, p, v) is None and not m.holding
    m.on_keyframe(1.0, 40, 0, None, landmarks_used=30)  # used from now on
    for k in range(1, 20):  # then 40 tracks per keyframe, none used
        m.on_keyframe(1.0 + 0.2 * k, 40, 0, None, landmarks_used=1)
        if m.check(1.0 + 0.2 * k + 0.01, p, v):
            break
    assert m.actions[0]["action"] == "hold_imu" and "no keyframe using 5" in m.actions[0]["cause"]
    assert m.reason.startswith("the estimator used fewer than 5 of the 20") and 2.5 < m.actions[-1]["t_s"] < 2.8
    few = DivergenceMonitor(0.0)  # a view with few tracks, most of them not used: not rejected
    few.on_keyframe(0.2, 40, 0, None, landmarks_used=30)
    for k in range(1, 20):
        few.on_keyframe(0.2 + 0.2 * k, 12, 0, None, landmarks_used=3)
        assert few.check(0.2 + 0.2 * k + 0.01, p, v) is None


@pytest.mark.parametrize("failed", [10, 0], ids=["refused", "waiting for parallax"])
def test_an_unused_view_lands_soon_if_its_tracks_were_refused_later_if_they_wait_for_parallax(failed):
    """Frames stamped off: the estimator refuses the tracks (gated, failed triangulation): land after 1.5 s. New
    tracks in a hover after a quick turn lost the old ones: none refused, they wait for parallax: land only
    after 4 s (in the campaign's rendered hover they were used again 3.3 s later)."""
    m = DivergenceMonitor(0.0)
    p = v = np.zeros(3)
    m.on_keyframe(1.0, 40, 0, None, landmarks_used=30, landmarks_failed=0)
    t = 1.0
    while m.reason is None and t < 8.0:
        t += 0.2
        m.on_keyframe(t, 40, 0, None, landmarks_used=3, landmarks_failed=failed)
        m.check(t + 0.01, p, v)
    assert m.actions[0]["action"] == "hold_imu"
    if failed:
        assert "refusing 5 or more" in m.reason and 2.5 < m.actions[-1]["t_s"] < 2.8
    else:
        assert "waiting for parallax" in m.reason and 5.0 < m.actions[-1]["t_s"] < 5.3
    m2 = DivergenceMonitor(0.0)  # used again in time: flies on
    m2.on_keyframe(1.0, 40, 0, None, landmarks_used=30, landmarks_failed=0)
    for k in range(1, 40):
        m2.on_keyframe(1.0 + 0.1 * k, 40, 0, None, landmarks_used=3 if k < 30 else 40, landmarks_failed=failed)
        m2.check(1.0 + 0.1 * k + 0.01, p, v)
    assert (m2.reason is None) == (failed == 0)


# ---------------------------------------------------------------------------------------------- options
def test_the_new_options_default_to_the_old_behaviour_and_round_trip():
    c = FlightConfig()
    assert (c.faults, c.pad_offset, c.yaw0_deg, c.texture_seed, c.noise_scale, c.wind_mps) == ((), (0.0, 0.0),
                                                                                                0.0, None, 1.0, 0.0)
    assert c.room_seed == c.seed and build_mission(c).duration == build_mission(FlightConfig()).duration
    assert ImuOptions().noise_scaled(1.0) == ImuOptions() and ImuOptions.autopilot().noise_scaled(1.0) == \
        ImuOptions.autopilot()
    d = replace(c, faults=(worst_setting("wind_gust"),), pad_offset=(0.5, -0.25), yaw0_deg=30.0, texture_seed=4,
                noise_scale=2.0, wind_mps=1.5).validate()
    assert FlightConfig.from_dict(json.loads(json.dumps(d.to_dict()))) == d and d.room_seed == 4
    k = ImuOptions().noise_scaled(2.0)
    assert k.accel_noise_density == 2 * ImuOptions().accel_noise_density
    assert k.accel_turn_on_bias == ImuOptions().accel_turn_on_bias


@pytest.mark.parametrize("change, words", [
    ({"pad_offset": (1.5, 0.0)}, "pad_offset"), ({"pad_offset": (0.1,)}, "pad_offset"),
    ({"yaw0_deg": 200.0}, "yaw0_deg"), ({"texture_seed": -1}, "texture_seed"), ({"texture_seed": 1.5}, "texture_seed"),
    ({"noise_scale": -0.1}, "noise_scale"), ({"wind_mps": float("inf")}, "wind_mps"), ({"faults": [1]}, "faults"),
])
def test_bad_new_options_are_refused(change, words):
    with pytest.raises(ConfigError, match=words):
        replace(FlightConfig(), **change).validate()


def test_a_pad_too_close_to_the_edge_is_refused_before_the_flight():
    with pytest.raises(ConfigError, match="pad_offset"):
        build_mission(FlightConfig(experiment="step", pad_offset=(-1.0, -0.9)))


@pytest.mark.parametrize("experiment, offset, yaw", [("figure8", (0.6, -0.4), 0.0), ("figure8", (0.0, 0.0), 170.0),
                                                     ("step", (0.5, 0.8), -90.0), ("ces", (-0.3, 0.5), 45.0)])
def test_a_displaced_pad_takes_off_there_and_then_flies_the_same_mission(experiment, offset, yaw):
    base = build_mission(FlightConfig(experiment=experiment))
    m = build_mission(FlightConfig(experiment=experiment, pad_offset=offset, yaw0_deg=yaw))
    pad = base.sample(0.0).p_w + [offset[0], offset[1], 0.0]
    s0 = m.sample(0.0)
    np.testing.assert_allclose(s0.p_w, pad, atol=1e-9)
    assert s0.p_w[2] == pytest.approx(GROUND_Z) and math.cos(s0.yaw - math.radians(yaw)) == pytest.approx(1.0)
    t0, t1 = m.phase_window("takeoff")
    assert (t0, t1) == pytest.approx(base.phase_window("takeoff"))
    np.testing.assert_allclose([m.sample(t).p_w[:2] for t in np.linspace(t0, t1, 50)], [pad[:2]] * 50, atol=1e-6)
    shift = m.metadata["pad_move_s"]
    assert m.duration == pytest.approx(base.duration + shift)
    ts = np.linspace(base.phase_window("hover")[0] + 1e-6, base.duration, 4000)  # the rest: the same, later
    np.testing.assert_allclose(m.sample_many(ts + shift).p_w, base.sample_many(ts).p_w, atol=1e-9)
    np.testing.assert_allclose(m.sample_many(ts + shift).yaw, base.sample_many(ts).yaw, atol=1e-9)
    S = m.sample_many(np.linspace(0, m.metadata["track_start_s"], 20001))  # continuous, turning at <= 1 rad/s
    assert np.abs(np.diff(S.p_w[:, :2], axis=0)).max() < 2e-3 and np.abs(S.yaw_rate).max() <= 1.0 + 1e-6
    assert m.metadata["track_start_s"] == pytest.approx(base.metadata["track_start_s"] + shift)


def test_faults_argument_takes_presets_and_files(tmp_path):
    assert faults_from_arg("none") == () and faults_from_arg("imu_dropout") == (worst_setting("imu_dropout"),)
    f = tmp_path / "f.json"
    f.write_text(json.dumps([{"kind": "imu_spike", "t_start": 3.0}]))
    assert faults_from_arg(str(f)) == ({"kind": "imu_spike", "t_start": 3.0},)
    f.write_text(json.dumps({"kind": "imu_spike"}))
    with pytest.raises(ConfigError, match="list"):
        faults_from_arg(str(f))
    f.write_text(json.dumps([{"kind": "imu_spike", "t_start": 3.0, "samples": 0}]))
    with pytest.raises(ConfigError, match=r"faults\[0\]\.samples"):
        faults_from_arg(str(f))
    with pytest.raises(ConfigError, match="neither a preset"):
        faults_from_arg("no_such_preset")


# ---------------------------------------------------------------------------------------------- short flights
def _short_flight(config: FlightConfig, duration: float, camera: bool = True):
    """The lockstep flight of ``config`` (landmark camera, the smoother unless truth) for its first
    ``duration`` seconds, as phonepilot fly builds it."""
    from functools import partial

    from phonepilot.estimators import SmootherStateSource
    from phonepilot.fly import fault_schedule
    from phonepilot.runner import LockstepFlight
    from sim.camera import CameraModel
    from sim.camera_sources import LandmarkSource
    from sim.world import build_room
    model = CameraModel()
    mission = build_mission(config)
    source = None if config.estimator == "truth" else partial(
        SmootherStateSource, camera_model=model, start_time=mission.phase_window("takeoff")[0])
    flight = LockstepFlight(
        mission, config.seed, room_builder=lambda c, s: build_room(c, config.room, config.room_seed),
        camera_factory=(lambda c, room, s: LandmarkSource(room, model, 7)) if camera else None,
        state_source_factory=source, faults=fault_schedule(config))
    try:
        return mission, flight.run(duration=duration)
    finally:
        flight.close()


def test_a_flight_from_a_displaced_turned_pad_is_told_the_pad_and_reaches_the_mission():
    c = FlightConfig(experiment="figure8", camera="landmarks", pad_offset=(0.5, -0.4), yaw0_deg=60.0).validate()
    m = build_mission(c)
    t_there = m.phase_window("takeoff")[1] + m.metadata["pad_move_s"] + 0.5  # the move to the hover point done
    mission, r = _short_flight(c, t_there)
    L = r.log
    from control import so3
    assert np.allclose(L["p_w"][0, :2], [0.5, -0.4], atol=1e-3) and L["p_w"][0, 2] == pytest.approx(GROUND_Z, abs=5e-3)
    assert math.degrees(so3.euler_zyx(so3.quat_to_rot(L["q_wxyz"][0]))[2]) == pytest.approx(60.0, abs=0.5)
    err = np.linalg.norm(L["p_est"] - L["p_w"], axis=1)
    assert err.max() < 0.1 and err[-1] < 0.03  # the estimator started from the pad's pose (take-off: <= 7 cm)
    end = mission.sample(t_there).p_w
    assert np.linalg.norm(L["p_w"][-1] - end) < 0.05  # at the mission's own start, facing its yaw
    assert abs(so3.euler_zyx(so3.quat_to_rot(L["q_wxyz"][-1]))[2]) < math.radians(2.0)
    assert not r.crashed and r.failsafe == ""


def test_a_short_imu_dropout_is_coasted_and_reinitialised():
    # in the hover (without the bias sweep, which turns the vehicle from 7 to 15 s: coasting through a turn
    # leaves the attitude 6 deg off, the tracks are refused and the failsafe lands)
    c = FlightConfig(experiment="figure8", camera="landmarks", bias_sweep_deg=0.0,
                     faults=({"kind": "imu_dropout", "t_start": 9.0, "duration": 0.3},)).validate()
    _, r = _short_flight(c, 11.0)
    L = r.log
    lost = np.isnan(L["imu_accel_b"][:, 0])
    assert lost.sum() == 60 and np.all((L["t"][lost] >= 9.0) & (L["t"][lost] < 9.3))
    acts = [a["action"] for a in r.failsafe_actions]
    assert "reinitialise" in acts and "land" not in acts and r.failsafe == ""
    err = np.linalg.norm(L["p_est"] - L["p_w"], axis=1)
    assert err.max() < 0.1 and err[L["t"] > 9.5].max() < 0.03
    assert r.faults[0]["count"] == 60 and r.faults[0]["first_s"] == pytest.approx(9.0)


def test_a_short_imu_dropout_in_a_turn_is_bridged_at_the_turn_rate():
    """In the bias sweep's turn (22 deg/s at 9 s): the 200 Hz filter restarts turned at the new sample's rate,
    the smoother's keyframes over the gap are not gated and trust the held sample little. Before: the attitude
    came out 0.8 deg off, every track was gated for good and the failsafe landed."""
    c = FlightConfig(experiment="figure8", camera="landmarks", bias_sweep_deg=40.0,
                     faults=({"kind": "imu_dropout", "t_start": 9.0, "duration": 0.3},)).validate()
    _, r = _short_flight(c, 12.0)
    L = r.log
    assert [a["action"] for a in r.failsafe_actions] == ["reinitialise"] and r.failsafe == ""
    err = np.linalg.norm(L["p_est"] - L["p_w"], axis=1)
    assert err.max() < 0.1 and err[L["t"] > 9.5].max() < 0.04 and err[L["t"] > 11.0].max() < 0.03


def test_a_gust_pushes_the_vehicle_and_the_controller_holds_it():
    gust = {"kind": "wind_gust", "t_start": 7.5, "duration": 2.0, "speed_mps": 5.0, "direction_deg": 90.0}
    c = FlightConfig(experiment="figure8", estimator="truth", faults=(gust,)).validate()
    _, r = _short_flight(c, 10.0, camera=False)
    L = r.log
    hover = (L["t"] > 7.5) & (L["t"] < 10.0)
    dy = L["p_w"][hover, 1] - L["p_d"][hover, 1]
    assert 0.01 < dy.max() < 0.3 and np.abs(L["p_w"][hover, 0] - L["p_d"][hover, 0]).max() < 0.5 * dy.max()
    assert r.faults[0]["peak_speed_reached_mps"] == pytest.approx(5.0, abs=1e-3)
