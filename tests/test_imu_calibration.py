"""The IMU scale/misalignment calibration: the file round-trips, the correction inverts the sensor model, the
simulator's file has the residual it states, bad files are named, and the flight and estimate commands wire it."""
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from estimator.imu_calibration import FILE_NAME, ImuCalibration, ImuCalibrationError
from estimator.types import ImuSample, NavEstimate
from phonepilot import cli
from phonepilot import fly as fly_mod
from phonepilot.config import FlightConfig
from phonepilot.seeds import sensor_rng
from sim.imu import CALIBRATION_RESIDUAL_STD, ImuModel, ImuOptions


def _random_cal(seed=0, std=5e-3) -> ImuCalibration:
    r = np.random.default_rng(seed)
    return ImuCalibration(np.eye(3) + r.normal(0, std, (3, 3)), np.eye(3) + r.normal(0, std, (3, 3)),
                          source="test", residual_std=1e-3)


def _scale_only() -> ImuOptions:
    return ImuOptions(gyro_noise_density=0.0, accel_noise_density=0.0, gyro_bias_walk=0.0, accel_bias_walk=0.0,
                      gyro_turn_on_bias=0.0, accel_turn_on_bias=0.0)


# ------------------------------------------------------------------------------------------------- the file
@pytest.mark.parametrize("residual", [1e-3, None])
def test_save_then_load_gives_the_same_calibration(tmp_path, residual):
    c = replace(_random_cal(), residual_std=residual)
    p = c.save(tmp_path / FILE_NAME)
    back = ImuCalibration.load(p)
    assert back == c and np.array_equal(back.M_a, c.M_a) and np.array_equal(back.M_g, c.M_g)
    assert back != replace(c, source="other")
    assert [f.name for f in tmp_path.iterdir()] == [FILE_NAME]  # no temporary file left
    assert json.loads(p.read_text())["M_a"] == c.M_a.tolist()


def test_correction_inverts_the_matrices_and_keeps_the_bias():
    c = _random_cal(1)
    r = np.random.default_rng(2)
    y_a, y_g = r.normal(0, 10, (50, 3)), r.normal(0, 2, (50, 3))
    a, g = c.apply(y_a, y_g)
    np.testing.assert_allclose(a @ c.M_a.T, y_a, atol=1e-12)
    np.testing.assert_allclose(g @ c.M_g.T, y_g, atol=1e-12)
    a0, g0 = c.apply(y_a[0], y_g[0])  # one sample (3,) as a batch row
    np.testing.assert_allclose(a0, a[0], atol=1e-14)
    np.testing.assert_allclose(g0, g[0], atol=1e-14)
    assert np.max(np.abs(a - y_a)) > 1e-3  # it did correct something
    # y = M f + b  ->  corrected = f + inv(M) b: the bias the estimator sees
    f, b = np.array([0.3, -0.2, -9.81]), np.array([0.05, -0.02, 0.04])
    np.testing.assert_allclose(c.apply(c.M_a @ f + b, np.zeros(3))[0], f + np.linalg.solve(c.M_a, b), atol=1e-12)
    i = ImuCalibration.identity()
    np.testing.assert_array_equal(i.apply(y_a, y_g)[0], y_a)


def test_exact_calibration_removes_the_sims_scale_error():
    imu = ImuModel(_scale_only(), np.random.default_rng(3))
    m = imu.calibration(np.random.default_rng(4), residual_std=0.0)
    c = ImuCalibration(m.M_a, m.M_g)
    r = np.random.default_rng(5)
    for _ in range(20):
        f, w = r.normal(0, 5, 3) + [0, 0, -9.81], r.normal(0, 1, 3)
        s = imu.measure(0.0, f, w)
        assert np.linalg.norm(s.accel_b - f) > 1e-3 * np.linalg.norm(f)  # the raw reading is off
        a, g = c.apply(s.accel_b, s.gyro_b)
        np.testing.assert_allclose(a, f, atol=1e-12)
        np.testing.assert_allclose(g, w, atol=1e-12)


