"""PoseTrajectory, TUM files, association and interpolation."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from control import so3
from evaluation.trajectory import (PoseTrajectory, TrajectoryError, TumFormatError, associate,
                                   associate_trajectories, interpolate, quats_to_rots, read_tum,
                                   rots_to_quats, slerp, write_tum)


def random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def random_traj(rng: np.random.Generator, n: int = 50) -> PoseTrajectory:
    t = np.cumsum(rng.uniform(0.001, 0.1, n)) + rng.uniform(0, 1e4)
    return PoseTrajectory(t, rng.normal(size=(n, 3)), random_quats(rng, n))


def test_tum_round_trip_is_lossless(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    tr = random_traj(rng)
    path = write_tum(tmp_path / "a.tum", tr, header="hello\nworld")
    back = read_tum(path)
    np.testing.assert_array_equal(back.t, tr.t)
    np.testing.assert_array_equal(back.p_w, tr.p_w)
    np.testing.assert_allclose(back.q_wxyz, tr.q_wxyz, atol=1e-15)
    assert path.read_text().startswith("# hello\n# world\n")
    assert not list(tmp_path.glob(".*tmp"))  # no temporary file left behind


def test_tum_quaternion_order_is_xyzw_in_file(tmp_path: Path) -> None:
    q = np.array([[np.cos(0.3), 0.0, 0.0, np.sin(0.3)]])  # yaw 0.6 rad, w first
    write_tum(tmp_path / "q.tum", PoseTrajectory([1.0], [[1.0, 2.0, 3.0]], q))
    line = [ln for ln in (tmp_path / "q.tum").read_text().splitlines() if not ln.startswith("#")][0]
    vals = [float(v) for v in line.split()]
    assert vals[:4] == [1.0, 1.0, 2.0, 3.0]
    np.testing.assert_allclose(vals[4:], [0.0, 0.0, np.sin(0.3), np.cos(0.3)])


@pytest.mark.parametrize("body, fragment", [
    ("1 2 3 4 0 0 0\n", ":1: expected 8 numbers"),
    ("# c\n\n1 2 3 4 0 0 0 1\n2 2 3 x 0 0 0 1\n", ":4: not a number"),
    ("1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", ":2: time"),
    ("1 0 0 0 0 0 0 0\n", ":1: zero quaternion"),
    ("1 0 0 nan 0 0 0 1\n", ":1: non-finite"),
    ("# only a comment\n", "no poses"),
])
def test_tum_malformed_input_names_file_and_line(tmp_path: Path, body: str, fragment: str) -> None:
    p = tmp_path / "bad.tum"
    p.write_text(body)
    with pytest.raises(TumFormatError) as ei:
        read_tum(p)
    assert str(p) in str(ei.value) and fragment in str(ei.value)
    assert isinstance(ei.value, ValueError)


def test_trajectory_validation() -> None:
    with pytest.raises(TrajectoryError, match="strictly increasing"):
        PoseTrajectory([0.0, 0.0], np.zeros((2, 3)), [[1, 0, 0, 0]] * 2)
    with pytest.raises(TrajectoryError, match="p_w"):
        PoseTrajectory([0.0], np.zeros((2, 3)), [[1, 0, 0, 0]])
    with pytest.raises(TrajectoryError, match="v_w"):
        PoseTrajectory([0.0], np.zeros((1, 3)), [[1, 0, 0, 0]], v_w=np.zeros((1, 2)))
    tr = PoseTrajectory([0.0], np.zeros((1, 3)), [[2.0, 0, 0, 0]])
    np.testing.assert_array_equal(tr.q_wxyz, [[1.0, 0, 0, 0]])
    with pytest.raises(ValueError):
        tr.p_w[0, 0] = 1.0  # read-only


def test_vectorised_rotations_match_so3() -> None:
    rng = np.random.default_rng(2)
    q = random_quats(rng, 20)
    R = quats_to_rots(q)
    for qi, Ri in zip(q, R):
        np.testing.assert_allclose(Ri, so3.quat_to_rot(qi), atol=1e-14)
    q2 = rots_to_quats(R)
    np.testing.assert_allclose(np.abs(np.sum(q2 * q, axis=1)), 1.0, atol=1e-12)


def test_associate_nearest_within_max_dt() -> None:
    t_a = np.array([0.0, 1.0, 2.0, 3.0])
    t_b = np.array([0.004, 0.996, 1.02, 2.5, 2.995, 3.003, 10.0])
    ia, ib = associate(t_a, t_b, max_dt=0.01)
    assert ia.tolist() == [0, 1, 3] and ib.tolist() == [0, 1, 5]  # 3.003 is nearer than 2.995
    ib2, ia2 = associate(t_b, t_a, max_dt=0.01)  # symmetric
    assert ia2.tolist() == ia.tolist() and ib2.tolist() == ib.tolist()


def test_associate_random_matches_brute_force() -> None:
    rng = np.random.default_rng(3)
    t_a = np.sort(rng.uniform(0, 10, 40))
    t_b = np.sort(rng.uniform(0, 10, 300))
    ia, ib = associate(t_a, t_b, max_dt=0.02)
    for i, j in zip(ia, ib):
        k = int(np.argmin(np.abs(t_b - t_a[i])))
        assert j == k and abs(t_b[j] - t_a[i]) <= 0.02
    missing = set(range(40)) - set(ia.tolist())
    for i in missing:
        assert np.min(np.abs(t_b - t_a[i])) > 0.02


def test_associate_trajectories_raises_when_disjoint() -> None:
    a = PoseTrajectory([0.0, 1.0], np.zeros((2, 3)), [[1, 0, 0, 0]] * 2)
    b = PoseTrajectory([5.0, 6.0], np.zeros((2, 3)), [[1, 0, 0, 0]] * 2)
    with pytest.raises(TrajectoryError, match="no timestamps match"):
        associate_trajectories(a, b)


def test_interpolate_linear_and_slerp() -> None:
    yaw = np.array([0.0, 1.0])
    q = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=1)
    tr = PoseTrajectory([0.0, 2.0], [[0, 0, 0], [2, 4, -6]], -q, v_w=[[0, 0, 0], [1, 1, 1]])  # sign-flipped
    out = interpolate(tr, np.array([0.0, 0.5, 2.0]))
    np.testing.assert_allclose(out.p_w[1], [0.5, 1.0, -1.5])
    np.testing.assert_allclose(out.v_w[1], [0.25] * 3)
    R = out.R_wb[1]
    assert so3.euler_zyx(R)[2] == pytest.approx(0.25, abs=1e-12)
    with pytest.raises(TrajectoryError, match="outside"):
        interpolate(tr, np.array([2.5]))


def test_slerp_halfway_has_half_angle() -> None:
    rng = np.random.default_rng(4)
    q0, q1 = random_quats(rng, 30), random_quats(rng, 30)
    qm = slerp(q0, q1, np.full(30, 0.5))
    R0, R1, Rm = quats_to_rots(q0), quats_to_rots(q1), quats_to_rots(qm)
    for a, b, m in zip(R0, R1, Rm):
        assert so3.angle_between(a, m) == pytest.approx(0.5 * so3.angle_between(a, b), abs=1e-9)
        assert so3.angle_between(m, b) == pytest.approx(0.5 * so3.angle_between(a, b), abs=1e-9)
