"""The sliding-window VIO smoother on lockstep-simulator data (fast landmark camera): exactness with ideal
sensors, accuracy with the default sensor models, bad input, and the guarded update."""
from __future__ import annotations

import numpy as np
import pytest

from control import so3
from estimator.smoother import Smoother, SmootherError, SmootherOptions
from estimator.types import FeatureFrame, ImuSample, NavEstimate
from phonepilot.vio_data import fly, replay


def run(data: dict, t_start: float, t_end: float, options: SmootherOptions = SmootherOptions(),
        smoother: Smoother | None = None):
    """Initialise at the truth at t_start, feed IMU up to each frame's time + 20 ms (the camera latency) then
    the frame. Returns (smoother, [(estimate, truth)])."""
    sm = smoother or Smoother(options)
    out, _ = replay(data, sm, t_start, t_end)
    return sm, out


def position_rmse(out) -> np.ndarray:
    e = np.array([est.p_w - tru.p_w for est, tru in out])
    return np.sqrt(np.mean(e ** 2, axis=0))


@pytest.fixture(scope="module")
def ideal():
    return fly(True, 28.0)


@pytest.fixture(scope="module")
def noisy():
    return fly(False, 28.0)


def test_ideal_sensors_follow_the_truth_to_millimetres(ideal):
    """Ideal IMU, noise-free pixels, initialised at the truth in hover at 8 s: 20 s of figure-8 (0.9 m/s)
    within 5 mm at every frame (3.3 mm max measured)."""
    sm, out = run(ideal, 8.0, 28.0)
    err = np.array([np.linalg.norm(e.p_w - t.p_w) for e, t in out])
    ang = np.array([so3.angle_between(e.R_wb, t.R_wb) for e, t in out])
    assert len(out) > 550 and sm.health["resets"] == 0
    print("ideal: max position error [m]", err.max())
    assert err.max() < 5e-3, err.max()
    assert np.degrees(ang.max()) < 0.1, np.degrees(ang.max())
    assert sm.health["landmarks_alive"] > 10
    with_cov = [e for e, _ in out if e.cov is not None]  # keyframes carry the covariance, predictions not
    assert len(with_cov) == sm.health["keyframes"]
    e = with_cov[-1]
    assert e.cov.shape == (9, 9) and np.all(np.linalg.eigvalsh(0.5 * (e.cov + e.cov.T)) > 0)


def test_default_sensors_position_rmse(noisy):
    """Default phone IMU and 0.5 px pixel noise, from the ground (2.9 s, just before take-off) through the
    take-off, hover and 18 s of the figure-8 (to 28 s, through a stretch at 14-16 s where the view holds only
    6-15 landmarks); the RMSE against the truth without alignment."""
    sm, out = run(noisy, 2.9, 28.0)
    rmse = position_rmse(out)
    print("position RMSE [m] (x, y, z):", rmse)
    assert np.all(np.isfinite(rmse))
    assert np.all(rmse < RMSE_BOUND_M), rmse
    assert sm.health["resets"] == 0


def test_one_second_camera_blackout_rides_on_the_imu(noisy):
    """No frames in (20, 21] s of the figure-8: the smoother bridges the gap on the IMU and re-joins
    (measured: 8 mm error at the end of the gap, 15 mm max after it, no reset)."""
    data = dict(noisy, frames=[f for f in noisy["frames"] if not 20.0 < f.t <= 21.0])
    sm, out = run(data, 2.9, 28.0)
    err = np.array([np.linalg.norm(e.p_w - t.p_w) for e, t in out])
    after = np.array([t.t > 21.0 for _, t in out])
    assert sm.health["resets"] == 0
    assert err[after].max() < 0.04, err[after].max()
    assert np.all(position_rmse(out) < RMSE_BOUND_M)


RMSE_BOUND_M = 0.02  # the per-axis target; measured 5.3, 8.0, 11.7 mm (seed 0)


def _estimate_equal(a: NavEstimate, b: NavEstimate) -> bool:
    return a.t == b.t and np.array_equal(a.p_w, b.p_w) and np.array_equal(a.R_wb, b.R_wb) and np.array_equal(
        a.v_w, b.v_w)


def test_out_of_order_input_is_rejected_and_changes_nothing(ideal):
    """Duplicated / older IMU samples and frames, NaNs: ValueError, and the estimates afterwards equal those of
    a smoother that never saw the bad input."""
    clean, out_clean = run(ideal, 8.0, 9.0)
    sm, _ = run(ideal, 8.0, 8.5)
    imu, frames = ideal["imu"], [f for f in ideal["frames"] if 8.5 < f.t <= 9.0]
    ki = next(k for k, s in enumerate(imu) if s.t > sm.t_imu)  # run() fed IMU to the last frame + 20 ms
    last_imu = imu[ki - 1]
    with pytest.raises(SmootherError, match="not after"):
        sm.add_imu(last_imu)
    with pytest.raises(SmootherError, match="not after"):
        sm.add_imu(imu[10])
    with pytest.raises(ValueError, match="non-finite"):
        sm.add_imu(ImuSample(last_imu.t + 0.005, np.array([np.nan, 0.0, 0.0]), np.zeros(3)))
    old_frame = [f for f in ideal["frames"] if f.t <= 8.5][-1]
    with pytest.raises(SmootherError, match="not after"):
        sm.add_frame(old_frame)
    bad = FeatureFrame(frames[0].t, frames[0].track_ids, frames[0].uv, frames[0].xy.copy())
    bad.xy[0, 0] = np.nan
    with pytest.raises(SmootherError, match="finite"):
        sm.add_frame(bad)
    # continue with the good data: identical to the clean run
    outs = []
    for fr in frames:
        while imu[ki].t <= fr.t + 0.02:
            sm.add_imu(imu[ki])
            ki += 1
        outs.append(sm.add_frame(fr))
    assert all(_estimate_equal(a, b) for a, (b, _) in zip(outs, out_clean[-len(outs):]))


def test_guarded_update_resets_and_keeps_estimating(ideal, monkeypatch):
    """A GTSAM failure inside an update (injected once): the smoother resets from its last good state, counts
    the reset and keeps producing estimates that stay close to the truth."""
    sm = Smoother()
    calls = {"n": 0}
    real = Smoother._update

    def flaky(self, g, vals, stamps):
        calls["n"] += 1
        if calls["n"] == 20:  # keyframe 20 (about 11.3 s, the figure-8 has started)
            raise RuntimeError("Indeterminate linear system detected (injected)")
        real(self, g, vals, stamps)

    monkeypatch.setattr(Smoother, "_update", flaky)
    sm, out = run(ideal, 8.0, 14.0, smoother=sm)
    assert sm.health["resets"] == 1 and "injected" in sm.health["last_error"]
    assert all(e is not None for e, _ in out)
    err = np.array([np.linalg.norm(e.p_w - t.p_w) for e, t in out])
    assert err[-30:].max() < 0.02, err[-30:].max()
    assert sm.health["landmarks_alive"] > 5  # the map rebuilt after the reset


def test_frames_before_initialisation_give_none(ideal):
    sm = Smoother()
    for s in ideal["imu"][:10]:
        sm.add_imu(s)
    assert sm.add_frame(ideal["frames"][1]) is None