def test_sim_calibration_file_has_the_stated_residual():
    res_a, res_g, raw = [], [], []
    for seed in range(40):
        imu = ImuModel(ImuOptions(), sensor_rng(seed, "phone_imu"))  # the flight's phone IMU
        c = fly_mod.sim_imu_calibration(seed)
        assert c.residual_std == CALIBRATION_RESIDUAL_STD == 1e-3
        res_a.append(c.M_a - imu.A_a)
        res_g.append(c.M_g - imu.A_g)
        raw.append(imu.A_a - np.eye(3))
    for res in (np.array(res_a), np.array(res_g)):  # 360 entries each: std known to about 4 %
        assert 0.8e-3 < res.std() < 1.2e-3
        assert abs(res.mean()) < 2e-4
    assert np.array(raw).std() > 4e-3  # uncalibrated: 0.5 % per entry
    assert not np.allclose(fly_mod.sim_imu_calibration(1).M_a, fly_mod.sim_imu_calibration(0).M_a)
    assert fly_mod.sim_imu_calibration(2) == fly_mod.sim_imu_calibration(2)


def test_sim_calibration_is_of_the_flights_own_phone_imu():
    from phonepilot.experiments import build_mission
    from phonepilot.runner import LockstepFlight
    f = LockstepFlight(build_mission(FlightConfig()), 7)
    try:
        A_a, A_g = f.phone_imu.A_a, f.phone_imu.A_g
    finally:
        f.close()
    c = fly_mod.sim_imu_calibration(7)
    assert np.abs(c.M_a - A_a).max() < 6e-3 and np.abs(c.M_g - A_g).max() < 6e-3  # residual only
    assert np.abs(np.eye(3) - A_a).max() > np.abs(c.M_a - A_a).max()


_GOOD = _random_cal(9).to_dict()


@pytest.mark.parametrize("content, words", [
    (None, "cannot read"),
    ("{not json", "not valid JSON"),
    ("[1, 2]", "JSON object"),
    ({k: v for k, v in _GOOD.items() if k != "M_a"}, "field 'M_a' missing"),
    ({k: v for k, v in _GOOD.items() if k != "M_g"}, "field 'M_g' missing"),
    ({**_GOOD, "M_a": [[1, 0, 0], [0, 1, 0]]}, "field 'M_a': expected a 3 x 3"),
    ({**_GOOD, "M_g": [[1, 0], [0, 1, 0], [0, 0, 1]]}, "field 'M_g': expected a 3 x 3"),
    ({**_GOOD, "M_g": 1.0}, "field 'M_g': expected a 3 x 3"),
    ({**_GOOD, "M_a": [[1, 0, 0], [0, "1", 0], [0, 0, 1]]}, "field 'M_a': entry [1][1]"),
    ({**_GOOD, "M_a": [[1, 0, 0], [0, True, 0], [0, 0, 1]]}, "field 'M_a': entry [1][1]"),
    ('{"M_a": [[1, 0, 0], [0, NaN, 0], [0, 0, 1]], "M_g": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}', "not finite"),
    ('{"M_a": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "M_g": [[1, 0, 0], [0, 1, 0], [0, 0, Infinity]]}',
     "field 'M_g': entry [2][2]"),
    ({**_GOOD, "M_g": [[1, 0, 0], [0, 1, 0], [0, 0, 0]]}, "field 'M_g': singular values"),
    ({**_GOOD, "M_a": np.diag([2.5, 1, 1]).tolist()}, "field 'M_a': singular values"),
    ({**_GOOD, "M_a": np.diag([1, 1, 0.3]).tolist()}, "field 'M_a': singular values"),
    ({**_GOOD, "M_a": np.diag([-1, 1, 1]).tolist()}, "field 'M_a': determinant"),
    ({**_GOOD, "M_g": [[0, -1, 0], [1, 0, 0], [0, 0, 1]]}, "field 'M_g': an entry of M - I"),
    ({**_GOOD, "residual_std": -1e-3}, "field 'residual_std'"),
    ({**_GOOD, "source": 3}, "field 'source'"),
    ({**_GOOD, "version": 2}, "field 'version'"),
    ({**_GOOD, "M_acc": 1}, "unknown field(s) ['M_acc']"),
])
def test_bad_files_are_refused_naming_file_and_field(tmp_path, content, words):
    p = tmp_path / "cal.json"
    if content is not None:
        p.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(ImuCalibrationError) as e:
        ImuCalibration.load(p)
    assert str(p) in str(e.value) and words in str(e.value), str(e.value)
    assert isinstance(e.value, ValueError)


def test_bad_matrices_are_refused_on_construction_too():
    with pytest.raises(ImuCalibrationError, match="field 'M_g': singular"):
        ImuCalibration(np.eye(3), np.zeros((3, 3)))
    with pytest.raises(ImuCalibrationError, match="field 'M_a': expected a 3 x 3"):
        ImuCalibration(np.eye(4), np.eye(3))


