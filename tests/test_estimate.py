"""``phonepilot estimate``: a flight exported as an EuRoC folder and estimated offline gives the accuracy of its
in-flight estimate; a z-up (EuRoC-convention) copy and a copy without ground truth run too; bad folders get exit
code 2, a one-line message naming the file and row, and no output folder."""
import json
import os
import shutil
import subprocess
import sys
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import pytest

from control import so3
from evaluation.trajectory import PoseTrajectory, read_tum
from phonepilot import cli
from phonepilot.estimate import ESTIMATE_FILES, accuracy, keyframe_trajectory

FLIGHT_S = 10.0  # ground 0-3 s (motors off on the pad), take-off 3-7 s, hover: 7 s of estimates


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A rendered-camera figure-8 flight on the smoother (its first FLIGHT_S seconds), exported with the
    flight's own exporter; the in-flight keyframe estimates and the log kept beside it."""
    from phonepilot.config import FlightConfig
    from phonepilot.estimators import SmootherStateSource
    from phonepilot.experiments import build_mission
    from phonepilot.export_dataset import FrameRecorder, export_euroc
    from phonepilot.runner import LockstepFlight
    from phonepilot.seeds import sensor_rng
    from sim.camera import CameraModel
    from sim.camera_sources import RenderedSource
    from sim.imu import ImuOptions
    from sim.world import build_room

    mission = build_mission(FlightConfig(experiment="figure8", speed=0.9))
    takeoff = mission.phase_window("takeoff")[0]
    model, rec = CameraModel(), FrameRecorder()
    f = LockstepFlight(
        mission, 0, room_builder=lambda c, s: build_room(c, "grasp_lab", s),
        camera_factory=lambda c, room, s: RenderedSource("grasp_lab", s, model,
                                                         int(sensor_rng(s, "camera").integers(2**31))),
        on_frame=rec, state_source_factory=partial(SmootherStateSource, camera_model=model, start_time=takeoff,
                                                   images=True))
    try:
        result = f.run(duration=FLIGHT_S)
    finally:
        f.close()
    assert not result.crashed
    root = tmp_path_factory.mktemp("estimate")
    export_euroc(root / "ds", result.log, rec.images, model, ImuOptions())
    L = result.log
    return {"dir": root / "ds", "root": root, "log": L, "vio": result.estimator["vio"], "takeoff": takeoff,
            "truth": PoseTrajectory(L["t"], L["p_w"], L["q_wxyz"], L["v_w"])}


def _in_flight(flight) -> dict:
    return accuracy(flight["truth"], keyframe_trajectory(flight["vio"]), flight["vio"])


def _metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())


@pytest.fixture(scope="module")
def replay(flight):
    """The export estimated offline on the flight's own schedule: start at the take-off command, 20 ms latency."""
    out = flight["root"] / "replay"
    code = cli.main(["estimate", "--dataset", str(flight["dir"]), "--out", str(out), "--start-time",
                     str(flight["takeoff"]), "--latency", "0.02", "--quiet"])
    assert code == 0
    return out


