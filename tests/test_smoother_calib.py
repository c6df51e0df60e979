"""Online camera-IMU calibration in the smoother (SmootherOptions.estimate_extrinsic / estimate_time_offset):
the tie factor's Jacobians, the options' plumbing (keys that the fixed lag never drops, health, recording and
batch), and convergence from a wrong extrinsic and an injected camera time offset on lockstep-simulator data.

Fast tier: a 16 s ideal-sensor flight (8 s of figure-8). Slow tier: the 28 s flights with the default sensors
(0.9 and 1.8 m/s) and ideal sensors at 1.8 m/s. The sim's own frames turn out to lag its IMU by about 1 ms
(t_d = 1.0 +- 0.2 ms on ideal sensors at 1.8 m/s; an injected +-8 ms comes back as 9.0 / -7.0 ms), so the time
offset bounds below leave room for it.
"""
from __future__ import annotations

import json
from dataclasses import replace

import gtsam
import numpy as np
import pytest

from control import so3
from estimator.batch import optimize_batch
from estimator.smoother import Smoother, SmootherError, SmootherOptions
from estimator.smoother_calib import D_KEY, E_KEY, W, camera_in_body, tie_error
from estimator.smoother_smart import SmartSmoother
from phonepilot.vio_data import fly, perturbed_T_bc, replay, shift_frames

T_TRUE = SmootherOptions().T_bc


def wrong_T_bc(deg: float = 1.0, mm: float = 10.0) -> np.ndarray:
    """The true T_bc rotated by deg and moved by mm (vio_data.perturbed_T_bc)."""
    return perturbed_T_bc(T_TRUE, deg, mm)


def rotation_error_deg(T: np.ndarray) -> float:
    return float(np.degrees(so3.angle_between(T[:3, :3], T_TRUE[:3, :3])))


def translation_error_mm(T: np.ndarray) -> float:
    return float(1e3 * np.linalg.norm(T[:3, 3] - T_TRUE[:3, 3]))


def rmse_norm(out) -> float:
    """Norm of the per-axis position RMSE [m]."""
    e = np.array([est.p_w - tru.p_w for est, tru in out])
    return float(np.linalg.norm(np.sqrt(np.mean(e ** 2, axis=0))))


def run(data, options: SmootherOptions, t0: float, t1: float = float("inf"), smoother: Smoother | None = None):
    sm = smoother or Smoother(options)
    out, _ = replay(data, sm, t0, t1)
    return sm, out


BOTH = replace(SmootherOptions(), estimate_extrinsic=True, estimate_time_offset=True)


# ------------------------------------------------------------------------------------------ no flight
def test_tie_jacobians_match_numerical_differentiation():
    rng = np.random.default_rng(3)
    pose = lambda s: gtsam.Pose3(gtsam.Rot3.Expmap(s * rng.normal(size=3)), s * rng.normal(size=3))  # noqa: E731
    E, X = pose(1.0), pose(1.0)
    w, u, t_d = rng.normal(size=3), rng.normal(size=3), 0.03
    W_k = X.compose(camera_in_body(E, w, u, t_d)).compose(pose(0.1))  # off the tie: a non-zero residual
    r, (H_W, H_X, H_td, H_E) = tie_error(W_k, X, t_d, E, w, u, jacobians=True)
    assert np.linalg.norm(r) > 0.05
    eps = 1e-6
    for H, f in ((H_W, lambda d: tie_error(W_k.retract(d), X, t_d, E, w, u)),
                 (H_X, lambda d: tie_error(W_k, X.retract(d), t_d, E, w, u)),
                 (H_E, lambda d: tie_error(W_k, X, t_d, E.retract(d), w, u))):
        num = np.column_stack([(f(eps * e) - f(-eps * e)) / (2 * eps) for e in np.eye(6)])
        np.testing.assert_allclose(H, num, atol=1e-7)
    num = (tie_error(W_k, X, t_d + eps, E, w, u) - tie_error(W_k, X, t_d - eps, E, w, u)) / (2 * eps)
    np.testing.assert_allclose(H_td[:, 0], num, atol=1e-7)
    assert np.allclose(tie_error(X.compose(camera_in_body(E, w, u, t_d)), X, t_d, E, w, u), 0.0, atol=1e-12)


def test_bad_calibration_options_are_rejected():
    with pytest.raises(SmootherError, match="extrinsic_prior"):
        Smoother(replace(SmootherOptions(), estimate_extrinsic=True, extrinsic_prior_rotation=0.0))
    with pytest.raises(SmootherError, match="time_offset_prior"):
        Smoother(replace(SmootherOptions(), estimate_time_offset=True, time_offset_prior=-1e-3))
    with pytest.raises(SmootherError, match="SmartSmoother"):
        SmartSmoother(replace(SmootherOptions(), estimate_extrinsic=True))