# ------------------------------------------------------------------------------- the estimator's plumbing
def test_state_source_corrects_every_sample_before_use():
    """Static initialisation gives the biases of the corrected readings (inv(M) b); the smoother and the front
    get inv(M) y."""
    from phonepilot.estimators import SmootherStateSource
    from sim.camera import CameraModel
    c = _random_cal(11)
    R_wb = np.eye(3)
    f = R_wb.T @ np.array([0.0, 0.0, -9.81])  # at rest: specific force against gravity
    b_a, b_g = np.array([0.05, -0.03, 0.08]), np.array([0.004, -0.002, 0.003])
    seen = {}
    for name, cal in (("calibrated", c), ("raw", None)):
        src = SmootherStateSource(NavEstimate(0.0, R_wb, np.zeros(3), np.zeros(3)), CameraModel(),
                                  start_time=1.0, imu_calibration=cal)
        init, fed_smoother, fed_front = [], [], []
        orig_init, orig_sm, orig_front = src.smoother.initialize, src.smoother.add_imu, src.front.add_imu
        src.smoother.initialize = lambda e, sig=None, _o=orig_init: (init.append(e), _o(e, sig))[1]
        src.smoother.add_imu = lambda s, _o=orig_sm: (fed_smoother.append(s), _o(s))[1]
        src.front.add_imu = lambda s, _o=orig_front: (fed_front.append(s), _o(s))[1]
        y_a, y_g = c.M_a @ f + b_a, c.M_g @ np.zeros(3) + b_g
        for k in range(210):
            src.on_imu(ImuSample(k / 200, y_a, y_g))
        seen[name] = init[0]
        want_a, want_g = c.apply(y_a, y_g) if cal is not None else (y_a, y_g)
        assert len(fed_smoother) >= 9 and len(fed_front) >= 9
        for s in fed_smoother + fed_front:
            np.testing.assert_allclose(s.accel_b, want_a, atol=1e-12)
            np.testing.assert_allclose(s.gyro_b, want_g, atol=1e-12)
    # gravity alignment on the corrected specific force f + inv(M) b (at rest a bias reads as a tilt)
    from phonepilot.estimators import static_attitude
    want_a = c.apply(y_a, y_g)[0]
    np.testing.assert_allclose(seen["calibrated"].R_wb, static_attitude(want_a, 0.0), atol=1e-9)
    np.testing.assert_allclose(seen["calibrated"].b_g, np.linalg.solve(c.M_g, b_g), atol=1e-12)
    assert np.abs(seen["raw"].R_wb - static_attitude(want_a, 0.0)).max() > 1e-3  # the scale error leaks in


# ------------------------------------------------------------------------------------------- the commands
class _Stop(Exception):
    pass


@pytest.mark.parametrize("choice", ["sim", "none", "file"])
def test_run_flight_hands_the_chosen_calibration_to_the_smoother(tmp_path, monkeypatch, choice):
    user = _random_cal(12)
    path = user.save(tmp_path / "mine.json")
    captured = {}

    def fake_flight(*args, **kw):
        captured.update(kw)
        raise _Stop

    monkeypatch.setattr(fly_mod, "LockstepFlight", fake_flight)
    config = FlightConfig(estimator="smoother", camera="landmarks", seed=3,
                          imu_calibration=str(path) if choice == "file" else choice)
    with pytest.raises(_Stop):
        fly_mod.run_flight(config)
    got = captured["state_source_factory"].keywords["imu_calibration"]
    want = {"sim": fly_mod.sim_imu_calibration(3), "none": None, "file": user}[choice]
    assert got == want


def _tiny_flight(config, progress=None, recorder=None, record_graph=True):
    from phonepilot.experiments import build_mission
    from phonepilot.runner import LockstepFlight
    from sim.camera import CameraModel
    mission = build_mission(config)
    f = LockstepFlight(mission, config.seed)
    try:
        return mission, f.run(duration=0.5), [], f.room, CameraModel()
    finally:
        f.close()


