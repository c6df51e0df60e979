"""Rotation helpers on SO(3): hat/vee, quaternions (w, x, y, z), exp/log.

All rotations are 3x3 numpy arrays ``R_ab`` mapping vectors in frame b to frame a.
Quaternions are Hamilton, scalar first (``q_wxyz``), unit norm.
"""
from __future__ import annotations

import math

import numpy as np


def cross(a, b) -> np.ndarray:
    """Cross product of two 3-vectors (np.cross is ~10x slower on single vectors)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """The nearest rotation to an almost-orthonormal R (3, 3): one Gram-Schmidt pass on its columns,
    symmetric in x and y, enough to remove integration drift."""
    x, y = R[:, 0], R[:, 1]
    err = 0.5 * (x @ y)
    x2, y2 = x - err * y, y - err * x
    z2 = cross(x2, y2)
    return np.column_stack((x2 / math.sqrt(x2 @ x2), y2 / math.sqrt(y2 @ y2), z2 / math.sqrt(z2 @ z2)))


def hat(w: np.ndarray) -> np.ndarray:
    """Skew matrix of a 3-vector: ``hat(w) @ v == cross(w, v)``. Shape (3,) -> (3, 3)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def vee(W: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat` (uses the skew part of ``W``). Shape (3, 3) -> (3,)."""
    return 0.5 * np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]])


def quat_to_rot(q_wxyz: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> rotation matrix (3, 3). The input is normalised first."""
    w, x, y, z = (float(c) for c in q_wxyz)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method)."""
    t = R[0, 0] + R[1, 1] + R[2, 2]
    if t > 0.0:
        s = math.sqrt(t + 1.0) * 2.0
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2.0
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2.0
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2.0
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    n = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2) * (1.0 if q[0] >= 0.0 else -1.0)
    return np.array([q[0] / n, q[1] / n, q[2] / n, q[3] / n])


def exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (3,) [rad] -> rotation matrix (3, 3)."""
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    t2 = x * x + y * y + z * z
    if t2 < 1e-12:
        a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        theta = math.sqrt(t2)
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / t2
    # R = I + a K + b K^2, K = hat(phi), K^2 = phi phi^T - t2 I
    return np.array([
        [1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
        [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
        [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)],
    ])


def log(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> rotation vector (3,) [rad], angle in [0, pi]."""
    c = max(-1.0, min(1.0, 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)))
    theta = math.acos(c)
    if theta < 1e-8:
        return 0.5 * vee(R - R.T)  # sin(theta) ~ theta: the skew part is 2 theta [axis]x
    if math.pi - theta < 1e-6:
        # Near pi the skew part vanishes: take the axis from the symmetric part.
        B = 0.5 * (R + np.eye(3))
        i = int(np.argmax(np.diag(B)))
        axis = B[:, i] / math.sqrt(max(B[i, i], 1e-12))
        return theta * axis / np.linalg.norm(axis)
    return theta / (2.0 * math.sin(theta)) * np.array(
        [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])


def angle_between(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle [rad] between two rotations, in [0, pi]."""
    c = 0.5 * (np.trace(R_a.T @ R_b) - 1.0)
    return math.acos(max(-1.0, min(1.0, c)))


def psi(R: np.ndarray, R_d: np.ndarray) -> float:
    """The paper's attitude error Psi(R, R_d) = 0.5 tr(I - R_d^T R), in [0, 2] (dimensionless)."""
    return 0.5 * (3.0 - float(np.trace(R_d.T @ R)))


def tilt(R_wb: np.ndarray) -> float:
    """Angle [rad] between body b3 and world e3 (NED: 0 when level)."""
    return math.acos(max(-1.0, min(1.0, R_wb[2, 2])))


def euler_zyx(R_wb: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) [rad] of R_wb = Rz(yaw) Ry(pitch) Rx(roll)."""
    pitch = -math.asin(max(-1.0, min(1.0, R_wb[2, 0])))
    roll = math.atan2(R_wb[2, 1], R_wb[2, 2])
    yaw = math.atan2(R_wb[1, 0], R_wb[0, 0])
    return roll, pitch, yaw


def from_euler_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R_wb = Rz(yaw) Ry(pitch) Rx(roll), angles in rad."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])
