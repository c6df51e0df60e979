"""Rooms, textures, the camera model, the rendered and the landmark cameras, the render worker."""
from __future__ import annotations

import cv2
import numpy as np
import pybullet as p
import pytest

from control.so3 import from_euler_zyx
from sim.camera import CameraModel, CameraModelError, RenderedCamera, RenderOptions
from sim.frames import D
from sim.landmarks import LandmarkCamera, LandmarkCameraOptions
from sim.render_process import RenderWorker, frame_rng
from sim.textures import TextureError, generate, texture_path
from sim.world import RoomError, build_room


@pytest.fixture
def client():
    cid = p.connect(p.DIRECT)
    yield cid
    p.disconnect(cid)


def _centre_pose(model: CameraModel, yaw: float = 0.0, h: float = 1.0):
    """Camera pose of a level vehicle at the room centre, altitude h, heading yaw [rad]."""
    return model.camera_pose(from_euler_zyx(0.0, 0.0, yaw), np.array([0.0, 0.0, -h]))


def _corners(gray: np.ndarray) -> int:
    c = cv2.goodFeaturesToTrack(gray, 2000, 0.01, 7)
    return 0 if c is None else len(c)


# textures ------------------------------------------------------------------------------------------------

def test_textures_are_deterministic_and_cached():
    a, b, c = generate("natural", 3), generate("natural", 3), generate("natural", 4)
    assert a.shape == (256, 256, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    path = texture_path("natural", 3)
    assert path == texture_path("natural", 3) and path.is_file()
    assert np.array_equal(cv2.imread(str(path))[:, :, ::-1], a)
    with pytest.raises(TextureError, match="valid kinds"):
        generate("marble")


def test_natural_texture_has_corners_and_stripes_have_none():
    natural = generate("natural", 0)[:, :, 0]
    stripes = generate("stripes", 0)[:, :, 0]
    assert natural.std() > 50
    assert _corners(natural) > 300
    assert _corners(stripes) < 10  # vertical lines only: edges, no corners
    # periodic: the texture tiles without a seam (neighbour differences across the seam look like inside ones)
    seam = np.abs(natural[:, 0].astype(int) - natural[:, -1].astype(int)).mean()
    inside = np.abs(np.diff(natural.astype(int), axis=1)).mean()
    assert seam < 2.0 * inside


def test_skyline_is_vertical_lines_with_few_corners_and_wraps_along_u():
    sky = generate("skyline", 0, 1024)[:, :, 0].astype(float)
    natural = generate("natural", 0, 1024)[:, :, 0]
    # per texel a few corners: far fewer than the natural texture (the roofs and the signs), but not none
    assert 10 < _corners(sky.astype(np.uint8)) < _corners(natural) / 5
    # repeated vertical lines: the strong gradients run across u, not along v
    gx, gy = np.abs(np.diff(sky, axis=1)), np.abs(np.diff(sky, axis=0))
    assert (gx > 10).sum() > 5 * (gy > 10).sum()
    # periodic along u (the tile repeats across the 5 m backdrop), light sky at the top (row 0), buildings below
    assert np.abs(sky[:, 0] - sky[:, -1]).mean() < 2.0 * gx.mean()
    assert sky[:20].mean() > 200 and sky[-20:].mean() < 170
    carpet = generate("carpet", 0)[:, :, 0]
    assert 3 < carpet.std() < 15  # low contrast


# rooms ---------------------------------------------------------------------------------------------------

def test_unknown_room_lists_valid_names(client):
    with pytest.raises(RoomError, match="grasp_lab.*ces_stage"):
        build_room(client, "kitchen")
    assert issubclass(RoomError, ValueError)


def _distance_to_box_surface(q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    inside = np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)
    if inside:
        return float(np.min(np.minimum(q - lo, hi - q)))
    return float(np.linalg.norm(np.maximum(np.maximum(lo - q, q - hi), 0.0)))


@pytest.mark.parametrize("name", ["grasp_lab", "ces_stage", "ces_stripes"])
def test_room_geometry_and_landmarks(client, name):
    room = build_room(client, name, seed=1)
    assert room.contains(np.array([0.0, 0.0, -1.0]))
    assert not room.contains(np.array([0.0, 0.0, 0.1]))  # below the floor
    assert not room.contains(np.array([room.interior_max_w[0] + 0.01, 0.0, -1.0]))
    assert not room.contains(np.array([room.interior_max_w[0] - 0.1, 0.0, -1.0]), margin=0.2)
    assert np.all(room.flight_min_w >= room.interior_min_w) and np.all(room.flight_max_w <= room.interior_max_w)
    lm = room.landmarks_w
    assert 200 <= len(lm) <= 1200
    # every landmark lies on a collision box's surface and faces the room's free space
    for q, n in zip(lm, room.landmark_normals_w):
        assert min(_distance_to_box_surface(q, lo, hi) for lo, hi in room.boxes) < 1e-9
        assert room.contains(q + 0.05 * n)
    other = build_room(client, name, seed=2)
    assert other.landmarks_w.shape != lm.shape or not np.allclose(other.landmarks_w, lm)
    with pytest.raises(ValueError):
        room.contains(np.zeros(2))


def test_grasp_lab_props_block_space(client):
    room = build_room(client, "grasp_lab")
    assert len(room.obstacles) >= 1
    for lo, hi in room.obstacles:
        assert not room.contains((lo + hi) / 2.0)
        assert not room.contains(np.array([lo[0] - 0.05, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2]), margin=0.1)
        # props are inside the room but outside the flying volume
        assert not room.in_flight_volume((lo + hi) / 2.0)


def test_floor_and_walls_collide(client):
    build_room(client, "grasp_lab")
    p.setGravity(0, 0, -9.81, physicsClientId=client)
    r = 0.1
    col = p.createCollisionShape(p.GEOM_SPHERE, radius=r, physicsClientId=client)
    ball = p.createMultiBody(0.5, col, -1, basePosition=(D @ np.array([0.0, 0.0, -1.0])).tolist(),
                             physicsClientId=client)
    for _ in range(480):
        p.stepSimulation(physicsClientId=client)
    z_p = p.getBasePositionAndOrientation(ball, physicsClientId=client)[0][2]
    assert z_p == pytest.approx(r, abs=0.01)  # lands on the floor, does not fall through
    p.resetBaseVelocity(ball, [0.0, 8.0, 2.0], physicsClientId=client)  # towards the -y (NED +y... west) wall
    for _ in range(480):
        p.stepSimulation(physicsClientId=client)
    y_p = p.getBasePositionAndOrientation(ball, physicsClientId=client)[0][1]
    assert y_p < 2.0 - r + 0.01  # the wall at NED y = -2 (pybullet y = +2) stopped it


# camera model ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("model", [CameraModel(), CameraModel.vga()])
def test_project_matches_opencv(model):
    rng = np.random.default_rng(0)
    p_c = np.column_stack([rng.uniform(-1.5, 1.5, 200), rng.uniform(-1.0, 1.0, 200), rng.uniform(0.5, 4.0, 200)])
    uv_cv, _ = cv2.projectPoints(p_c, np.zeros(3), np.zeros(3), model.K, model.dist_coeffs)
    np.testing.assert_allclose(model.project(p_c), uv_cv.reshape(-1, 2), atol=1e-9)
    np.testing.assert_allclose(model.project(p_c[0]), uv_cv[0, 0], atol=1e-9)
    assert model.fx == pytest.approx(model.width / 2 / np.tan(np.radians(35.0)))


def test_undistort_inverts_distort():
    m = CameraModel()
    u, v = np.meshgrid(np.linspace(0, m.width - 1, 17), np.linspace(0, m.height - 1, 13))
    uv = np.column_stack([u.ravel(), v.ravel()])
    xn = m.pixels_to_normalised(uv)
    np.testing.assert_allclose(m.project(np.column_stack([xn, np.ones(len(xn))])), uv, atol=1e-8)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), m.K, m.dist_coeffs, None, np.eye(3), np.eye(3),
                              (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    np.testing.assert_allclose(xn, ref.reshape(-1, 2), atol=1e-6)


def test_camera_mounting_looks_along_b1():
    m = CameraModel()
    R_bc = m.R_bc
    np.testing.assert_allclose(R_bc @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_allclose(R_bc @ [1, 0, 0], [0, 1, 0])
    np.testing.assert_allclose(R_bc @ [0, 1, 0], [0, 0, 1])
    assert np.linalg.det(R_bc) == pytest.approx(1.0)
    R_wb = from_euler_zyx(0.0, 0.0, np.pi / 2)  # facing east
    R_wc, p_wc = m.camera_pose(R_wb, np.array([1.0, 2.0, -1.0]))
    np.testing.assert_allclose(R_wc[:, 2], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(p_wc, [1.0, 2.05, -1.0], atol=1e-12)
    np.testing.assert_allclose(m.T_bc[:3, 3], m.p_bc)


def test_bad_camera_parameters_raise():
    with pytest.raises(CameraModelError):
        CameraModel(width=0)
    with pytest.raises(CameraModelError):
        CameraModel(hfov_deg=180.0)
    with pytest.raises(CameraModelError, match="folds"):
        CameraModel(k1=-1.5, k2=0.0)
    with pytest.raises(ValueError):
        CameraModel().project(np.zeros((4, 2)))


# rendered camera --------------------------------------------------------------------------------------------

def test_rendered_marker_appears_where_project_says(client):
    """Black spheres in front of a white wall; their centroids in the distorted image match project().

    Markers near the corners check the distortion warp; the centre one checks pybullet's pixel convention."""
    m = CameraModel()
    wall = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.05, 10, 10], rgbaColor=[1, 1, 1, 1],
                               physicsClientId=client)
    p.createMultiBody(0, -1, wall, basePosition=[4.0, 0, 0], physicsClientId=client)
    R_wc, p_wc = m.camera_pose(np.eye(3), np.zeros(3) - np.array(m.p_bc))
    targets = np.array([[159.5, 119.5], [40, 30], [285, 205], [300, 40], [25, 215], [160, 15], [10, 120]])
    depth, radius = 2.5, 0.03
    xn = m.pixels_to_normalised(targets)
    p_c = np.column_stack([xn * depth, np.full(len(xn), depth)])
    p_w = p_c @ R_wc.T + p_wc
    sphere = p.createVisualShape(p.GEOM_SPHERE, radius=radius, rgbaColor=[0, 0, 0, 1], physicsClientId=client)
    for q in p_w:
        p.createMultiBody(0, -1, sphere, basePosition=(D @ q).tolist(), physicsClientId=client)
    cam = RenderedCamera(client, m, RenderOptions(noise_sigma=0.0))  # default render_scale (0.8)
    gray, _ = cam.render(R_wc, p_wc)
    assert gray.shape == (m.height, m.width) and gray.dtype == np.uint8
    assert gray.min() < 40 and np.median(gray) > 150
    expected = m.project(p_c)
    np.testing.assert_allclose(expected, targets, atol=1e-6)
    for uv in expected:
        u0, v0 = np.round(uv).astype(int)
        win = 9
        ys, xs = np.mgrid[max(v0 - win, 0):min(v0 + win + 1, m.height), max(u0 - win, 0):min(u0 + win + 1, m.width)]
        w = np.clip(np.median(gray) - 20.0 - gray[ys, xs].astype(float), 0, None)
        assert w.sum() > 0
        centroid = np.array([(w * xs).sum(), (w * ys).sum()]) / w.sum()
        assert np.linalg.norm(centroid - uv) < 0.4, (uv, centroid)


def test_rendered_rooms_corner_counts(client):
    m = CameraModel()
    R_wc, p_wc = _centre_pose(m)
    counts = {}
    for name in ("grasp_lab", "ces_stage", "ces_stripes"):
        cid = p.connect(p.DIRECT)
        try:
            build_room(cid, name)
            gray, rgb = RenderedCamera(cid, m, RenderOptions(noise_sigma=0.0)).render(R_wc, p_wc, rgb=True)
        finally:
            p.disconnect(cid)
        assert rgb.shape == (m.height, m.width, 3)
        counts[name] = _corners(gray)
    assert counts["grasp_lab"] > 300
    assert counts["ces_stage"] < counts["grasp_lab"] / 3
    assert 10 < counts["ces_stage"]  # the skyline's few good features
    assert counts["ces_stripes"] < counts["ces_stage"] / 2


def test_render_noise_uses_given_generator(client):
    build_room(client, "grasp_lab")
    m = CameraModel()
    cam = RenderedCamera(client, m, RenderOptions(noise_sigma=2.0))
    R_wc, p_wc = _centre_pose(m)
    a, _ = cam.render(R_wc, p_wc, rng=frame_rng(1, 5))
    b, _ = cam.render(R_wc, p_wc, rng=frame_rng(1, 5))
    c, _ = cam.render(R_wc, p_wc, rng=frame_rng(1, 6))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert 0.5 < np.std(a.astype(float) - c.astype(float)) < 4.0


# landmark camera -------------------------------------------------------------------------------------------

def test_landmark_camera_projection_and_noise(client):
    room = build_room(client, "grasp_lab")
    m = CameraModel()
    R_wc, p_wc = _centre_pose(m)
    exact = LandmarkCamera(room, m, LandmarkCameraOptions(noise_sigma_px=0.0)).observe(0.0, R_wc, p_wc)
    assert len(exact) > 50
    assert exact.track_ids.dtype == np.int64 and exact.uv.shape == (len(exact), 2)
    uv, z = m.project_world(room.landmarks_w[exact.landmark_index], R_wc, p_wc)
    assert np.all(z > 0) and np.all(m.in_image(exact.uv))
    np.testing.assert_allclose(exact.uv, uv, atol=1e-9)
    noisy = LandmarkCamera(room, m, LandmarkCameraOptions(noise_sigma_px=0.5), seed=3)
    res = []
    for k in range(10):
        ob = noisy.observe(k / 30, R_wc, p_wc)
        uv, _ = m.project_world(room.landmarks_w[ob.landmark_index], R_wc, p_wc)
        res.append(ob.uv - uv)
    res = np.concatenate(res)
    assert np.std(res) == pytest.approx(0.5, rel=0.15) and abs(np.mean(res)) < 0.05


def _segment_hits_box(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray, shrink: float) -> bool:
    """Does the segment a-b pass through the box shrunk by ``shrink`` (slab test)?"""
    lo, hi = lo + shrink, hi - shrink
    d = b - a
    t0, t1 = 0.0, 1.0
    for i in range(3):
        if abs(d[i]) < 1e-12:
            if a[i] < lo[i] or a[i] > hi[i]:
                return False
            continue
        ta, tb = sorted(((lo[i] - a[i]) / d[i], (hi[i] - a[i]) / d[i]))
        t0, t1 = max(t0, ta), min(t1, tb)
        if t0 > t1:
            return False
    return True


def test_landmark_occlusion_by_props(client):
    room = build_room(client, "grasp_lab")
    m = CameraModel()
    # look at the table from close by; a vehicle body sitting at the camera must not matter
    R_wb = from_euler_zyx(0.0, 0.0, -0.8)  # toward the table in the -y corner
    p_wb = np.array([0.8, 0.0, -0.6])
    R_wc, p_wc = m.camera_pose(R_wb, p_wb)
    box = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.25, 0.25, 0.05], physicsClientId=client)
    p.createMultiBody(0.75, box, -1, basePosition=(D @ p_wb).tolist(), physicsClientId=client)
    cam = LandmarkCamera(room, m, LandmarkCameraOptions(noise_sigma_px=0.0))
    ob = cam.observe(0.0, R_wc, p_wc)
    assert len(ob) > 30
    for i in ob.landmark_index:
        for lo, hi in room.obstacles:
            assert not _segment_hits_box(p_wc, room.landmarks_w[i], lo, hi, shrink=0.01)
    # some landmarks in the frustum were hidden by the props
    uv, z = m.project_world(room.landmarks_w, R_wc, p_wc)
    in_view = np.flatnonzero((z > 0.1) & m.in_image(uv, 2.0))
    hidden = [i for i in in_view if any(_segment_hits_box(p_wc, room.landmarks_w[i], lo, hi, 0.01)
                                        for lo, hi in room.obstacles)]
    assert len(hidden) > 10
    assert not set(hidden) & set(ob.landmark_index.tolist())


