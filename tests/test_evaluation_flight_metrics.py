"""tracking_metrics, step_metrics and estimation_metrics on flights with known answers."""
from __future__ import annotations

import math

import numpy as np
import pytest

from control import so3
from evaluation.flight_metrics import (estimation_metrics, nees, percentile_stats, position_covariance_world,
                                       step_metrics, tilt_deg, timing_metrics, tracking_metrics)
from evaluation.metrics import MetricsError
from evaluation.trajectory import PoseTrajectory, rots_to_quats


def test_tracking_metrics_known_offsets_and_tilt() -> None:
    n = 400
    t = np.arange(n) * 0.005
    rng = np.random.default_rng(0)
    p_d = rng.normal(size=(n, 3))
    v_d = rng.normal(size=(n, 3))
    p = p_d + [0.03, -0.04, 0.0]
    v = v_d + [0.0, 0.0, 0.2]
    q = np.tile(rots_to_quats(so3.from_euler_zyx(math.radians(20), 0, 1.0)[None]), (n, 1))
    q[:10] = rots_to_quats(so3.from_euler_zyx(0, math.radians(35), 0)[None])  # outside the mask
    mask = np.arange(n) >= 10
    m = tracking_metrics(t, p, v, q, p_d, v_d, mask)
    assert m["position_rmse_m"]["x"] == pytest.approx(0.03)
    assert m["position_rmse_m"]["y"] == pytest.approx(0.04)
    assert m["position_rmse_m"]["norm"] == pytest.approx(0.05)
    assert m["position_max_m"] == pytest.approx(0.05)
    assert m["velocity_rmse_mps"] == pytest.approx({"x": 0.0, "y": 0.0, "z": 0.2, "norm": 0.2})
    assert m["tilt_max_deg"] == pytest.approx(20.0)
    assert tracking_metrics(t, p, v, q, p_d, v_d)["tilt_max_deg"] == pytest.approx(35.0)
    assert all(isinstance(x, float) for x in m["position_rmse_m"].values())


def test_tilt_matches_so3() -> None:
    rng = np.random.default_rng(1)
    q = rng.normal(size=(50, 4))
    from evaluation.trajectory import quats_to_rots
    expect = [math.degrees(so3.tilt(R)) for R in quats_to_rots(q)]
    np.testing.assert_allclose(tilt_deg(q), expect, atol=1e-6)


def test_tracking_metrics_rejects_bad_input() -> None:
    z = np.zeros((5, 3))
    q = np.tile([1.0, 0, 0, 0], (5, 1))
    with pytest.raises(MetricsError, match="p_d"):
        tracking_metrics(np.arange(5.0), z, z, q, np.zeros((4, 3)), z)
    with pytest.raises(MetricsError, match="no samples"):
        tracking_metrics(np.arange(5.0), z, z, q, z, z, np.zeros(5, dtype=bool))
    with pytest.raises(MetricsError, match="boolean"):
        tracking_metrics(np.arange(5.0), z, z, q, z, z, np.ones(5))


