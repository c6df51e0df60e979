"""The EKF VIO baseline (estimator/ekf/): IMU propagation against the simulator, accuracy and consistency on the
lockstep landmark camera, analytic Jacobians against numerical ones, the unobservable directions, the output
covariance convention, bad input."""
from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest

from control import so3
from estimator.ekf import EkfError, EkfOptions, EkfVio
from estimator.ekf import camera, propagation, slam
from estimator.ekf import update as upd
from estimator.ekf.state import FilterState, nav_to_body
from estimator.smoother_options import SmootherOptions
from estimator.types import FeatureFrame, ImuSample, NavEstimate
from evaluation.flight_metrics import nees, position_covariance_world
from phonepilot.vio_data import fly, intrinsics_of, truth
from sim.camera import CameraModel

T_BC = SmootherOptions().T_bc
CAMERA = intrinsics_of(CameraModel())


@pytest.fixture(scope="module")
def ideal():
    return fly(True, 14.0)


@pytest.fixture(scope="module")
def noisy():
    return fly(False, 14.0)


def static_start(data: dict, t0: float) -> NavEstimate:
    """The truth at the IMU sample nearest t0 with the biases a flight's static initialisation reads on the pad
    (phonepilot/estimators.py): the gyro's mean, the accel's excess over g along the mean specific force."""
    k0 = int(round(t0 * 200))
    acc = np.mean([s.accel_b for s in data["imu"][20:k0 + 1]], axis=0)
    b_g = np.mean([s.gyro_b for s in data["imu"][20:k0 + 1]], axis=0)
    tr = truth(data["log"], float(data["log"]["t"][k0]))
    return NavEstimate(tr.t, tr.R_wb, tr.p_w, tr.v_w, acc / np.linalg.norm(acc) * (np.linalg.norm(acc) - 9.81), b_g)


def run(data: dict, t0: float, t1: float, ekf: EkfVio | None = None, static: bool = True):
    """Initialise at t0, then for each frame in (t0, t1] the IMU up to its time + 20 ms, then the frame.
    Returns (ekf, [(estimate, truth)])."""
    ekf = ekf or EkfVio(EkfOptions(), T_BC, CAMERA)
    log, imu = data["log"], data["imu"]
    k0 = int(round(t0 * 200))
    for s in imu[:k0 + 1]:
        ekf.add_imu(s)
    ekf.initialize(static_start(data, t0) if static else truth(log, float(log["t"][k0])))
    ki, out = k0 + 1, []
    for fr in data["frames"]:
        if fr.t <= log["t"][k0] or fr.t > t1:
            continue
        while ki < len(imu) and imu[ki].t <= fr.t + 0.02:
            ekf.add_imu(imu[ki])
            ki += 1
        out.append((ekf.add_frame(fr), truth(log, fr.t)))
    return ekf, out


def empty_frame(t: float) -> FeatureFrame:
    return FeatureFrame(t, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)))


def test_ideal_imu_propagation_matches_truth(ideal):
    """No camera, ideal IMU, 3 s of the figure-8 from 10 s: the mechanisation follows the simulator (measured
    0.45 mm, 1e-15 m/s, 0 rad: the sample convention is the simulator's) while the covariance grows."""
    ekf = EkfVio(EkfOptions(), T_BC)
    log, imu = ideal["log"], ideal["imu"]
    k0 = 2000
    for s in imu[:k0 + 1]:
        ekf.add_imu(s)
    ekf.initialize(truth(log, float(log["t"][k0])))
    sig = []
    for k in range(k0 + 1, k0 + 601):
        ekf.add_imu(imu[k])
        if (k - k0) % 50 == 0:
            e = ekf.add_frame(empty_frame(float(log["t"][k])))
            tr = truth(log, e.t)
            assert np.linalg.norm(e.p_w - tr.p_w) < 2e-3
            assert np.linalg.norm(e.v_w - tr.v_w) < 1e-6
            assert so3.angle_between(e.R_wb, tr.R_wb) < 1e-6
            sig.append(np.trace(e.cov[3:6, 3:6]))
    assert np.all(np.diff(sig) > 0)


