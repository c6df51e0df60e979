"""The paper's 200 Hz UKF (estimator/ukf.py): the unscented transform, the update, tracking the simulated
figure-8, the delayed-pose replay against the naive filter, covariance health, bad input."""
import math

import numpy as np
import pytest

from control import so3
from estimator.smoother_options import PriorSigmas
from estimator.types import ImuSample, NavEstimate
from estimator.ukf import Ukf, UkfError, UkfOptions, exp_batch, log_batch, unscented_transform
from phonepilot.vio_data import fly

T_START, T_EVAL, DURATION = 5.0, 10.0, 20.0  # filter start (hover), the figure-8 from 10 s, end [s]


@pytest.fixture(scope="module")
def ideal():
    """20 s of the 0.9 m/s figure-8 (the 8 from 10 s) with an ideal phone IMU."""
    return fly(True, DURATION)["log"]


@pytest.fixture(scope="module")
def noisy():
    """The same with the default phone IMU (noise, turn-on biases, 0.5 % scale and misalignment)."""
    return fly(False, DURATION)["log"]


def truth(L, t: float) -> NavEstimate:
    """The true state at t [s], interpolated between the 200 Hz samples (rotation on the geodesic)."""
    k = min(max(int(np.searchsorted(L["t"], t)), 1), len(L["t"]) - 1)
    u = (t - L["t"][k - 1]) / (L["t"][k] - L["t"][k - 1])
    R0, R1 = so3.quat_to_rot(L["q_wxyz"][k - 1]), so3.quat_to_rot(L["q_wxyz"][k])
    return NavEstimate(float(t), R0 @ so3.exp(u * so3.log(R0.T @ R1)), (1 - u) * L["p_w"][k - 1] + u * L["p_w"][k],
                       (1 - u) * L["v_w"][k - 1] + u * L["v_w"][k])


def imu_samples(L):
    return [ImuSample(float(t), a, g) for t, a, g in zip(L["t"], L["imu_accel_b"], L["imu_gyro_b"])]


def run(L, options=UkfOptions(), delay=0.05, sigma_p=0.01, sigma_r=math.radians(0.5), seed=1, check_cov=False):
    """Initialise at the truth at T_START (biases unknown: zero), feed every IMU sample and 30 Hz truth poses with
    Gaussian noise, each delivered ``delay`` s after its capture. Returns the position errors (N, 3) [m] and
    attitude errors (N,) [rad] at 200 Hz from T_EVAL, and the filter; with ``check_cov`` also the position NEES
    (N,) (error in the body frame against the returned NavState covariance)."""
    rng = np.random.default_rng(seed)
    k0 = int(round(T_START * 200))
    ukf = Ukf(options)
    x0 = truth(L, L["t"][k0])
    ukf.initialize(NavEstimate(x0.t, x0.R_wb, x0.p_w, x0.v_w))
    poses = []
    for tc in np.arange(math.ceil(T_START * 30) + 1, int(DURATION * 30)) / 30.0:
        x = truth(L, tc)
        poses.append((tc + delay, NavEstimate(tc, x.R_wb @ so3.exp(sigma_r * rng.standard_normal(3)),
                                              x.p_w + sigma_p * rng.standard_normal(3), x.v_w)))
    ep, er, nees, pi = [], [], [], 0
    for k, s in enumerate(imu_samples(L)[k0 + 1:], k0 + 1):
        out = ukf.add_imu(s)
        while pi < len(poses) and poses[pi][0] <= s.t + 1e-9:
            out = ukf.add_pose(poses[pi][1])
            pi += 1
        if check_cov:
            assert np.array_equal(out.cov, out.cov.T) and np.min(np.linalg.eigvalsh(out.cov)) > 0.0, s.t
            P = ukf.covariance
            assert np.array_equal(P, P.T) and np.min(np.linalg.eigvalsh(P)) > 0.0, s.t
        if s.t >= T_EVAL:
            ep.append(out.p_w - L["p_w"][k])
            er.append(so3.angle_between(out.R_wb, so3.quat_to_rot(L["q_wxyz"][k])))
            if check_cov:
                e_b = out.R_wb.T @ ep[-1]
                nees.append(e_b @ np.linalg.solve(out.cov[3:6, 3:6], e_b))
    if check_cov:
        return np.array(ep), np.array(er), ukf, np.array(nees)
    return np.array(ep), np.array(er), ukf


def rmse(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))


# --- mathematical properties -------------------------------------------------------------------------------------

