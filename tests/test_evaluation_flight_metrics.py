"""tracking_metrics, step_metrics and estimation_metrics on flights with known answers."""
from __future__ import annotations

import math

import numpy as np
import pytest

from control import so3
from evaluation.flight_metrics import estimation_metrics, step_metrics, tilt_deg, tracking_metrics
from evaluation.metrics import MetricsError
from evaluation.trajectory import PoseTrajectory, rots_to_quats


def test_tracking_metrics_known_offsets_and_tilt() -> None:
    n = 400
    t = np.arange(n) * 0.005
    rng = np.random.default_rng(0)
    p_d = rng.normal(size=(n, 3))
    v_d = rng.normal(size=(n, 3))
    p = p_d + [0.03, -0.04, 0.0]
    v = v_d + [0.0, 0.0, 0.2]
    q = np.tile(rots_to_quats(so3.from_euler_zyx(math.radians(20), 0, 1.0)[None]), (n, 1))
    q[:10] = rots_to_quats(so3.from_euler_zyx(0, math.radians(35), 0)[None])  # outside the mask
    mask = np.arange(n) >= 10
    m = tracking_metrics(t, p, v, q, p_d, v_d, mask)
    assert m["position_rmse_m"]["x"] == pytest.approx(0.03)
    assert m["position_rmse_m"]["y"] == pytest.approx(0.04)
    assert m["position_rmse_m"]["norm"] == pytest.approx(0.05)
    assert m["position_max_m"] == pytest.approx(0.05)
    assert m["velocity_rmse_mps"] == pytest.approx({"x": 0.0, "y": 0.0, "z": 0.2, "norm": 0.2})
    assert m["tilt_max_deg"] == pytest.approx(20.0)
    assert tracking_metrics(t, p, v, q, p_d, v_d)["tilt_max_deg"] == pytest.approx(35.0)
    assert all(isinstance(x, float) for x in m["position_rmse_m"].values())


def test_tilt_matches_so3() -> None:
    rng = np.random.default_rng(1)
    q = rng.normal(size=(50, 4))
    from evaluation.trajectory import quats_to_rots
    expect = [math.degrees(so3.tilt(R)) for R in quats_to_rots(q)]
    np.testing.assert_allclose(tilt_deg(q), expect, atol=1e-6)


def test_tracking_metrics_rejects_bad_input() -> None:
    z = np.zeros((5, 3))
    q = np.tile([1.0, 0, 0, 0], (5, 1))
    with pytest.raises(MetricsError, match="p_d"):
        tracking_metrics(np.arange(5.0), z, z, q, np.zeros((4, 3)), z)
    with pytest.raises(MetricsError, match="no samples"):
        tracking_metrics(np.arange(5.0), z, z, q, z, z, np.zeros(5, dtype=bool))
    with pytest.raises(MetricsError, match="boolean"):
        tracking_metrics(np.arange(5.0), z, z, q, z, z, np.ones(5))