def test_ideal_sensors_follow_the_truth(ideal):
    """Ideal IMU and noise-free pixels from the hover at 8 s through 3 s of figure-8: millimetres."""
    ekf, out = run(ideal, 8.0, 13.0, static=False)
    err = np.array([np.linalg.norm(e.p_w - t.p_w) for e, t in out])
    print("ideal: max position error [m]", err.max())
    assert len(out) > 140 and err.max() < 3e-3, err.max()
    assert ekf.health["slam_initialized"] > 20 and ekf.health["n_msckf_total"] > 100


def test_default_sensors_accuracy_and_consistency(noisy):
    """Default phone IMU (uncalibrated 0.5 % scale/misalignment) and 0.5 px pixels, from the pad (2.9 s) through
    take-off, hover and 4 s of figure-8, pixel noise through the lens' undistortion: per-axis RMSE under 2.5 cm
    and position NEES under 6 (measured 5.9, 3.5, 5.2 mm, NEES 2.2; with an isotropic pixel sigma 4.8, 4.9,
    16.0 mm, NEES 4.3), the chi-square gate refusing few features (67 of 1200); every output covariance
    symmetric positive definite, the filter's semi-definite."""
    ekf, out = run(noisy, 2.9, 14.0)
    e = np.array([a.p_w - b.p_w for a, b in out])
    rmse = np.sqrt(np.mean(e ** 2, axis=0))
    P_w = position_covariance_world(np.array([a.R_wb for a, _ in out]), np.array([a.cov for a, _ in out]))
    n = nees(e, P_w)
    print("RMSE [mm]", 1e3 * rmse, "NEES", n.mean(), ekf.health)
    assert np.all(rmse < 0.025), rmse
    assert n.mean() < 6.0, n.mean()
    assert ekf.health["update_failures"] == 0
    assert ekf.health["rejected"] < 0.2 * (ekf.health["n_msckf_total"] + ekf.health["slam_initialized"])
    for a, _ in out:
        assert np.array_equal(a.cov, a.cov.T) and np.min(np.linalg.eigvalsh(a.cov)) > 0
    P = ekf.state.P  # positive semi-definite: the newest clone is an exact copy of the IMU pose
    assert np.array_equal(P, P.T) and np.min(np.linalg.eigvalsh(P)) > -1e-12 * np.max(np.diag(P))


# ----------------------------------------------------------------------------------------- Jacobians
def random_state(rng, extrinsic=True, intrinsics=False, clones=4) -> FilterState:
    n = 18 + 6 * extrinsic + 18 * intrinsics
    st = FilterState(0.0, so3.exp(rng.normal(size=3)), rng.normal(size=3), rng.normal(size=3),
                     np.array([0.1, -0.2, 9.81]), 0.01 * rng.normal(size=3), 0.1 * rng.normal(size=3), T_BC,
                     np.eye(n) * 1e-4, extrinsic, intrinsics)
    if intrinsics:
        st.D_g, st.D_a = np.eye(3) + 0.01 * rng.normal(size=(3, 3)), np.eye(3) + 0.01 * rng.normal(size=(3, 3))
    for c in range(clones):
        st.R_wb = so3.exp(0.1 * rng.normal(size=3)) @ st.R_wb
        st.p_w = st.p_w + 0.2 * rng.normal(size=3)
        st.augment_clone(c)
    st.add_slam(7, 0, np.array([0.1, -0.05, 0.4]), np.zeros((3, st.dim)), np.eye(3))
    st.add_slam(8, 2, np.array([-0.1, 0.05, 0.3]), np.zeros((3, st.dim)), np.eye(3))
    A = rng.normal(size=(st.dim, st.dim))
    st.P = A @ A.T * 1e-3
    return st


def numerical(st: FilterState, f, eps=1e-6) -> np.ndarray:
    """d f(st [+] dx) / d dx by central differences, f: FilterState -> (m,)."""
    cols = []
    for i in range(st.dim):
        a, b = copy.deepcopy(st), copy.deepcopy(st)
        dx = np.zeros(st.dim)
        dx[i] = eps
        a.inject(dx)
        b.inject(-dx)
        cols.append((f(a) - f(b)) / (2 * eps))
    return np.array(cols).T