def test_defaults_hold_the_calibration_fixed():
    sm = Smoother()
    assert "calibration" not in sm.health
    c = sm.calibration()
    assert np.array_equal(c.T_bc, T_TRUE) and c.t_d == 0.0 and c.T_bc_sigma is None and c.t_d_sigma is None


# ------------------------------------------------------------------------------ short ideal flight
@pytest.fixture(scope="module")
def ideal16():
    return fly(True, 16.0)


def test_wrong_extrinsic_rotation_converges_and_the_keys_stay(ideal16):
    """Ideal sensors, T_bc 1 deg / 10 mm off, 8 s of figure-8: with the extrinsic estimated the rotation
    comes to within 0.3 deg (measured 0.12) and the positions beat the run that trusts the wrong T_bc; E outlives
    the fixed lag (the first keyframes are gone) and its sigma shrank below the prior."""
    off, out_off = run(ideal16, replace(SmootherOptions(), T_bc=wrong_T_bc()), 8.0)
    on, out_on = run(ideal16, replace(SmootherOptions(), T_bc=wrong_T_bc(), estimate_extrinsic=True), 8.0)
    assert off.health["resets"] == on.health["resets"] == 0
    assert rotation_error_deg(off.calibration().T_bc) == pytest.approx(1.0)
    c = on.calibration()
    print("rotation error [deg]", rotation_error_deg(c.T_bc), "sigma", c.T_bc_sigma)
    assert rotation_error_deg(c.T_bc) < 0.3
    assert np.all(c.T_bc_sigma[:3] < 0.5 * on.options.extrinsic_prior_rotation)
    assert rmse_norm(out_on) < 0.6 * rmse_norm(out_off), (rmse_norm(out_on), rmse_norm(out_off))
    est = on._smoother.calculateEstimate()
    assert est.exists(E_KEY) and not est.exists(gtsam.symbol("x", 1))
    h = on.health["calibration"]
    json.dumps(h)  # plain lists and floats: the health report goes into metrics.json
    assert np.allclose(h["T_bc"], c.T_bc) and h["t_d_sigma_s"] is None


def test_injected_time_offset_and_the_batch_on_the_recording(ideal16):
    """Both options on, T_bc 1 deg / 10 mm off, frames stamped 8 ms early: t_d within 3 ms of 8 ms after 8 s
    of figure-8 (measured 7.3 +- 2.3 ms), W keys leave with their keyframes, and the batch reference optimises
    the recording with the calibration keys in it."""
    data = shift_frames(ideal16, 0.008)
    sm, out = run(data, replace(BOTH, T_bc=wrong_T_bc(), record_graph=True), 8.0)
    c = sm.calibration()
    print("t_d [ms]", 1e3 * c.t_d, "+-", 1e3 * c.t_d_sigma, "rotation error [deg]", rotation_error_deg(c.T_bc))
    assert sm.health["resets"] == 0
    assert abs(c.t_d - 0.008) < 0.003 and c.t_d_sigma < 0.003
    assert rotation_error_deg(c.T_bc) < 0.3
    est = sm._smoother.calculateEstimate()
    assert est.exists(D_KEY) and est.exists(E_KEY) and est.exists(W(sm._i)) and not est.exists(W(1))
    rec = sm.recorded
    assert rec.initial.exists(E_KEY) and rec.initial.exists(D_KEY) and rec.initial.exists(W(1))
    res = optimize_batch(rec)
    print("batch t_d [ms]", 1e3 * res.t_d, "rotation error [deg]", rotation_error_deg(res.T_bc))
    assert res.error_after < res.error_before
    assert abs(res.t_d - 0.008) < 0.003 and rotation_error_deg(res.T_bc) < 0.3


def test_reset_keeps_the_calibration_estimate(ideal16, monkeypatch):
    """A GTSAM failure (injected) after 5 s: the smoother restarts with E and D at their last estimates and
    keeps estimating them."""
    calls = {"n": 0}
    real = Smoother._update

    def flaky(self, g, vals, stamps):
        calls["n"] += 1
        if calls["n"] == 30:
            raise RuntimeError("Indeterminate linear system detected (injected)")
        real(self, g, vals, stamps)

    monkeypatch.setattr(Smoother, "_update", flaky)
    sm, out = run(shift_frames(ideal16, 0.008), replace(BOTH, T_bc=wrong_T_bc()), 8.0)
    assert sm.health["resets"] == 1
    c = sm.calibration()
    assert rotation_error_deg(c.T_bc) < 0.5 and abs(c.t_d - 0.008) < 0.004
    err = np.array([np.linalg.norm(e.p_w - t.p_w) for e, t in out])
    assert err[-30:].max() < 0.02