def second_order_step(tau: np.ndarray, zeta: float, wn: float) -> np.ndarray:
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2), tau >= 0."""
    wd = wn * math.sqrt(1 - zeta**2)
    return 1 - np.exp(-zeta * wn * tau) * (np.cos(wd * tau) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * tau))


@pytest.mark.parametrize("zeta", [0.3, 0.5, 0.8])
def test_step_metrics_on_analytic_second_order_response(zeta: float) -> None:
    dt, wn = 0.001, 4.0
    t = np.arange(0.0, 30.0, dt)
    steps = [(3.0, 2, -1.0), (13.0, 0, 1.0), (23.0, 1, 0.5)]  # climb 1 m (NED), x +1 m, y +0.5 m
    p = np.tile([0.0, 0.0, -1.0], (len(t), 1))
    p_d = p.copy()
    for t0, ax, size in steps:
        tau = np.clip(t - t0, 0.0, None)
        p[:, ax] += size * np.where(t >= t0, second_order_step(tau, zeta, wn), 0.0)
        p_d[t >= t0, ax] += size
    out = step_metrics(t, p, [s[0] for s in steps], ["z", "x", "y"], [s[2] for s in steps], p_d=p_d)
    expect_os = math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    tau = np.arange(0.0, 10.0, dt)
    err = np.abs(second_order_step(tau, zeta, wn) - 1.0)
    expect_rise = tau[np.argmax(err < 0.1)]
    for a in "xyz":
        assert out["overshoot"][a] == pytest.approx(expect_os, abs=1e-4)
        assert out["rise_time_s"][a] == pytest.approx(expect_rise, abs=1.5 * dt)
    # Without p_d the baseline comes from the hover before the step: same answer here.
    out2 = step_metrics(t, p, [s[0] for s in steps], ["z", "x", "y"], [s[2] for s in steps])
    assert out2["overshoot"]["z"] == pytest.approx(expect_os, abs=1e-4)


def test_step_metrics_first_order_no_overshoot_and_never_reached() -> None:
    dt, tc = 0.002, 0.4
    t = np.arange(0.0, 10.0, dt)
    p = np.zeros((len(t), 3))
    p[:, 0] = np.where(t >= 2.0, 1.0 - np.exp(-(t - 2.0) / tc), 0.0)
    p[:, 1] = np.where(t >= 5.0, 0.5 * (t - 5.0) / 5.0, 0.0)  # too slow: never within 10 cm of +1
    out = step_metrics(t, p, [2.0, 5.0], [0, 1], 1.0)
    assert out["rise_time_s"]["x"] == pytest.approx(tc * math.log(10.0), abs=2 * dt)
    assert out["overshoot"]["x"] == 0.0
    assert out["rise_time_s"]["y"] is None


def test_step_metrics_rejects_bad_steps() -> None:
    t = np.arange(0.0, 10.0, 0.01)
    p = np.zeros((len(t), 3))
    with pytest.raises(MetricsError, match="at most once"):
        step_metrics(t, p, [1.0, 2.0], ["x", "x"], 1.0)
    with pytest.raises(MetricsError, match="axis"):
        step_metrics(t, p, [1.0], ["w"], 1.0)
    with pytest.raises(MetricsError, match="outside"):
        step_metrics(t, p, [20.0], ["x"], 1.0)
    with pytest.raises(MetricsError, match="length"):
        step_metrics(t, p, [1.0, 2.0], ["x"], 1.0)


def test_estimation_metrics_known_offsets() -> None:
    t = np.arange(0.0, 5.0, 0.005)
    rng = np.random.default_rng(2)
    p = np.cumsum(rng.normal(scale=0.01, size=(len(t), 3)), axis=0)
    R = np.array([so3.from_euler_zyx(0.1 * np.sin(s), 0.0, s) for s in t])
    gt = PoseTrajectory(t, p, rots_to_quats(R), v_w=np.gradient(p, t, axis=0))
    idx = np.r_[np.arange(0, len(t) - 1, 7), len(t) - 1]
    dR = so3.exp(np.array([0.0, 0.02, 0.0]))
    est = PoseTrajectory(t[idx] + 1e-9, p[idx] + [0.01, 0.0, -0.02], rots_to_quats(R[idx] @ dR),
                         v_w=gt.v_w[idx] + [0.0, 0.05, 0.0])
    m = estimation_metrics(gt, est)
    assert m["n_samples"] == len(idx) - 1  # the last one lies past the ground truth's end
    assert m["position_rmse_m"]["x"] == pytest.approx(0.01, abs=1e-6)
    assert m["position_rmse_m"]["z"] == pytest.approx(0.02, abs=1e-6)
    assert m["position_std_m"]["x"] == pytest.approx(0.0, abs=1e-6)
    assert m["velocity_rmse_mps"]["y"] == pytest.approx(0.05, abs=1e-4)
    assert m["psi_rmse"] == pytest.approx(1 - math.cos(0.02), rel=1e-4)
    assert m["angle_rmse_deg"] == pytest.approx(math.degrees(0.02), rel=1e-4)
    no_vel = estimation_metrics(gt, PoseTrajectory(est.t, est.p_w, est.q_wxyz))
    assert no_vel["velocity_rmse_mps"] is None