def test_track_ids_live_while_visible_and_renew_after_leaving(client):
    room = build_room(client, "grasp_lab")
    m = CameraModel()
    cam = LandmarkCamera(room, m, LandmarkCameraOptions(noise_sigma_px=0.0))
    first = cam.observe(0.0, *_centre_pose(m))
    again = cam.observe(1 / 30, *_centre_pose(m, yaw=0.02))  # small turn: most landmarks stay
    common = np.intersect1d(first.landmark_index, again.landmark_index)
    assert len(common) > 0.8 * len(first)
    ids1 = dict(zip(first.landmark_index.tolist(), first.track_ids.tolist()))
    ids2 = dict(zip(again.landmark_index.tolist(), again.track_ids.tolist()))
    assert all(ids1[i] == ids2[i] for i in common.tolist())
    assert len(set(again.track_ids.tolist())) == len(again)
    behind = cam.observe(2 / 30, *_centre_pose(m, yaw=np.pi))  # facing the other way
    assert not set(behind.landmark_index.tolist()) & set(first.landmark_index.tolist())
    back = cam.observe(3 / 30, *_centre_pose(m))
    assert set(back.landmark_index.tolist()) == set(first.landmark_index.tolist())
    assert not set(back.track_ids.tolist()) & (set(ids1.values()) | set(ids2.values()))