def test_replay_gives_the_in_flight_keyframes_and_accuracy(flight, replay):
    for name in ESTIMATE_FILES + ("groundtruth.tum",):
        assert (replay / name).is_file(), name
    est = read_tum(replay / "estimate.tum")
    # the same images at the same times in the same order: the same keyframes at the same times
    np.testing.assert_allclose(est.t, [k.t for k in flight["vio"]], rtol=0, atol=1e-9)
    m = _metrics(replay)
    assert m["start"]["how"] == "option" and m["start"]["initial"] == "groundtruth"
    assert m["counts"]["keyframes"] == len(flight["vio"]) and m["counts"]["resets"] == 0
    assert m["counts"]["frames_after_imu_end"] == 0 and m["counts"]["imu_samples"] == len(flight["log"]["t"])
    # every frame after the take-off went through the front end (the one at 3.0 s is the start's own)
    t_img = np.array([int(s.split(",")[0]) for s in (flight["dir"] / "mav0/cam0/data.csv").read_text()
                      .splitlines()[1:]]) * 1e-9
    assert m["counts"]["frames_used"] == np.count_nonzero(t_img > flight["takeoff"] + 1e-9)
    off, ref = m["estimation"]["vio"]["position_rmse_m"], _in_flight(flight)["position_rmse_m"]
    for ax in "xyz":  # measured: within 0.15 mm (inputs equal but for 1-ulp times and the start pose)
        assert abs(off[ax] - ref[ax]) <= max(2e-3, 0.3 * ref[ax]), (ax, off, ref)
    assert off["norm"] < 0.03
    # the 200 Hz front on the flight's schedule (20 ms latency) is the state the controller flew on (measured:
    # within 4.5 mm in the climb, at 4.4 s, where few landmarks hold the estimate, and within 1 mm from 6 s on;
    # 0.16 mm before the tracks were anchored: the anchor's drop and retake thresholds turn the ulp-level input
    # differences into a different track now and then; with --latency 0 its re-anchoring comes 20 ms early and it
    # differs by up to 13 mm)
    front, L = read_tum(replay / "estimate_200hz.tum"), flight["log"]
    k = int(np.searchsorted(L["t"], front.t[0] - 1e-9))
    np.testing.assert_allclose(front.t, L["t"][k:k + len(front)], rtol=0, atol=1e-9)
    assert len(front) == len(L["t"]) - k
    d_front = np.linalg.norm(front.p_w - L["p_est"][k:], axis=1)
    assert np.max(d_front) < 6e-3 and np.max(d_front[front.t >= 6.0]) < 2e-3
    # metrics.json is the written files' accuracy: estimate.tum against groundtruth.tum
    gt = read_tum(replay / "groundtruth.tum")
    again = accuracy(gt, est)["position_rmse_m"]
    for ax in "xyz":
        assert again[ax] == pytest.approx(off[ax], rel=1e-6)
    cfg = json.loads((replay / "config.json").read_text())
    assert cfg["options"]["latency_s"] == 0.02 and cfg["options"]["seed"] == 0
    assert cfg["dataset"] == str(flight["dir"].resolve())
    np.testing.assert_allclose(cfg["smoother"]["T_bc"], np.array([[0, 0, 1, 0.05], [1, 0, 0, 0], [0, 1, 0, 0],
                                                                  [0, 0, 0, 1]]))
    assert cfg["smoother"]["keyframe_every"] == 5


def _copy_dataset(src: Path, dst: Path, t_end_s: float | None = None, groundtruth: bool = True) -> Path:
    """A copy of an export (images hard-linked), optionally only its rows before t_end_s, optionally without
    ground truth."""
    shutil.copytree(src, dst, copy_function=os.link, ignore=shutil.ignore_patterns("*.csv"))
    for rel in ("mav0/imu0/data.csv", "mav0/cam0/data.csv", "mav0/state_groundtruth_estimate0/data.csv"):
        lines = (src / rel).read_text().splitlines()
        if t_end_s is not None:
            lines = [s for s in lines if s.startswith("#") or int(s.split(",")[0]) < t_end_s * 1e9]
        (dst / rel).write_text("\n".join(lines) + "\n")
    if t_end_s is not None:
        keep = {s.split(",")[1] for s in (dst / "mav0/cam0/data.csv").read_text().splitlines()[1:]}
        for p in (dst / "mav0/cam0/data").iterdir():
            if p.name not in keep:
                p.unlink()
    if not groundtruth:
        shutil.rmtree(dst / "mav0" / "state_groundtruth_estimate0")
    return dst


def _to_z_up(root: Path) -> None:
    """Rewrite an export's ground truth in EuRoC's z-up world R (180 deg about x: y, z negated) and drop the
    phonepilot marker, as a genuine EuRoC folder would be."""
    (root / "mav0" / "phonepilot.yaml").unlink()
    csv = root / "mav0/state_groundtruth_estimate0/data.csv"
    out = []
    for s in csv.read_text().splitlines():
        if s.startswith("#"):
            out.append(s)
            continue
        f = s.split(",")
        x, y, z, qw, qx, qy, qz, vx, vy, vz = (float(v) for v in f[1:11])
        # q_RS = q_RW (x) q_WS with q_RW = (0, 1, 0, 0): (-qx, qw, -qz, qy)
        row = [x, -y, -z, -qx, qw, -qz, qy, vx, -vy, -vz] + [float(v) for v in f[11:]]
        out.append(",".join([f[0]] + [repr(v) for v in row]))
    csv.write_text("\n".join(out) + "\n")