# ------------------------------------------------------------------------ full flights (slow tier)
@pytest.fixture(scope="module")
def noisy():
    return fly(False, 28.0)


@pytest.fixture(scope="module")
def noisy_fast():
    return fly(False, 28.0, speed=1.8)


@pytest.fixture(scope="module")
def ideal_fast():
    return fly(True, 28.0, speed=1.8)


@pytest.mark.slow
def test_extrinsic_from_a_wrong_start_default_sensors(noisy_fast):
    """Default sensors, 1.8 m/s figure-8 (tilts up to 20 deg), both options on, T_bc 1 deg / 10 mm off: the
    rotation converges to 0.09 deg (bound 0.3); the translation only to 11 mm (bound 15): it absorbs the IMU's
    unmodelled 0.5 % scale and misalignment (with ideal sensors 3.6 mm, next test). Trusting the wrong T_bc
    instead gives 40 mm position RMSE against 16 mm."""
    off, out_off = run(noisy_fast, replace(SmootherOptions(), T_bc=wrong_T_bc()), 2.9)
    on, out_on = run(noisy_fast, replace(BOTH, T_bc=wrong_T_bc()), 2.9)
    c = on.calibration()
    print("rotation [deg]", rotation_error_deg(c.T_bc), "translation [mm]", translation_error_mm(c.T_bc),
          "RMSE on / off [m]", rmse_norm(out_on), rmse_norm(out_off))
    assert on.health["resets"] == 0
    assert rotation_error_deg(c.T_bc) < 0.3
    assert translation_error_mm(c.T_bc) < 15.0
    assert rmse_norm(out_on) < 0.6 * rmse_norm(out_off)


@pytest.mark.slow
def test_extrinsic_from_a_wrong_start_ideal_sensors(ideal_fast):
    """Ideal sensors, 1.8 m/s: the translation too comes to within 5 mm (measured 3.6 mm, 0.07 deg)."""
    on, _ = run(ideal_fast, replace(BOTH, T_bc=wrong_T_bc()), 2.9)
    c = on.calibration()
    print("rotation [deg]", rotation_error_deg(c.T_bc), "translation [mm]", translation_error_mm(c.T_bc))
    assert rotation_error_deg(c.T_bc) < 0.1 and translation_error_mm(c.T_bc) < 5.0


@pytest.mark.slow
def test_calibration_on_with_the_true_values_costs_little_accuracy_at_speed(noisy_fast):
    """Default sensors, 1.8 m/s, true T_bc: both options on give 17.6 mm RMSE (norm of the axes) against
    16.7 mm off. (At 0.9 m/s the motion does not excite T_bc and estimating it costs 2x: see the options.)"""
    _, out_off = run(noisy_fast, SmootherOptions(), 2.9)
    _, out_on = run(noisy_fast, BOTH, 2.9)
    print("RMSE on / off [m]", rmse_norm(out_on), rmse_norm(out_off))
    assert rmse_norm(out_on) < 1.25 * rmse_norm(out_off)


@pytest.mark.slow
def test_injected_time_offset_default_sensors(noisy):
    """Default sensors, 0.9 m/s (the benchmark flight), frames stamped 8 ms early: the time offset comes back
    as 11.8 +- 1.6 ms (8.9 +- 1.6 before the position loop's integral term changed the flight; bound: within 3 of
    its own sigmas and 5 ms) and the RMSE drops (16.6 to 15.2 mm with the persistent landmarks, which hold the
    drift the offset caused; 20 to 14 mm without them); with no offset injected the option costs nothing."""
    data = shift_frames(noisy, 0.008)
    _, out_off = run(data, SmootherOptions(), 2.9)
    on, out_on = run(data, replace(SmootherOptions(), estimate_time_offset=True), 2.9)
    c = on.calibration()
    print("t_d [ms]", 1e3 * c.t_d, "+-", 1e3 * c.t_d_sigma, "RMSE on / off [m]", rmse_norm(out_on),
          rmse_norm(out_off))
    assert abs(c.t_d - 0.008) < min(3.0 * c.t_d_sigma, 0.005)
    assert rmse_norm(out_on) < rmse_norm(out_off)
    _, out_off0 = run(noisy, SmootherOptions(), 2.9)
    _, out_on0 = run(noisy, replace(SmootherOptions(), estimate_time_offset=True), 2.9)
    assert rmse_norm(out_on0) < 1.1 * rmse_norm(out_off0)