def project(st: FilterState, p_f: np.ndarray, cids) -> np.ndarray:
    R_wc, p_wc = upd.camera_poses(st, cids)
    pc = np.einsum("nji,nj->ni", R_wc, p_f - p_wc)
    return (pc[:, :2] / pc[:, 2:3]).ravel()


def test_msckf_measurement_jacobian_matches_numerical():
    """Clone and extrinsic columns, and the world-point Jacobian, of a point seen from 4 clones."""
    st = random_state(np.random.default_rng(1))
    cids = [0, 1, 2, 3]
    R_wc, p_wc = upd.camera_poses(st, cids)
    p_f = p_wc[0] + R_wc[0] @ np.array([0.1, -0.05, 1.0]) * 3.0
    r, Hx, cols, Hf, _ = upd.point_jacobians(st, cids, project(st, p_f, cids).reshape(-1, 2), p_f)
    H = np.zeros((len(r), st.dim))
    H[:, cols] = Hx
    assert np.abs(r).max() < 1e-12
    assert np.allclose(numerical(st, lambda s: project(s, p_f, cids)), H, atol=1e-7)
    eps = 1e-6
    Hf_num = np.array([(project(st, p_f + eps * e, cids) - project(st, p_f - eps * e, cids)) / (2 * eps)
                       for e in np.eye(3)]).T
    assert np.allclose(Hf_num, Hf, atol=1e-7)


def test_slam_measurement_jacobian_matches_numerical():
    """Anchored inverse-depth features seen from their anchor and from other clones (extrinsic estimated)."""
    st = random_state(np.random.default_rng(2))

    def h(s, cid):
        return np.concatenate([project(s, slam.anchored_point(s, s.slam[f].anchor, s.slam[f].f)[0], [cid])
                               for f in (7, 8)])
    for cid in (0, 2, 3):
        r, H, cols, _ = slam.slam_jacobians(st, [7, 8], cid, h(st, cid).reshape(-1, 2), np.tile(np.eye(2), (2, 1, 1)))
        stack = upd.Stack()
        stack.add_batch(r, H, cols)
        _, Hs, c = stack.build()
        H_full = np.zeros((4, st.dim))
        H_full[:, c] = Hs
        assert np.allclose(numerical(st, lambda s: h(s, cid)), H_full, atol=1e-7), cid


def test_propagation_transition_matches_numerical():
    """The discrete error transition (IMU intrinsics and extrinsic in the state) against finite differences of
    the mean integration over 7 IMU samples of random motion."""
    rng = np.random.default_rng(3)
    st = random_state(rng, extrinsic=True, intrinsics=True)
    segs = [(0.005, rng.normal(size=3) + [0.0, 0.0, -9.81], 0.5 * rng.normal(size=3)) for _ in range(7)]
    base = copy.deepcopy(st)
    propagation.propagate(base, segs, EkfOptions())

    def f(s):
        s = copy.deepcopy(s)
        propagation.propagate(s, segs, EkfOptions())
        return s.minus(base.snapshot())
    num = numerical(st, f)
    n = st.n_core
    Phi = propagation.transition(st, segs, EkfOptions())[3]
    assert np.allclose(num[:n, :n], Phi, atol=1e-5), np.abs(num[:n, :n] - Phi).max()  # O(dt^3) truncation
    assert np.allclose(num[n:, :], np.eye(st.dim)[n:, :], atol=1e-6)  # clones and features are static


