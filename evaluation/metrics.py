"""Error metrics on trajectories: pure math, no I/O.

- per-axis RMSE and STD of position / velocity errors (the paper's Tables I and II; STD is the standard
  deviation of the error, population form, so RMSE^2 = mean^2 + STD^2 holds exactly),
- the orientation error Psi(R, R_d) = 0.5 tr(I - R_d^T R) = 1 - cos(angle) (Table III),
- alignments of an estimate onto a reference: SE(3) / Sim(3) Umeyama, origin (first pose), and
  position-yaw (4 DoF: rotation about the world e3 axis, which is "down" in NED, plus translation),
- ATE (position error after alignment) and RPE (relative pose error over ``delta`` frames).

An :class:`Alignment` maps estimate coordinates to reference coordinates: ``p_ref ~ s R p_est + t``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from evaluation.trajectory import PoseTrajectory, TrajectoryError, rots_to_quats


class MetricsError(ValueError):
    """Bad input to a metric (shapes, empty data, degenerate geometry)."""


AXES = ("x", "y", "z")


# -------------------------------------------------------------------------------------------- statistics

@dataclass(frozen=True)
class ErrorStats:
    """Summary of a scalar error series (population statistics, ddof = 0)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    n: int

    def as_dict(self) -> dict[str, float | int]:
        return {"rmse": self.rmse, "mean": self.mean, "median": self.median, "std": self.std,
                "min": self.min, "max": self.max, "n": self.n}


def error_stats(e: np.ndarray) -> ErrorStats:
    """Statistics of an error series (N,), N >= 1."""
    e = np.asarray(e, dtype=float).ravel()
    if e.size == 0:
        raise MetricsError("no samples to compute error statistics on")
    if not np.all(np.isfinite(e)):
        raise MetricsError("error series contains non-finite values")
    return ErrorStats(rmse=float(np.sqrt(np.mean(e * e))), mean=float(np.mean(e)),
                      median=float(np.median(e)), std=float(np.std(e)), min=float(np.min(e)),
                      max=float(np.max(e)), n=int(e.size))


@dataclass(frozen=True)
class AxisStats:
    """Per-axis statistics of a vector error (N, 3): rmse and std (3,) per axis x, y, z, and the
    RMSE of the norm, sqrt(mean |e|^2)."""

    rmse: np.ndarray
    std: np.ndarray
    mean: np.ndarray
    rmse_norm: float
    max_norm: float
    n: int

    def rmse_dict(self) -> dict[str, float]:
        """{"x", "y", "z", "norm"} -> RMSE."""
        return {**{a: float(v) for a, v in zip(AXES, self.rmse)}, "norm": self.rmse_norm}

    def std_dict(self) -> dict[str, float]:
        """{"x", "y", "z"} -> STD."""
        return {a: float(v) for a, v in zip(AXES, self.std)}


def axis_stats(err: np.ndarray) -> AxisStats:
    """Per-axis RMSE / STD / mean of a vector error ``err`` (N, 3), N >= 1."""
    e = np.asarray(err, dtype=float)
    if e.ndim != 2 or e.shape[1] != 3:
        raise MetricsError(f"vector error must have shape (N, 3), got {e.shape}")
    if e.shape[0] == 0:
        raise MetricsError("no samples to compute per-axis statistics on")
    if not np.all(np.isfinite(e)):
        raise MetricsError("vector error contains non-finite values")
    sq = np.sum(e * e, axis=1)
    return AxisStats(rmse=np.sqrt(np.mean(e * e, axis=0)), std=np.std(e, axis=0), mean=np.mean(e, axis=0),
                     rmse_norm=float(np.sqrt(np.mean(sq))), max_norm=float(np.sqrt(np.max(sq))),
                     n=int(e.shape[0]))


# ------------------------------------------------------------------------------------------- orientation

def _as_rots(R: np.ndarray, name: str) -> np.ndarray:
    R = np.asarray(R, dtype=float)
    if R.ndim == 2:
        R = R[None]
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise MetricsError(f"{name} must have shape (N, 3, 3), got {R.shape}")
    return R


def psi_errors(R: np.ndarray, R_d: np.ndarray) -> np.ndarray:
    """Psi(R, R_d) = 0.5 tr(I - R_d^T R) per sample, (N, 3, 3) x2 -> (N,), in [0, 2] (dimensionless)."""
    R, R_d = _as_rots(R, "R"), _as_rots(R_d, "R_d")
    if R.shape != R_d.shape:
        raise MetricsError(f"R and R_d differ in shape: {R.shape} vs {R_d.shape}")
    return 0.5 * (3.0 - np.einsum("nij,nij->n", R_d, R))


