"""Active map-point search (estimator/map_search.py) on a textured plane rendered through the camera model."""
import cv2
import numpy as np
import pytest

from control.so3 import from_euler_zyx
from estimator.frontend import CameraIntrinsics
from estimator.map_search import PatchSearchOptions, make_reference, search

CAM = CameraIntrinsics(fx=228.5, fy=228.5, cx=159.5, cy=119.5, width=320, height=240, k1=-0.08, k2=0.01)
PLANE_X = 2.5  # the wall x = 2.5 m (world NED-like: the camera looks along +x)
R_WC0 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # optical z along world x


def _texture(seed: int, n: int = 1024, stripes: bool = False) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if stripes:
        u = np.arange(n)
        return np.tile(128 + 80 * np.sign(np.sin(2 * np.pi * u / 12.0)), (n, 1)).astype(np.float32)
    t = rng.normal(0, 1, (n, n)).astype(np.float32)
    t = cv2.GaussianBlur(t, (0, 0), 2.5)
    return (128 + 60 * t / t.std()).clip(0, 255).astype(np.float32)


def _render(tex: np.ndarray, R_wc: np.ndarray, p_wc: np.ndarray, m_per_texel: float = 0.004) -> np.ndarray:
    """Image (240, 320) uint8 of the textured plane x = PLANE_X (texture centred on y = z = 0)."""
    u, v = np.meshgrid(np.arange(CAM.width, dtype=float), np.arange(CAM.height, dtype=float))
    xy = CAM.undistort(np.stack([u, v], -1).reshape(-1, 2))
    rays = np.c_[xy, np.ones(len(xy))] @ R_wc.T
    s = (PLANE_X - p_wc[0]) / rays[:, 0]
    hit = p_wc + s[:, None] * rays
    n = tex.shape[0]
    mx = (hit[:, 1] / m_per_texel + n / 2).reshape(CAM.height, CAM.width).astype(np.float32)
    my = (hit[:, 2] / m_per_texel + n / 2).reshape(CAM.height, CAM.width).astype(np.float32)
    return cv2.remap(tex, mx, my, cv2.INTER_LINEAR).clip(0, 255).astype(np.uint8)


def _points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.c_[np.full(n, PLANE_X), rng.uniform(-0.8, 0.8, n), rng.uniform(-0.6, 0.6, n)]


def _project(P: np.ndarray, R_wc: np.ndarray, p_wc: np.ndarray) -> np.ndarray:
    q = (P - p_wc) @ R_wc
    return CAM.distort_to_pixels(q[:, :2] / q[:, 2:3])


def _references(img, P, R_wc, p_wc):
    uv = _project(P, R_wc, p_wc)
    refs = [make_reference(img, u, (p - p_wc) @ R_wc, R_wc, CAM) for u, p in zip(uv, P)]
    keep = np.array([r is not None for r in refs])
    return [r for r in refs if r is not None], P[keep]


@pytest.mark.parametrize("move, yaw, roll", [((0.0, 0.0, 0.0), 0.0, 0.0), ((0.5, 0.2, -0.1), 0.06, 0.0),
                                             ((-0.6, -0.1, 0.1), -0.05, 0.1)])
def test_finds_points_in_a_new_view_to_a_fraction_of_a_pixel(move, yaw, roll):
    """Nearer, farther, sideways, rolled: the warped reference finds the true projection, from a pose prediction
    that is off by 2 cm (the drift it exists to correct)."""
    tex = _texture(1)
    pA = np.array([0.0, 0.0, 0.0])
    imgA = _render(tex, R_WC0, pA)
    refs, P = _references(imgA, _points(60), R_WC0, pA)
    R_b = from_euler_zyx(roll, 0.0, yaw) @ R_WC0
    pB = pA + np.array(move)
    imgB = _render(tex, R_b, pB)
    uv, score, found = search(imgB, refs, P, R_b, pB + np.array([0.0, 0.02, -0.01]), CAM)
    truth = _project(P, R_b, pB)
    assert found.sum() >= 0.6 * len(P)
    err = np.linalg.norm(uv[found] - truth[found], axis=1)
    assert np.median(err) < 0.15 and err.max() < 0.5
    assert np.all(score[found] >= PatchSearchOptions().min_zncc)
    assert np.all(np.isnan(uv[~found]))