@pytest.mark.parametrize("alpha,kappa", [(1.0, 0.0), (0.5, 0.0), (1e-3, 0.0), (1.0, 2.0)])
def test_unscented_transform_of_a_linear_map_is_the_linear_result(alpha, kappa):
    rng = np.random.default_rng(3)
    n, m = 12, 5
    mean, A, b = rng.standard_normal(n), rng.standard_normal((m, n)), rng.standard_normal(m)
    B = rng.standard_normal((n, n))
    P = B @ B.T + 0.1 * np.eye(n)
    mu, C = unscented_transform(mean, P, lambda X: X @ A.T + b, alpha=alpha, kappa=kappa)
    scale = 1.0 if alpha > 0.1 else 1e6  # W_0 ~ -1/alpha^2 costs digits
    assert np.allclose(mu, A @ mean + b, rtol=0, atol=1e-12 * scale)
    assert np.allclose(C, A @ P @ A.T, rtol=0, atol=1e-11 * scale * np.abs(A @ P @ A.T).max())


def test_batched_exp_and_log_match_so3_and_invert_each_other():
    rng = np.random.default_rng(0)
    for scale in (1e-7, 1e-3, 0.1, 1.0, 3.0):
        phi = scale * rng.standard_normal((50, 3))
        phi = phi[np.linalg.norm(phi, axis=1) < math.pi - 1e-3]
        R = exp_batch(phi)
        assert np.allclose(R, [so3.exp(p) for p in phi], atol=1e-14)
        assert np.allclose(log_batch(R), phi, rtol=1e-9, atol=1e-15)


def test_prediction_of_position_and_velocity_equals_the_linear_kalman_prediction():
    """With (almost) no attitude and bias uncertainty the propagation of p, v is linear: the sigma-point
    covariance must be F P F^T + Q exactly."""
    o = UkfOptions()
    ukf = Ukf(o)
    ukf.initialize(NavEstimate(0.0, so3.from_euler_zyx(0.1, -0.2, 0.7), np.zeros(3), np.array([1.0, 0.0, 0.0])),
                   PriorSigmas(rotation=1e-10, position=0.3, velocity=0.2, accel_bias=1e-10, gyro_bias=1e-10))
    P0 = ukf.covariance
    dt = 0.005
    ukf.add_imu(ImuSample(dt, np.array([0.3, -0.2, -9.7]), np.array([0.2, 0.1, -0.3])))
    F = np.eye(6)
    F[0:3, 3:6] = dt * np.eye(3)
    q = o.accel_noise_density ** 2
    Q = np.block([[q * dt ** 3 / 3 * np.eye(3), q * dt ** 2 / 2 * np.eye(3)],
                  [q * dt ** 2 / 2 * np.eye(3), q * dt * np.eye(3)]])
    expected = F @ P0[3:9, 3:9] @ F.T + Q
    assert np.allclose(ukf.covariance[3:9, 3:9], expected, rtol=1e-10, atol=1e-14)


def test_a_pose_at_the_estimate_leaves_the_state_and_shrinks_the_covariance_by_the_kalman_gain():
    ukf = Ukf(UkfOptions(pose_rotation_sigma=0.02, pose_position_sigma=0.05))
    x = ukf.initialize(NavEstimate(0.0, so3.exp(np.array([0.1, 0.2, 0.3])), np.ones(3), np.zeros(3)))
    P = ukf.covariance
    out = ukf.add_pose(NavEstimate(0.0, x.R_wb, x.p_w, x.v_w))
    assert np.allclose(out.R_wb, x.R_wb, atol=1e-15) and np.allclose(out.p_w, x.p_w, atol=1e-15)
    Rm = np.diag([0.02 ** 2] * 3 + [0.05 ** 2] * 3)
    S = P[0:6, 0:6] + Rm
    expected = P - P[:, 0:6] @ np.linalg.solve(S, P[0:6, :])
    assert np.allclose(ukf.covariance, expected, rtol=1e-9, atol=1e-16)