def test_unobservable_directions_stay_unobservable():
    """Yaw about gravity and global translation: constant error vectors that every Jacobian maps to zero (H N = 0)
    and the transition keeps (Phi N = N), at whatever estimate: no first-estimates Jacobians needed."""
    rng = np.random.default_rng(4)
    st = random_state(rng, extrinsic=False)
    N = np.zeros((st.dim, 4))
    for c in range(4):
        k = st.clone_index(c)
        N[k:k + 3, 0] = st.g_w / np.linalg.norm(st.g_w)
        N[k + 3:k + 6, 1:] = np.eye(3)
    N[0:3, 0] = st.g_w / np.linalg.norm(st.g_w)
    N[3:6, 1:] = np.eye(3)  # SLAM features (anchored) and biases: zero
    R_wc, p_wc = upd.camera_poses(st, [0, 1, 2, 3])
    p_f = p_wc[0] + R_wc[0] @ np.array([0.2, 0.1, 1.0]) * 2.5
    r, Hx, cols, Hf, _ = upd.point_jacobians(st, [0, 1, 2, 3], project(st, p_f, [0, 1, 2, 3]).reshape(-1, 2), p_f)
    r2, H2, _ = upd.nullspace_project(r, Hx, Hf)
    assert np.abs(H2 @ N[cols]).max() < 1e-9
    r, H, c, _ = slam.slam_jacobians(st, [7, 8], 3, np.zeros((2, 2)), np.tile(np.eye(2), (2, 1, 1)))
    for j in range(2):
        assert np.abs(H[j] @ N[c[j]]).max() < 1e-9
    s3 = copy.deepcopy(st)
    s3.P = N @ N.T
    segs = [(0.005, rng.normal(size=3) + [0.0, 0.0, -9.81], 0.5 * rng.normal(size=3)) for _ in range(7)]
    propagation.propagate(s3, segs, EkfOptions(gyro_noise_density=1e-30, accel_noise_density=1e-30,
                                                gyro_bias_walk=1e-30, accel_bias_walk=1e-30))
    assert np.allclose(s3.P, N @ N.T, atol=1e-9)


def test_reanchoring_keeps_the_point_and_maps_the_covariance():
    st = random_state(np.random.default_rng(5))
    p_before = slam.anchored_point(st, 0, st.slam[7].f)[0]

    def f_new(s):
        x = s.slam[7]
        p_f = slam.anchored_point(s, x.anchor, x.f)[0]
        (R,), (p,) = upd.camera_poses(s, [3])
        q = R.T @ (p_f - p)
        return np.array([q[0] / q[2], q[1] / q[2], 1.0 / q[2]])
    T = numerical(st, f_new)
    s2 = copy.deepcopy(st)
    slam.reanchor(s2, 7, 3)
    assert s2.slam[7].anchor == 3
    assert np.allclose(slam.anchored_point(s2, 3, s2.slam[7].f)[0], p_before, atol=1e-12)
    k = st.slam_index(7)
    other = np.ones(st.dim, bool)
    other[k:k + 3] = False
    assert np.allclose(s2.P[k:k + 3, other], (T @ st.P)[:, other], atol=1e-8)
    assert np.allclose(s2.P[k:k + 3, k:k + 3], T @ st.P @ T.T, atol=1e-8)


def test_pixel_noise_follows_the_lens_distortion():
    """The observation whitening is d uv / d xy of the simulator's camera model over sigma_px (checked by finite
    differences of CameraModel.distort): at the image corner the normalised noise is about twice the centre's."""
    model = CameraModel()
    xy = np.array([[0.0, 0.0], [0.3, -0.2], [0.8, 0.6], [-0.9, 0.5]])
    J = camera.distortion_jacobian(CAMERA, xy)
    eps = 1e-6
    for i, p in enumerate(xy):
        num = np.array([(model.distort(p + eps * e) - model.distort(p - eps * e)) / (2 * eps) for e in np.eye(2)]).T
        assert np.allclose(J[i], num * [[model.fx], [model.fy]], rtol=1e-6, atol=1e-6)
    W = camera.whitening(CAMERA, xy, 0.5 / CAMERA.fx)
    sig = [np.sqrt(np.max(np.linalg.eigvalsh(np.linalg.inv(w.T @ w)))) * CAMERA.fx for w in W]
    assert abs(sig[0] - 0.5) < 1e-9 and sig[2] > 0.9
    Wi = camera.inflate(W, 0.01)
    for w, wi in zip(W, Wi):
        assert np.allclose(np.linalg.inv(wi.T @ wi), np.linalg.inv(w.T @ w) + 1e-4 * np.eye(2))