def rotation_angles(R: np.ndarray) -> np.ndarray:
    """Rotation angle [rad] in [0, pi] of each rotation (N, 3, 3) -> (N,); accurate near 0 and pi
    (atan2 of the skew and trace parts)."""
    R = _as_rots(R, "R")
    c = 0.5 * (np.trace(R, axis1=1, axis2=2) - 1.0)
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    s = 0.5 * np.linalg.norm(w, axis=1)
    return np.arctan2(s, c)


def angle_errors_deg(R: np.ndarray, R_d: np.ndarray) -> np.ndarray:
    """Geodesic angle between R and R_d per sample [deg], (N,)."""
    R, R_d = _as_rots(R, "R"), _as_rots(R_d, "R_d")
    if R.shape != R_d.shape:
        raise MetricsError(f"R and R_d differ in shape: {R.shape} vs {R_d.shape}")
    return np.degrees(rotation_angles(np.einsum("nji,njk->nik", R_d, R)))


@dataclass(frozen=True)
class OrientationStats:
    """Table III: RMSE and STD of Psi (dimensionless), and of the angle error [deg]."""

    psi_rmse: float
    psi_std: float
    angle_rmse_deg: float
    angle_std_deg: float
    n: int


def orientation_stats(R: np.ndarray, R_d: np.ndarray) -> OrientationStats:
    """Orientation error statistics of (N, 3, 3) rotations R against references R_d."""
    p = error_stats(psi_errors(R, R_d))
    a = error_stats(angle_errors_deg(R, R_d))
    return OrientationStats(psi_rmse=p.rmse, psi_std=p.std, angle_rmse_deg=a.rmse, angle_std_deg=a.std, n=p.n)


# -------------------------------------------------------------------------------------------- alignment

