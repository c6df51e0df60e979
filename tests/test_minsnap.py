"""control.minsnap: waypoints, continuity, constraints, exact limits, optimality, errors."""
from __future__ import annotations

import math

import numpy as np
import numpy.polynomial.polynomial as P
import pytest

from control import minsnap as ms
from control.minsnap import Limits, TrajectoryError, allocate_times, minimum_snap, plan, trajectory_maxima

G = 9.81


def _random_waypoints(rng, n: int) -> np.ndarray:
    W = np.cumsum(rng.uniform(-1.0, 1.0, (n, 3)), axis=0)
    W[:, 2] -= 1.0
    return W


@pytest.fixture(params=[0, 1, 2])
def case(request):
    rng = np.random.default_rng(request.param)
    n = [3, 6, 11][request.param]
    W = _random_waypoints(rng, n)
    T = rng.uniform(0.5, 3.0, n - 1)
    yaw = rng.uniform(-1.0, 1.0, n)
    return W, T, yaw


def _ends(traj, i: int, tau: float) -> np.ndarray:
    """Derivatives 0..4 (5, 4) on segment i at tau, evaluated from the raw coefficients (independent path)."""
    c, T = traj.coeffs[i], traj.times[i]
    out = np.zeros((5, 4))
    for d in range(4):
        p = c[d]
        for r in range(5):
            out[r, d] = P.polyval(tau, p) / T**r
            p = P.polyder(p)
    return out


def test_waypoints_are_hit(case):
    W, T, yaw = case
    tr = minimum_snap(W, T, yaw=yaw)
    for k, t in enumerate(tr.knot_times):
        o = tr.sample(float(t))
        assert np.linalg.norm(o.p_w - W[k]) <= 1e-6
        assert abs(o.yaw - yaw[k]) <= 1e-6
    assert tr.duration == pytest.approx(T.sum())


def test_continuity_through_snap(case):
    W, T, yaw = case
    tr = minimum_snap(W, T, yaw=yaw)
    left = np.array([_ends(tr, i, 1.0) for i in range(len(T) - 1)])
    right = np.array([_ends(tr, i + 1, 0.0) for i in range(len(T) - 1)])
    scale = np.maximum(np.abs(left).max(axis=0), 1.0)  # per derivative order and dim
    assert np.all(np.abs(left - right) <= 1e-6 * scale)


def test_default_rest_and_given_constraints(case):
    W, T, yaw = case
    tr = minimum_snap(W, T, yaw=yaw)
    for t in (0.0, tr.duration):
        D = tr.table(t)
        assert np.allclose(D[1:4, :], 0.0, atol=1e-7)  # v, a, j and yaw rate/acc/jerk
    v_mid, a_end = np.array([0.3, -0.2, 0.1]), np.array([0.5, 0.0, -0.4])
    k = len(W) // 2
    cons = {0: {1: [0.1, 0.0, 0.0]}, k: {1: v_mid}, -1: {1: [0, 0, 0], 2: a_end, 3: None}}
    tr = minimum_snap(W, T, yaw=yaw, constraints=cons, yaw_constraints={0: {1: 0.2}})
    kt = tr.knot_times
    assert np.allclose(tr.table(0.0)[1, :3], [0.1, 0, 0], atol=1e-7)
    assert abs(tr.table(0.0)[1, 3] - 0.2) < 1e-7
    assert np.allclose(tr.table(kt[k])[1, :3], v_mid, atol=1e-7)
    assert np.allclose(tr.table(kt[-1])[2, :3], a_end, atol=1e-7)
    assert np.allclose(tr.table(kt[-1])[1, :3], 0.0, atol=1e-7)


def test_solvers_agree(case):
    W, T, yaw = case
    a = minimum_snap(W, T, yaw=yaw, solver="proxqp")
    b = minimum_snap(W, T, yaw=yaw, solver="qrqp")
    S_a, S_b = a.sample_many(np.linspace(0, a.duration, 500)), b.sample_many(np.linspace(0, a.duration, 500))
    assert np.max(np.abs(S_a.p_w - S_b.p_w)) < 1e-6


# ---- minimality: an independent constraint matrix, its null space, a quadrature cost --------------------------