def test_drift_whitening_whitens_white_noise_plus_a_random_walk():
    """drift_whitening's (2n, 2n) matrix L whitens the covariance it documents (white noise W_white^-1 W_white^-T
    per observation plus ratio^2 min(f_i, f_j) W_i^-1 W_j^-T), built here term by term; with ratio 0 it is the
    block diagonal of the per-observation whitening."""
    rng = np.random.default_rng(4)
    xy = rng.uniform(-0.8, 0.8, (5, 2))
    W = camera.whitening(CAMERA, xy, 0.5 / CAMERA.fx)
    W_white = camera.inflate(W, 2e-3)
    frames, ratio = np.array([4, 3, 2, 1, 0]), 0.3
    L = camera.drift_whitening(W_white, W, ratio ** 2 * frames)
    C = np.zeros((10, 10))
    for i in range(5):
        for j in range(5):
            C[2 * i:2 * i + 2, 2 * j:2 * j + 2] = (ratio ** 2 * min(frames[i], frames[j])
                                                   * np.linalg.inv(W[i]) @ np.linalg.inv(W[j]).T)
        Wi = np.linalg.inv(W_white[i])
        C[2 * i:2 * i + 2, 2 * i:2 * i + 2] += Wi @ Wi.T
    assert np.allclose(L @ C @ L.T, np.eye(10), atol=1e-9)
    L0 = camera.drift_whitening(W_white, W, 0.0 * frames)
    r = rng.normal(size=10)
    assert np.allclose(upd.whiten(L0, r)[0], upd.whiten(W_white, r)[0], atol=1e-9)


def _drifted(data: dict, sigma_px: float, seed: int = 3) -> dict:
    """The recording's landmark tracks with a random walk of sigma_px [px] per frame and coordinate added to each
    track's pixels (as KLT tracks drift off their point), from zero at the track's first frame."""
    rng = np.random.default_rng(seed)
    walk: dict[int, np.ndarray] = {}
    frames = []
    for fr in data["frames"]:
        ids = fr.track_ids.tolist()
        d = np.array([walk.setdefault(j, np.zeros(2)) for j in ids]).reshape(-1, 2)
        for j in ids:
            walk[j] = walk[j] + rng.normal(0.0, sigma_px, 2)
        uv = fr.uv + d
        frames.append(FeatureFrame(fr.t, fr.track_ids, uv, CAMERA.undistort(uv)))
    return dict(data, frames=frames)


def test_drifting_tracks_are_consistent_with_the_drift_model(noisy):
    """Landmark tracks with a 0.1 px per frame random walk added (the rendered camera's KLT drift is 0.07 px),
    pad to 10 s: the white-noise filter reads the drift as motion and is overconfident (measured NEES 14, RMSE
    7/8/24 mm), with ``track_drift_sigma`` at the walk's sigma it is near consistent (NEES 4.5, 5/10/9 mm).
    (39 and 1.5 before the position loop's integral term changed the flight slightly.)"""
    data = _drifted(noisy, 0.1)
    res = {}
    for drift in (0.0, 0.1 / CAMERA.fx):
        ekf, out = run(data, 2.9, 10.0, EkfVio(EkfOptions(track_drift_sigma=drift), T_BC, CAMERA))
        e = np.array([a.p_w - b.p_w for a, b in out])
        P_w = position_covariance_world(np.array([a.R_wb for a, _ in out]), np.array([a.cov for a, _ in out]))
        res[drift > 0] = (np.sqrt(np.mean(e ** 2, axis=0)), nees(e, P_w).mean())
        assert ekf.health["update_failures"] == 0
    print("white: RMSE", res[False][0], "NEES", res[False][1], "drift model: RMSE", res[True][0], "NEES", res[True][1])
    assert res[False][1] > 10.0 and res[True][1] < 6.0 and res[False][1] > 2.5 * res[True][1], res
    assert np.linalg.norm(res[True][0]) < 0.6 * np.linalg.norm(res[False][0]), res