def test_z_up_copy_with_the_default_start_matches_the_flight(flight, replay, tmp_path):
    """EuRoC's convention (z-up ground truth, no marker) and the start found in the IMU: the ground truth comes
    back in NED exactly, the rest ends before the vehicle leaves the pad, and the accuracy is the flight's."""
    ds = _copy_dataset(flight["dir"], tmp_path / "zup")
    _to_z_up(ds)
    row = (ds / "mav0/state_groundtruth_estimate0/data.csv").read_text().splitlines()[500].split(",")
    q_rs, k = np.array([float(v) for v in row[4:8]]), 499
    np.testing.assert_allclose(so3.quat_to_rot(q_rs), np.diag([1.0, -1.0, -1.0]) @ so3.quat_to_rot(
        flight["log"]["q_wxyz"][k]), atol=1e-12)
    out = tmp_path / "est"
    assert cli.main(["estimate", "--dataset", str(ds), "--out", str(out), "--quiet"]) == 0
    a, b = read_tum(out / "groundtruth.tum"), read_tum(replay / "groundtruth.tum")
    np.testing.assert_array_equal(a.p_w, b.p_w)
    np.testing.assert_allclose(a.R_wb, b.R_wb, rtol=0, atol=1e-15)
    m = _metrics(out)
    assert m["start"]["how"] == "rest"
    # the take-off command is at 3.0 s and the vehicle leaves the pad at about 3.05 s: the rest ends before
    assert flight["takeoff"] - 0.3 < m["start"]["t_s"] <= flight["takeoff"] + 0.05
    off, ref = m["estimation"]["vio"]["position_rmse_m"], _in_flight(flight)["position_rmse_m"]
    # another start (by tens of ms) perturbs the estimate by its own noise, a few mm per axis (measured 1.4 mm
    # on the norm): the same accuracy within that
    assert abs(off["norm"] - ref["norm"]) <= max(4e-3, 0.3 * ref["norm"]), (off, ref)


def test_without_ground_truth_gravity_gives_the_attitude(flight, tmp_path):
    """No ground truth: the world is fixed at the start by gravity (zero yaw) and the origin; no accuracy."""
    ds = _copy_dataset(flight["dir"], tmp_path / "nogt", t_end_s=5.0, groundtruth=False)
    out = tmp_path / "est"
    assert cli.main(["estimate", "--dataset", str(ds), "--out", str(out), "--quiet"]) == 0
    assert not (out / "groundtruth.tum").exists()
    m = _metrics(out)
    assert m["estimation"] is None and m["start"]["initial"] == "gravity" and m["start"]["how"] == "rest"
    est = read_tum(out / "estimate.tum")
    assert len(est) >= 5
    truth = flight["truth"]
    k0 = int(np.searchsorted(truth.t, est.t[0]))
    down_est, down_true = est.R_wb[0].T @ [0, 0, 1], truth.R_wb[k0].T @ [0, 0, 1]
    assert np.degrees(np.arccos(np.clip(down_est @ down_true, -1, 1))) < 1.0  # roll and pitch from gravity
    assert np.linalg.norm(est.p_w[0]) < 0.01
    k1 = int(np.searchsorted(truth.t, est.t[-1]))
    climb_true = truth.p_w[k1, 2] - truth.p_w[k0, 2]
    assert climb_true < -0.1  # it took off
    assert abs((est.p_w[-1, 2] - est.p_w[0, 2]) - climb_true) < 0.02


# ---- bad input ------------------------------------------------------------------------------------------------
@pytest.fixture
def small(flight, tmp_path):
    """The first 1.5 s of the export (static on the pad), a copy to spoil."""
    return _copy_dataset(flight["dir"], tmp_path / "small", t_end_s=1.5)


def _line(path: Path, lineno: int, fn) -> str:
    lines = path.read_text().splitlines()
    lines[lineno - 1] = fn(lines[lineno - 1])
    path.write_text("\n".join(lines) + "\n")
    return lines[lineno - 1]