@pytest.mark.parametrize("choice", ["sim", "none", "file"])
def test_fly_flag_writes_the_file_and_the_config_entry(tmp_path, monkeypatch, choice):
    monkeypatch.setattr(fly_mod, "run_flight", _tiny_flight)
    monkeypatch.setattr(fly_mod, "write_report", lambda run_dir: None)
    monkeypatch.chdir(tmp_path)
    user = _random_cal(13)
    user.save(tmp_path / "mine.json")
    flag = "mine.json" if choice == "file" else choice  # a relative path: recorded absolute
    out = tmp_path / "run"
    code = cli.main(["fly", "--estimator", "truth", "--camera", "landmarks", "--seed", "4", "--imu-calibration",
                     flag, "--out", str(out), "--quiet"])
    assert code == 3  # the tiny flight is incomplete, but the folder is written
    cfg = json.loads((out / "config.json").read_text())
    want = {"sim": "sim", "none": "none", "file": str(tmp_path / "mine.json")}[choice]
    assert cfg["imu_calibration"] == want
    assert json.loads((out / "metrics.json").read_text())["imu_calibration"] == want
    assert FlightConfig.from_file(out / "config.json").imu_calibration == want  # config.json flies it again
    if choice == "none":
        assert not (out / FILE_NAME).exists()
    else:
        expected = fly_mod.sim_imu_calibration(4) if choice == "sim" else user
        assert ImuCalibration.load(out / FILE_NAME) == expected


def test_fly_defaults_to_the_sims_calibration():
    a = cli.build_parser().parse_args(["fly"])
    assert cli.config_from_args(a).imu_calibration == "sim" == FlightConfig().imu_calibration


def test_fly_with_a_bad_calibration_file_fails_before_flying(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"M_a": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}')
    out = tmp_path / "run"
    code = cli.main(["fly", "--estimator", "truth", "--camera", "landmarks", "--imu-calibration", str(bad),
                     "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and str(bad) in err and "field 'M_g' missing" in err
    assert not out.exists()


def _export(tmp_path: Path, calibration) -> Path:
    from phonepilot.export_dataset import export_euroc
    from sim.camera import CameraModel
    model, n = CameraModel(), 40
    t = np.arange(n) / 200
    log = {"t": t, "imu_accel_b": np.tile([0.0, 0.0, -9.81], (n, 1)), "imu_gyro_b": np.zeros((n, 3)),
           "p_w": np.zeros((n, 3)), "v_w": np.zeros((n, 3)), "q_wxyz": np.tile([1.0, 0, 0, 0], (n, 1))}
    images = [(k / 30, np.zeros((model.height, model.width), np.uint8)) for k in range(6)]
    return export_euroc(tmp_path / "ds", log, images, model, ImuOptions(), imu_calibration=calibration)


def test_export_carries_the_file_and_estimate_picks_it_up(tmp_path):
    from estimator.datasets import load_euroc
    from phonepilot.estimate import resolve_imu_calibration
    c = _random_cal(14)
    ds = load_euroc(_export(tmp_path, c))
    assert (ds.root / "imu0" / FILE_NAME).is_file()
    got, info = resolve_imu_calibration(ds.root, None)  # default: the dataset's file
    assert got == c and info["how"] == "dataset" and info["path"].endswith(f"imu0/{FILE_NAME}")
    assert resolve_imu_calibration(ds.root, "none") == (None, {"how": "none", "path": None})
    other = _random_cal(15).save(tmp_path / "other.json")
    got, info = resolve_imu_calibration(ds.root, str(other))
    assert got == ImuCalibration.load(other) and info["how"] == "option"
    with pytest.raises(ImuCalibrationError, match="missing.json"):
        resolve_imu_calibration(ds.root, str(tmp_path / "missing.json"))


def test_export_without_a_calibration_has_no_file(tmp_path):
    from estimator.datasets import load_euroc
    from phonepilot.estimate import resolve_imu_calibration
    ds = load_euroc(_export(tmp_path, None))
    assert not (ds.root / "imu0" / FILE_NAME).exists()
    assert resolve_imu_calibration(ds.root, None) == (None, {"how": "none", "path": None})


def test_estimate_flag_parses_into_the_options(monkeypatch, tmp_path):
    import phonepilot.estimate as est
    seen = {}
    monkeypatch.setattr(est, "estimate", lambda dataset, out, options, quiet: seen.update(options=options))
    assert cli.main(["estimate", "--dataset", str(tmp_path), "--imu-calibration", "x.json"]) == 0
    assert seen["options"].imu_calibration == "x.json"
    assert cli.main(["estimate", "--dataset", str(tmp_path)]) == 0
    assert seen["options"].imu_calibration is None  # the dataset's file if present
