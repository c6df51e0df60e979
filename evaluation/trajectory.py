"""Timestamped pose trajectories: the data class, TUM files, association and interpolation.

A :class:`PoseTrajectory` holds N samples of the body pose in the world W (NED):
``t`` (N,) [s] strictly increasing, ``p_w`` (N, 3) [m], ``q_wxyz`` (N, 4) unit quaternions of R_wb
(scalar first), and optionally ``v_w`` (N, 3) [m/s].

TUM format: one pose per line, ``t x y z qx qy qz qw`` separated by white space, ``#`` starts a comment
line. Note the scalar-LAST quaternion order in the file (converted here, at the boundary).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from control import so3
from evaluation.atomic import atomic_write_text


class TrajectoryError(ValueError):
    """A trajectory is malformed or two trajectories do not fit together."""


class TumFormatError(TrajectoryError):
    """A TUM file could not be parsed; the message names the file and the line."""


def _frozen_array(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.flags.writeable = False
    return a


@dataclass(frozen=True)
class PoseTrajectory:
    """N timestamped poses in W. Arrays are copied, made float and read-only; quaternions are
    normalised (their sign is left as given: q and -q are the same rotation)."""

    t: np.ndarray
    """(N,) sample times [s], strictly increasing."""
    p_w: np.ndarray
    """(N, 3) positions in W [m]."""
    q_wxyz: np.ndarray
    """(N, 4) unit quaternions of R_wb, scalar first."""
    v_w: np.ndarray | None = None
    """(N, 3) velocities in W [m/s], optional."""

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float)
        p = np.asarray(self.p_w, dtype=float)
        q = np.asarray(self.q_wxyz, dtype=float)
        if t.ndim != 1:
            raise TrajectoryError(f"t must have shape (N,), got {t.shape}")
        n = t.shape[0]
        if p.shape != (n, 3):
            raise TrajectoryError(f"p_w must have shape ({n}, 3), got {p.shape}")
        if q.shape != (n, 4):
            raise TrajectoryError(f"q_wxyz must have shape ({n}, 4), got {q.shape}")
        for name, a in (("t", t), ("p_w", p), ("q_wxyz", q)):
            if not np.all(np.isfinite(a)):
                raise TrajectoryError(f"{name} contains non-finite values")
        if n > 1 and not np.all(np.diff(t) > 0.0):
            i = int(np.argmin(np.diff(t) > 0.0))
            raise TrajectoryError(f"t must be strictly increasing; t[{i}]={t[i]!r} >= t[{i + 1}]={t[i + 1]!r}")
        qn = np.linalg.norm(q, axis=1)
        if n and np.min(qn) < 1e-9:
            raise TrajectoryError(f"q_wxyz has a zero quaternion at index {int(np.argmin(qn))}")
        object.__setattr__(self, "t", _frozen_array(t))
        object.__setattr__(self, "p_w", _frozen_array(p))
        object.__setattr__(self, "q_wxyz", _frozen_array(q / qn[:, None] if n else q))
        if self.v_w is not None:
            v = np.asarray(self.v_w, dtype=float)
            if v.shape != (n, 3):
                raise TrajectoryError(f"v_w must have shape ({n}, 3), got {v.shape}")
            if not np.all(np.isfinite(v)):
                raise TrajectoryError("v_w contains non-finite values")
            object.__setattr__(self, "v_w", _frozen_array(v))

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def R_wb(self) -> np.ndarray:
        """(N, 3, 3) rotation matrices body -> world."""
        return quats_to_rots(self.q_wxyz)

    @property
    def T_wb(self) -> np.ndarray:
        """(N, 4, 4) homogeneous poses body -> world."""
        T = np.zeros((len(self), 4, 4))
        T[:, :3, :3] = self.R_wb
        T[:, :3, 3] = self.p_w
        T[:, 3, 3] = 1.0
        return T

    def select(self, idx: np.ndarray | slice) -> PoseTrajectory:
        """The samples at ``idx`` (indices, boolean mask or slice), as a new trajectory."""
        return PoseTrajectory(self.t[idx], self.p_w[idx], self.q_wxyz[idx],
                              None if self.v_w is None else self.v_w[idx])

    @staticmethod
    def from_T(t: np.ndarray, T_wb: np.ndarray, v_w: np.ndarray | None = None) -> PoseTrajectory:
        """From (N,) times and (N, 4, 4) poses."""
        T_wb = np.asarray(T_wb, dtype=float)
        return PoseTrajectory(t, T_wb[:, :3, 3], rots_to_quats(T_wb[:, :3, :3]), v_w)


# ---------------------------------------------------------------------------------------------- rotations

def quats_to_rots(q_wxyz: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions (w, x, y, z), normalised here -> (N, 3, 3) rotation matrices."""
    q = np.asarray(q_wxyz, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rots_to_quats(R: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices -> (N, 4) quaternions (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=float)
    return np.array([so3.rot_to_quat(Ri) for Ri in R]).reshape(-1, 4)


def slerp(q0_wxyz: np.ndarray, q1_wxyz: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation, row by row: (N, 4), (N, 4), (N,) fractions in [0, 1] -> (N, 4).
    Takes the short way (flips q1 when the dot product is negative)."""
    q0 = np.asarray(q0_wxyz, dtype=float)
    q1 = np.asarray(q1_wxyz, dtype=float)
    s = np.asarray(s, dtype=float)[:, None]
    q0 = q0 / np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    d = np.sum(q0 * q1, axis=1, keepdims=True)
    q1 = np.where(d < 0.0, -q1, q1)
    d = np.clip(np.abs(d), -1.0, 1.0)
    theta = np.arccos(d)
    sin_t = np.sin(theta)
    small = sin_t < 1e-9
    safe = np.where(small, 1.0, sin_t)
    a = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    b = np.where(small, s, np.sin(s * theta) / safe)
    q = a * q0 + b * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


# --------------------------------------------------------------------------------------------- TUM files

def read_tum(path: str | os.PathLike[str]) -> PoseTrajectory:
    """Read a TUM file (``t x y z qx qy qz qw`` per line, ``#`` comments, blank lines skipped).

    Raises :class:`TumFormatError` naming the file and line on malformed input, and when the file
    holds no pose or its times are not strictly increasing.
    """
    path = Path(path)
    rows: list[list[float]] = []
    lines: list[int] = []
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, start=1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            fields = s.split()
            if len(fields) != 8:
                raise TumFormatError(f"{path}:{lineno}: expected 8 numbers 't x y z qx qy qz qw', "
                                     f"got {len(fields)}: {s[:80]!r}")
            try:
                row = [float(v) for v in fields]
            except ValueError as e:
                raise TumFormatError(f"{path}:{lineno}: not a number ({e}): {s[:80]!r}") from None
            if not all(math.isfinite(v) for v in row):
                raise TumFormatError(f"{path}:{lineno}: non-finite value: {s[:80]!r}")
            if math.hypot(*row[4:8]) < 1e-9:
                raise TumFormatError(f"{path}:{lineno}: zero quaternion")
            if rows and row[0] <= rows[-1][0]:
                raise TumFormatError(f"{path}:{lineno}: time {row[0]!r} not after the previous "
                                     f"line's {rows[-1][0]!r} (line {lines[-1]})")
            rows.append(row)
            lines.append(lineno)
    if not rows:
        raise TumFormatError(f"{path}: no poses in file")
    a = np.array(rows)
    return PoseTrajectory(a[:, 0], a[:, 1:4], a[:, [7, 4, 5, 6]])


def format_tum(traj: PoseTrajectory, header: str | None = None) -> str:
    """The TUM text of ``traj`` (lossless shortest float representation); ``header`` lines get ``# ``."""
    out: list[str] = []
    if header:
        out.extend(f"# {h}" for h in header.splitlines())
    out.append("# t x y z qx qy qz qw")
    q = traj.q_wxyz
    for i in range(len(traj)):
        vals = (traj.t[i], *traj.p_w[i], q[i, 1], q[i, 2], q[i, 3], q[i, 0])
        out.append(" ".join(repr(float(v)) for v in vals))
    return "\n".join(out) + "\n"


def write_tum(path: str | os.PathLike[str], traj: PoseTrajectory, header: str | None = None) -> Path:
    """Write ``traj`` as a TUM file, atomically (temporary file + ``os.replace``). Velocities are not
    part of the format and are dropped. Returns the path."""
    return atomic_write_text(path, format_tum(traj, header))


# ------------------------------------------------------------------------------ association, interpolation

def associate(t_a: np.ndarray, t_b: np.ndarray, max_dt: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-time matching of two increasing time vectors.

    Every sample of the shorter vector (``t_a`` on a tie) is matched to the nearest sample of the other
    (the earlier one when two are equally near) and kept when ``|dt| <= max_dt`` [s].
    Returns index arrays ``(ia, ib)`` of equal length, ``ia`` increasing.
    """
    t_a = np.asarray(t_a, dtype=float)
    t_b = np.asarray(t_b, dtype=float)
    if max_dt < 0:
        raise TrajectoryError(f"max_dt must be >= 0, got {max_dt}")
    if len(t_a) == 0 or len(t_b) == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    swap = len(t_b) < len(t_a)
    short, long_ = (t_b, t_a) if swap else (t_a, t_b)
    j = np.searchsorted(long_, short, side="left")
    hi = np.clip(j, 0, len(long_) - 1)
    lo = np.clip(j - 1, 0, len(long_) - 1)
    d_hi = np.abs(long_[hi] - short)
    d_lo = np.abs(short - long_[lo])
    best = np.where(d_lo <= d_hi, lo, hi)
    d = np.minimum(d_lo, d_hi)
    keep = d <= max_dt
    i_short = np.nonzero(keep)[0]
    i_long = best[keep]
    return (i_long, i_short) if swap else (i_short, i_long)


def associate_trajectories(ref: PoseTrajectory, est: PoseTrajectory,
                           max_dt: float = 0.01) -> tuple[PoseTrajectory, PoseTrajectory]:
    """Reduce ``ref`` and ``est`` to their nearest-time matched samples (see :func:`associate`).
    Raises :class:`TrajectoryError` when nothing matches."""
    ia, ib = associate(ref.t, est.t, max_dt)
    if len(ia) == 0:
        raise TrajectoryError(f"no timestamps match within max_dt={max_dt} s "
                              f"(ref spans [{ref.t[0]}, {ref.t[-1]}], est [{est.t[0]}, {est.t[-1]}])")
    return ref.select(ia), est.select(ib)


def interpolate(traj: PoseTrajectory, t_query: np.ndarray) -> PoseTrajectory:
    """``traj`` resampled at ``t_query`` (M,) [s], strictly increasing and inside ``[t[0], t[-1]]``: position
    (and velocity) linear, rotation by slerp."""
    tq = np.asarray(t_query, dtype=float)
    if tq.ndim != 1:
        raise TrajectoryError(f"t_query must have shape (M,), got {tq.shape}")
    if len(traj) == 0:
        raise TrajectoryError("cannot interpolate an empty trajectory")
    if len(tq) and (np.min(tq) < traj.t[0] or np.max(tq) > traj.t[-1]):
        raise TrajectoryError(f"t_query spans [{tq.min()}, {tq.max()}], outside the trajectory's "
                              f"[{traj.t[0]}, {traj.t[-1]}]")
    if len(traj) == 1:
        k = np.zeros(len(tq), dtype=int)
        return PoseTrajectory(tq, traj.p_w[k], traj.q_wxyz[k], None if traj.v_w is None else traj.v_w[k])
    i = np.clip(np.searchsorted(traj.t, tq, side="right") - 1, 0, len(traj) - 2)
    s = (tq - traj.t[i]) / (traj.t[i + 1] - traj.t[i])
    lerp = lambda a: a[i] + s[:, None] * (a[i + 1] - a[i])  # noqa: E731
    q = slerp(traj.q_wxyz[i], traj.q_wxyz[i + 1], s)
    return PoseTrajectory(tq, lerp(traj.p_w), q, None if traj.v_w is None else lerp(traj.v_w))