def _image_of_line(ds: Path, lineno: int) -> Path:
    name = (ds / "mav0/cam0/data.csv").read_text().splitlines()[lineno - 1].split(",")[1]
    return ds / "mav0/cam0/data" / name


def _spoil(ds: Path, how: str) -> None:
    imu, cam = ds / "mav0/imu0/data.csv", ds / "mav0/cam0/data.csv"
    if how == "missing imu csv":
        imu.unlink()
    elif how == "missing camera yaml":
        (ds / "mav0/cam0/sensor.yaml").unlink()
    elif how == "missing image":
        _image_of_line(ds, 5).unlink()
    elif how == "imu time goes back":
        rows = imu.read_text().splitlines()
        rows[10], rows[11] = rows[11], rows[10]
        imu.write_text("\n".join(rows) + "\n")
    elif how == "duplicated image time":
        _line(cam, 4, lambda s: cam.read_text().splitlines()[2].split(",")[0] + "," + s.split(",")[1])
    elif how == "nan in imu":
        _line(imu, 20, lambda s: ",".join(s.split(",")[:3] + ["nan"] + s.split(",")[4:]))
    elif how == "nan in ground truth":
        gt = ds / "mav0/state_groundtruth_estimate0/data.csv"
        _line(gt, 30, lambda s: ",".join(s.split(",")[:2] + ["NaN"] + s.split(",")[3:]))
    elif how == "short imu row":
        _line(imu, 7, lambda s: ",".join(s.split(",")[:5]))
    elif how in ("wrong size image (first)", "wrong size image (middle)"):
        p = _image_of_line(ds, 2 if "first" in how else 6)
        p.unlink()  # a hard link: replace, do not write through
        cv2.imwrite(str(p), np.zeros((120, 160), np.uint8))
    else:
        raise AssertionError(how)