def test_the_pose_covariance_is_rotated_from_the_body_into_the_world():
    """A pose yawed 90 deg whose position is sure along body y (= world -x) and unsure along body x (= world y):
    the update must pull world x to the measurement and leave world y."""
    ukf = Ukf()
    ukf.initialize(NavEstimate(0.0, np.eye(3), np.zeros(3), np.zeros(3)),
                   PriorSigmas(rotation=1e-3, position=0.1, velocity=0.1))
    R_m = so3.from_euler_zyx(0.0, 0.0, math.pi / 2)
    cov = np.diag([1e-6] * 3 + [10.0 ** 2, 1e-4 ** 2, 1e-4 ** 2] + [1.0] * 3)
    out = ukf.add_pose(NavEstimate(0.0, R_m, np.array([0.1, 0.1, 0.0]), np.zeros(3), cov=cov))
    assert abs(out.p_w[0] - 0.1) < 1e-4 and abs(out.p_w[1]) < 1e-3, out.p_w
    # the returned covariance is in GTSAM's NavState frames: position in the body
    assert np.allclose(out.cov[3:6, 3:6], out.R_wb.T @ ukf.covariance[3:6, 3:6] @ out.R_wb)


def test_initial_covariance_round_trips_through_the_navstate_convention():
    R = so3.from_euler_zyx(0.3, -0.1, 2.0)
    B = np.random.default_rng(1).standard_normal((9, 9))
    cov = 1e-4 * (B @ B.T + np.eye(9))
    out = Ukf().initialize(NavEstimate(1.0, R, np.zeros(3), np.zeros(3), cov=cov))
    assert np.allclose(out.cov, cov, rtol=1e-12, atol=1e-18)


# --- the figure-8 ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("gyro_bias", [True, False])
def test_ideal_imu_and_exact_delayed_poses_track_the_truth(ideal, gyro_bias):
    ep, er, ukf = run(ideal, UkfOptions(estimate_gyro_bias=gyro_bias, pose_position_sigma=1e-3,
                                        pose_rotation_sigma=1e-3), sigma_p=0.0, sigma_r=0.0)
    # measured 0.013 mm RMSE: the truth poses are interpolated between 200 Hz samples
    assert np.max(np.linalg.norm(ep, axis=1)) < 2e-4 and np.degrees(np.max(er)) < 2e-3, \
        (np.max(np.linalg.norm(ep, axis=1)), np.degrees(np.max(er)))
    assert np.max(np.abs(ukf.latest.b_a)) < 2e-3


def test_replay_beats_the_naive_filter_on_delayed_poses_and_nears_the_undelayed_one(noisy):
    """30 Hz poses (1 cm, 0.5 deg) 50 ms late, default phone IMU: with replay the 200 Hz position RMSE stays near
    the undelayed filter's; applying the late poses as if they were measured now lags along the path."""
    e_replay, r_replay, ukf, nees = run(noisy, check_cov=True)
    e_naive, _, _ = run(noisy, UkfOptions(replay=False))
    e_now, _, _ = run(noisy, delay=0.0)
    a, b, c = rmse(e_replay), rmse(e_naive), rmse(e_now)
    # measured 5.8, 35 and 5.4 mm
    assert a < 0.3 * b and a < 1.2 * c + 1e-3, (a, b, c)
    assert a < 0.01 and np.degrees(np.sqrt(np.mean(r_replay ** 2))) < 0.15
    assert 1.5 < np.mean(nees) < 6.0, np.mean(nees)  # consistent covariance: 3 (measured 2.9)
    b_g_true = noisy["imu_b_g"][-1]
    assert np.max(np.abs(ukf.latest.b_g - b_g_true)) < 1e-3, (ukf.latest.b_g, b_g_true)


def test_a_late_pose_with_replay_gives_the_state_of_the_pose_delivered_on_time(noisy):
    """The same pose delivered at its capture time or 10 samples later (with replay): the same state after."""
    imu = imu_samples(noisy)
    x0 = truth(noisy, imu[1000].t)
    pose = truth(noisy, (imu[1020].t + imu[1021].t) / 2)  # between two samples
    pose = NavEstimate(pose.t, pose.R_wb @ so3.exp(np.array([0.01, -0.01, 0.02])), pose.p_w + 0.02, pose.v_w)
    a, b = Ukf(), Ukf()
    for f in (a, b):
        f.initialize(NavEstimate(x0.t, x0.R_wb, x0.p_w, x0.v_w))
    for k in range(1001, 1040):
        a.add_imu(imu[k])
        b.add_imu(imu[k])
        if k == 1021:
            a.add_pose(pose)
        if k == 1031:
            b.add_pose(pose)
    xa, xb = a.latest, b.latest
    assert np.array_equal(xa.p_w, xb.p_w) and np.array_equal(xa.R_wb, xb.R_wb) and np.array_equal(xa.cov, xb.cov)


