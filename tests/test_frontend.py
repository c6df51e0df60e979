"""The visual front end on rendered sequences with known camera poses: persistence, spread, geometric truth,
outlier rejection, the CES backdrop, bad input, undistortion."""
from __future__ import annotations

import numpy as np
import pytest

from control.so3 import exp, from_euler_zyx
from estimator.frontend import (CameraIntrinsics, Frontend, FrontendError, FrontendOptions,
                                epipolar_distance)
from estimator.types import FeatureFrame
from phonepilot.vio_data import intrinsics_of, render_sequence
from sim.camera import CameraModel

MODEL = CameraModel()
DT = 1.0 / 30.0
N_FRAMES = 16


intrinsics_from_model = intrinsics_of


def camera_pose(t: float) -> tuple[np.ndarray, np.ndarray]:
    """A smooth known motion [s] -> (R_wc, p_wc): drifting east and up while yawing and rolling a little."""
    R_wb = from_euler_zyx(0.05 * np.sin(2.0 * t), 0.05, 0.3 * np.sin(1.5 * t))
    p_wb = np.array([0.2 * t, 0.6 * t - 0.3, -1.0 - 0.2 * t])
    return MODEL.camera_pose(R_wb, p_wb)


def relative_pose(k0: int, k1: int) -> tuple[np.ndarray, np.ndarray]:
    """True (R_c1c0, t_c1) with x_c1 = R_c1c0 x_c0 + t_c1 between frames k0 and k1."""
    R0, p0 = camera_pose(k0 * DT)
    R1, p1 = camera_pose(k1 * DT)
    return R1.T @ R0, R1.T @ (p0 - p1)


def _render(room: str, n: int) -> list[np.ndarray]:
    return render_sequence(room, [camera_pose(k * DT) for k in range(n)], MODEL, seed=1)


@pytest.fixture(scope="module")
def grasp_images() -> list[np.ndarray]:
    return _render("grasp_lab", N_FRAMES)


@pytest.fixture(scope="module")
def ces_images() -> list[np.ndarray]:
    return _render("ces_stage", N_FRAMES)


@pytest.fixture(scope="module")
def stripes_images() -> list[np.ndarray]:
    return _render("ces_stripes", N_FRAMES)


def run(images, options: FrontendOptions = FrontendOptions(), gyro: bool = False) -> list[FeatureFrame]:
    fe = Frontend(intrinsics_from_model(MODEL), options)
    return [fe.process(k * DT, img, relative_pose(k - 1, k)[0] if (gyro and k) else None)
            for k, img in enumerate(images)]


def epipolar_errors(frames: list[FeatureFrame], k0: int, k1: int) -> np.ndarray:
    """True-geometry epipolar distances [normalised] of the tracks seen in both frames k0 and k1."""
    a, b = frames[k0], frames[k1]
    _, i0, i1 = np.intersect1d(a.track_ids, b.track_ids, return_indices=True)
    R, t = relative_pose(k0, k1)
    return epipolar_distance(a.xy[i0], b.xy[i1], R, t)


def all_pair_errors(frames: list[FeatureFrame]) -> np.ndarray:
    return np.concatenate([epipolar_errors(frames, k - 1, k) for k in range(1, len(frames))])


# persistence, budget, spread -------------------------------------------------------------------------------

def test_tracks_persist_within_budget_and_spread(grasp_images):
    frames = run(grasp_images)
    fe = Frontend(intrinsics_from_model(MODEL))
    n_cells = fe.options.grid_cols * fe.options.grid_rows
    seen: set[int] = set()
    dead: set[int] = set()
    for k, f in enumerate(frames):
        assert f.track_ids.dtype == np.int64 and f.uv.shape == (len(f), 2) and f.xy.shape == (len(f), 2)
        assert len(f) <= 150 and len(set(f.track_ids.tolist())) == len(f)
        ids = set(f.track_ids.tolist())
        assert not ids & dead  # an id never comes back
        new = ids - seen
        assert len(new) == f.stats["n_new"]
        if seen:
            assert min(new, default=max(seen) + 1) > max(seen)  # ids are monotonic
            assert f.stats["n_tracked"] >= 0.85 * len(frames[k - 1])  # most tracks survive a frame
        dead |= seen - ids
        seen |= ids
        assert len(f) >= (90 if k == 0 else 140)  # the first frame: the strong corners of the band-limited texture
        occupied = len(set(fe.cell_of(f.uv).tolist()))
        assert occupied >= 0.6 * n_cells, (k, occupied)
    # some features live through the whole sequence with their first id
    assert len(np.intersect1d(frames[0].track_ids, frames[-1].track_ids)) >= 50


