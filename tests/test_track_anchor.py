"""Anchored tracks (estimator/track_anchor.py): the affine alignment recovers known warps, fails safe on bad
patches, and in the front end bounds the tracks' error against the true points where KLT alone drifts."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from control.so3 import from_euler_zyx
from estimator import track_anchor as ta
from estimator.frontend import Frontend, FrontendOptions
from phonepilot.vio_data import intrinsics_of, render_sequence, track_errors
from sim.camera import CameraModel

HALF = 7


def texture(seed: int = 0, size: int = 160) -> np.ndarray:
    """A smooth random grey texture (size, size) float32 [0, 255]."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (size, size)).astype(np.float32), (0, 0), 2.0)
    return (img - img.min()) / (img.max() - img.min()) * 255.0


def affine_image(img: np.ndarray, A: np.ndarray) -> np.ndarray:
    """img warped so that the point x of img lands at A @ [x, 1] (A (2, 3))."""
    return cv2.warpAffine(img, A, img.shape[::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def test_singular_values_match_numpy():
    m = np.random.default_rng(1).normal(size=(200, 2, 2))
    lo, hi = ta.singular_values_2x2(m)
    sv = np.linalg.svd(m, compute_uv=False)
    np.testing.assert_allclose(hi, sv[:, 0], atol=1e-12)
    np.testing.assert_allclose(lo, sv[:, 1], atol=1e-12)


@pytest.mark.parametrize("scale, angle_deg, shear", [(1.0, 0.0, 0.0), (1.12, 0.0, 0.0), (0.9, 4.0, 0.05)])
def test_affine_alignment_recovers_a_known_warp(scale, angle_deg, shear):
    img = texture()
    rng = np.random.default_rng(2)
    uv0 = rng.uniform(40, 120, (30, 2))
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    L = scale * np.array([[c, -s], [s, c]]) @ np.array([[1.0, shear], [0.0, 1.0]])
    centre = np.array([80.0, 80.0])
    A = np.column_stack([L, centre + np.array([0.37, -0.21]) - L @ centre])
    moved = affine_image(img, A)
    truth = uv0 @ L.T + A[:, 2]
    anchors = ta.make_anchors(img, uv0, HALF)
    start = truth + rng.uniform(-0.6, 0.6, truth.shape)  # as far off as KLT's positions may be
    uv, res = ta.align(moved, start, anchors, HALF, iterations=10)
    err = np.linalg.norm(uv - truth, axis=1)
    assert np.median(err) < 0.08 and err.max() < 0.15, err  # bilinear sampling's interpolation bias ~0.05 px
    np.testing.assert_allclose(anchors.linear, np.repeat(L[None], len(uv0), 0), atol=0.02)
    assert np.all(res < 0.05 * anchors.contrast)


def test_translation_alone_is_biased_by_a_scale_change_the_affine_warp_is_not():
    """Why the warp is affine: under a 12 % scale change a translation-only alignment (its linear part pinned
    at identity by re-anchoring every step) lands off the point."""
    img = texture(3)
    uv0 = np.random.default_rng(4).uniform(40, 120, (40, 2))
    L = 1.12 * np.eye(2)
    A = np.column_stack([L, np.array([80.0, 80.0]) - L @ np.array([80.0, 80.0])])
    moved = affine_image(img, A)
    truth = uv0 @ L.T + A[:, 2]
    affine_err, trans_err = [], []
    for k in range(len(uv0)):
        a = ta.make_anchors(img, uv0[k:k + 1], HALF)
        uv, _ = ta.align(moved, truth[k:k + 1], a, HALF, iterations=10)
        affine_err.append(np.linalg.norm(uv - truth[k]))
        b = ta.make_anchors(img, uv0[k:k + 1], HALF)
        p = truth[k:k + 1].copy()
        for _ in range(10):  # translation only: a single step, then the linear part back to identity
            p, _ = ta.align(moved, p, b, HALF, iterations=1)
            b.linear[:] = np.eye(2)
        trans_err.append(np.linalg.norm(p - truth[k]))
    assert np.median(affine_err) < 0.08
    assert np.median(trans_err) > 2 * np.median(affine_err)


def test_untextured_and_diverging_patches_fail_safe():
    flat = np.full((100, 100), 128.0, np.float32)
    anchors = ta.make_anchors(flat, np.array([[50.0, 50.0]]), HALF)
    assert not np.any(anchors.h_inv)  # no texture: nothing to align
    uv, res = ta.align(flat, np.array([[50.3, 49.8]]), anchors, HALF)
    np.testing.assert_array_equal(uv, [[50.3, 49.8]])
    assert np.isinf(res[0])
    img = texture(5)
    anchors = ta.make_anchors(img, np.array([[80.0, 80.0]]), HALF)
    noise = np.random.default_rng(6).uniform(0, 255, img.shape).astype(np.float32)  # a different image
    uv, res = ta.align(noise, np.array([[80.0, 80.0]]), anchors, HALF, iterations=20)
    assert np.all(np.isnan(uv)) or np.linalg.norm(uv - 80.0) < 3.0  # diverged (NaN) or stayed near
    assert np.isfinite(uv).all() or np.isinf(res).all()


def test_pending_anchors_are_taken_at_the_next_refined_frame():
    img = texture(7).astype(np.uint8)
    img = np.pad(np.tile(img, (2, 2)), ((0, 0), (0, 0)))[:240, :320].copy()
    fe = Frontend(intrinsics_of(CameraModel()))
    f0 = fe.process(0.0, img, anchor=False)
    assert len(f0) > 20 and not fe._state.anchors.taken.any()
    f1 = fe.process(1 / 30, img, anchor=True)  # no rotation prior: the 5-point RANSAC on zero motion
    assert fe._state.anchors.taken.all()
    np.testing.assert_allclose(f1.uv[:len(f0)], f0.uv, atol=0.05)  # the same image: nothing moved


MODEL = CameraModel()
DT = 1.0 / 30.0


def approach_pose(t: float) -> tuple[np.ndarray, np.ndarray]:
    """Flying forward toward a wall and sideways while yawing a little: patches grow and shear."""
    R_wb = from_euler_zyx(0.02 * np.sin(3 * t), 0.03, 0.15 * np.sin(1.2 * t))
    p_wb = np.array([-0.3 + 0.5 * t, 0.3 * np.sin(1.5 * t), -1.0])
    return MODEL.camera_pose(R_wb, p_wb)


@pytest.fixture(scope="module")
def approach_images() -> list[np.ndarray]:
    return render_sequence("grasp_lab", [approach_pose(k * DT) for k in range(60)], MODEL, seed=0)


def refined_frame_errors(images, options: FrontendOptions, min_age: int) -> np.ndarray:
    """Errors [px] against the true points of the observations at least min_age frames after each track's
    first, on the refined frames (every 5th: the smoother's keyframes)."""
    fe = Frontend(intrinsics_of(MODEL), options)
    poses = [approach_pose(k * DT) for k in range(len(images))]
    frames = [fe.process(k * DT, img, poses[k][0].T @ poses[k - 1][0] if k else None, anchor=k % 5 == 0)
              for k, img in enumerate(images)]
    err = track_errors("grasp_lab", poses, frames, MODEL)
    return err[(err[:, 0] >= min_age) & (err[:, 1] % 5 == 0), 2]


def test_anchored_tracks_stay_on_their_points_where_klt_drifts(approach_images):
    anchored = refined_frame_errors(approach_images, FrontendOptions(), 30)
    klt = refined_frame_errors(approach_images, FrontendOptions(anchor=False), 30)
    assert len(anchored) > 100 and len(klt) > 100
    assert np.median(anchored) < 0.5 * np.median(klt), (np.median(anchored), np.median(klt))
    assert np.percentile(anchored, 90) < np.percentile(klt, 90)


def test_many_tracks_are_aligned_in_chunks():
    """cv2.remap limits a map's side to SHRT_MAX rows; 2500 patches of 15 x 15 need more."""
    img = texture(8, 400)
    uv = np.random.default_rng(9).uniform(20, 380, (2500, 2))
    anchors = ta.make_anchors(img, uv, HALF)
    pos, res = ta.align(img, uv + 0.3, anchors, HALF, iterations=6)
    assert np.median(np.linalg.norm(pos - uv, axis=1)) < 0.02


@pytest.mark.parametrize("bad", [dict(anchor_half=7.0), dict(anchor_half=1), dict(anchor_iterations=0),
                                 dict(anchor_max_shift_px=-1.0), dict(anchor_retake=float("nan")),
                                 dict(anchor_max_deformation=0.0)])
def test_bad_anchor_options_are_refused(bad):
    from estimator.frontend import FrontendError
    with pytest.raises(FrontendError, match="anchor"):
        FrontendOptions(**bad)
