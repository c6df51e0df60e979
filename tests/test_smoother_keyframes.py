"""The smoother's keyframe policies (estimator/smoother.py): the motion policy (``keyframe_flow``) takes keyframes
more often when the image moves faster, ignores image motion the gyro explains, and keeps the longest interval;
the window by count (``window_keyframes``) holds at most that many keyframes; ``covariance_every_s`` spaces the
covariances. Synthetic, exactly consistent data: a level body with a camera looking north at a wall of points."""
from __future__ import annotations

import numpy as np
import pytest

from control import so3
from estimator.smoother import Smoother, SmootherError, SmootherOptions
from estimator.types import FeatureFrame, ImuSample, NavEstimate

G = 9.81
FPS, IMU_HZ = 30.0, 200.0


def wall(seed: int = 0, n: int = 4000) -> np.ndarray:
    """World points (n, 3) on a wall 3-4 m north of the origin, spread east/down."""
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(3.0, 4.0, n), rng.uniform(-6.0, 10.0, n), rng.uniform(-3.0, 1.0, n)]


def fly_synthetic(v_east: float, yaw_rate: float, duration: float, options: SmootherOptions,
                  keyframes: list | None = None) -> Smoother:
    """Hover at 1 m (level) drifting east at v_east [m/s] and turning at yaw_rate [rad/s]; feed ideal IMU
    samples and the projections of the wall's points as frames. Returns the smoother; the keyframe estimates
    are appended to ``keyframes`` if given."""
    o = options
    T_bc = np.asarray(o.T_bc)
    pts = wall()

    def pose(t):
        return so3.exp(np.array([0.0, 0.0, yaw_rate * t])), np.array([0.0, v_east * t, -1.0])

    sm = Smoother(o)
    # specific force of a level body moving at constant velocity: -g along the body's z (up), ideal gyro
    imu = [ImuSample(k / IMU_HZ, np.array([0.0, 0.0, -G]), np.array([0.0, 0.0, yaw_rate]))
           for k in range(int(duration * IMU_HZ) + 20)]
    sm.add_imu(imu[0])
    R0, p0 = pose(0.0)
    sm.initialize(NavEstimate(0.0, R0, p0, np.array([0.0, v_east, 0.0])))
    ki = 1
    for f in range(1, int(duration * FPS)):
        t = f / FPS
        while imu[ki].t <= t + 1e-9:
            sm.add_imu(imu[ki])
            ki += 1
        R_wb, p_wb = pose(t)
        R_wc, p_wc = R_wb @ T_bc[:3, :3], p_wb + R_wb @ T_bc[:3, 3]
        q = (pts - p_wc) @ R_wc  # points in the camera frame
        xy = q[:, :2] / q[:, 2:]
        vis = np.flatnonzero((q[:, 2] > 0.5) & (np.abs(xy[:, 0]) < 0.65) & (np.abs(xy[:, 1]) < 0.5))[:80]
        n = sm.health["keyframes"]
        est = sm.add_frame(FeatureFrame(t, vis, np.zeros((len(vis), 2)), xy[vis]))
        if keyframes is not None and sm.health["keyframes"] > n:
            keyframes.append(est)
    return sm


MOTION = SmootherOptions(keyframe_flow=6.0 / 228.5, keyframe_every=10, keyframe_min_every=1)


def test_keyframes_come_more_often_when_the_image_moves_faster():
    """0.3 m/s east at 3-4 m: ~0.6 px of image motion per frame, a keyframe about every 10 frames; 1.2 m/s:
    ~2.5 px, one about every 3 frames."""
    slow = fly_synthetic(0.3, 0.0, 3.0, MOTION).health["keyframes"]
    fast = fly_synthetic(1.2, 0.0, 3.0, MOTION).health["keyframes"]
    print("keyframes slow, fast:", slow, fast)
    assert fast >= 2.5 * slow, (slow, fast)
    assert slow <= 90 / 7, slow  # mostly the longest interval (10 frames)


def test_rotation_alone_does_not_trigger_keyframes():
    """Hovering while yawing at 0.5 rad/s moves the image ~4 px per frame; the gyro explains it all, so
    keyframes come at the longest interval (keyframe_every) only."""
    sm = fly_synthetic(0.0, 0.5, 3.0, MOTION)
    n = sm.health["keyframes"]
    assert n == 1 + (int(3.0 * FPS) - 2) // 10, n  # the first frame (no keyframe tracks yet), then every 10th
    fixed = fly_synthetic(0.0, 0.5, 3.0, SmootherOptions(keyframe_every=10)).health["keyframes"]
    assert abs(n - fixed) <= 1


def test_the_longest_interval_holds_without_motion():
    """Hovering still: no image motion, keyframes every keyframe_every frames."""
    sm = fly_synthetic(0.0, 0.0, 2.0, MOTION)
    assert sm.health["keyframes"] == 1 + (int(2.0 * FPS) - 2) // 10


def test_window_by_count_holds_at_most_n_keyframes():
    """window_keyframes = 6 with a keyframe every 2nd frame: the graph never holds more than 6 poses, though
    the 3 s default window would hold 45."""
    o = SmootherOptions(keyframe_every=2, window_keyframes=6)
    sm = fly_synthetic(0.6, 0.0, 2.0, o)
    est = sm._smoother.calculateEstimate()
    poses = [k for k in est.keys() if chr(__import__("gtsam").Symbol(k).chr()) == "x"]
    assert sm.health["keyframes"] >= 25 and sm.health["resets"] == 0
    assert len(poses) <= 6 and len(sm._kf_t) <= 6, (len(poses), len(sm._kf_t))
    assert sm.health["landmarks_alive"] > 10


def test_covariance_every_spaces_the_covariances():
    """covariance_every_s = 0.2 with keyframes every 2nd frame (15 Hz): a covariance every 3rd keyframe."""
    kfs: list[NavEstimate] = []
    sm = fly_synthetic(0.6, 0.0, 2.0, SmootherOptions(keyframe_every=2, covariance_every_s=0.2), kfs)
    t_cov = np.array([e.t for e in kfs if e.cov is not None])
    assert sm.health["resets"] == 0 and len(kfs) >= 25
    assert len(t_cov) >= len(kfs) // 3 - 1
    assert np.all(np.diff(t_cov) >= 0.2 - 1e-9), np.diff(t_cov)


@pytest.mark.parametrize("kw", [dict(keyframe_flow=-1.0), dict(keyframe_min_every=0), dict(window_keyframes=2),
                                dict(window_keyframes=-1), dict(covariance_every_s=-0.1)])
def test_bad_policy_options_are_refused(kw):
    with pytest.raises(SmootherError):
        Smoother(SmootherOptions(**kw))