# geometric truth ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("gyro", [False, True], ids=["5pt", "gyro-2pt"])
def test_accepted_tracks_satisfy_the_true_epipolar_geometry(grasp_images, gyro):
    frames = run(grasp_images, gyro=gyro)
    assert all(f.stats["ransac_ran"] for f in frames[1:])
    assert {f.stats["ransac_method"] for f in frames[1:]} == {"2pt-gyro" if gyro else "5pt"}
    err = all_pair_errors(frames)
    assert len(err) > 1500
    assert np.median(err) < 1e-3
    assert err.max() < 5e-3, np.sort(err)[-5:]
    # over the long baseline (first to last frame, ~0.3 m) the surviving tracks are still right
    long = epipolar_errors(frames, 0, len(frames) - 1)
    assert len(long) >= 50 and np.median(long) < 1.5e-3 and long.max() < 5e-3


def _corrupt(img: np.ndarray, shift: int = 6) -> tuple[np.ndarray, tuple[slice, slice]]:
    """Shift the content of a 80 x 80 patch down by ``shift`` px: a coherent, wrong motion in that patch."""
    out = img.copy()
    rows, cols = slice(80, 160), slice(120, 200)
    out[rows, cols] = img[80 - shift:160 - shift, cols]
    return out, (rows, cols)


@pytest.mark.parametrize("gyro", [False, True], ids=["5pt", "gyro-2pt"])
def test_injected_outliers_are_rejected(grasp_images, gyro):
    imgs = list(grasp_images[:6])
    imgs[4], (rows, cols) = _corrupt(imgs[4])
    frames = run(imgs, gyro=gyro)
    prev, cur = frames[3], frames[4]
    in_patch = ((prev.uv[:, 0] > cols.start + 8) & (prev.uv[:, 0] < cols.stop - 8)
                & (prev.uv[:, 1] > rows.start + 8) & (prev.uv[:, 1] < rows.stop - 8))
    assert in_patch.sum() >= 6  # the patch held tracks to corrupt
    assert cur.stats["n_ransac_rejected"] + cur.stats["n_fb_rejected"] + cur.stats["n_error_rejected"] >= 0.8 * in_patch.sum()
    survivors = np.isin(prev.track_ids[in_patch], cur.track_ids)
    assert survivors.sum() <= 0.2 * in_patch.sum()
    err = epipolar_errors(frames, 3, 4)
    assert len(err) >= 100 and np.median(err) < 1e-3
    if gyro:  # with the rotation known, no corrupted track gets through
        assert err.max() < 5e-3
    else:  # the 5-point model is near-degenerate on a wall-dominated view: a few may pass (documented gap)
        assert np.sum(err > 5e-3) <= 3
    # the control: without RANSAC's help (threshold huge) the corrupted tracks do get through
    loose = run(imgs, FrontendOptions(ransac_threshold_px=50.0), gyro=gyro)
    assert epipolar_errors(loose, 3, 4).max() > 1e-2


# the CES backdrop -----------------------------------------------------------------------------------------

def test_ces_stage_gives_fewer_tracks_and_no_wrong_ones(grasp_images, ces_images):
    grasp = run(grasp_images)
    ces = run(ces_images)
    n_grasp = np.mean([len(f) for f in grasp])
    n_ces = np.mean([len(f) for f in ces])
    assert n_ces < n_grasp / 3
    err = all_pair_errors(ces)
    assert len(err) == 0 or err.max() < 5e-3
    for f in ces:  # RANSAC is skipped, and says so, when there are too few tracks
        if f.stats["n_tracked"] + f.stats["n_ransac_rejected"] < 8 and f.stats["ransac_method"] != "2pt-gyro":
            assert not f.stats["ransac_ran"]
    gyro = run(ces_images, gyro=True)
    err = all_pair_errors(gyro)
    assert len(err) == 0 or err.max() < 5e-3


def test_pure_stripes_give_no_wrong_tracks_but_a_naive_front_end_hops_them(stripes_images):
    fe = run(stripes_images, gyro=True)
    err = all_pair_errors(fe)
    assert len(err) == 0 or err.max() < 5e-3
    # the control: without the uniqueness test the stripe ends are tracked, and some of them hop stripes (with a
    # full-pyramid backward pass, which can hop back with them; the default one-level pass catches more hops)
    naive = run(stripes_images, FrontendOptions(distinct_radius_px=0, min_eigenvalue=0.01, klt_levels_backward=3))
    assert np.mean([len(f) for f in naive]) > np.mean([len(f) for f in fe])
    assert all_pair_errors(naive).max() > 5e-3