def test_initializing_in_the_past_replays_the_buffered_samples(noisy):
    imu = imu_samples(noisy)
    x0 = truth(noisy, imu[1000].t)
    late, now = Ukf(), Ukf()
    for s in imu[990:1010]:
        assert late.add_imu(s) is None
    late.initialize(x0)
    now.initialize(x0)
    for s in imu[1001:1010]:
        now.add_imu(s)
    assert late.latest.t == now.latest.t and np.array_equal(late.latest.p_w, now.latest.p_w)
    assert np.array_equal(late.covariance, now.covariance)


# --- bad input ---------------------------------------------------------------------------------------------------

def _snapshot(ukf: Ukf):
    x = ukf.latest
    return (x.t, x.R_wb.copy(), x.p_w.copy(), x.v_w.copy(), x.b_a.copy(), x.b_g.copy(), ukf.covariance)


def _same(a, b) -> bool:
    return all(np.array_equal(u, v) for u, v in zip(a, b))


def test_bad_input_is_refused_by_name_and_changes_nothing(noisy):
    imu = imu_samples(noisy)
    x0 = truth(noisy, imu[1000].t)
    ukf, twin = Ukf(UkfOptions(buffer_s=0.2)), Ukf(UkfOptions(buffer_s=0.2))
    with pytest.raises(UkfError, match="before initialize"):
        ukf.add_pose(x0)
    for f in (ukf, twin):
        f.initialize(x0)
        for s in imu[1001:1100]:
            f.add_imu(s)
    good_pose = truth(noisy, imu[1090].t)
    ukf.add_pose(good_pose)
    twin.add_pose(good_pose)
    s_next = imu[1100]
    nan3 = np.array([np.nan, 0.0, 0.0])
    bad_cov = np.eye(9)
    bad_cov[0, 0] = -1.0
    asym = np.eye(9) * 1e-4
    asym[0, 1] = 1e-5
    R_bad = np.eye(3) * 1.1
    cases = [
        (lambda: ukf.add_imu(ImuSample(s_next.t, nan3, s_next.gyro_b)), "non-finite"),
        (lambda: ukf.add_imu(ImuSample(s_next.t, s_next.accel_b, np.zeros(2))), r"shape \(3,\)"),
        (lambda: ukf.add_imu(imu[1099]), "not after the previous"),  # duplicate
        (lambda: ukf.add_imu(imu[1050]), "not after the previous"),  # out of order
        (lambda: ukf.add_imu(ImuSample(s_next.t + 0.5, s_next.accel_b, s_next.gyro_b)), "gap"),
        (lambda: ukf.add_pose(truth(noisy, imu[1100].t)), "from the future"),
        (lambda: ukf.add_pose(truth(noisy, imu[1050].t)), "older than the buffer"),
        (lambda: ukf.add_pose(truth(noisy, imu[1085].t)), "older than the previous pose"),
        (lambda: ukf.add_pose(NavEstimate(imu[1095].t, np.eye(3), nan3, np.zeros(3))), "p_w has non-finite"),
        (lambda: ukf.add_pose(NavEstimate(imu[1095].t, R_bad, np.zeros(3), np.zeros(3))), "not a rotation"),
        (lambda: ukf.add_pose(NavEstimate(imu[1095].t, np.eye(3), np.zeros(3), np.zeros(3), cov=bad_cov)),
         "not positive semi-definite"),
        (lambda: ukf.add_pose(NavEstimate(imu[1095].t, np.eye(3), np.zeros(3), np.zeros(3), cov=asym)),
         "not symmetric"),
        (lambda: ukf.add_pose(NavEstimate(imu[1095].t, np.eye(3), np.zeros(3), np.zeros(3), cov=np.eye(6))),
         r"shape \(9, 9\)"),
        (lambda: ukf.initialize(NavEstimate(math.nan, np.eye(3), np.zeros(3), np.zeros(3))), "not finite"),
        (lambda: ukf.initialize(x0, PriorSigmas(position=0.0)), "position must be"),
    ]
    for call, message in cases:
        before = _snapshot(ukf)
        with pytest.raises(UkfError, match=message):
            call()
        assert _same(before, _snapshot(ukf)), message
    # the refused calls left no trace: it goes on exactly as its twin that never saw them
    for f in (ukf, twin):
        for s in imu[1100:1120]:
            f.add_imu(s)
        f.add_pose(truth(noisy, imu[1110].t))
    assert _same(_snapshot(ukf), _snapshot(twin))
    assert issubclass(UkfError, ValueError)


def test_options_are_checked():
    with pytest.raises(UkfError, match="buffer_s"):
        UkfOptions(buffer_s=-1.0)
    with pytest.raises(UkfError, match="alpha"):
        UkfOptions(alpha=0.0)