def test_image_options_change_the_track_noise_and_the_depth_prior():
    """EkfOptions.for_images() is the defaults with the measured KLT noise (larger pixel sigma, the drift on) and
    a depth prior as weak against it as the default one against the landmark camera's noise; changes on top win;
    a negative drift is refused."""
    o, d = EkfOptions.for_images(), EkfOptions()
    assert o.track_drift_sigma > 0 and o.pixel_sigma > d.pixel_sigma
    assert o.pixel_sigma / o.triangulation_rho_sigma == pytest.approx(d.pixel_sigma / d.triangulation_rho_sigma)
    assert replace(o, pixel_sigma=d.pixel_sigma, track_drift_sigma=0.0, track_drift_per_motion=0.0,
                   triangulation_rho_sigma=d.triangulation_rho_sigma) == d
    assert EkfOptions.for_images(max_slam=3).max_slam == 3
    with pytest.raises(EkfError, match="track_drift_sigma"):
        EkfOptions(track_drift_sigma=-1e-3)


def test_state_source_takes_image_options_and_the_static_gyro_bias(noisy):
    """EkfStateSource: the image options with rendered images, the defaults with the landmark camera; after the
    static start on the pad the EKF's gyro-bias sigma is 3 standard errors of the pad's mean gyro reading (about
    3e-4 rad/s on 2.9 s of the phone IMU) instead of the prior's 1e-2."""
    from phonepilot.estimators import EkfStateSource
    from estimator.ekf.state import BG
    init = truth(noisy["log"], 0.0)
    assert EkfStateSource(init, CameraModel(), images=True).ekf.options == EkfOptions.for_images()
    src = EkfStateSource(init, CameraModel(), start_time=2.9)
    assert src.ekf.options == EkfOptions()
    for s in noisy["imu"][:int(2.9 * 200) + 2]:
        src.on_imu(s)
    assert src.started
    sig = np.sqrt(np.diag(src.ekf.state.P[BG, BG]))
    gyro = np.array([s.gyro_b for s in noisy["imu"][20:int(2.9 * 200)]])
    sem = np.max(np.std(gyro, axis=0)) / np.sqrt(len(gyro))
    assert np.allclose(sig, max(3.0 * sem, 2e-4), rtol=0.05), (sig, sem)
    assert sig[0] < 1e-3


# --------------------------------------------------------------------------------------------- output
def test_covariance_is_body_frame_as_gtsam_navstate():
    """Sampled errors of the world-left state, pushed through the true states: their position scatter matches
    position_covariance_world(R, cov), the body-frame rotation and velocity scatter the cov blocks."""
    rng = np.random.default_rng(6)
    R, p, v = so3.exp(np.array([0.3, -0.5, 1.2])), np.array([1.5, -0.7, -1.0]), np.array([0.6, 0.2, -0.1])
    A = rng.normal(size=(9, 9)) * 1e-2
    P_nav = A @ A.T
    st = FilterState(0.0, R, p, v, np.array([0, 0, 9.81]), np.zeros(3), np.zeros(3), T_BC, np.eye(18))
    st.P[:9, :9] = P_nav
    cov = st.nav_covariance()
    dx = rng.multivariate_normal(np.zeros(9), P_nav, 20000)
    xi_R, p_true, v_b = [], [], []
    for d in dx:
        E = so3.exp(d[:3])
        R_t = E @ R
        xi_R.append(so3.log(R.T @ R_t))
        p_true.append(E @ p + d[3:6])
        v_b.append(R.T @ (E @ v + d[6:9] - v))
    P_w = position_covariance_world(R[None], cov[None])[0]
    scale = np.sqrt(np.outer(np.diag(P_w), np.diag(P_w)))
    assert np.all(np.abs(np.cov(np.array(p_true).T) - P_w) < 0.05 * scale + 1e-9)
    C_R = np.cov(np.array(xi_R).T)
    assert np.all(np.abs(C_R - cov[:3, :3]) < 0.05 * np.sqrt(np.outer(np.diag(C_R), np.diag(C_R))) + 1e-9)
    C_v = np.cov(np.array(v_b).T)
    assert np.all(np.abs(C_v - cov[6:, 6:]) < 0.05 * np.sqrt(np.outer(np.diag(C_v), np.diag(C_v))) + 1e-6)
    assert np.allclose(nav_to_body(R, p, v) @ P_nav @ nav_to_body(R, p, v).T, cov)


# ------------------------------------------------------------------------------------------ bad input
def _state_of(ekf: EkfVio):
    st = ekf.state
    return (st.t, st.R_wb.copy(), st.p_w.copy(), st.v_w.copy(), st.P.copy(), ekf.t_imu, ekf.t_frame,
            len(ekf._imu), {j: len(o) for j, o in ekf._tracks.items()})


