"""Minimum-snap trajectories: a CasADi QP over 7th-order polynomial segments, exact limit checks, time allocation.

Each segment i of duration T_i is a polynomial in normalised time tau = (t - t_i) / T_i in [0, 1]:
``p(tau) = sum_k c_k tau^k``, k = 0..7, for each of the four flat outputs x, y, z (world NED) and yaw.
Yaw is planned exactly like position (minimum snap, same segment times), from per-waypoint yaw angles
(unwrapped, rad). The QP minimises sum_i integral ||p_i''''(t)||^2 dt subject to: waypoint positions, continuity of
derivatives 0..4 at interior waypoints (the optimum is then C^6), and optional derivative constraints at any
waypoint (default: start and end at rest, v = a = j = 0; yaw rate, acc, jerk also 0 there).

For conditioning the QP is posed in per-segment normalised time, with all segment times divided by their mean.
Solver objects are built once per problem structure (segment count + which derivatives are fixed) and cached.

Limits are checked exactly: per segment speed^2, |a|^2 and the tilt condition are polynomials in tau; their maxima
come from the real roots of their derivatives (numpy companion-matrix roots, Newton-polished) plus the end points.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import casadi as ca
import numpy as np
import numpy.polynomial.polynomial as P
from scipy.optimize import brentq

from control.flat import FlatOutput
from control.params import GRAVITY

N_COEF = 8  # 7th order
N_DERIV = 5  # tables hold derivatives 0..4 (position .. snap)
N_DIM = 4  # x, y, z, yaw
CONTINUITY_ORDER = 4  # derivatives 0..4 continuous at interior waypoints
MIN_WAYPOINT_SPACING = 1e-3  # m
_K = np.arange(N_COEF, dtype=float)
_REST = {1: 0.0, 2: 0.0, 3: 0.0}


class TrajectoryError(ValueError):
    """A trajectory request that cannot be met (bad input, infeasible limits, solver failure)."""


@dataclass(frozen=True)
class Limits:
    """Kinematic limits along the whole trajectory.

    max_speed [m/s] (default 2.0), max_acc [m/s^2] norm of the acceleration (default 6.0),
    max_tilt [rad] angle between the thrust direction g e3 - a and e3 (default 35 deg).
    """

    max_speed: float = 2.0
    max_acc: float = 6.0
    max_tilt: float = math.radians(35.0)

    def __post_init__(self) -> None:
        for name in ("max_speed", "max_acc", "max_tilt"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0.0:
                raise TrajectoryError(f"Limits.{name} must be a finite positive number, got {v!r}")
        if self.max_tilt >= math.pi / 2:
            raise TrajectoryError(f"Limits.max_tilt must be below pi/2 rad, got {self.max_tilt!r}")


@dataclass(frozen=True)
class FlatSamples:
    """Flat outputs at n instants: t (n,) [s]; p_w, v_w, a_w, j_w, s_w (n, 3); yaw, yaw_rate, yaw_acc (n,)."""

    t: np.ndarray
    p_w: np.ndarray
    v_w: np.ndarray
    a_w: np.ndarray
    j_w: np.ndarray
    s_w: np.ndarray
    yaw: np.ndarray
    yaw_rate: np.ndarray
    yaw_acc: np.ndarray

    @staticmethod
    def from_table(t: np.ndarray, V: np.ndarray) -> "FlatSamples":
        """V: (n, 5, 4) derivative r of dimension d (x, y, z, yaw)."""
        return FlatSamples(t, V[:, 0, :3], V[:, 1, :3], V[:, 2, :3], V[:, 3, :3], V[:, 4, :3],
                           V[:, 0, 3], V[:, 1, 3], V[:, 2, 3])


def rest_output(p_w: np.ndarray, yaw: float) -> FlatOutput:
    """A FlatOutput at p_w (3,) [m], yaw [rad], all derivatives zero."""
    return FlatOutput(p_w=np.array(p_w, dtype=float), yaw=float(yaw))


# ----------------------------------------------------------------------------------------------------------------
# Polynomial trajectory


def _derivative_tables(coeffs: np.ndarray, times: np.ndarray) -> np.ndarray:
    """coeffs (M, 4, 8) in tau -> C (M, 5, 4, 8): tau-coefficients of the r-th derivative in physical time."""
    M = coeffs.shape[0]
    C = np.zeros((M, N_DERIV, N_DIM, N_COEF))
    for r in range(N_DERIV):
        fall = np.array([math.perm(k, r) for k in range(r, N_COEF)], dtype=float)  # k! / (k - r)!
        C[:, r, :, : N_COEF - r] = coeffs[:, :, r:] * fall * (times[:, None, None] ** -float(r))
    return C


class PolynomialTrajectory:
    """Piecewise 7th-order polynomial flat-output trajectory (implements control.flat.Trajectory).

    coeffs (M, 4, 8): ascending tau-coefficients of x, y, z [m] (world NED) and yaw [rad] per segment;
    times (M,) segment durations [s]. ``sample(t)`` clamps: before 0 the start at rest, after ``duration``
    the end at rest.
    """

    def __init__(self, coeffs: np.ndarray, times: np.ndarray) -> None:
        coeffs = np.asarray(coeffs, dtype=float)
        times = np.asarray(times, dtype=float)
        if coeffs.ndim != 3 or coeffs.shape[1:] != (N_DIM, N_COEF) or times.shape != (coeffs.shape[0],):
            raise TrajectoryError(f"coeffs must be (M, 4, 8) and times (M,), got {coeffs.shape}, {times.shape}")
        if not (np.all(np.isfinite(coeffs)) and np.all(np.isfinite(times)) and np.all(times > 0)):
            raise TrajectoryError("coefficients and segment times must be finite, times > 0")
        self.coeffs = coeffs
        self.times = times
        self.t_start = np.concatenate(([0.0], np.cumsum(times)[:-1]))
        self.duration = float(np.sum(times))
        self._t_start_list = self.t_start.tolist()
        self._inv_T = (1.0 / times).tolist()
        self._C = _derivative_tables(coeffs, times)
        self._C2 = self._C.reshape(len(times), N_DERIV * N_DIM, N_COEF)
        end = self._C[-1, 0].sum(axis=-1)
        start = self._C[0, 0, :, 0]
        self._start = (start[:3].copy(), float(start[3]))
        self._end = (end[:3].copy(), float(end[3]))

    @property
    def n_segments(self) -> int:
        return len(self.times)

    @property
    def knot_times(self) -> np.ndarray:
        """Waypoint times (M + 1,) [s]."""
        return np.concatenate((self.t_start, [self.duration]))

    def scaled(self, s: float) -> "PolynomialTrajectory":
        """Same path with all segment times multiplied by s > 0 (exact for rest/free derivative constraints)."""
        return PolynomialTrajectory(self.coeffs, self.times * s)

    def table(self, t: float) -> np.ndarray:
        """Derivatives 0..4 of (x, y, z, yaw) at t in [0, duration]: (5, 4)."""
        i = bisect.bisect_right(self._t_start_list, t) - 1
        if i < 0:
            i = 0
        elif i >= len(self._inv_T):
            i = len(self._inv_T) - 1
        tau = (t - self._t_start_list[i]) * self._inv_T[i]
        return (self._C2[i] @ (tau ** _K)).reshape(N_DERIV, N_DIM)

    def sample(self, t: float) -> FlatOutput:
        """Flat output at time t [s] (see class docstring for clamping)."""
        if t < 0.0:
            return rest_output(*self._start)
        if t > self.duration:
            return rest_output(*self._end)
        V = self.table(t)
        return FlatOutput(V[0, :3], V[1, :3], V[2, :3], V[3, :3], V[4, :3], V[0, 3], V[1, 3], V[2, 3])

    def sample_many(self, ts: Sequence[float]) -> FlatSamples:
        """Vectorised :meth:`sample` at times ts (n,) [s]."""
        ts = np.asarray(ts, dtype=float).reshape(-1)
        tc = np.clip(ts, 0.0, self.duration)
        idx = np.clip(np.searchsorted(self.t_start, tc, side="right") - 1, 0, self.n_segments - 1)
        tau = (tc - self.t_start[idx]) / self.times[idx]
        V = np.einsum("nrdk,nk->nrd", self._C[idx], tau[:, None] ** _K)
        outside = (ts < 0.0) | (ts > self.duration)
        V[outside, 1:, :] = 0.0
        return FlatSamples.from_table(ts, V)

    def segment_polys(self, i: int) -> np.ndarray:
        """(5, 4, 8) ascending tau-coefficients of derivatives 0..4 (physical units) on segment i."""
        return self._C[i]


# ----------------------------------------------------------------------------------------------------------------
# Input checking


def _check_array(name: str, a, shape_tail: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError) as e:
        raise TrajectoryError(f"{name} must be numeric: {e}") from None
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        raise TrajectoryError(f"{name} must have shape (N, {', '.join(map(str, shape_tail))}), got {arr.shape}"
                              if shape_tail else f"{name} must have shape (N,), got {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        rows = sorted(set(np.argwhere(bad)[:, 0].tolist()))
        raise TrajectoryError(f"{name} has non-finite values at index {rows}")
    return arr


def check_waypoints(waypoints, yaw=None) -> tuple[np.ndarray, np.ndarray]:
    """Validate waypoints (N, 3) [m] and yaw (N,) [rad] (default zeros); returns float arrays."""
    W = _check_array("waypoints", waypoints, (3,))
    if W.shape[0] < 2:
        raise TrajectoryError(f"need at least 2 waypoints, got {W.shape[0]}")
    d = np.linalg.norm(np.diff(W, axis=0), axis=1)
    close = np.flatnonzero(d < MIN_WAYPOINT_SPACING)
    if close.size:
        pairs = ", ".join(f"{i} and {i + 1} ({d[i]:.2e} m)" for i in close)
        raise TrajectoryError(f"consecutive waypoints closer than {MIN_WAYPOINT_SPACING} m: {pairs}")
    Y = np.zeros(W.shape[0]) if yaw is None else _check_array("yaw", yaw, ())
    if Y.shape[0] != W.shape[0]:
        raise TrajectoryError(f"yaw has {Y.shape[0]} entries for {W.shape[0]} waypoints")
    return W, Y


def _check_times(times, M: int) -> np.ndarray:
    T = np.asarray(times, dtype=float).reshape(-1)
    if T.shape != (M,):
        raise TrajectoryError(f"need {M} segment times, got {T.shape[0]}")
    bad = np.flatnonzero(~np.isfinite(T) | (T <= 0.0))
    if bad.size:
        raise TrajectoryError(f"segment times must be finite and > 0; bad at segments {bad.tolist()}: {T[bad]}")
    return T


def _normalise_constraints(cons, N: int, dim: int, name: str) -> dict[int, dict[int, np.ndarray]]:
    """{waypoint: {order: value}} with defaults (rest at both ends unless that end is given). None = free."""
    out: dict[int, dict[int, np.ndarray]] = {}
    given = {} if cons is None else dict(cons)
    for end in (0, N - 1):
        if end not in given and (end - N) not in given:
            given[end] = _REST
    for k, orders in given.items():
        if not isinstance(k, (int, np.integer)) or not -N <= k < N:
            raise TrajectoryError(f"{name}: waypoint index {k!r} out of range for {N} waypoints")
        k = int(k) % N
        if k in out:
            raise TrajectoryError(f"{name}: waypoint {k} given twice")
        out[k] = {}
        for r, val in dict(orders or {}).items():
            if r not in (1, 2, 3, 4):
                raise TrajectoryError(f"{name}: waypoint {k}: derivative order must be 1..4, got {r!r}")
            if val is None:
                continue
            v = np.broadcast_to(np.asarray(val, dtype=float), (dim,)).astype(float) if np.ndim(val) == 0 \
                else np.asarray(val, dtype=float)
            if v.shape != (dim,) or not np.all(np.isfinite(v)):
                raise TrajectoryError(f"{name}: waypoint {k} order {r}: need {dim} finite values, got {val!r}")
            out[k][r] = v
    return out


def _check_constraints_against_limits(cons: dict[int, dict[int, np.ndarray]], limits: Limits) -> None:
    for k, orders in cons.items():
        if 1 in orders and np.linalg.norm(orders[1]) > limits.max_speed:
            raise TrajectoryError(f"velocity constraint at waypoint {k} ({np.linalg.norm(orders[1]):.3f} m/s) "
                                  f"exceeds max_speed {limits.max_speed} m/s")
        if 2 in orders:
            a = orders[2]
            if np.linalg.norm(a) > limits.max_acc:
                raise TrajectoryError(f"acceleration constraint at waypoint {k} ({np.linalg.norm(a):.3f} m/s^2) "
                                      f"exceeds max_acc {limits.max_acc} m/s^2")
            if math.atan2(math.hypot(a[0], a[1]), GRAVITY - a[2]) > limits.max_tilt:
                raise TrajectoryError(f"acceleration constraint at waypoint {k} needs a tilt above max_tilt "
                                      f"{math.degrees(limits.max_tilt):.1f} deg")


# ----------------------------------------------------------------------------------------------------------------
# The QP


def _snap_cost_matrix() -> np.ndarray:
    """Q0 (8, 8): integral over tau in [0, 1] of (d^4 p / d tau^4)^2 = c^T Q0 c."""
    Q = np.zeros((N_COEF, N_COEF))
    for j in range(4, N_COEF):
        for k in range(4, N_COEF):
            Q[j, k] = math.perm(j, 4) * math.perm(k, 4) / (j + k - 7)
    return Q


_Q0 = _snap_cost_matrix()


def _deriv_row(r: int, tau: float) -> np.ndarray:
    """Row (8,) giving d^r p / d tau^r at tau in {0, 1}."""
    row = np.zeros(N_COEF)
    for k in range(r, N_COEF):
        row[k] = math.perm(k, r) * (tau ** (k - r) if k > r else 1.0)
    return row


class _QPStructure:
    """Sparsity, value recipes and a cached CasADi conic solver for one problem structure.

    Variables: c[d, i, k] at index (d * M + i) * 8 + k. Matrix entries are base * Tn[seg] ** (-power).
    """

    def __init__(self, M: int, fixed: tuple[tuple[tuple[int, int], ...], ...], solver: str) -> None:
        self.M, self.fixed = M, fixed
        nv = N_DIM * M * N_COEF
        ar, ac, ab, aseg, apow = [], [], [], [], []
        self.pos_rows, self.pos_knot, self.pos_dim = [], [], []
        self.der_rows, self.der_key = [], []  # der_key: (dim, knot, order)
        row = 0

        def add(col0: int, vec: np.ndarray, seg: int, power: int, sign: float = 1.0) -> None:
            for k in np.flatnonzero(vec):
                ar.append(row), ac.append(col0 + k), ab.append(sign * vec[k]), aseg.append(seg), apow.append(power)

        r0, r1 = [_deriv_row(r, 0.0) for r in range(N_DERIV)], [_deriv_row(r, 1.0) for r in range(N_DERIV)]
        for d in range(N_DIM):
            for i in range(M):
                col = (d * M + i) * N_COEF
                for end, knot in ((0, i), (1, i + 1)):
                    add(col, (r0, r1)[end][0], i, 0)
                    self.pos_rows.append(row), self.pos_knot.append(knot), self.pos_dim.append(d)
                    row += 1
            for j in range(1, M):  # interior knot j between segments j-1 and j
                for r in range(1, CONTINUITY_ORDER + 1):
                    add((d * M + j - 1) * N_COEF, r1[r], j - 1, r)
                    add((d * M + j) * N_COEF, r0[r], j, r, -1.0)
                    row += 1
            for knot, r in fixed[d]:
                if knot < M:
                    add((d * M + knot) * N_COEF, r0[r], knot, r)
                else:
                    add((d * M + M - 1) * N_COEF, r1[r], M - 1, r)
                self.der_rows.append(row), self.der_key.append((d, knot, r))
                row += 1
        self.n_rows = row
        if row > nv:
            raise TrajectoryError(f"over-constrained: {row} equality constraints for {nv} coefficients "
                                  f"({M} segments); free some derivative constraints")
        A_sp, self.a_perm = self._sparsity(row, nv, ar, ac)
        self.a_base, self.a_seg, self.a_pow = (np.array(x)[self.a_perm] for x in (ab, aseg, apow))
        hr, hc, hb, hs = [], [], [], []
        for d in range(N_DIM):
            for i in range(M):
                col = (d * M + i) * N_COEF
                for j in range(4, N_COEF):
                    for k in range(4, N_COEF):
                        hr.append(col + j), hc.append(col + k), hb.append(_Q0[j, k]), hs.append(i)
        H_sp, h_perm = self._sparsity(nv, nv, hr, hc)
        self.h_base, self.h_seg = np.array(hb)[h_perm], np.array(hs)[h_perm]
        self.A_sp, self.H_sp = A_sp, H_sp
        self.pos_rows, self.pos_knot, self.pos_dim = map(np.array, (self.pos_rows, self.pos_knot, self.pos_dim))
        opts: dict = {"error_on_fail": False, "print_time": False}
        if solver == "proxqp":
            opts["proxqp"] = {"eps_abs": 1e-10, "eps_rel": 0.0, "max_iter": 10000, "verbose": False}
        elif solver == "qrqp":
            opts.update({"print_iter": False, "print_header": False, "print_info": False})
        self.solver = ca.conic("minsnap", solver, {"h": H_sp, "a": A_sp}, opts)
        self.nv = nv

    @staticmethod
    def _sparsity(nr: int, nc: int, rows: list, cols: list) -> tuple[ca.Sparsity, np.ndarray]:
        rows, cols = np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)
        perm = np.lexsort((rows, cols))  # column-major, as CasADi stores nonzeros
        sp = ca.Sparsity.triplet(nr, nc, rows[perm].tolist(), cols[perm].tolist())
        if sp.nnz() != len(rows):
            raise AssertionError("duplicate matrix entries in QP structure")
        return sp, perm

    def solve(self, W4: np.ndarray, Tn: np.ndarray, Tbar: float,
              der_values: Mapping[tuple[int, int, int], float]) -> np.ndarray:
        """W4 (N, 4) waypoint values, Tn (M,) normalised times; returns coeffs (M, 4, 8) in tau."""
        a_val = self.a_base * Tn[self.a_seg] ** (-self.a_pow.astype(float))
        h_val = self.h_base * Tn[self.h_seg] ** -7.0
        b = np.zeros(self.n_rows)
        b[self.pos_rows] = W4[self.pos_knot, self.pos_dim]
        for row, key in zip(self.der_rows, self.der_key):
            b[row] = der_values[key] * Tbar ** key[2]
        A = ca.DM(self.A_sp, a_val)
        H = ca.DM(self.H_sp, h_val)
        try:
            res = self.solver(h=H, a=A, g=ca.DM.zeros(self.nv), lba=b, uba=b)
        except RuntimeError as e:  # pragma: no cover - solver raised despite error_on_fail False
            raise TrajectoryError(f"minimum-snap QP solver raised: {e}") from None
        stats = self.solver.stats()
        x = np.asarray(res["x"]).reshape(-1)
        status = stats.get("return_status", "?")
        if not stats.get("success", False) or not np.all(np.isfinite(x)):
            raise TrajectoryError(f"minimum-snap QP failed: status {status!r}")
        resid = np.abs(np.asarray(ca.mtimes(A, ca.DM(x))).reshape(-1) - b)
        tol = 1e-8 * max(1.0, float(np.max(np.abs(b))))
        if resid.max() > tol:
            raise TrajectoryError(f"minimum-snap QP constraints violated by {resid.max():.2e} (status {status!r}); "
                                  "the constraints may be inconsistent")
        return x.reshape(N_DIM, self.M, N_COEF).transpose(1, 0, 2).copy()


_STRUCTURES: dict[tuple, _QPStructure] = {}


def minimum_snap(waypoints, times, *, yaw=None, constraints=None, yaw_constraints=None,
                 solver: str = "proxqp") -> PolynomialTrajectory:
    """Minimum-snap trajectory through waypoints (N, 3) [m, world NED] with segment times (N - 1,) [s].

    yaw (N,) [rad, unwrapped], default 0. constraints: {waypoint index: {order: (3,) value or None}} with orders
    1..4 (velocity .. snap); an index present replaces that waypoint's default (rest, v = a = j = 0, at the first
    and last waypoint; interior derivatives free); an order absent or None is free. yaw_constraints: same with
    scalar values. solver: a CasADi conic plugin ("proxqp" default, "qrqp"). Raises TrajectoryError.
    """
    W, Y = check_waypoints(waypoints, yaw)
    N = W.shape[0]
    M = N - 1
    T = _check_times(times, M)
    cons = _normalise_constraints(constraints, N, 3, "constraints")
    ycons = _normalise_constraints(yaw_constraints, N, 1, "yaw_constraints")
    fixed, values = [], {}
    for d in range(N_DIM):
        src = ycons if d == 3 else cons
        keys = []
        for knot in sorted(src):
            for r in sorted(src[knot]):
                keys.append((knot, r))
                values[(d, knot, r)] = float(src[knot][r][0 if d == 3 else d])
        fixed.append(tuple(keys))
    key = (M, tuple(fixed), solver)
    st = _STRUCTURES.get(key)
    if st is None:
        st = _QPStructure(M, tuple(fixed), solver)
        _STRUCTURES[key] = st
    Tbar = float(np.mean(T))
    W4 = np.column_stack((W, Y))
    coeffs = st.solve(W4, T / Tbar, Tbar, values)
    return PolynomialTrajectory(coeffs, T)


def snap_cost(traj: PolynomialTrajectory, dims: Sequence[int] = (0, 1, 2, 3)) -> float:
    """Integral of the squared snap over the trajectory, summed over dims (x, y, z, yaw) [m^2/s^7]."""
    c = traj.coeffs[:, list(dims), :]
    return float(np.einsum("idj,jk,idk,i->", c, _Q0, c, traj.times ** -7.0))


# ----------------------------------------------------------------------------------------------------------------
# Exact maxima


def _real_roots_01(c: np.ndarray) -> np.ndarray:
    """Real roots in [0, 1] of the ascending polynomial c (Newton-polished; generous: extra roots are harmless)."""
    c = np.trim_zeros(np.asarray(c, dtype=float), "b")
    if c.size < 2:
        return np.zeros(0)
    scale = np.max(np.abs(c))
    big = np.flatnonzero(np.abs(c) > 1e-13 * scale)
    c = c[: big[-1] + 1]
    if c.size < 2:
        return np.zeros(0)
    z = np.roots(c[::-1])
    z = z[np.abs(z.imag) < 1e-5 * (1.0 + np.abs(z))].real
    z = z[(z > -1e-6) & (z < 1.0 + 1e-6)]
    if z.size == 0:
        return z
    dc = P.polyder(c)
    for _ in range(3):
        f, df = P.polyval(z, c), P.polyval(z, dc)
        step = np.where(np.abs(df) > 1e-300, f / np.where(df == 0, 1.0, df), 0.0)
        z_new = z - step
        ok = np.abs(P.polyval(z_new, c)) <= np.abs(f)
        z = np.where(ok, z_new, z)
    return np.clip(z, 0.0, 1.0)


def _candidates(crit_poly: np.ndarray) -> np.ndarray:
    return np.concatenate(([0.0, 1.0], _real_roots_01(crit_poly)))


def _poly_max(c: np.ndarray) -> tuple[float, float]:
    """(max value, tau) of an ascending polynomial over tau in [0, 1]."""
    tau = _candidates(P.polyder(c))
    v = P.polyval(tau, c)
    i = int(np.argmax(v))
    return float(v[i]), float(tau[i])


def _sumsq(polys: np.ndarray) -> np.ndarray:
    out = np.zeros(1)
    for p in polys:
        out = P.polyadd(out, P.polymul(p, p))
    return out


def _segment_maxima(C: np.ndarray) -> dict:
    """Exact maxima on one segment from its derivative table C (5, 4, 8)."""
    v2, tv = _poly_max(_sumsq(C[1, :3]))
    a2, ta = _poly_max(_sumsq(C[2, :3]))
    N = _sumsq(C[2, :2])  # a_x^2 + a_y^2
    w = P.polysub(np.array([GRAVITY]), C[2, 2])  # g - a_z
    crit = P.polysub(P.polymul(P.polyder(N), w), 2.0 * P.polymul(N, P.polyder(w)))
    tau = _candidates(crit)
    tilt = np.arctan2(np.sqrt(np.maximum(P.polyval(tau, N), 0.0)), P.polyval(tau, w))
    i = int(np.argmax(tilt))
    return {"speed": math.sqrt(max(v2, 0.0)), "tau_speed": tv, "acc": math.sqrt(max(a2, 0.0)), "tau_acc": ta,
            "tilt": float(tilt[i]), "tau_tilt": float(tau[i])}


def trajectory_maxima(traj: PolynomialTrajectory) -> dict:
    """Exact maxima over the whole trajectory: speed [m/s], acc [m/s^2] (norm), tilt [rad] (angle between
    g e3 - a and e3), with the times t_speed, t_acc, t_tilt [s] where they occur."""
    best = {"speed": -1.0, "acc": -1.0, "tilt": -1.0, "t_speed": 0.0, "t_acc": 0.0, "t_tilt": 0.0}
    for i in range(traj.n_segments):
        m = _segment_maxima(traj.segment_polys(i))
        for k in ("speed", "acc", "tilt"):
            if m[k] > best[k]:
                best[k] = m[k]
                best["t_" + k] = float(traj.t_start[i] + m["tau_" + k] * traj.times[i])
    return best


def check_limits(traj: PolynomialTrajectory, limits: Limits, rtol: float = 1e-9) -> None:
    """Raise TrajectoryError if speed, acceleration or tilt exceed the limits anywhere (exact check).

    Tilt: per segment, max of a_x^2 + a_y^2 - tan^2(max_tilt) (g - a_z)^2 <= 0 and min of g - a_z > 0.
    """
    tan2 = math.tan(limits.max_tilt) ** 2
    m = trajectory_maxima(traj)
    if m["speed"] > limits.max_speed * (1 + rtol):
        raise TrajectoryError(f"speed {m['speed']:.6f} m/s at t = {m['t_speed']:.3f} s exceeds {limits.max_speed}")
    if m["acc"] > limits.max_acc * (1 + rtol):
        raise TrajectoryError(f"acceleration {m['acc']:.4f} m/s^2 at t = {m['t_acc']:.3f} s exceeds "
                              f"{limits.max_acc}")
    for i in range(traj.n_segments):
        C = traj.segment_polys(i)
        w = P.polysub(np.array([GRAVITY]), C[2, 2])
        wmin = -_poly_max(-w)[0]
        f = P.polysub(_sumsq(C[2, :2]), tan2 * P.polymul(w, w))
        fmax = _poly_max(f)[0]
        if wmin <= 0.0 or fmax > rtol * GRAVITY**2:
            raise TrajectoryError(f"tilt limit {math.degrees(limits.max_tilt):.1f} deg exceeded on segment {i} "
                                  f"(peak tilt {math.degrees(m['tilt']):.2f} deg)")


# ----------------------------------------------------------------------------------------------------------------
# Time allocation


def _initial_times(W: np.ndarray, limits: Limits) -> np.ndarray:
    """Per-segment times [s] of a rest-to-rest trapezoidal speed profile (relative allocation)."""
    d = np.linalg.norm(np.diff(W, axis=0), axis=1)
    v, a = limits.max_speed, limits.max_acc
    return np.where(d >= v * v / a, d / v + v / a, 2.0 * np.sqrt(d / a))


def _scale_factors(traj: PolynomialTrajectory, limits: Limits) -> tuple[float, float, float]:
    """Uniform time-scale factors (s_v, s_a, s_tilt) at which each limit is met exactly, for pure scaling
    (times * s: v / s, a / s^2). s_tilt from the exact max over tau of |a_xy| / tan(max_tilt) + a_z."""
    m = trajectory_maxima(traj)
    s_v = m["speed"] / limits.max_speed
    s_a = math.sqrt(m["acc"] / limits.max_acc)
    tant = math.tan(limits.max_tilt)
    hmax = -math.inf
    for i in range(traj.n_segments):
        C = traj.segment_polys(i)
        N = _sumsq(C[2, :2])
        az = C[2, 2]
        dN, daz = P.polyder(N), P.polyder(az)
        crit = P.polysub(P.polymul(dN, dN), 4.0 * tant**2 * P.polymul(N, P.polymul(daz, daz)))
        tau = _candidates(crit)
        h = np.sqrt(np.maximum(P.polyval(tau, N), 0.0)) / tant + P.polyval(tau, az)
        hmax = max(hmax, float(np.max(h)))
    s_t = math.sqrt(hmax / GRAVITY) if hmax > 0.0 else 0.0
    return s_v, s_a, s_t


def _ratios(traj: PolynomialTrajectory, limits: Limits) -> tuple[float, float, float]:
    m = trajectory_maxima(traj)
    return m["speed"] / limits.max_speed, m["acc"] / limits.max_acc, m["tilt"] / limits.max_tilt


def _is_pure_scaling(cons: dict, ycons: dict) -> bool:
    return all(not np.any(v) for c in (cons, ycons) for o in c.values() for v in o.values())


def plan(waypoints, limits: Limits, *, yaw=None, constraints=None, yaw_constraints=None,
         relative_times=None, exact_speed: bool = False, balance_iters: int = 0,
         solver: str = "proxqp") -> PolynomialTrajectory:
    """Minimum-snap trajectory with segment times allocated for the limits (see :func:`allocate_times`)."""
    times = allocate_times(waypoints, limits, yaw=yaw, constraints=constraints, yaw_constraints=yaw_constraints,
                           relative_times=relative_times, exact_speed=exact_speed, balance_iters=balance_iters,
                           solver=solver)
    return minimum_snap(waypoints, times, yaw=yaw, constraints=constraints, yaw_constraints=yaw_constraints,
                        solver=solver)


def allocate_times(waypoints, limits: Limits, *, yaw=None, constraints=None, yaw_constraints=None,
                   relative_times=None, exact_speed: bool = False, balance_iters: int = 0,
                   solver: str = "proxqp") -> np.ndarray:
    """Segment times (N - 1,) [s]: relative_times (default: trapezoidal profile per segment from max_speed and
    max_acc), optionally balanced, then scaled uniformly so that the exact maxima meet the limits.

    balance_iters > 0: that many fixed-point steps T_i <- T_i sqrt(v_i / max_j v_j) on the per-segment exact peak
    speeds v_i, which evens out the speed along the path (shorter total time for the same peak speed).

    exact_speed False: the tightest of speed, acc, tilt is met exactly, the others hold.
    exact_speed True: the peak speed equals max_speed (1e-9 relative); raises TrajectoryError if acc or tilt
    would then exceed their limits. With only rest/free derivative constraints the scaling is closed-form;
    otherwise the scale is found by a root search that re-solves the QP.
    """
    if not isinstance(limits, Limits):
        raise TrajectoryError(f"limits must be a Limits, got {type(limits).__name__}")
    W, Y = check_waypoints(waypoints, yaw)
    M = W.shape[0] - 1
    rel = _initial_times(W, limits) if relative_times is None else _check_times(relative_times, M)
    cons = _normalise_constraints(constraints, M + 1, 3, "constraints")
    ycons = _normalise_constraints(yaw_constraints, M + 1, 1, "yaw_constraints")
    _check_constraints_against_limits(cons, limits)

    if not isinstance(balance_iters, (int, np.integer)) or balance_iters < 0:
        raise TrajectoryError(f"balance_iters must be a non-negative integer, got {balance_iters!r}")
    rel = rel / np.max(rel)
    for _ in range(int(balance_iters)):
        tr = minimum_snap(W, rel, yaw=Y, constraints=constraints, yaw_constraints=yaw_constraints, solver=solver)
        v = np.array([_segment_maxima(tr.segment_polys(i))["speed"] for i in range(M)])
        if v.max() <= 0.0:
            break
        rel = rel * np.sqrt(np.maximum(v, 1e-3 * v.max()) / v.max())
        rel = rel / np.max(rel)

    def solve(s: float) -> PolynomialTrajectory:
        return minimum_snap(W, rel * s, yaw=Y, constraints=constraints, yaw_constraints=yaw_constraints,
                            solver=solver)

    if _is_pure_scaling(cons, ycons):
        base = solve(1.0)
        s_v, s_a, s_t = _scale_factors(base, limits)
        if exact_speed:
            if s_v <= 0.0:
                raise TrajectoryError("trajectory has zero speed; cannot reach max_speed")
            if s_a > s_v * (1 + 1e-12) or s_t > s_v * (1 + 1e-12):
                fast = base.scaled(s_v)
                m = trajectory_maxima(fast)
                raise TrajectoryError(
                    f"at peak speed {limits.max_speed} m/s the limits fail: acc {m['acc']:.3f} m/s^2 "
                    f"(max {limits.max_acc}), tilt {math.degrees(m['tilt']):.2f} deg "
                    f"(max {math.degrees(limits.max_tilt):.2f})")
            return rel * s_v
        return rel * max(s_v, s_a, s_t)
    return _allocate_by_search(solve, limits, exact_speed)


def _allocate_by_search(solve, limits: Limits, exact_speed: bool) -> np.ndarray:
    """Root search (Brent) on the uniform scale s (log space) when derivative constraints are not all zero."""
    def excess(log_s: float) -> float:
        r = _ratios(solve(math.exp(log_s)), limits)
        return (r[0] if exact_speed else max(r)) - 1.0

    lo = hi = 0.0
    f_lo = f_hi = excess(0.0)
    for _ in range(60):
        if f_hi <= 0.0:
            break
        hi += math.log(2.0)
        f_hi = excess(hi)
    else:
        raise TrajectoryError("no time scaling meets the limits (derivative constraints too close to the limits?)")
    if f_lo <= 0.0:
        lo = hi
        for _ in range(60):
            lo -= math.log(2.0)
            f_lo = excess(lo)
            if f_lo > 0.0:
                break
        else:
            raise TrajectoryError("time allocation did not find a bracket")
    if hi - lo > 0.0:  # Brent's method on the bracket [lo (too fast), hi (within limits)]
        root = brentq(excess, lo, hi, xtol=1e-12, rtol=1e-12, maxiter=200)
        hi = root + 1e-10 if excess(root) > 0.0 else root
    traj = solve(math.exp(hi))
    r = _ratios(traj, limits)
    if exact_speed and (abs(r[0] - 1.0) > 1e-6 or r[1] > 1 + 1e-9 or r[2] > 1 + 1e-9):
        raise TrajectoryError(f"cannot hit max_speed {limits.max_speed} m/s exactly within the limits "
                              f"(speed/acc/tilt ratios {r[0]:.4f}/{r[1]:.4f}/{r[2]:.4f})")
    check_limits(traj, limits)
    return traj.times.copy()
