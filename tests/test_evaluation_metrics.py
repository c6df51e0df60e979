"""Identities and properties of evaluation.metrics on random samples."""
from __future__ import annotations

import math

import numpy as np
import pytest

from control import so3
from evaluation.metrics import (Alignment, MetricsError, align, align_position_yaw, align_umeyama,
                                angle_errors_deg, ate, axis_stats, error_stats, orientation_stats,
                                psi_errors, rotation_angles, rpe, rpe_pairs)
from evaluation.trajectory import PoseTrajectory, TrajectoryError, quats_to_rots

SEEDS = range(5)


def random_rots(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return quats_to_rots(q)


def random_traj(rng: np.random.Generator, n: int = 80) -> PoseTrajectory:
    t = np.arange(n) * 0.05
    q = rng.normal(size=(n, 4))
    return PoseTrajectory(t, rng.normal(scale=2.0, size=(n, 3)), q, v_w=rng.normal(size=(n, 3)))


def random_alignment(rng: np.random.Generator, scale: float = 1.0) -> Alignment:
    return Alignment(random_rots(rng, 1)[0], rng.normal(scale=5.0, size=3), scale)


@pytest.mark.parametrize("seed", SEEDS)
def test_rmse_squared_is_mean_squared_plus_std_squared(seed: int) -> None:
    rng = np.random.default_rng(seed)
    e = rng.normal(loc=rng.normal(), scale=rng.uniform(0.1, 3), size=200)
    s = error_stats(e)
    assert s.rmse**2 == pytest.approx(s.mean**2 + s.std**2, rel=1e-12)
    E = rng.normal(loc=rng.normal(size=3), size=(200, 3))
    a = axis_stats(E)
    np.testing.assert_allclose(a.rmse**2, a.mean**2 + a.std**2, rtol=1e-12)
    assert a.rmse_norm**2 == pytest.approx(np.sum(a.rmse**2), rel=1e-12)  # norm RMSE = sqrt(mean |e|^2)
    assert set(a.rmse_dict()) == {"x", "y", "z", "norm"}


def test_stats_reject_bad_input() -> None:
    with pytest.raises(MetricsError):
        error_stats(np.array([]))
    with pytest.raises(MetricsError):
        axis_stats(np.zeros((4, 2)))
    with pytest.raises(MetricsError, match="non-finite"):
        error_stats(np.array([1.0, np.nan]))


@pytest.mark.parametrize("seed", SEEDS)
def test_psi_range_and_cosine_relation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    R, R_d = random_rots(rng, 500), random_rots(rng, 500)
    p = psi_errors(R, R_d)
    assert np.all(p >= -1e-12) and np.all(p <= 2.0 + 1e-12)
    ang = np.radians(angle_errors_deg(R, R_d))
    np.testing.assert_allclose(p, 1.0 - np.cos(ang), atol=1e-12)
    for i in range(5):
        assert p[i] == pytest.approx(so3.psi(R[i], R_d[i]), abs=1e-12)
        assert ang[i] == pytest.approx(so3.angle_between(R[i], R_d[i]), abs=1e-7)
    assert np.all(psi_errors(R, R) < 1e-12)


def test_rotation_angle_accurate_near_zero_and_pi() -> None:
    for theta in (1e-10, 1e-5, 0.3, math.pi - 1e-7, math.pi):
        R = so3.exp(np.array([0.0, theta, 0.0]))
        assert rotation_angles(R)[0] == pytest.approx(theta, rel=1e-9, abs=1e-15)


def test_orientation_stats_on_known_angle() -> None:
    R_d = np.repeat(np.eye(3)[None], 10, axis=0)
    R = np.array([so3.exp(np.array([0.0, 0.0, 0.1]))] * 10)
    o = orientation_stats(R, R_d)
    assert o.psi_rmse == pytest.approx(1 - math.cos(0.1), rel=1e-12)
    assert o.psi_std == pytest.approx(0.0, abs=1e-15)
    assert o.angle_rmse_deg == pytest.approx(math.degrees(0.1), rel=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("mode", ["se3", "sim3"])
def test_aligning_to_transformed_copy_gives_zero_ate(seed: int, mode: str) -> None:
    rng = np.random.default_rng(seed)
    ref = random_traj(rng)
    g = random_alignment(rng, scale=rng.uniform(0.5, 2.0) if mode == "sim3" else 1.0)
    est = g.apply(ref)
    res = ate(ref, est, mode)  # type: ignore[arg-type]
    assert res.stats.rmse < 1e-9 and res.stats.max < 1e-9
    assert res.alignment.s == pytest.approx(1.0 / g.s, rel=1e-9)
    # The recovered alignment is the inverse of g.
    np.testing.assert_allclose(res.alignment.matrix @ g.matrix, np.eye(4), atol=1e-9)


@pytest.mark.parametrize("seed", SEEDS)
def test_origin_alignment_of_transformed_copy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ref = random_traj(rng)
    est = random_alignment(rng).apply(ref)
    res = ate(ref, est, "origin")
    assert res.stats.max < 1e-9
    assert res.errors[0] < 1e-12


@pytest.mark.parametrize("seed", SEEDS)
def test_alignment_is_invariant_to_frame_order(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(60, 3))
    y = x @ random_rots(rng, 1)[0].T + rng.normal(scale=0.1, size=(60, 3)) + 3.0
    perm = rng.permutation(60)
    for fn in (lambda a, b: align_umeyama(a, b), lambda a, b: align_umeyama(a, b, True), align_position_yaw):
        a1, a2 = fn(x, y), fn(x[perm], y[perm])
        np.testing.assert_allclose(a1.matrix, a2.matrix, atol=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_umeyama_is_optimal_against_perturbations(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(40, 3))
    y = x @ random_rots(rng, 1)[0].T + rng.normal(scale=0.3, size=(40, 3))
    a = align_umeyama(x, y)
    cost = np.sum((y - a.apply_points(x)) ** 2)
    for _ in range(20):
        d = Alignment(so3.exp(rng.normal(scale=1e-3, size=3)) @ a.R, a.t + rng.normal(scale=1e-3, size=3))
        assert np.sum((y - d.apply_points(x)) ** 2) >= cost
    assert np.linalg.det(a.R) == pytest.approx(1.0)


@pytest.mark.parametrize("seed", SEEDS)
def test_position_yaw_alignment_recovers_yaw_and_translation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-math.pi, math.pi)
    g = Alignment(so3.from_euler_zyx(0.0, 0.0, yaw), rng.normal(scale=3.0, size=3))
    p_ref = rng.normal(size=(50, 3))
    p_est = (p_ref - g.t) @ g.R  # p_ref = R p_est + t
    a = align_position_yaw(p_est, p_ref)
    np.testing.assert_allclose(a.R, g.R, atol=1e-12)
    np.testing.assert_allclose(a.t, g.t, atol=1e-12)
    assert a.R[2, 2] == 1.0 and a.R[0, 2] == 0.0  # about e3 only: z unchanged


def test_position_yaw_keeps_vertical_and_is_optimal() -> None:
    rng = np.random.default_rng(9)
    x = rng.normal(size=(30, 3))
    y = x + rng.normal(scale=0.2, size=(30, 3))
    a = align_position_yaw(x, y)
    cost = np.sum((y - a.apply_points(x)) ** 2)
    for dyaw in (-1e-3, 1e-3):
        R = so3.from_euler_zyx(0, 0, dyaw) @ a.R
        b = Alignment(R, np.mean(y, 0) - R @ np.mean(x, 0))
        assert np.sum((y - b.apply_points(x)) ** 2) >= cost


def test_alignment_rejects_degenerate_and_unassociated() -> None:
    with pytest.raises(MetricsError, match="degenerate"):
        align_umeyama(np.zeros((5, 3)), np.zeros((5, 3)))
    with pytest.raises(MetricsError, match="at least"):
        align_umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    rng = np.random.default_rng(0)
    a, b = random_traj(rng, 10), random_traj(rng, 12)
    with pytest.raises(TrajectoryError, match="not associated"):
        ate(a, b)
    with pytest.raises(MetricsError, match="unknown alignment"):
        align(a, a, "bogus")  # type: ignore[arg-type]


@pytest.mark.parametrize("seed", SEEDS)
def test_rpe_zero_for_globally_transformed_copy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ref = random_traj(rng)
    est = random_alignment(rng).apply(ref)
    r = rpe(ref, est, delta=3, all_pairs=True)
    assert r.translation_stats.max < 1e-9 and r.rotation_stats_deg.max < 1e-6


def test_rpe_sees_a_constant_body_offset_per_step() -> None:
    # est moves 1 mm further per frame along x than ref: RPE translation = 1 mm * delta
    n = 20
    t = np.arange(n) * 0.1
    q = np.tile([1.0, 0, 0, 0], (n, 1))
    ref = PoseTrajectory(t, np.c_[t, 0 * t, 0 * t], q)
    est = PoseTrajectory(t, np.c_[t + 0.001 * np.arange(n), 0 * t, 0 * t], q)
    r = rpe(ref, est, delta=2)
    np.testing.assert_allclose(r.translation, 0.002, atol=1e-12)
    assert r.pairs.tolist()[:3] == [[0, 2], [2, 4], [4, 6]]


def test_rpe_pairs() -> None:
    assert rpe_pairs(7, 3).tolist() == [[0, 3], [3, 6]]
    assert rpe_pairs(5, 2, all_pairs=True).tolist() == [[0, 2], [1, 3], [2, 4]]
    with pytest.raises(MetricsError):
        rpe_pairs(5, 0)
