import math

import numpy as np
import pytest

from control import so3


def random_rotations(n, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        q = rng.normal(size=4)
        yield so3.quat_to_rot(q / np.linalg.norm(q))


def test_rotation_is_orthonormal_and_inverse_is_transpose():
    for R in random_rotations(50):
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(R), 1.0)


def test_quaternion_round_trip():
    for R in random_rotations(50, 1):
        assert np.allclose(so3.quat_to_rot(so3.rot_to_quat(R)), R, atol=1e-12)


def test_exp_log_round_trip_including_near_pi():
    rng = np.random.default_rng(2)
    for _ in range(100):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        theta = rng.uniform(0.0, math.pi - 1e-9)
        phi = theta * axis
        assert np.allclose(so3.log(so3.exp(phi)), phi, atol=1e-6)
    R = so3.exp(np.array([0.0, 0.0, math.pi]))
    assert np.isclose(np.linalg.norm(so3.log(R)), math.pi)


def test_hat_vee_and_cross():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        assert np.allclose(so3.hat(a) @ b, np.cross(a, b))
        assert np.allclose(so3.cross(a, b), np.cross(a, b))
        assert np.allclose(so3.vee(so3.hat(a)), a)


def test_exp_matches_matrix_exponential():
    from scipy.linalg import expm
    rng = np.random.default_rng(4)
    for _ in range(20):
        phi = rng.normal(size=3) * rng.choice([1e-7, 1e-3, 1.0, 3.0])
        assert np.allclose(so3.exp(phi), expm(so3.hat(phi)), atol=1e-12)


def test_psi_relation_to_angle():
    for R, Rd in zip(random_rotations(30, 5), random_rotations(30, 6)):
        ang = so3.angle_between(R, Rd)
        assert 0.0 <= so3.psi(R, Rd) <= 2.0
        assert np.isclose(so3.psi(R, Rd), 1.0 - math.cos(ang))


def test_euler_round_trip():
    rng = np.random.default_rng(7)
    for _ in range(30):
        r, p, y = rng.uniform(-3, 3), rng.uniform(-1.5, 1.5), rng.uniform(-3, 3)
        assert np.allclose(so3.euler_zyx(so3.from_euler_zyx(r, p, y)), (r, p, y))


def test_orthonormalize_removes_drift():
    R = so3.exp(np.array([0.3, -0.2, 1.0])) + 1e-4 * np.random.default_rng(8).normal(size=(3, 3))
    Q = so3.orthonormalize(R)
    assert np.allclose(Q @ Q.T, np.eye(3), atol=1e-7)
    assert so3.angle_between(Q, R / np.linalg.norm(R, axis=0)) < 1e-3


def test_frames_pybullet_ned_quaternion_agrees_with_matrix():
    import pybullet as pb
    from sim import frames
    rng = np.random.default_rng(9)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R_p = np.array(pb.getMatrixFromQuaternion(q.tolist())).reshape(3, 3)
        q_w = frames.quat_xyzw_p_to_wxyz_w(q)
        assert np.allclose(so3.quat_to_rot(q_w), frames.rot_p_to_w(R_p), atol=1e-12)
        assert np.allclose(frames.quat_wxyz_w_to_xyzw_p(q_w), q)


def test_log_of_tiny_rotations_is_the_rotation_vector():
    # below ~1e-8 rad acos cannot resolve the angle and the small-angle branch answers: it must not double it
    for phi in ([3e-9, 0.0, 0.0], [1e-10, -2e-10, 5e-11], [0.0, 0.0, 0.0], [2e-7, 1e-7, -3e-7]):
        phi = np.array(phi)
        assert np.allclose(so3.log(so3.exp(phi)), phi, rtol=1e-6, atol=1e-16)
