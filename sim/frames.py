"""Conversions between pybullet's z-up world and phonepilot's NED world.

pybullet world P: x north, y west, z up. World W: x north, y east, z down.
The two differ by a rotation of pi about x: D = diag(1, -1, -1), D = D^T = D^-1.
The vehicle's pybullet body is x forward, y left, z up (FLU); our body B is FRD: the same D.
So p_w = D p_p, v_w = D v_p, R_wb = D R_pb D, omega_b = D omega_b(FLU).
"""
from __future__ import annotations

import numpy as np

D = np.diag([1.0, -1.0, -1.0])


def vec_p_to_w(v_p) -> np.ndarray:
    """A vector in pybullet's world (or FLU body) -> NED world (or FRD body). Shape (3,)."""
    return np.array([v_p[0], -v_p[1], -v_p[2]])


vec_w_to_p = vec_p_to_w  # D is its own inverse


def rot_p_to_w(R_p: np.ndarray) -> np.ndarray:
    """R_pb (FLU body in z-up world) -> R_wb (FRD body in NED world)."""
    return D @ R_p @ D


rot_w_to_p = rot_p_to_w


def quat_xyzw_p_to_wxyz_w(q_xyzw) -> np.ndarray:
    """pybullet quaternion (x, y, z, w) of R_pb -> our (w, x, y, z) of R_wb.

    Conjugating by D (rotation pi about x) maps the vector part (x, y, z) -> (x, -y, -z).
    """
    x, y, z, w = q_xyzw
    return np.array([w, x, -y, -z])


def quat_wxyz_w_to_xyzw_p(q_wxyz) -> list[float]:
    """Inverse of :func:`quat_xyzw_p_to_wxyz_w`."""
    w, x, y, z = q_wxyz
    return [x, -y, -z, w]