def second_order_step(tau: np.ndarray, zeta: float, wn: float) -> np.ndarray:
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2), tau >= 0."""
    wd = wn * math.sqrt(1 - zeta**2)
    return 1 - np.exp(-zeta * wn * tau) * (np.cos(wd * tau) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * tau))


@pytest.mark.parametrize("zeta", [0.3, 0.5, 0.8])
def test_step_metrics_on_analytic_second_order_response(zeta: float) -> None:
    dt, wn = 0.001, 4.0
    t = np.arange(0.0, 30.0, dt)
    steps = [(3.0, 2, -1.0), (13.0, 0, 1.0), (23.0, 1, 0.5)]  # climb 1 m (NED), x +1 m, y +0.5 m
    p = np.tile([0.0, 0.0, -1.0], (len(t), 1))
    p_d = p.copy()
    for t0, ax, size in steps:
        tau = np.clip(t - t0, 0.0, None)
        p[:, ax] += size * np.where(t >= t0, second_order_step(tau, zeta, wn), 0.0)
        p_d[t >= t0, ax] += size
    out = step_metrics(t, p, [s[0] for s in steps], ["z", "x", "y"], [s[2] for s in steps], p_d=p_d)
    expect_os = math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    tau = np.arange(0.0, 10.0, dt)
    err = np.abs(second_order_step(tau, zeta, wn) - 1.0)
    expect_rise = tau[np.argmax(err < 0.1)]
    for a in "xyz":
        assert out["overshoot"][a] == pytest.approx(expect_os, abs=1e-4)
        assert out["rise_time_s"][a] == pytest.approx(expect_rise, abs=1.5 * dt)
    # Without p_d the baseline comes from the hover before the step: same answer here.
    out2 = step_metrics(t, p, [s[0] for s in steps], ["z", "x", "y"], [s[2] for s in steps])
    assert out2["overshoot"]["z"] == pytest.approx(expect_os, abs=1e-4)


def test_step_metrics_first_order_no_overshoot_and_never_reached() -> None:
    dt, tc = 0.002, 0.4
    t = np.arange(0.0, 10.0, dt)
    p = np.zeros((len(t), 3))
    p[:, 0] = np.where(t >= 2.0, 1.0 - np.exp(-(t - 2.0) / tc), 0.0)
    p[:, 1] = np.where(t >= 5.0, 0.5 * (t - 5.0) / 5.0, 0.0)  # too slow: never within 10 cm of +1
    out = step_metrics(t, p, [2.0, 5.0], [0, 1], 1.0)
    assert out["rise_time_s"]["x"] == pytest.approx(tc * math.log(10.0), abs=2 * dt)
    assert out["overshoot"]["x"] == 0.0
    assert out["rise_time_s"]["y"] is None


def test_step_metrics_rejects_bad_steps() -> None:
    t = np.arange(0.0, 10.0, 0.01)
    p = np.zeros((len(t), 3))
    with pytest.raises(MetricsError, match="at most once"):
        step_metrics(t, p, [1.0, 2.0], ["x", "x"], 1.0)
    with pytest.raises(MetricsError, match="axis"):
        step_metrics(t, p, [1.0], ["w"], 1.0)
    with pytest.raises(MetricsError, match="outside"):
        step_metrics(t, p, [20.0], ["x"], 1.0)
    with pytest.raises(MetricsError, match="length"):
        step_metrics(t, p, [1.0, 2.0], ["x"], 1.0)


def test_estimation_metrics_known_offsets() -> None:
    t = np.arange(0.0, 5.0, 0.005)
    rng = np.random.default_rng(2)
    p = np.cumsum(rng.normal(scale=0.01, size=(len(t), 3)), axis=0)
    R = np.array([so3.from_euler_zyx(0.1 * np.sin(s), 0.0, s) for s in t])
    gt = PoseTrajectory(t, p, rots_to_quats(R), v_w=np.gradient(p, t, axis=0))
    idx = np.r_[np.arange(0, len(t) - 1, 7), len(t) - 1]
    dR = so3.exp(np.array([0.0, 0.02, 0.0]))
    est = PoseTrajectory(t[idx] + 1e-9, p[idx] + [0.01, 0.0, -0.02], rots_to_quats(R[idx] @ dR),
                         v_w=gt.v_w[idx] + [0.0, 0.05, 0.0])
    m = estimation_metrics(gt, est)
    assert m["n_samples"] == len(idx) - 1  # the last one lies past the ground truth's end
    assert m["position_rmse_m"]["x"] == pytest.approx(0.01, abs=1e-6)
    assert m["position_rmse_m"]["z"] == pytest.approx(0.02, abs=1e-6)
    assert m["position_std_m"]["x"] == pytest.approx(0.0, abs=1e-6)
    assert m["velocity_rmse_mps"]["y"] == pytest.approx(0.05, abs=1e-4)
    assert m["orientation_psi_rmse"] == pytest.approx(1 - math.cos(0.02), rel=1e-4)
    assert m["orientation_psi_std"] == pytest.approx(0.0, abs=1e-9)
    assert m["orientation_rms_deg"] == pytest.approx(math.degrees(0.02), rel=1e-4)
    assert m["ate_m"] == pytest.approx(math.hypot(0.01, 0.02), abs=1e-6)  # no alignment takes the offset away
    assert m["nees_position_mean"] is None and m["nees_samples"] == 0  # no covariances given
    no_vel = estimation_metrics(gt, PoseTrajectory(est.t, est.p_w, est.q_wxyz))
    assert no_vel["velocity_rmse_mps"] is None


def random_spd(rng: np.random.Generator, n: int, scale: float = 0.01) -> np.ndarray:
    """n random symmetric positive definite 3x3 matrices with sigmas around ``scale``, anisotropic."""
    A = rng.normal(size=(n, 3, 3)) * scale
    return np.einsum("nij,nkj->nik", A, A) + np.eye(3) * (0.1 * scale) ** 2


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.array([so3.exp(w) for w in rng.normal(scale=1.5, size=(n, 3))])


def draw(rng: np.random.Generator, P: np.ndarray) -> np.ndarray:
    """One sample of N(0, P_i) per matrix, (n, 3)."""
    L = np.linalg.cholesky(P)
    return np.einsum("nij,nj->ni", L, rng.normal(size=(len(P), 3)))


def full_cov(P_pos_body: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(n, 9, 9) [rotation, position, velocity] covariances with the given position block and unrelated,
    much larger rotation and velocity blocks (so that taking the wrong block shows)."""
    n = len(P_pos_body)
    C = np.zeros((n, 9, 9))
    C[:, :3, :3] = random_spd(rng, n, 0.5)
    C[:, 3:6, 3:6] = P_pos_body
    C[:, 6:, 6:] = random_spd(rng, n, 2.0)
    return C