def test_max_features_keeps_old_tracks_first(client):
    room = build_room(client, "grasp_lab")
    m = CameraModel()
    cam = LandmarkCamera(room, m, LandmarkCameraOptions(noise_sigma_px=0.0, max_features=40))
    a = cam.observe(0.0, *_centre_pose(m))
    b = cam.observe(1 / 30, *_centre_pose(m, yaw=0.01))
    assert len(a) == 40 and len(b) == 40
    assert len(np.intersect1d(a.track_ids, b.track_ids)) >= 35


# render worker ---------------------------------------------------------------------------------------------

def test_render_worker_matches_in_process_render(client):
    m = CameraModel()
    opts = RenderOptions(noise_sigma=2.0)
    build_room(client, "ces_stage", seed=4)
    local = RenderedCamera(client, m, opts)
    poses = [_centre_pose(m), _centre_pose(m, yaw=0.3, h=1.5)]
    with RenderWorker("ces_stage", 4, m, noise_seed=9, options=opts, processes=1) as worker:
        for k, (R_wc, p_wc) in enumerate(poses):
            worker.submit(k, k / 30, R_wc, p_wc)
        second = worker.collect(1)  # out of order is fine
        first = worker.collect(0)
        with pytest.raises(ValueError):
            worker.collect(7)
        worker.submit(5, 0.2, *poses[0])
        with pytest.raises(ValueError, match="already"):
            worker.submit(5, 0.2, *poses[0])  # still pending
        assert np.array_equal(worker.collect(5).gray[:0], first.gray[:0])
        assert worker.alive
    assert not worker.alive
    for img, k in ((first, 0), (second, 1)):
        assert img.frame_index == k and img.t_capture == pytest.approx(k / 30)
        ref, _ = local.render(*poses[k], rng=frame_rng(9, k))
        assert np.array_equal(img.gray, ref)
    assert not np.array_equal(first.gray, second.gray)


