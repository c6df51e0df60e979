"""The backend's live view (phonepilot/onboard/live_view.py, the paper's Fig. 5) and the estimators' map points:
the map points of both estimators lie on the room's true landmarks and reading them changes nothing; the .rrd
holds the pose, frustum, path (one point per keyframe) and the map's two colours, is readable while it is written
and after a kill; a viewer URL gets the stream; bad targets fail at once; the backend process logs its keyframes."""
from __future__ import annotations

import copy
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from control import so3
from estimator.ekf import EkfOptions, EkfVio, slam
from estimator.smoother import Smoother, SmootherOptions
from estimator.types import NavEstimate
from phonepilot.onboard.backend import BackendConfig, BackendError, VioBackend, replay_recording
from phonepilot.onboard.live_view import (CURRENT_RGB, PAST_RGB, PATH_RGB, LiveView, LiveViewError,
                                          LiveViewOptions, check_target, numbered_target,
                                          room_boxes)
from phonepilot.vio_data import fly, intrinsics_of, replay, truth
from sim.camera import CameraModel

ROOT = Path(__file__).resolve().parents[1]
BOXES = [((-2.5, -2.0, -5.0), (2.5, 2.0, 0.0)), ((1.0, 1.0, -1.0), (1.5, 1.5, 0.0))]


@pytest.fixture(autouse=True)
def _home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HOME", str(tmp_path))  # rerun's caches


@pytest.fixture(scope="module")
def flight():
    """10 s of the figure-8 flight (take-off at about 3 s) and the room's true landmarks."""
    import pybullet as p

    from sim.world import build_room
    cid = p.connect(p.DIRECT)
    try:
        landmarks = build_room(cid, "grasp_lab", 0).landmarks_w
    finally:
        p.disconnect(cid)
    return fly(False, 10.0), landmarks