def test_nees_of_errors_drawn_from_their_covariance_averages_three() -> None:
    rng = np.random.default_rng(11)
    n = 20000
    P = random_spd(rng, n)
    x = nees(draw(rng, P), P)
    assert np.mean(x) == pytest.approx(3.0, abs=0.1)  # std of the mean: sqrt(6 / n) = 0.017
    assert np.var(x) == pytest.approx(6.0, rel=0.1)  # chi-square(3): variance 2 k
    assert nees(np.array([[0.02, 0.0, 0.0]]), np.eye(3)[None] * 1e-4)[0] == pytest.approx(4.0)
    # a covariance too small by 4 in every direction quadruples it: the test can tell an overconfident filter
    assert np.mean(nees(draw(rng, P), P / 4)) == pytest.approx(12.0, rel=0.05)


def test_rotated_covariance_gives_the_body_frame_nees() -> None:
    """Errors and covariances in the body frame, rotated consistently into W: the same NEES; the unrotated
    body covariance used with world errors gives a different (wrong) one."""
    rng = np.random.default_rng(12)
    n = 4000
    R = random_rotations(rng, n)
    P_b = random_spd(rng, n)
    e_b = draw(rng, P_b)
    e_w = np.einsum("nij,nj->ni", R, e_b)
    P_w = position_covariance_world(R, full_cov(P_b, rng))
    assert np.allclose(P_w, np.einsum("nij,njk,nlk->nil", R, P_b, R))
    assert np.allclose(nees(e_w, P_w), nees(e_b, P_b), rtol=1e-9)
    assert abs(np.mean(nees(e_w, P_b)) - 3.0) > 1.0  # forgetting the rotation is caught


def test_position_covariance_world_input_checks() -> None:
    with pytest.raises(MetricsError, match="cov must have shape"):
        position_covariance_world(np.eye(3)[None], np.eye(6)[None])
    with pytest.raises(MetricsError, match="R_wb must have shape"):
        position_covariance_world(np.eye(3), np.eye(9)[None])
    with pytest.raises(MetricsError, match="not positive definite"):
        nees(np.ones((1, 3)), -np.eye(3)[None])
    with pytest.raises(MetricsError, match="non-finite"):
        nees(np.full((1, 3), np.nan), np.eye(3)[None])


