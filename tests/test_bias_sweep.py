"""The missions' optional bias sweep: a turn on the spot and back at the hover point after the take-off."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from phonepilot.cli import build_parser, config_from_args
from phonepilot.config import ConfigError, FlightConfig
from phonepilot.experiments import build_mission


@pytest.mark.parametrize("experiment, deg, leg", [("figure8", 40.0, 4.0), ("step", 30.0, 2.0), ("ces", 90.0, 5.0)])
def test_the_sweep_turns_on_the_spot_and_back_then_flies_the_same_mission_later(experiment, deg, leg):
    base = build_mission(FlightConfig(experiment=experiment))
    m = build_mission(FlightConfig(experiment=experiment, bias_sweep_deg=deg, bias_sweep_s=leg))
    t_top = base.phase_window("takeoff")[1]
    top = base.sample(t_top)
    assert m.phase_window("takeoff") == pytest.approx(base.phase_window("takeoff"))
    S = m.sample_many(np.linspace(t_top, t_top + 2 * leg, 4001))
    np.testing.assert_allclose(S.p_w, np.tile(top.p_w, (len(S.p_w), 1)), atol=1e-9)  # on the spot
    assert math.degrees(m.sample(t_top + leg).yaw - top.yaw) == pytest.approx(deg, abs=1e-9)
    assert m.sample(t_top + 2 * leg).yaw == pytest.approx(top.yaw, abs=1e-12)
    assert np.abs(S.yaw_rate).max() <= 1.0 + 1e-9 and np.abs(np.diff(S.yaw)).max() <= 1.0 * (S.t[1] - S.t[0]) + 1e-9  # continuous, <= 1 rad/s
    assert [m.phase_at(t) for t in (t_top + 0.1, t_top + leg + 0.1)] == ["hover", "hover"]
    shift = 2 * leg
    assert m.duration == pytest.approx(base.duration + shift)
    assert m.metadata["track_start_s"] == pytest.approx(base.metadata["track_start_s"] + shift)
    ts = np.linspace(t_top + 1e-6, base.duration, 3000)
    np.testing.assert_allclose(m.sample_many(ts + shift).p_w, base.sample_many(ts).p_w, atol=1e-9)
    np.testing.assert_allclose(m.sample_many(ts + shift).yaw, base.sample_many(ts).yaw, atol=1e-9)


def test_off_by_default_and_with_a_turned_pad_the_sweep_comes_after_the_move():
    assert FlightConfig().bias_sweep_deg == 0.0
    assert build_mission(FlightConfig()).duration == build_mission(FlightConfig(bias_sweep_deg=0.0)).duration
    c = FlightConfig(experiment="figure8", yaw0_deg=30.0, pad_offset=(0.2, 0.1), bias_sweep_deg=40.0)
    m, plain = build_mission(c), build_mission(replace(c, bias_sweep_deg=0.0))
    t_move_end = plain.phase_window("takeoff")[1] + plain.metadata["pad_move_s"]
    yaw_m = plain.sample(t_move_end).yaw
    assert m.sample(t_move_end + 4.0).yaw == pytest.approx(yaw_m + math.radians(40.0), abs=1e-9)
    assert m.metadata["track_start_s"] == pytest.approx(plain.metadata["track_start_s"] + 8.0)


@pytest.mark.parametrize("change, words", [
    ({"bias_sweep_deg": -1.0}, "bias_sweep_deg"), ({"bias_sweep_deg": 120.0}, "bias_sweep_deg"),
    ({"bias_sweep_deg": float("nan")}, "bias_sweep_deg"), ({"bias_sweep_s": 0.5}, "bias_sweep_s"),
    ({"bias_sweep_s": True}, "bias_sweep_s"),
])
def test_bad_sweep_options_are_refused(change, words):
    with pytest.raises(ConfigError, match=words):
        replace(FlightConfig(), **change).validate()


def test_a_sweep_faster_than_one_radian_per_second_is_refused_with_the_duration_it_needs():
    with pytest.raises(ConfigError, match=r"bias_sweep_s >= 3\.5"):
        build_mission(FlightConfig(bias_sweep_deg=90.0, bias_sweep_s=1.0))


def test_the_fly_flag_sets_the_sweep():
    a = build_parser().parse_args(["fly", "--bias-sweep", "40", "--camera", "landmarks"])
    assert config_from_args(a).bias_sweep_deg == 40.0
    assert config_from_args(build_parser().parse_args(["fly"])).bias_sweep_deg == 0.0