@pytest.mark.parametrize("how, words", [
    ("missing imu csv", "mav0/imu0/data.csv: file missing"),
    ("missing camera yaml", "mav0/cam0/sensor.yaml: file missing"),
    ("missing image", "mav0/cam0/data.csv line 5: image mav0/cam0/data/"),
    ("imu time goes back", "mav0/imu0/data.csv line 12: timestamp"),
    ("duplicated image time", "mav0/cam0/data.csv line 4: timestamp"),
    ("nan in imu", "mav0/imu0/data.csv line 20: NaN"),
    ("nan in ground truth", "mav0/state_groundtruth_estimate0/data.csv line 30: NaN"),
    ("short imu row", "mav0/imu0/data.csv line 7: 5 fields"),
    ("wrong size image (first)", "(listed on mav0/cam0/data.csv line 2): size 160 x 120"),
    ("wrong size image (middle)", "(listed on mav0/cam0/data.csv line 6): size 160 x 120"),  # found while running
])
def test_bad_dataset_exits_2_naming_file_and_row_and_writes_nothing(small, tmp_path, capsys, how, words):
    _spoil(small, how)
    out = tmp_path / "runs" / "est"
    code = cli.main(["estimate", "--dataset", str(small), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("phonepilot: error: ") and err.count("\n") == 1, err
    assert words in err, err
    assert not (tmp_path / "runs").exists()  # neither the folder nor a partial one nor its parent


def test_existing_output_folder_is_refused(small, tmp_path, capsys):
    out = tmp_path / "est"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    assert cli.main(["estimate", "--dataset", str(small), "--out", str(out), "--quiet"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["mine.txt"]


@pytest.mark.parametrize("args, words", [
    (["--latency", "-0.1"], "--latency must be in [0, 1] s"),
    (["--start-time", "nan"], "--start-time must be a finite number"),
    (["--seed", "-1"], "--seed must be a non-negative integer"),
    (["--start-time", "99"], "leaves no images or IMU samples"),
])
def test_bad_options_exit_2(small, tmp_path, capsys, args, words):
    out = tmp_path / "est"
    assert cli.main(["estimate", "--dataset", str(small), "--out", str(out), "--quiet", *args]) == 2
    assert words in capsys.readouterr().err
    assert not out.exists()


def test_command_line_error_is_one_line_without_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "phonepilot", "estimate", "--dataset", str(tmp_path / "nothing"),
                        "--out", str(tmp_path / "est")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "Traceback" not in r.stderr
    assert "dataset folder missing" in r.stderr
    assert not (tmp_path / "est").exists()


# ---- the dataset's calibration -> the estimator's options --------------------------------------------------
def test_options_and_frames_come_from_the_calibration(tmp_path):
    """EuRoC's own calibration (a 20 Hz camera, here 40 x 30 px): T_bc is cam0's T_BS relative to imu0's, noise from
    imu0/sensor.yaml, the KLT tracks' 3 px feature noise (scaled to the dataset's fx), 6 Hz keyframes; an IMU off the body origin moves the ground truth."""
    from estimator.datasets import load_euroc
    from phonepilot.estimate import camera_intrinsics, imu_groundtruth, smoother_options
    from test_datasets import make_euroc

    root = make_euroc(tmp_path / "e")
    ds = load_euroc(root)
    o = smoother_options(ds)
    np.testing.assert_allclose(o.T_bc, ds.cam.T_bc)  # imu0 T_BS is the identity
    assert o.keyframe_every == 3 and o.pixel_sigma == pytest.approx(3.0 / ds.cam.fx)
    assert o.huber_k == 1.0 and o.gate_sigmas == 2.0  # the in-flight image options
    assert o.gyro_noise_density == ds.imu_calib.gyro_noise_density
    assert o.accel_bias_walk == ds.imu_calib.accel_random_walk
    k = camera_intrinsics(ds)
    assert (k.width, k.height, k.fx, k.k1) == (40, 30, ds.cam.fx, ds.cam.distortion[0])

    T_bi = np.eye(4)
    T_bi[:3, :3] = so3.exp(np.array([0.1, -0.2, 0.3]))
    T_bi[:3, 3] = (0.1, 0.02, -0.03)
    yaml = root / "mav0/imu0/sensor.yaml"
    text = yaml.read_text()
    start = text.index("data: [", text.index("T_BS")) + len("data: [")
    end = text.index("]", start)
    yaml.write_text(text[:start] + ", ".join(repr(float(v)) for v in T_bi.ravel()) + text[end:])
    ds2 = load_euroc(root)
    np.testing.assert_allclose(ds2.imu_calib.T_bi, T_bi, atol=1e-15)
    np.testing.assert_allclose(smoother_options(ds2).T_bc, np.linalg.inv(T_bi) @ ds.cam.T_bc, atol=1e-12)
    g_body = imu_groundtruth(ds, int(ds.imu.t_ns[0]))  # identity T_BS: the body's own pose, in NED
    np.testing.assert_allclose(g_body.t, (ds.groundtruth.t_ns - ds.imu.t_ns[0]) * 1e-9)
    np.testing.assert_allclose(g_body.p_w, ds.to_ned().groundtruth.p_w)
    g_imu = imu_groundtruth(ds2, int(ds.imu.t_ns[0]))
    np.testing.assert_allclose(g_imu.t, g_body.t)
    np.testing.assert_allclose(g_imu.R_wb, g_body.R_wb @ T_bi[:3, :3], atol=1e-12)
    np.testing.assert_allclose(g_imu.p_w, g_body.p_w + g_body.R_wb @ T_bi[:3, 3], atol=1e-12)


def test_default_output_folder_is_named_after_the_dataset(small, tmp_path, monkeypatch):
    """Without --out: runs/estimate-<dataset name> in the working folder (-2 when taken, as fly does). The
    1.5 s on the pad never leave the rest: the estimate starts at the first image."""
    monkeypatch.chdir(tmp_path)
    assert cli.main(["estimate", "--dataset", str(small / "mav0"), "--quiet"]) == 0
    out = tmp_path / "runs" / "estimate-small"
    m = _metrics(out)
    assert m["start"]["how"] == "first_image" and m["start"]["rest_end_s"] is None
    assert m["counts"]["frames"] == m["counts"]["frames_used"] + 1  # the first image is the start's own
    assert sorted(p.name for p in out.iterdir()) == sorted(ESTIMATE_FILES + ("groundtruth.tum",))