# bad input ------------------------------------------------------------------------------------------------

def test_bad_input_raises_and_leaves_the_state_intact(grasp_images):
    imgs = grasp_images[:4]
    ref = run(imgs, gyro=True)
    fe = Frontend(intrinsics_from_model(MODEL))
    fe.process(0.0, imgs[0])
    fe.process(DT, imgs[1], relative_pose(0, 1)[0])
    n, t_last = fe.n_tracks, fe.last_t
    R_ok = relative_pose(1, 2)[0]
    R_nan = R_ok.copy()
    R_nan[1, 2] = np.nan
    bad = [
        ((2 * DT, imgs[2][:, :-1], R_ok), "shape"),
        ((2 * DT, imgs[2].T.copy(), R_ok), "shape"),
        ((2 * DT, np.dstack([imgs[2]] * 3), R_ok), "shape"),
        ((2 * DT, imgs[2].astype(np.float32), R_ok), "dtype"),
        ((2 * DT, imgs[2].tolist(), R_ok), "numpy array"),
        ((DT, imgs[2], R_ok), "increase"),
        ((0.5 * DT, imgs[2], R_ok), "increase"),
        ((float("nan"), imgs[2], R_ok), "finite"),
        ((2 * DT, imgs[2], R_nan), "NaN"),
        ((2 * DT, imgs[2], np.eye(4)), r"\(3, 3\)"),
        ((2 * DT, imgs[2], 2.0 * np.eye(3)), "rotation"),
    ]
    for args, match in bad:
        with pytest.raises(FrontendError, match=match):
            fe.process(*args)
        assert fe.n_tracks == n and fe.last_t == t_last
    assert issubclass(FrontendError, ValueError)
    # the next good frames continue exactly as if the bad ones had never come
    for k in (2, 3):
        f = fe.process(k * DT, imgs[k], relative_pose(k - 1, k)[0])
        np.testing.assert_array_equal(f.track_ids, ref[k].track_ids)
        np.testing.assert_allclose(f.uv, ref[k].uv)
    with pytest.raises(FrontendError):
        CameraIntrinsics(fx=-1.0, fy=1.0, cx=0.0, cy=0.0, width=320, height=240)
    with pytest.raises(FrontendError):
        FrontendOptions(klt_window=14)
    with pytest.raises(FrontendError):
        FrontendOptions(max_features=0)


# undistortion ----------------------------------------------------------------------------------------------

def test_undistortion_matches_the_camera_model(grasp_images):
    intr = intrinsics_from_model(MODEL)
    u, v = np.meshgrid(np.linspace(0, MODEL.width - 1, 21), np.linspace(0, MODEL.height - 1, 17))
    uv = np.column_stack([u.ravel(), v.ravel()])
    np.testing.assert_allclose(intr.undistort(uv), MODEL.pixels_to_normalised(uv), atol=1e-6)
    xy = MODEL.pixels_to_normalised(uv)
    np.testing.assert_allclose(intr.distort_to_pixels(xy), uv, atol=1e-8)
    frames = run(grasp_images[:3])
    for f in frames:
        np.testing.assert_allclose(f.xy, MODEL.pixels_to_normalised(f.uv), atol=1e-6)


def test_rotation_prior_predicts_a_pure_rotation():
    """With a pure rotation R the predicted pixels of distort(R x) are exact; check the helper maths."""
    intr = intrinsics_from_model(MODEL)
    rng = np.random.default_rng(2)
    xy0 = rng.uniform(-0.5, 0.5, (50, 2))
    R = exp(np.array([0.01, -0.02, 0.015]))
    rays = np.column_stack([xy0, np.ones(50)]) @ R.T
    xy1 = rays[:, :2] / rays[:, 2:]
    # a pure rotation satisfies the epipolar constraint for any translation direction
    for t in (np.array([1.0, 0, 0]), np.array([0.2, -0.5, 1.0])):
        assert epipolar_distance(xy0, xy1, R, t).max() < 1e-12
    uv1 = intr.distort_to_pixels(xy1)
    np.testing.assert_allclose(intr.undistort(uv1), xy1, atol=1e-9)