def consistent_estimate(seed: int, n: int = 3000):
    """A ground truth and an estimate whose position errors are drawn from the covariances it reports (body
    frame, as the smoother gives them), plus a few samples without a covariance."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.2
    R = random_rotations(rng, n)
    p = np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)
    gt = PoseTrajectory(t, p, rots_to_quats(R), v_w=rng.normal(size=(n, 3)))
    P_b = random_spd(rng, n)
    e_w = np.einsum("nij,nj->ni", R, draw(rng, P_b))
    P_w = position_covariance_world(R, full_cov(P_b, rng))
    P_w[::10] = np.nan  # these samples carry no covariance
    est = PoseTrajectory(t, p + e_w, rots_to_quats(R), v_w=gt.v_w)
    return gt, est, P_w, e_w


def test_estimation_metrics_nees_of_a_consistent_estimate() -> None:
    gt, est, P_w, e_w = consistent_estimate(13)
    m = estimation_metrics(gt, est, P_w)
    assert m["nees_samples"] == len(est) - len(est.t[::10])
    assert m["nees_position_mean"] == pytest.approx(3.0, abs=0.25)
    assert m["ate_m"] == pytest.approx(np.sqrt(np.mean(np.sum(e_w**2, axis=1))), rel=1e-9)
    assert m["position_std_m"]["y"] == pytest.approx(np.std(e_w[:, 1]), rel=1e-9)
    # an estimator whose covariance is twice too large reads about 1.5
    half = estimation_metrics(gt, est, 2 * P_w)["nees_position_mean"]
    assert half == pytest.approx(1.5, abs=0.15)
    all_nan = np.full_like(P_w, np.nan)
    assert estimation_metrics(gt, est, all_nan)["nees_position_mean"] is None
    with pytest.raises(MetricsError, match="position_cov_w must have shape"):
        estimation_metrics(gt, est, P_w[:-1])


def test_nees_is_taken_against_the_reference_it_is_given() -> None:
    """The ground truth has a motion-capture offset the estimator knows nothing about: NEES against it
    grows; against the true trajectory (nees_reference) it stays near 3, while the RMSE is the ground truth's."""
    truth, est, P_w, _ = consistent_estimate(14)
    mocap = PoseTrajectory(truth.t, truth.p_w + [0.02, 0.0, 0.0], truth.q_wxyz, truth.v_w)
    against_mocap = estimation_metrics(mocap, est, P_w)
    against_truth = estimation_metrics(mocap, est, P_w, nees_reference=truth)
    assert against_truth["nees_position_mean"] == pytest.approx(3.0, abs=0.25)
    assert against_mocap["nees_position_mean"] > 4.0
    assert against_truth["position_rmse_m"] == against_mocap["position_rmse_m"]
    short = truth.select(slice(0, len(truth) // 2))
    with pytest.raises(MetricsError, match="NEES reference"):
        estimation_metrics(mocap, est, P_w, nees_reference=short)


def test_timing_metrics() -> None:
    ms = list(np.arange(1.0, 101.0))  # 1 .. 100
    m = timing_metrics({"frontend_ms": [], "backend_keyframe_ms": ms, "backend_frame_ms": [1.0, 2.0, 6.0],
                        "front_us": [5.0, 7.0, float("nan")]})
    assert m["frontend_ms"] == {"median": None, "p99": None}
    assert m["backend_keyframe_ms"]["median"] == pytest.approx(50.5)
    assert m["backend_keyframe_ms"]["p99"] == pytest.approx(np.percentile(ms, 99))
    assert m["front_us"] == {"median": 6.0, "p99": pytest.approx(6.98)}
    assert m["backend_ms_per_frame_mean"] == pytest.approx(3.0)
    assert timing_metrics({})["backend_ms_per_frame_mean"] is None
    assert percentile_stats([2.0]) == {"median": 2.0, "p99": 2.0}
