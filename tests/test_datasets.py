"""EuRoC ASL datasets: export a flight, read it back, read hand-made folders, reject bad input clearly."""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from control import so3
from estimator.datasets import (DatasetError, EurocDataset, euroc_to_ned, load_euroc, parse_simple_yaml,
                                quat_mul)
from evaluation.trajectory import rots_to_quats
from phonepilot.export_dataset import ExportError, FrameRecorder, export_euroc
from sim.camera import CameraImage, CameraModel
from sim.imu import ImuOptions

EUROC_CAM_YAML = """%YAML:1.0
# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [40, 30]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""

EUROC_IMU_YAML = """#Default imu sensor yaml file
sensor_type: imu
comment: VI-Sensor IMU (ADIS16448)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.0,
         0.0, 1.0, 0.0, 0.0,
         0.0, 0.0, 1.0, 0.0,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 200

# inertial sensor noise model parameters (static)
gyroscope_noise_density: 1.6968e-04     # [ rad / s / sqrt(Hz) ]   ( gyro "white noise" )
gyroscope_random_walk: 1.9393e-05       # [ rad / s^2 / sqrt(Hz) ] ( gyro bias diffusion )
accelerometer_noise_density: 2.0000e-3  # [ m / s^2 / sqrt(Hz) ]   ( accel "white noise" )
accelerometer_random_walk: 3.0000e-3    # [ m / s^3 / sqrt(Hz) ].  ( accel bias diffusion )
"""

IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
              "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
GT_HEADER = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
             "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], "
             "b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], "
             "b_a_RS_S_z [m s^-2]")
T0 = 1403636579763555584  # a real EuRoC (MH_01) start time [ns]


def make_euroc(root: Path, n_imu: int = 20, n_img: int = 3, size=(40, 30)) -> Path:
    """A minimal hand-made EuRoC folder: 200 Hz IMU, 20 Hz images, 17-column ground truth."""
    mav0 = root / "mav0"
    (mav0 / "cam0" / "data").mkdir(parents=True)
    (mav0 / "imu0").mkdir()
    (mav0 / "state_groundtruth_estimate0").mkdir()
    (mav0 / "cam0" / "sensor.yaml").write_text(EUROC_CAM_YAML)
    (mav0 / "imu0" / "sensor.yaml").write_text(EUROC_IMU_YAML)
    lines = [IMU_HEADER]
    for k in range(n_imu):
        lines.append(f"{T0 + k * 5_000_000},{0.01 * k},-0.02,0.03,9.81,0.1,{-0.2 * k}\r")  # CRLF like EuRoC
    (mav0 / "imu0" / "data.csv").write_text("\n".join(lines) + "\n")
    lines = ["#timestamp [ns],filename"]
    rng = np.random.default_rng(0)
    for k in range(n_img):
        ts = T0 + k * 50_000_000
        cv2.imwrite(str(mav0 / "cam0" / "data" / f"{ts}.png"),
                    rng.integers(0, 256, (size[1], size[0]), dtype=np.uint8))
        lines.append(f"{ts},{ts}.png")
    (mav0 / "cam0" / "data.csv").write_text("\n".join(lines) + "\n")
    lines = [GT_HEADER]
    for k in range(n_imu):
        lines.append(f"{T0 + k * 5_000_000}, {0.1 * k}, 2.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, "
                     f"-0.002, 0.02, 0.07, -0.02, 0.1, 0.07")
    (mav0 / "state_groundtruth_estimate0" / "data.csv").write_text("\n".join(lines) + "\n")
    return root


# ---- reading a hand-made EuRoC folder -------------------------------------------------------------------------
def test_reads_handmade_euroc_folder(tmp_path):
    ds = load_euroc(make_euroc(tmp_path))
    assert isinstance(ds, EurocDataset) and ds.world_frame == "z_up"
    assert len(ds.imu) == 20 and ds.imu.t_ns.dtype == np.int64 and ds.imu.t_ns[0] == T0
    assert ds.imu.t[1] - ds.imu.t[0] == pytest.approx(0.005, abs=1e-6)
    np.testing.assert_array_equal(ds.imu.gyro_b[3], [0.03, -0.02, 0.03])
    np.testing.assert_array_equal(ds.imu.accel_b[3], [9.81, 0.1, -0.6000000000000001])
    s = ds.imu_samples()[3]
    assert s.t == ds.imu.t[3] and np.array_equal(s.accel_b, ds.imu.accel_b[3])
    c = ds.cam
    assert (c.width, c.height, c.rate_hz) == (40, 30, 20.0)
    np.testing.assert_array_equal(c.intrinsics, [458.654, 457.296, 367.215, 248.375])
    np.testing.assert_array_equal(c.distortion, [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
    assert c.T_bc[0, 1] == -0.999880929698 and c.T_bc[2, 3] == 0.00981073058949
    assert ds.imu_calib.gyro_noise_density == 1.6968e-4 and ds.imu_calib.accel_random_walk == 3e-3
    np.testing.assert_array_equal(ds.imu_calib.T_bi, np.eye(4))
    frames = list(ds.images)
    assert len(frames) == 3 and frames[1][1].shape == (30, 40) and frames[1][1].dtype == np.uint8
    assert frames[2][0] == pytest.approx(T0 * 1e-9 + 0.1, abs=1e-6)
    g = ds.groundtruth
    assert len(g) == 20
    np.testing.assert_array_equal(g.p_w[2], [0.2, 2.0, 1.0])
    np.testing.assert_array_equal(g.q_wxyz[0], [1, 0, 0, 0])
    np.testing.assert_array_equal(g.v_w[0], [0.5, 0, 0])
    np.testing.assert_array_equal(g.b_g[0], [-0.002, 0.02, 0.07])
    np.testing.assert_array_equal(g.b_a[0], [-0.02, 0.1, 0.07])


def test_accepts_the_mav0_folder_itself_and_no_groundtruth(tmp_path):
    root = make_euroc(tmp_path)
    import shutil
    shutil.rmtree(root / "mav0" / "state_groundtruth_estimate0")
    ds = load_euroc(root / "mav0")
    assert ds.groundtruth is None and len(ds.images) == 3


def test_to_ned_makes_gravity_point_down(tmp_path):
    """A z-up world rotated into NED: positions and velocities flip y and z, the body frame stays, and a static
    body's measured specific force (+g up in the z-up world) points along -e3 (up) in the NED world."""
    rng = np.random.default_rng(1)
    q = rng.normal(size=(5, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    p, v = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    p2, q2, v2 = euroc_to_ned(p, q, v)
    np.testing.assert_allclose(p2, p * [1, -1, -1])
    np.testing.assert_allclose(v2, v * [1, -1, -1])
    for qa, qb in zip(q, q2):
        np.testing.assert_allclose(so3.quat_to_rot(qb), np.diag([1, -1, -1]) @ so3.quat_to_rot(qa), atol=1e-12)
    # a static body in the z-up world measures f_b = R_wb^T (0, 0, +g); in NED the same f_b = R_WB^T (0, 0, -g)
    R_zup = so3.quat_to_rot(q[0])
    f_b = R_zup.T @ [0, 0, 9.81]
    np.testing.assert_allclose(so3.quat_to_rot(q2[0]) @ f_b, [0, 0, -9.81], atol=1e-12)
    ds = load_euroc(make_euroc(tmp_path)).to_ned()
    assert ds.world_frame == "ned" and ds.groundtruth.p_w[2, 1] == -2.0 and ds.to_ned() is ds


def test_quat_mul_matches_rotation_product():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=4), rng.normal(size=4)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    np.testing.assert_allclose(so3.quat_to_rot(quat_mul(a, b)), so3.quat_to_rot(a) @ so3.quat_to_rot(b),
                               atol=1e-12)


def test_yaml_subset():
    d = parse_simple_yaml("%YAML:1.0\n---\na: 1 # c\nb:\n  c: [1, 2,\n     3]\n  d: 'x # y'\ne:\n  - 1.5\n"
                          "  - two\nf: [[1, 2], []]\n")
    assert d == {"a": 1, "b": {"c": [1, 2, 3], "d": "x # y"}, "e": [1.5, "two"], "f": [[1, 2], []]}
    with pytest.raises(DatasetError, match=r"f.yaml line 3"):
        parse_simple_yaml("a: 1\nb: 2\nnot a mapping\n", "f.yaml")
    with pytest.raises(DatasetError, match=r"line 1: unterminated"):
        parse_simple_yaml("a: [1, 2\n", "f.yaml")


# ---- bad input ------------------------------------------------------------------------------------------------
def _rewrite_line(path: Path, lineno: int, fn) -> None:
    lines = path.read_text().split("\n")
    lines[lineno - 1] = fn(lines[lineno - 1])
    path.write_text("\n".join(lines))


def test_missing_imu_csv(tmp_path):
    root = make_euroc(tmp_path)
    (root / "mav0" / "imu0" / "data.csv").unlink()
    with pytest.raises(DatasetError, match=r"mav0/imu0/data.csv: file missing"):
        load_euroc(root)


@pytest.mark.parametrize("missing", ["mav0/imu0", "mav0/cam0/sensor.yaml", "mav0/imu0/sensor.yaml",
                                     "mav0/cam0/data.csv", "mav0/cam0/data",
                                     "mav0/state_groundtruth_estimate0/data.csv"])
def test_missing_files_and_folders(tmp_path, missing):
    import shutil
    root = make_euroc(tmp_path)
    target = root / missing
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    with pytest.raises(DatasetError, match=missing):
        load_euroc(root)


def test_missing_dataset_folder(tmp_path):
    with pytest.raises(DatasetError, match="dataset folder missing"):
        load_euroc(tmp_path / "nope")
    with pytest.raises(DatasetError, match="no mav0"):
        load_euroc(tmp_path)


def test_timestamp_going_backwards(tmp_path):
    root = make_euroc(tmp_path)
    csv = root / "mav0" / "imu0" / "data.csv"
    _rewrite_line(csv, 8, lambda s: str(T0) + s[s.index(","):])  # row 7 (line 8) jumps back to the start
    with pytest.raises(DatasetError, match=r"mav0/imu0/data.csv line 8: timestamp .* does not increase"):
        load_euroc(root)


def test_duplicated_image_timestamp(tmp_path):
    root = make_euroc(tmp_path)
    csv = root / "mav0" / "cam0" / "data.csv"
    _rewrite_line(csv, 3, lambda s: str(T0) + s[s.index(","):])
    with pytest.raises(DatasetError, match=r"mav0/cam0/data.csv line 3: .*does not increase"):
        load_euroc(root)


def test_nan(tmp_path):
    root = make_euroc(tmp_path)
    csv = root / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    _rewrite_line(csv, 5, lambda s: s.replace(" 2.0,", " nan,"))
    with pytest.raises(DatasetError, match=r"state_groundtruth_estimate0/data.csv line 5: NaN"):
        load_euroc(root)
    root2 = make_euroc(tmp_path / "b")
    _rewrite_line(root2 / "mav0" / "imu0" / "data.csv", 4, lambda s: s.replace("9.81", "NaN"))
    with pytest.raises(DatasetError, match=r"mav0/imu0/data.csv line 4: NaN"):
        load_euroc(root2)


def test_malformed_rows(tmp_path):
    root = make_euroc(tmp_path)
    csv = root / "mav0" / "imu0" / "data.csv"
    _rewrite_line(csv, 6, lambda s: s.rsplit(",", 1)[0])  # too few fields
    with pytest.raises(DatasetError, match=r"mav0/imu0/data.csv line 6: 6 fields, expected 7"):
        load_euroc(root)
    _rewrite_line(csv, 6, lambda s: s + ",abc")
    with pytest.raises(DatasetError, match=r"mav0/imu0/data.csv line 6: a field is not a number"):
        load_euroc(root)
    _rewrite_line(csv, 6, lambda s: "12x" + s[s.index(","):])
    with pytest.raises(DatasetError, match=r"mav0/imu0/data.csv line 6: timestamp '12x' is not an integer"):
        load_euroc(root)


def test_bad_quaternion(tmp_path):
    root = make_euroc(tmp_path)
    _rewrite_line(root / "mav0" / "state_groundtruth_estimate0" / "data.csv", 4,
                  lambda s: s.replace(" 1.0, 0.0, 0.0, 0.0,", " 2.0, 0.0, 0.0, 0.0,", 1))
    with pytest.raises(DatasetError, match=r"data.csv line 4: quaternion norm"):
        load_euroc(root)


def test_wrong_size_image(tmp_path):
    # the last image (checked eagerly at load)
    root = make_euroc(tmp_path / "a")
    last = sorted((root / "mav0" / "cam0" / "data").iterdir())[-1]
    cv2.imwrite(str(last), np.zeros((30, 41), np.uint8))
    with pytest.raises(DatasetError, match=rf"image {last.name} \(listed on mav0/cam0/data.csv line 4\): "
                                           r"size 41 x 30, sensor.yaml resolution is 40 x 30"):
        load_euroc(root)
    # a middle image: found lazily, when it is read
    root = make_euroc(tmp_path / "b")
    mid = sorted((root / "mav0" / "cam0" / "data").iterdir())[1]
    cv2.imwrite(str(mid), np.zeros((20, 40), np.uint8))
    ds = load_euroc(root)
    it = iter(ds.images)
    next(it)
    with pytest.raises(DatasetError, match=rf"image {mid.name} \(listed on mav0/cam0/data.csv line 3\)"):
        next(it)


def test_listed_image_missing_and_bad_yaml(tmp_path):
    root = make_euroc(tmp_path)
    mid = sorted((root / "mav0" / "cam0" / "data").iterdir())[1]
    mid.unlink()
    with pytest.raises(DatasetError, match=rf"mav0/cam0/data.csv line 3: image mav0/cam0/data/{mid.name} missing"):
        load_euroc(root)
    root = make_euroc(tmp_path / "b")
    y = root / "mav0" / "cam0" / "sensor.yaml"
    y.write_text(EUROC_CAM_YAML.replace("intrinsics: [458.654, 457.296, 367.215, 248.375]", "intrinsics: [1, 2]"))
    with pytest.raises(DatasetError, match=r"mav0/cam0/sensor.yaml: 'intrinsics' must be a list of 4"):
        load_euroc(root)
    y.write_text(EUROC_CAM_YAML.replace("radial-tangential", "equidistant"))
    with pytest.raises(DatasetError, match=r"cam0/sensor.yaml: distortion_model 'equidistant' not supported"):
        load_euroc(root)


# ---- export -> load round trip ---------------------------------------------------------------------------------
def synthetic_flight(n: int = 400, rate: float = 200.0, seed: int = 0):
    """A flight log as LockstepFlight.run() returns it (the keys the exporter reads) and a few 30 Hz images."""
    rng = np.random.default_rng(seed)
    model = CameraModel()
    t = np.arange(n) * (1.0 / rate)
    R = np.stack([so3.from_euler_zyx(0.1 * math.sin(ti), 0.05 * ti, 0.3 * ti) for ti in t])
    log = {"t": t, "p_w": rng.normal(size=(n, 3)), "v_w": rng.normal(size=(n, 3)), "q_wxyz": rots_to_quats(R),
           "imu_accel_b": rng.normal(size=(n, 3)) + [0, 0, -9.81], "imu_gyro_b": 1e-3 * rng.normal(size=(n, 3)),
           "phase": np.zeros(n)}
    t_img = np.arange(0.0, t[-1], 1.0 / 30.0) + 0.001
    images = [(float(ti), rng.integers(0, 256, (model.height, model.width), dtype=np.uint8)) for ti in t_img]
    return log, images, model


def test_export_round_trip(tmp_path):
    log, images, model = synthetic_flight()
    opts = ImuOptions()
    out = export_euroc(tmp_path / "flight", log, images, model, opts)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flight"]  # nothing staged left behind
    assert "NED" in (out / "README.txt").read_text() and "FRD" in (out / "README.txt").read_text()
    ds = load_euroc(out)
    assert ds.world_frame == "ned" and ds.to_ned() is ds
    np.testing.assert_allclose(ds.imu.t, log["t"], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ds.imu.accel_b, log["imu_accel_b"])  # bit-exact: 17-digit reprs
    np.testing.assert_array_equal(ds.imu.gyro_b, log["imu_gyro_b"])
    g = ds.groundtruth
    np.testing.assert_allclose(g.t, log["t"], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(g.p_w, log["p_w"])
    np.testing.assert_array_equal(g.v_w, log["v_w"])
    np.testing.assert_array_equal(g.q_wxyz, log["q_wxyz"])
    assert np.all(g.b_g == 0) and np.all(g.b_a == 0)
    assert len(ds.images) == len(images)
    for (t0, img0), (t1, img1) in zip(images, ds.images):
        assert abs(t0 - t1) <= 0.5e-9 + 1e-15 and np.array_equal(img0, img1)  # times go through ns
    c = ds.cam
    assert (c.width, c.height, c.rate_hz) == (model.width, model.height, model.rate_hz)
    np.testing.assert_array_equal(c.intrinsics, [model.fx, model.fy, model.cx, model.cy])
    np.testing.assert_array_equal(c.distortion, model.dist_coeffs)
    np.testing.assert_array_equal(c.T_bc, model.T_bc)
    ic = ds.imu_calib
    assert (ic.gyro_noise_density, ic.accel_noise_density, ic.gyro_random_walk, ic.accel_random_walk) == (
        opts.gyro_noise_density, opts.accel_noise_density, opts.gyro_bias_walk, opts.accel_bias_walk)
    assert ic.rate_hz == 200.0 and np.array_equal(ic.T_bi, np.eye(4))
    # a z-down world: a level static body measures f_b ~ -g e3 (our log), and the dataset keeps it
    assert np.median(ds.imu.accel_b[:, 2]) < -5


def test_export_writes_true_biases_and_overwrites_atomically(tmp_path):
    log, images, model = synthetic_flight(n=50)
    log["imu_b_g"] = np.full((50, 3), 1e-3)
    log["imu_b_a"] = np.full((50, 3), -0.05)
    out = tmp_path / "f"
    export_euroc(out, log, images[:2], model, ImuOptions())
    with pytest.raises(ExportError, match="already exists"):
        export_euroc(out, log, images, model, ImuOptions())
    export_euroc(out, log, images, model, ImuOptions(), overwrite=True)
    ds = load_euroc(out)
    assert len(ds.images) == len(images) and np.all(ds.groundtruth.b_a == -0.05)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]


def test_export_rejects_bad_input_and_leaves_nothing(tmp_path):
    log, images, model = synthetic_flight(n=50)
    bad = dict(log, imu_accel_b=log["imu_accel_b"].copy())
    bad["imu_accel_b"][3, 1] = np.nan
    with pytest.raises(ExportError, match=r"imu_accel_b.*NaN"):
        export_euroc(tmp_path / "x", bad, images, model, ImuOptions())
    with pytest.raises(ExportError, match=r"images\[1\].*expected uint8 \(240, 320\)"):
        export_euroc(tmp_path / "x", log, [images[0], (images[1][0], np.zeros((10, 10), np.uint8))], model,
                     ImuOptions())
    with pytest.raises(ExportError, match=r"strictly increase"):
        export_euroc(tmp_path / "x", log, [images[1], images[0]], model, ImuOptions())
    with pytest.raises(ExportError, match=r"'q_wxyz' missing"):
        export_euroc(tmp_path / "x", {k: v for k, v in log.items() if k != "q_wxyz"}, images, model,
                     ImuOptions())
    assert list(tmp_path.iterdir()) == []


def test_frame_recorder_keeps_rendered_frames():
    rec = FrameRecorder()
    gray = np.zeros((240, 320), np.uint8)
    rec(CameraImage(0, 0.034, gray), 0.055)
    rec(object(), 0.09)  # a landmark observation: no image
    assert rec.images[0][0] == 0.034 and rec.images[0][1] is gray and rec.skipped == 1


def test_rendered_flight_exports_and_reads_back(tmp_path):
    """The real path: a 1 s rendered-camera flight, its frames kept by FrameRecorder, exported and read back."""
    from phonepilot.config import FlightConfig
    from phonepilot.experiments import build_mission
    from phonepilot.runner import LockstepFlight
    from sim.camera_sources import RenderedSource
    from sim.world import build_room

    rec, model = FrameRecorder(), CameraModel()
    flight = LockstepFlight(build_mission(FlightConfig(experiment="figure8", speed=0.9)), 0,
                            room_builder=lambda c, s: build_room(c, "grasp_lab", s),
                            camera_factory=lambda c, room, s: RenderedSource("grasp_lab", s, model, 1),
                            on_frame=rec)
    try:
        result = flight.run(duration=1.0)
    finally:
        flight.close()
    log = result.log
    ds = load_euroc(export_euroc(tmp_path / "flight", log, rec.images, model, ImuOptions()))
    assert len(ds.images) == len(rec.images) >= 29
    np.testing.assert_allclose(ds.imu.t, log["t"], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ds.imu.accel_b, log["imu_accel_b"])
    np.testing.assert_array_equal(ds.imu.gyro_b, log["imu_gyro_b"])
    np.testing.assert_array_equal(ds.groundtruth.p_w, log["p_w"])
    np.testing.assert_array_equal(ds.groundtruth.q_wxyz, log["q_wxyz"])
    np.testing.assert_array_equal(ds.groundtruth.v_w, log["v_w"])
    for (t0, img0), (t1, img1) in zip(rec.images, ds.images):
        assert abs(t0 - t1) < 1e-12 and np.array_equal(img0, img1)  # captures sit on the 1 ms physics grid


def test_header_without_hash_is_skipped_but_a_second_text_row_is_an_error(tmp_path):
    root = make_euroc(tmp_path)
    csv = root / "mav0" / "imu0" / "data.csv"
    _rewrite_line(csv, 1, lambda s: s.lstrip("#"))
    assert len(load_euroc(root).imu) == 20
    _rewrite_line(csv, 2, lambda s: "timestamp" + s[s.index(","):])
    with pytest.raises(DatasetError, match=r"mav0/imu0/data.csv line 2: timestamp 'timestamp'"):
        load_euroc(root)