def _constraint_matrix(W: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Rows of the default problem for one dimension, coefficients in per-segment tau (built independently)."""
    M = len(T)
    rows = []

    def deriv_row(i, r, tau):
        row = np.zeros(8 * M)
        for k in range(r, 8):
            row[8 * i + k] = math.factorial(k) / math.factorial(k - r) * tau ** (k - r) / T[i] ** r
        return row

    for i in range(M):
        rows += [deriv_row(i, 0, 0.0), deriv_row(i, 0, 1.0)]
    for i in range(M - 1):
        rows += [deriv_row(i, r, 1.0) - deriv_row(i + 1, r, 0.0) for r in range(1, 5)]
    rows += [deriv_row(0, r, 0.0) for r in (1, 2, 3)] + [deriv_row(M - 1, r, 1.0) for r in (1, 2, 3)]
    return np.array(rows)


def _quadrature_cost(c: np.ndarray, T: np.ndarray) -> float:
    """Integral of snap^2 by 8-point Gauss-Legendre per segment; c (M, 8)."""
    x, w = np.polynomial.legendre.leggauss(8)
    tau, w = 0.5 * (x + 1.0), 0.5 * w
    total = 0.0
    for ci, Ti in zip(c, T):
        s = P.polyval(tau, P.polyder(ci, 4)) / Ti**4
        total += Ti * np.sum(w * s * s)
    return total


def test_minimality_in_constraint_null_space():
    import scipy.linalg

    rng = np.random.default_rng(7)
    W = _random_waypoints(rng, 6)
    T = rng.uniform(0.6, 2.0, 5)
    tr = minimum_snap(W, T)
    A = _constraint_matrix(W, T)
    Z = scipy.linalg.null_space(A)
    assert Z.shape[1] > 0
    for d in range(3):
        c = tr.coeffs[:, d, :].reshape(-1)
        J0 = _quadrature_cost(c.reshape(-1, 8), T)
        assert ms.snap_cost(tr, dims=[d]) == pytest.approx(J0, rel=1e-8)
        for _ in range(50):
            eps = 10.0 ** rng.uniform(-6, 0)
            delta = Z @ rng.normal(size=Z.shape[1]) * eps
            assert np.abs(A @ delta).max() < 1e-8
            assert _quadrature_cost((c + delta).reshape(-1, 8), T) >= J0 * (1 - 1e-10)


# ---- exact maxima and time allocation ------------------------------------------------------------------------


def _dense(tr, n=10_000):
    S = tr.sample_many(np.linspace(0.0, tr.duration, n))
    speed = np.linalg.norm(S.v_w, axis=1)
    acc = np.linalg.norm(S.a_w, axis=1)
    tilt = np.arctan2(np.linalg.norm(S.a_w[:, :2], axis=1), G - S.a_w[:, 2])
    return speed, acc, tilt


@pytest.mark.parametrize("exact", [False, True])
def test_limits_hold_exactly_and_densely(case, exact):
    W, T, yaw = case
    limits = Limits(max_speed=1.5, max_acc=6.0, max_tilt=math.radians(30.0))
    tr = plan(W, limits, yaw=yaw, exact_speed=exact)
    m = trajectory_maxima(tr)
    speed, acc, tilt = _dense(tr)
    tol = 1 + 1e-9
    assert m["speed"] <= limits.max_speed * tol and speed.max() <= limits.max_speed * tol
    assert m["acc"] <= limits.max_acc * tol and acc.max() <= limits.max_acc * tol
    assert m["tilt"] <= limits.max_tilt * tol and tilt.max() <= limits.max_tilt * tol
    # the dense maxima approach the exact ones from below
    assert speed.max() <= m["speed"] * tol and speed.max() > m["speed"] * (1 - 1e-4)
    assert acc.max() <= m["acc"] * tol and tilt.max() <= m["tilt"] * tol
    ratios = [m["speed"] / limits.max_speed, m["acc"] / limits.max_acc]
    if exact:
        assert m["speed"] == pytest.approx(limits.max_speed, rel=1e-6)
    else:  # one limit is active
        assert max(ratios + [m["tilt"] / limits.max_tilt]) == pytest.approx(1.0, rel=1e-6)
    ms.check_limits(tr, limits)


def test_exact_speed_infeasible_raises():
    W = np.array([[0, 0, -1], [1, 1, -1], [2, 0, -1], [1, -1, -1.0]])
    with pytest.raises(TrajectoryError, match="acc"):
        allocate_times(W, Limits(max_speed=3.0, max_acc=0.5, max_tilt=1.0), exact_speed=True)


def test_allocation_with_nonzero_end_velocity():
    W = np.array([[0.0, 0.0, -1.2], [0.0, 0.0, -0.3]])
    limits = Limits(0.5, 1.5, math.radians(15))
    cons = {1: {1: [0.0, 0.0, 0.25], 2: [0, 0, 0], 3: [0, 0, 0]}}
    tr = plan(W, limits, constraints=cons)
    m = trajectory_maxima(tr)
    assert max(m["speed"] / 0.5, m["acc"] / 1.5) == pytest.approx(1.0, rel=1e-6)
    assert np.allclose(tr.table(tr.duration)[1, :3], [0, 0, 0.25], atol=1e-7)
    speed, _, _ = _dense(tr)
    assert speed.max() <= 0.5 * (1 + 1e-9)


def test_maxima_of_known_trajectory():
    # 1-D rest-to-rest over distance D in time T: the 7th-order smoothstep, peak speed 35/16 D/T at the middle
    D, T = 2.0, 4.0
    tr = minimum_snap([[0, 0, -1], [D, 0, -1]], [T])
    m = trajectory_maxima(tr)
    assert m["speed"] == pytest.approx(35.0 / 16.0 * D / T, rel=1e-9)
    assert m["t_speed"] == pytest.approx(T / 2, abs=1e-6)
    a_peak = m["acc"]
    assert m["tilt"] == pytest.approx(math.atan(a_peak / G), rel=1e-9)


def test_scaled_is_exact_for_rest_constraints(case):
    W, T, yaw = case
    tr = minimum_snap(W, T, yaw=yaw)
    s = 1.7
    a, b = tr.scaled(s), minimum_snap(W, T * s, yaw=yaw)
    assert np.allclose(a.coeffs, b.coeffs, atol=1e-6 * max(1.0, np.abs(b.coeffs).max()))
    assert trajectory_maxima(a)["speed"] == pytest.approx(trajectory_maxima(tr)["speed"] / s, rel=1e-9)


# ---- sampling -------------------------------------------------------------------------------------------------


def test_sample_many_matches_sample_and_clamps(case):
    W, T, yaw = case
    tr = minimum_snap(W, T, yaw=yaw)
    ts = np.concatenate(([-1.0, 0.0], np.linspace(0, tr.duration, 37), [tr.duration + 2.0]))
    S = tr.sample_many(ts)
    for i, t in enumerate(ts):
        o = tr.sample(float(t))
        for name in ("p_w", "v_w", "a_w", "j_w", "s_w", "yaw", "yaw_rate", "yaw_acc"):
            assert np.allclose(getattr(S, name)[i], getattr(o, name), atol=1e-9), name
    before, after = tr.sample(-1.0), tr.sample(tr.duration + 1.0)
    assert np.allclose(before.p_w, W[0]) and np.allclose(after.p_w, W[-1])
    assert np.all(after.v_w == 0) and np.all(before.a_w == 0)


def test_sample_derivatives_are_consistent():
    rng = np.random.default_rng(3)
    W = _random_waypoints(rng, 5)
    tr = minimum_snap(W, rng.uniform(1, 2, 4))
    h = 1e-5
    for t in rng.uniform(0.1, tr.duration - 0.1, 10):
        lo, hi, mid = tr.sample(t - h), tr.sample(t + h), tr.sample(t)
        assert np.allclose((hi.p_w - lo.p_w) / (2 * h), mid.v_w, atol=1e-5)
        assert np.allclose((hi.a_w - lo.a_w) / (2 * h), mid.j_w, atol=1e-4)
        assert np.allclose((hi.j_w - lo.j_w) / (2 * h), mid.s_w, atol=1e-3)


# ---- errors ---------------------------------------------------------------------------------------------------

W3 = np.array([[0, 0, -1], [1, 0, -1], [1, 1, -1.0]])


@pytest.mark.parametrize("call, match", [
    (lambda: minimum_snap([[0, 0, -1], [1, 0, -1], [1, 0.0005, -1], [2, 0, -1]], [1, 1, 1]), "1 and 2"),
    (lambda: minimum_snap([[0, 0, -1]], []), "at least 2"),
    (lambda: minimum_snap([[0, 0, -1], [1, np.nan, -1]], [1]), "non-finite"),
    (lambda: minimum_snap([[0, 0, -1], [1, np.inf, -1]], [1]), "non-finite"),
    (lambda: minimum_snap(W3, [1.0, 0.0]), "times"),
    (lambda: minimum_snap(W3, [1.0, -1.0]), "times"),
    (lambda: minimum_snap(W3, [1.0, np.nan]), "times"),
    (lambda: minimum_snap(W3, [1.0]), "segment times"),
    (lambda: minimum_snap(W3, [1, 1], yaw=[0, 1]), "yaw"),
    (lambda: minimum_snap(W3, [1, 1], constraints={5: {1: [0, 0, 0]}}), "out of range"),
    (lambda: minimum_snap(W3, [1, 1], constraints={1: {7: [0, 0, 0]}}), "order"),
    (lambda: minimum_snap(W3, [1, 1], constraints={1: {1: [0, np.nan, 0]}}), "finite"),
    (lambda: minimum_snap(W3[:2], [1], constraints={0: {1: 0, 2: 0, 3: 0, 4: 0}, 1: {1: 0, 2: 0, 3: 0, 4: 0}}),
     "over-constrained"),
    (lambda: Limits(max_speed=0.0), "max_speed"),
    (lambda: Limits(max_speed=-1.0), "max_speed"),
    (lambda: Limits(max_acc=math.inf), "max_acc"),
    (lambda: Limits(max_tilt=math.nan), "max_tilt"),
    (lambda: Limits(max_tilt=2.0), "max_tilt"),
    (lambda: plan(W3, Limits(1.0, 5.0, 0.5), constraints={1: {1: [2.0, 0, 0]}}), "max_speed"),
    (lambda: plan(W3, Limits(1.0, 5.0, 0.5), constraints={1: {2: [0, 0, 9.0]}}), "max_acc"),
    (lambda: plan(W3, Limits(1.0, 5.0, 0.3), constraints={1: {2: [4.0, 0, 0]}}), "tilt"),
    (lambda: plan(W3, Limits(3.0, 0.2, 0.5), exact_speed=True), "limits fail"),
    (lambda: allocate_times(W3, "fast"), "Limits"),
])
def test_bad_input_raises(call, match):
    with pytest.raises(TrajectoryError, match=match):
        call()


def test_solver_failure_is_reported(monkeypatch):
    tr = minimum_snap(W3, [1.0, 1.0])  # builds the structure
    st = next(s for k, s in ms._STRUCTURES.items() if k[0] == 2 and k[2] == "proxqp")

    class Failing:
        def __call__(self, **kw):
            return {"x": np.zeros(st.nv)}

        def stats(self):
            return {"success": False, "return_status": "PROXQP_MAX_ITER_REACHED"}

    monkeypatch.setattr(st, "solver", Failing())
    with pytest.raises(TrajectoryError, match="MAX_ITER"):
        minimum_snap(W3, [1.0, 1.0])
    assert tr.duration == 2.0


def test_wrong_solution_is_caught(monkeypatch):
    minimum_snap(W3, [1.0, 1.0])
    st = next(s for k, s in ms._STRUCTURES.items() if k[0] == 2 and k[2] == "proxqp")

    class Lying:  # claims success, returns garbage
        def __call__(self, **kw):
            return {"x": np.ones(st.nv)}

        def stats(self):
            return {"success": True, "return_status": "PROXQP_SOLVED"}

    monkeypatch.setattr(st, "solver", Lying())
    with pytest.raises(TrajectoryError, match="violated"):
        minimum_snap(W3, [1.0, 1.0])


def test_check_limits_rejects_each_violation():
    tr = minimum_snap(W3, [1.0, 1.0])
    m = trajectory_maxima(tr)
    ok = Limits(m["speed"] * 1.01, m["acc"] * 1.01, m["tilt"] * 1.01)
    ms.check_limits(tr, ok)
    with pytest.raises(TrajectoryError, match="speed"):
        ms.check_limits(tr, Limits(m["speed"] * 0.99, ok.max_acc, ok.max_tilt))
    with pytest.raises(TrajectoryError, match="acceleration"):
        ms.check_limits(tr, Limits(ok.max_speed, m["acc"] * 0.99, ok.max_tilt))
    with pytest.raises(TrajectoryError, match="tilt"):
        ms.check_limits(tr, Limits(ok.max_speed, ok.max_acc, m["tilt"] * 0.99))