def nearest(points: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """Distance of each point (N, 3) to its nearest true landmark [m]."""
    return np.min(np.linalg.norm(points[:, None, :] - landmarks[None, :, :], axis=2), axis=1)


def same_map(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(a, b))


def lockstep(data: dict, a, b, t0: float, t1: float, between) -> list[tuple]:
    """Feed two estimators the same IMU and frames in (t0, t1] (as vio_data.replay), calling between(b) after each
    of b's frames; returns their estimates per frame."""
    log, imu = data["log"], data["imu"]
    k0 = int(round(t0 * 200))
    for s in imu[:k0 + 1]:
        a.add_imu(s)
        b.add_imu(s)
    a.initialize(truth(log, float(log["t"][k0])))
    b.initialize(truth(log, float(log["t"][k0])))
    ki, out = k0 + 1, []
    for fr in data["frames"]:
        if fr.t <= log["t"][k0] or fr.t > t1:
            continue
        while ki < len(imu) and imu[ki].t <= fr.t + 0.02:
            a.add_imu(imu[ki])
            b.add_imu(imu[ki])
            ki += 1
        out.append((a.add_frame(fr), b.add_frame(fr)))
        between(b)
    return out


def equal_estimates(pairs) -> bool:
    return all(np.array_equal(x.p_w, y.p_w) and np.array_equal(x.R_wb, y.R_wb) and np.array_equal(x.v_w, y.v_w)
               for x, y in pairs)


# ------------------------------------------------------------------------------------------ map points
def test_smoother_map_points_lie_on_the_room_landmarks(flight):
    """From the take-off into the figure-8: the landmarks' estimates sit on the true landmarks (median 31 mm
    measured; random points in the room: 0.5 m), ids unique, the observed ones are the newest keyframe's
    landmark observations; with the landmark map on, its points (never observed) come too."""
    data, landmarks = flight
    sm = Smoother(SmootherOptions(landmark_map=True))
    replay(data, sm, 3.0, 10.0)
    ids, p_w, observed = sm.map_points()
    assert p_w.shape == (len(ids), 3) and observed.shape == (len(ids),) and ids.dtype == np.int64
    assert len(np.unique(ids)) == len(ids) and len(ids) >= 30
    assert observed.sum() == sm.health["tracks_used"] > 10
    assert len(ids) == sm.health["landmarks_alive"] + sum(1 for m in sm.map.points if m not in sm.map.bound)
    d = nearest(p_w, landmarks)
    print("smoother map points: median / 90 % distance to a true landmark [m]", np.median(d), np.percentile(d, 90))
    assert np.median(d) < 0.05 and np.percentile(d, 90) < 0.1
    assert same_map(sm.map_points(), (ids, p_w, observed))
    ids[:] = -1  # copies: the caller cannot reach the estimator's state
    p_w[:] = 0.0
    assert not np.any(sm.map_points()[0] == -1) and np.median(nearest(sm.map_points()[1], landmarks)) < 0.05


def test_smoother_map_points_change_nothing(flight):
    data, _ = flight
    calls = []
    pairs = lockstep(data, Smoother(), Smoother(), 3.0, 6.0, lambda sm: calls.append(sm.map_points()))
    assert len(pairs) > 80 and equal_estimates(pairs) and sum(len(c[0]) for c in calls) > 0


def test_ekf_map_points_are_its_slam_features_on_the_room_landmarks(flight):
    """The EKF's SLAM features in the world (slam.anchored_point's, batched): on the true landmarks (climbing
    after the take-off: 7 mm median measured; 26-57 mm in other 2 s windows), all seen in the newest frame;
    reading them changes nothing (a copy fed the same frames with map_points read after each keeps equal
    estimates)."""
    data, landmarks = flight
    ekf = EkfVio(EkfOptions(), None, intrinsics_of(CameraModel()))
    replay(data, ekf, 4.0, 6.0)
    ids, p_w, observed = ekf.map_points()
    assert len(ids) == ekf.health["n_slam"] >= 5 and observed.all()
    st = ekf.state
    assert list(ids) == list(st.slam)
    assert np.allclose(p_w, [slam.anchored_point(st, x.anchor, x.f)[0] for x in st.slam.values()], atol=1e-12)
    last = [f for f in data["frames"] if f.t <= 6.0][-1]
    assert set(ids.tolist()) <= set(last.track_ids.tolist())
    d = nearest(p_w, landmarks)
    print("EKF SLAM features: median distance to a true landmark [m]", np.median(d))
    assert np.median(d) < 0.05
    twin = copy.deepcopy(ekf)
    assert same_map(ekf.map_points(), (ids, p_w, observed))
    imu, frames = data["imu"], [f for f in data["frames"] if 6.0 < f.t <= 6.4]
    k = int(np.searchsorted([s.t for s in imu], ekf.t_imu, side="right"))
    pairs = []
    for fr in frames:
        while k < len(imu) and imu[k].t <= fr.t + 0.02:
            ekf.add_imu(imu[k])
            twin.add_imu(imu[k])
            k += 1
        pairs.append((twin.add_frame(fr), ekf.add_frame(fr)))
        ekf.map_points()
    assert len(pairs) >= 10 and equal_estimates(pairs)
    assert EkfVio().map_points()[1].shape == (0, 3)  # before initialize: nothing


# ------------------------------------------------------------------------------------------ the .rrd
def read_rrd(path: Path) -> dict[str, list[tuple[float | None, dict]]]:
    """Rows per entity: (sim_time [s] or None for static, {component: value}), in time order."""
    from rerun.chunk import RrdReader
    out: dict[str, list] = {}
    with warnings.catch_warnings():  # a file without rerun's footer (a kill) reads as a stream, with a warning
        warnings.simplefilter("ignore")
        chunks = RrdReader(path).stream().to_chunks()
    for c in chunks:
        rb = c.to_record_batch()
        names = rb.schema.names
        cols = {n: rb.column(n).to_pylist() for n in names if ":" in n}
        times = rb.column("sim_time").to_pylist() if "sim_time" in names else [None] * rb.num_rows
        for r in range(rb.num_rows):
            t = None if times[r] is None else times[r].total_seconds()
            out.setdefault(c.entity_path, []).append((t, {k: v[r] for k, v in cols.items()}))
    for rows in out.values():
        rows.sort(key=lambda tr: -1.0 if tr[0] is None else tr[0])
    return out


def rgba(rgb) -> int:
    return (rgb[0] << 24) | (rgb[1] << 16) | (rgb[2] << 8) | 255


def latest(rows, component):
    vals = [v[component] for _, v in rows if v.get(component) is not None]
    return vals[-1]


def estimates(n: int, dt: float = 0.1) -> list[NavEstimate]:
    t = np.arange(n) * dt
    return [NavEstimate(float(ti), so3.from_euler_zyx(0.0, 0.0, 0.3 * ti), np.array([np.sin(ti), np.cos(ti), -1.0]),
                        np.zeros(3)) for ti in t]


class FakeMap:
    """Map points of a moving view: ids k..k+9 observed at call k, positions id-dependent; counts its calls."""

    def __init__(self):
        self.calls = 0

    def __call__(self):
        k = self.calls
        self.calls += 1
        ids = np.arange(k, k + 10, dtype=np.int64)
        return ids, np.c_[ids * 0.1, np.zeros(10), -np.ones(10)], np.ones(10, bool)


@pytest.mark.parametrize("send_period_s, map_times", [(0.0, np.arange(8) * 0.5), (0.2, np.arange(7) * 0.6)])
def test_rrd_has_pose_frustum_path_and_two_coloured_map(tmp_path: Path, send_period_s, map_times):
    """Every keyframe sent at once, or gathered for 0.2 s (the map then goes with the first send 0.5 s after
    the last map log): the same poses and path."""
    est = estimates(40)
    fake = FakeMap()
    path = tmp_path / "sub" / "live.rrd"  # parent folders are made
    opts = LiveViewOptions(send_period_s=send_period_s, map_period_s=0.5, path_piece=7)
    with LiveView(str(path), CameraModel(), BOXES, opts) as view:
        for e in est:
            view.log(e, fake)
        assert view.keyframes == 40 and view.map_logs == fake.calls == len(map_times)
    rows = read_rrd(path)
    for e in ("/world", "/world/room", "/world/estimate", "/world/estimate/body", "/world/estimate/camera",
              "/world/map/past", "/world/map/current"):
        assert e in rows, e
    cam = [v for t, v in rows["/world/estimate/camera"] if t is None]
    pin = [v for v in cam if v.get("Pinhole:image_from_camera") is not None]
    m = CameraModel()
    assert len(pin) == 1 and np.allclose(np.reshape(pin[0]["Pinhole:image_from_camera"], (3, 3)).T,
                                         [[m.fx, 0, m.cx], [0, m.fy, m.cy], [0, 0, 1]])
    assert latest(rows["/world/estimate/camera"], "Transform3D:translation")[0] == pytest.approx(list(m.T_bc[:3, 3]))
    assert len(latest(rows["/world/room"], "Boxes3D:half_sizes")) == 2
    poses = [(t, v) for t, v in rows["/world/estimate"] if t is not None]
    assert [t for t, _ in poses] == pytest.approx([e.t for e in est])
    assert np.allclose([v["Transform3D:translation"][0] for _, v in poses], [e.p_w for e in est], atol=1e-6)
    q = poses[5][1]["Transform3D:quaternion"][0]  # xyzw
    assert np.allclose(so3.quat_to_rot(np.r_[q[3], q[:3]]), est[5].R_wb, atol=1e-6)
    pieces = sorted(k for k in rows if k.startswith("/world/path/estimate/"))
    strips = [np.array(latest(rows[k], "LineStrips3D:strips")[0]) for k in pieces]
    assert len(pieces) == 6 and all(len(s) <= 8 for s in strips)
    joined = np.concatenate([strips[0]] + [s[1:] for s in strips[1:]])  # pieces share their end points
    assert np.allclose(joined, [e.p_w for e in est], atol=1e-6)  # one path point per keyframe
    assert latest(rows[pieces[0]], "LineStrips3D:colors") == [rgba(PATH_RGB)]
    cur, past = rows["/world/map/current"], rows["/world/map/past"]
    assert len(cur) == len(past) == len(map_times) and [t for t, _ in cur] == pytest.approx(map_times)
    assert len(latest(cur, "Points3D:positions")) == 10 and latest(cur, "Points3D:colors") == [rgba(CURRENT_RGB)]
    # past: every id reported before and not observed now (0..k-1 at call k), at its last position
    k = fake.calls - 1
    assert np.allclose(latest(past, "Points3D:positions"), np.c_[np.arange(k) * 0.1, np.zeros(k), -np.ones(k)])
    assert latest(past, "Points3D:colors") == [rgba(PAST_RGB)]
    from rerun.chunk import RrdReader
    assert [r.application_id for r in RrdReader(path).recordings()] == ["phonepilot"]
    RrdReader(path).store()  # a normal stop writes the footer (store() refuses a file without one)


def test_past_points_are_bounded(tmp_path: Path):
    """At most max_points are remembered: the ones reported longest ago leave."""
    path = tmp_path / "bounded.rrd"
    fake = FakeMap()
    opts = LiveViewOptions(send_period_s=0.0, map_period_s=0.0, max_points=15)
    with LiveView(str(path), CameraModel(), (), opts) as view:
        for e in estimates(12):
            view.log(e, fake)
        assert view.points_known == 15
    past = latest(read_rrd(path)["/world/map/past"], "Points3D:positions")
    assert np.allclose(np.array(past)[:, 0], np.arange(6, 11) * 0.1)  # ids 6..20 kept, 11..20 observed now


WRITER = """
import sys, time, numpy as np
sys.path.insert(0, {root!r})
from estimator.types import NavEstimate
from phonepilot.onboard.live_view import LiveView
from sim.camera import CameraModel
v = LiveView({path!r}, CameraModel())
for i in range(100000):
    v.log(NavEstimate(0.05 * i, np.eye(3), np.array([0.01 * i, 0.0, -1.0]), np.zeros(3)))
    print(i, flush=True)
    time.sleep(0.005)
"""


def test_rrd_is_readable_while_written_and_after_a_kill(tmp_path: Path):
    path = tmp_path / "killed.rrd"
    proc = subprocess.Popen([sys.executable, "-c", WRITER.format(root=str(ROOT), path=str(path))],
                            stdout=subprocess.PIPE, text=True)
    try:
        for _ in range(150):  # about 1 s of keyframes: several of rerun's 200 ms batches
            proc.stdout.readline()
        time.sleep(0.5)
        live = len([t for t, _ in read_rrd(path).get("/world/estimate", []) if t is not None])
        assert live > 20  # while it is written
        proc.send_signal(signal.SIGKILL)
        proc.wait(5.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5.0)
    n_written = sum(1 for _ in proc.stdout) + 150
    rows = read_rrd(path)  # no footer: read as a stream
    timed = [t for t, _ in rows["/world/estimate"] if t is not None]
    # (the last keyframe may be logged and not yet printed when the kill lands)
    assert live <= len(timed) <= n_written + 1 and timed == pytest.approx(np.arange(len(timed)) * 0.05)


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_a_viewer_url_gets_the_stream(tmp_path: Path):
    """``rerun --port P --save FILE`` stands in for a viewer: what the view sends arrives there."""
    cli = shutil.which("rerun", path=str(Path(sys.executable).parent))
    if cli is None:
        pytest.skip("no rerun CLI beside the python")
    port, out = _free_port(), tmp_path / "received.rrd"
    viewer = subprocess.Popen([cli, "--port", str(port), "--save", str(out)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)  # its group: the CLI and its binary
    try:
        deadline = time.monotonic() + 20.0
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                assert time.monotonic() < deadline and viewer.poll() is None, "the rerun CLI did not listen"
                time.sleep(0.05)
        with LiveView(f"rerun+http://127.0.0.1:{port}/proxy", CameraModel(), BOXES) as view:
            for e in estimates(12):
                view.log(e, FakeMap())
        deadline = time.monotonic() + 10.0
        while len([t for t, _ in read_rrd(out).get("/world/estimate", []) if t is not None]) < 12:
            assert time.monotonic() < deadline, "the viewer did not get the 12 keyframes"
            time.sleep(0.1)
    finally:
        os.killpg(viewer.pid, signal.SIGINT)
        try:
            viewer.wait(5.0)
        except subprocess.TimeoutExpired:
            os.killpg(viewer.pid, signal.SIGKILL)
            viewer.wait(5.0)
    assert "/world/map/current" in read_rrd(out)


def test_bad_targets_fail_at_once(tmp_path: Path):
    (tmp_path / "file").write_text("")
    for target, why in ((str(tmp_path / "file" / "x.rrd"), "cannot write"),  # a parent that is a file
                        ("/proc/phonepilot/x.rrd", "cannot write"),
                        (str(tmp_path / "x.txt"), "ending in .rrd"),
                        (f"rerun+http://127.0.0.1:{_free_port()}/proxy", "no rerun viewer listens")):
        t0 = time.monotonic()
        with pytest.raises(LiveViewError, match=why):
            LiveView(target, CameraModel())
        assert time.monotonic() - t0 < 3.0, target
    for target, why in ((str(tmp_path / "file" / "x.rrd"), "not a writable folder"), (str(tmp_path / "x.txt"), ".rrd"),
                        (f"rerun+http://127.0.0.1:{_free_port()}/proxy", "no rerun viewer listens")):
        with pytest.raises(LiveViewError, match=why):
            check_target(target)  # the command line's early look, without rerun
    check_target(str(tmp_path / "new" / "folder" / "ok.rrd"))
    assert not (tmp_path / "new").exists()  # a look only
    with pytest.raises(LiveViewError, match="room box 0"):
        LiveView(str(tmp_path / "y.rrd"), CameraModel(), [((0, 0, 0), (-1, 1, 1))])
    with pytest.raises(LiveViewError):
        LiveViewOptions(path_piece=0)


def test_numbered_targets_keep_backends_apart():
    assert numbered_target("/runs/a/live.rrd", 0) == "/runs/a/live.rrd"
    assert numbered_target("/runs/a/live.rrd", 2) == "/runs/a/live-2.rrd"
    url = "rerun+http://127.0.0.1:9876/proxy"
    assert numbered_target(url, 3) == url


# ------------------------------------------------------------------------------------------ the backend
def test_backend_logs_each_keyframe_and_reports_a_bad_target(flight, tmp_path: Path):
    data, _ = flight
    log = data["log"]
    pad = NavEstimate(0.0, so3.quat_to_rot(log["q_wxyz"][0]), log["p_w"][0].copy(), np.zeros(3))
    with pytest.raises(BackendError, match="live view: cannot write /proc/phonepilot/x.rrd"):
        VioBackend(BackendConfig("smoother", CameraModel(), False, pad, live_view="/proc/phonepilot/x.rrd"))
    path = tmp_path / "flight.rrd"
    b = VioBackend(BackendConfig("smoother", CameraModel(), False, pad, live_view=str(path),
                                 live_view_room="grasp_lab"), 4)
    try:
        frames = [f for f in data["frames"] if f.t <= 6.0]
        msgs = replay_recording(b, data["imu"], frames, 2.9)
        keyframes = [m[1] for m in msgs if m[0] == "anchor"][1:]  # the first anchor: the static start
        b.request_stats()
        stats = None
        deadline = time.monotonic() + 10.0
        while stats is None and time.monotonic() < deadline:
            stats = next((m[1] for m in b.poll() if m[0] == "stats"), None)
            time.sleep(0.01)
    finally:
        b.close()
    assert len(keyframes) > 10 and stats["keyframes"] == len(keyframes)
    lv = stats["live_view"]
    assert lv["on"] and lv["keyframes"] == len(keyframes) and lv["error"] == "" and 1 <= lv["map_logs"] <= 7
    rows = read_rrd(path)
    poses = [(t, v) for t, v in rows["/world/estimate"] if t is not None]
    assert [t for t, _ in poses] == pytest.approx([k.t for k in keyframes])
    assert np.allclose([v["Transform3D:translation"][0] for _, v in poses], [k.p_w for k in keyframes], atol=1e-5)
    assert len(latest(rows["/world/room"], "Boxes3D:half_sizes")) == len(room_boxes("grasp_lab"))
    assert len(latest(rows["/world/map/current"], "Points3D:positions")) > 0