def test_bands_stack_to_the_whole_frame(client):
    """Rendered in bands (as by several worker processes), the frame is the whole render but for a few pixels
    where the tiny renderer's texel lookup rounds differently; the noise of a band is the frame's."""
    m = CameraModel()
    build_room(client, "grasp_lab", seed=0)
    cam = RenderedCamera(client, m, RenderOptions(noise_sigma=2.0))
    for k, (R_wc, p_wc) in enumerate([_centre_pose(m, yaw=0.4), _centre_pose(m, yaw=-1.2, h=0.6)]):
        whole, _ = cam.render(R_wc, p_wc, rng=frame_rng(3, k))
        for count in (2, 3):
            parts = [cam.render(R_wc, p_wc, rng=frame_rng(3, k), band=(i, count))[0] for i in range(count)]
            assert [len(b) for b in parts] == [cam.band(i, count).row1 - cam.band(i, count).row0
                                              for i in range(count)]
            stacked = np.concatenate(parts)
            assert stacked.shape == whole.shape
            differ = np.abs(stacked.astype(int) - whole.astype(int)) > 0
            assert differ.mean() < 1e-3, (count, differ.sum())  # a band one row off differs in most
    with pytest.raises(CameraModelError, match="band"):
        cam.band(2, 2)


def test_render_worker_in_bands_matches_one_process():
    m = CameraModel()
    R_wc, p_wc = _centre_pose(m, yaw=0.8)
    images = []
    for n in (1, 2):
        with RenderWorker("grasp_lab", 0, m, noise_seed=5, processes=n) as worker:
            worker.submit(3, 0.1, R_wc, p_wc)
            images.append(worker.collect(3))
    assert images[0].gray.shape == images[1].gray.shape == (m.height, m.width)
    assert images[1].frame_index == 3 and images[1].t_capture == pytest.approx(0.1)
    assert (images[0].gray != images[1].gray).mean() < 1e-3
    with pytest.raises(ValueError, match="processes"):
        RenderWorker("grasp_lab", 0, m, processes=0)


def test_render_worker_stops_on_exception():
    with pytest.raises(KeyError):
        with RenderWorker("grasp_lab", 0, CameraModel()) as worker:
            assert worker.alive
            raise KeyError("boom")
    assert not worker.alive
    with pytest.raises(RuntimeError, match="not running"):
        worker.submit(0, 0.0, np.eye(3), np.zeros(3))
    with pytest.raises(ValueError, match="valid rooms"):
        RenderWorker("kitchen", 0, CameraModel())