def _same(a, b) -> bool:
    return all(np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y for x, y in zip(a, b))


def test_bad_input_is_rejected_and_changes_nothing(ideal):
    """Duplicated / older IMU samples and frames, NaNs, duplicated ids, a frame ahead of the IMU: EkfError (a
    ValueError) naming the problem, the state identical, and the run afterwards equal to a clean one."""
    clean, out_clean = run(ideal, 8.0, 9.0, static=False)
    ekf, _ = run(ideal, 8.0, 8.5, static=False)
    imu, frames = ideal["imu"], [f for f in ideal["frames"] if 8.5 < f.t <= 9.0]
    ki = next(k for k, s in enumerate(imu) if s.t > ekf.t_imu)
    before = _state_of(ekf)
    last = imu[ki - 1]
    with pytest.raises(EkfError, match="not after"):
        ekf.add_imu(last)
    with pytest.raises(EkfError, match="not after"):
        ekf.add_imu(imu[10])
    with pytest.raises(ValueError, match="non-finite"):
        ekf.add_imu(ImuSample(last.t + 0.005, np.array([np.nan, 0.0, 0.0]), np.zeros(3)))
    with pytest.raises(EkfError, match="not after"):
        ekf.add_frame([f for f in ideal["frames"] if f.t <= 8.5][-1])
    bad = FeatureFrame(frames[0].t, frames[0].track_ids, frames[0].uv, frames[0].xy.copy())
    bad.xy[0, 0] = np.nan
    with pytest.raises(EkfError, match="finite"):
        ekf.add_frame(bad)
    dup = FeatureFrame(frames[0].t, np.r_[frames[0].track_ids[:2], frames[0].track_ids[:1]],
                       np.zeros((3, 2)), np.zeros((3, 2)))
    with pytest.raises(EkfError, match="duplicated"):
        ekf.add_frame(dup)
    with pytest.raises(EkfError, match="ahead of the IMU"):
        ekf.add_frame(empty_frame(ekf.t_imu + 1.0))
    with pytest.raises(EkfError, match="not finite"):
        ekf.initialize(NavEstimate(9.0, np.eye(3), np.array([np.nan, 0, 0]), np.zeros(3)))
    assert _same(before, _state_of(ekf))
    outs = []
    for fr in frames:
        while imu[ki].t <= fr.t + 0.02:
            ekf.add_imu(imu[ki])
            ki += 1
        outs.append(ekf.add_frame(fr))
    for a, (b, _) in zip(outs, out_clean[-len(outs):]):
        assert a.t == b.t and np.array_equal(a.p_w, b.p_w) and np.array_equal(a.cov, b.cov)


def test_frames_before_initialisation_give_none_and_options_are_checked(ideal):
    ekf = EkfVio(EkfOptions(), T_BC)
    for s in ideal["imu"][:10]:
        ekf.add_imu(s)
    assert ekf.add_frame(ideal["frames"][1]) is None and not ekf.initialized
    with pytest.raises(EkfError, match="pixel_sigma"):
        EkfOptions(pixel_sigma=-1.0)
    with pytest.raises(EkfError, match="min_track_obs"):
        EkfOptions(min_track_obs=1)
    with pytest.raises(EkfError, match="T_bc"):
        EkfVio(EkfOptions(), np.eye(3))


def test_calibration_states_run(noisy):
    """With the extrinsic and the IMU's scale/misalignment in the state (both off by default) the filter runs
    through the take-off and hover, stays finite and within a few centimetres."""
    ekf = EkfVio(EkfOptions(estimate_extrinsic=True, estimate_imu_intrinsics=True), T_BC, CAMERA)
    ekf, out = run(noisy, 2.9, 7.0, ekf)
    err = np.array([np.linalg.norm(e.p_w - t.p_w) for e, t in out])
    assert ekf.state.dim > 18 + 24 and np.all(np.isfinite(err)) and err.max() < 0.1, err.max()
    assert np.min(np.linalg.eigvalsh(ekf.state.P)) > -1e-12 * np.max(np.diag(ekf.state.P))