@dataclass(frozen=True)
class Alignment:
    """Similarity transform estimate -> reference: x_ref = s R x_est + t. R (3, 3), t (3,) [m], s > 0."""

    R: np.ndarray
    t: np.ndarray
    s: float = 1.0

    def apply_points(self, p: np.ndarray) -> np.ndarray:
        """Transform points (N, 3)."""
        return self.s * np.asarray(p, dtype=float) @ self.R.T + self.t

    def apply(self, traj: PoseTrajectory) -> PoseTrajectory:
        """Transform a trajectory: positions by the similarity, attitudes R_wb -> R R_wb, velocities
        -> s R v."""
        R_wb = np.einsum("ij,njk->nik", self.R, traj.R_wb)
        v = None if traj.v_w is None else self.s * traj.v_w @ self.R.T
        return PoseTrajectory(traj.t, self.apply_points(traj.p_w), rots_to_quats(R_wb), v)

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous matrix [[s R, t], [0, 1]]."""
        T = np.eye(4)
        T[:3, :3] = self.s * self.R
        T[:3, 3] = self.t
        return T


IDENTITY = Alignment(np.eye(3), np.zeros(3), 1.0)


def _check_pairs(p_est: np.ndarray, p_ref: np.ndarray, min_n: int) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(p_est, dtype=float)
    y = np.asarray(p_ref, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape != y.shape:
        raise MetricsError(f"point sets must both have shape (N, 3); got {x.shape} and {y.shape}")
    if x.shape[0] < min_n:
        raise MetricsError(f"alignment needs at least {min_n} point pairs, got {x.shape[0]}")
    return x, y


def align_umeyama(p_est: np.ndarray, p_ref: np.ndarray, with_scale: bool = False) -> Alignment:
    """Least-squares rigid (SE(3)) or similarity (Sim(3), ``with_scale``) alignment of point pairs
    (N, 3) in closed form (Umeyama 1991): minimises sum |p_ref - (s R p_est + t)|^2."""
    x, y = _check_pairs(p_est, p_ref, 3)
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    cov = yc.T @ xc / x.shape[0]
    U, d, Vt = np.linalg.svd(cov)
    if d[1] < 1e-12 * max(d[0], 1e-300):
        raise MetricsError("degenerate point set for alignment (collinear or coincident points)")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = 1.0
    if with_scale:
        var_x = np.mean(np.sum(xc * xc, axis=1))
        s = float(np.sum(d * np.diag(S)) / var_x)
    return Alignment(R, my - s * R @ mx, s)


def align_origin(est: PoseTrajectory, ref: PoseTrajectory) -> Alignment:
    """The rigid transform that puts the estimate's first pose onto the reference's first pose."""
    if len(est) == 0 or len(ref) == 0:
        raise MetricsError("origin alignment needs non-empty trajectories")
    R = ref.R_wb[0] @ est.R_wb[0].T
    return Alignment(R, ref.p_w[0] - R @ est.p_w[0], 1.0)


def align_position_yaw(p_est: np.ndarray, p_ref: np.ndarray) -> Alignment:
    """Least-squares 4-DoF alignment: rotation about the world e3 axis (NED down: a yaw) plus translation,
    in closed form. Yaw = atan2(sum (x_c cross y_c)_z, sum x_c.y_c) over the horizontal parts of the
    centred points."""
    x, y = _check_pairs(p_est, p_ref, 2)
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    a = float(np.sum(xc[:, 0] * yc[:, 0] + xc[:, 1] * yc[:, 1]))
    b = float(np.sum(xc[:, 0] * yc[:, 1] - xc[:, 1] * yc[:, 0]))
    if math.hypot(a, b) < 1e-15:
        raise MetricsError("degenerate point set for position-yaw alignment (no horizontal extent)")
    yaw = math.atan2(b, a)
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Alignment(R, my - R @ mx, 1.0)


AlignMode = Literal["none", "se3", "sim3", "origin", "posyaw"]


def align(est: PoseTrajectory, ref: PoseTrajectory, mode: AlignMode = "se3") -> Alignment:
    """The alignment of an associated estimate onto the reference by ``mode``."""
    _check_associated(ref, est)
    if mode == "none":
        return IDENTITY
    if mode == "se3":
        return align_umeyama(est.p_w, ref.p_w, with_scale=False)
    if mode == "sim3":
        return align_umeyama(est.p_w, ref.p_w, with_scale=True)
    if mode == "origin":
        return align_origin(est, ref)
    if mode == "posyaw":
        return align_position_yaw(est.p_w, ref.p_w)
    raise MetricsError(f"unknown alignment mode {mode!r}; use none, se3, sim3, origin or posyaw")


def _check_associated(ref: PoseTrajectory, est: PoseTrajectory) -> None:
    if len(ref) != len(est):
        raise TrajectoryError(f"trajectories are not associated: {len(ref)} vs {len(est)} samples "
                              "(use evaluation.trajectory.associate_trajectories first)")
    if len(ref) == 0:
        raise MetricsError("empty trajectories")


# ------------------------------------------------------------------------------------------------ ATE / RPE

@dataclass(frozen=True)
class AteResult:
    """Absolute trajectory error: position error norms (N,) [m] after ``alignment``, and their stats."""

    errors: np.ndarray
    stats: ErrorStats
    alignment: Alignment


def ate(ref: PoseTrajectory, est: PoseTrajectory, mode: AlignMode = "se3") -> AteResult:
    """ATE of an associated estimate (same length as ``ref``, sample i matched to sample i)."""
    al = align(est, ref, mode)
    e = np.linalg.norm(ref.p_w - al.apply_points(est.p_w), axis=1)
    return AteResult(errors=e, stats=error_stats(e), alignment=al)


def rpe_pairs(n: int, delta: int, all_pairs: bool = False) -> np.ndarray:
    """Index pairs (M, 2) for RPE over ``delta`` frames: consecutive (0, d), (d, 2d), ... or, with
    ``all_pairs``, every (i, i + d)."""
    if delta < 1:
        raise MetricsError(f"RPE delta must be >= 1 frame, got {delta}")
    if all_pairs:
        i = np.arange(0, max(n - delta, 0))
        return np.stack([i, i + delta], axis=1)
    i = np.arange(0, n, delta)
    return np.stack([i[:-1], i[1:]], axis=1) if len(i) > 1 else np.zeros((0, 2), dtype=int)


def _inv_mul(Ta: np.ndarray, Tb: np.ndarray) -> np.ndarray:
    """inv(Ta) @ Tb for stacks of rigid transforms (M, 4, 4)."""
    R = np.einsum("nji,njk->nik", Ta[:, :3, :3], Tb[:, :3, :3])
    t = np.einsum("nji,nj->ni", Ta[:, :3, :3], Tb[:, :3, 3] - Ta[:, :3, 3])
    T = np.zeros_like(Ta)
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, t, 1.0
    return T


@dataclass(frozen=True)
class RpeResult:
    """Relative pose error over ``delta`` frames: translation part [m] and rotation angle [deg]
    of E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) per pair (Q reference, P estimate)."""

    pairs: np.ndarray
    translation: np.ndarray
    rotation_deg: np.ndarray
    translation_stats: ErrorStats
    rotation_stats_deg: ErrorStats


def rpe(ref: PoseTrajectory, est: PoseTrajectory, delta: int = 1, all_pairs: bool = False) -> RpeResult:
    """RPE of an associated estimate; alignment-free (relative motions do not see a global transform)."""
    _check_associated(ref, est)
    pairs = rpe_pairs(len(ref), delta, all_pairs)
    if len(pairs) == 0:
        raise MetricsError(f"no RPE pairs: {len(ref)} samples, delta {delta}")
    Q, P = ref.T_wb, est.T_wb
    E = _inv_mul(_inv_mul(Q[pairs[:, 0]], Q[pairs[:, 1]]), _inv_mul(P[pairs[:, 0]], P[pairs[:, 1]]))
    tr = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = np.degrees(rotation_angles(E[:, :3, :3]))
    return RpeResult(pairs=pairs, translation=tr, rotation_deg=rot,
                     translation_stats=error_stats(tr), rotation_stats_deg=error_stats(rot))