def test_refuses_points_beyond_the_search_radius_and_flat_or_repeated_patches():
    tex = _texture(2)
    pA = np.zeros(3)
    img = _render(tex, R_WC0, pA)
    refs, P = _references(img, _points(40, seed=3), R_WC0, pA)
    # a prediction 10 cm sideways at 2.5 m is ~9 px off: inside a 12 px radius, outside a 4 px one
    off = pA + np.array([0.0, 0.1, 0.0])
    assert search(img, refs, P, R_WC0, off, CAM)[2].sum() >= 0.6 * len(P)
    assert search(img, refs, P, R_WC0, off, CAM, PatchSearchOptions(radius_px=4))[2].sum() == 0
    flat = np.full((CAM.height, CAM.width), 120, np.uint8)
    refs_flat, P_flat = _references(flat, P, R_WC0, pA)
    assert search(flat, refs_flat, P_flat, R_WC0, pA, CAM)[2].sum() == 0
    stripes = _render(_texture(0, stripes=True), R_WC0, pA)
    refs_s, P_s = _references(stripes, P, R_WC0, pA)
    found = search(stripes, refs_s, P_s, R_WC0, pA + np.array([0.0, 0.01, 0.0]), CAM)[2]
    assert found.sum() == 0  # every stripe edge looks the same: no unique peak


def test_points_behind_or_outside_the_image_are_not_searched():
    tex = _texture(4)
    img = _render(tex, R_WC0, np.zeros(3))
    refs, P = _references(img, _points(10, seed=5), R_WC0, np.zeros(3))
    turned = from_euler_zyx(0.0, 0.0, np.pi) @ R_WC0  # looking away from the wall
    uv, score, found = search(img, refs, P, turned, np.zeros(3), CAM)
    assert not found.any() and np.all(score == 0)
    assert search(img, [], np.zeros((0, 3)), R_WC0, np.zeros(3), CAM)[2].shape == (0,)


def test_reference_needs_the_whole_patch_inside_the_image():
    img = _render(_texture(5), R_WC0, np.zeros(3))
    assert make_reference(img, np.array([3.0, 100.0]), np.array([0.1, 0.0, 2.5]), R_WC0, CAM) is None
    ref = make_reference(img, np.array([100.0, 100.0]), np.array([0.1, 0.0, 2.5]), R_WC0, CAM)
    assert ref.patch.shape == (25, 25) and ref.E_w.shape == (3, 2)
    # one pixel right is ~depth / fx metres along the world direction of the camera's x axis (world y here)
    assert ref.E_w[:, 0] == pytest.approx([0.0, 2.5 / 228.5, 0.0], rel=0.1, abs=2e-4)
    with pytest.raises(ValueError):
        PatchSearchOptions(patch_px=10)


@pytest.mark.slow
def test_map_search_in_a_rendered_flight_finds_returning_points_and_cuts_the_error():
    """The rendered 0.9 m/s figure-8 (flown on the truth) through the phone's VIO with and without the map search:
    the search finds map points and the keyframe position error over the figure-8 shrinks (measured: 18.1 against
    20.2 mm norm; on the VIO-flown figure-8 of the campaign 14.9 against 19.2, at 0.5 m/s 55 against 76)."""
    from dataclasses import replace

    from estimator.smoother import SmootherOptions
    from phonepilot.vio_data import fly_rendered, replay_images, truth

    data = fly_rendered(64.0)
    err = {}
    for on in (True, False):
        kfs, health = replay_images(data, replace(SmootherOptions(), map_search=on))
        assert health["resets"] == 0
        if on:
            assert health["map_found"] > 0.3 * health["map_searched"] > 300
        else:
            assert health["map_searched"] == 0
        e = np.array([k.p_w - truth(data["log"], k.t).p_w for k in kfs if k.t > 12.0])
        err[on] = float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))
    assert err[True] < 0.95 * err[False], err
