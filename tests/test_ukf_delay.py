"""The paper's delay handling on a recorded run: the EKF VIO's own poses from a recorded figure-8 (landmark
camera, default sensors), delivered to the 200 Hz UKF as late as a phone delivers them; buffering and replaying the
IMU samples since the pose's capture beats the same UKF that applies each pose on arrival."""
from __future__ import annotations

import numpy as np
import pytest

from estimator.ekf import EkfOptions, EkfVio
from estimator.smoother_options import SmootherOptions
from estimator.ukf import Ukf, UkfOptions
from phonepilot.vio_data import fly, intrinsics_of, truth
from sim.camera import CameraModel

T_START, T_EVAL, DURATION = 3.0, 8.0, 22.0  # filter start (hover before the 8), evaluation from, end [s]
LATENCY = 0.06  # capture to pose: the camera's 20 ms plus the EKF's processing, about a frame [s]


@pytest.fixture(scope="module")
def recorded():
    """The recording and the EKF's pose at every frame (with its covariance), computed once."""
    data = fly(False, DURATION)
    log, imu = data["log"], data["imu"]
    ekf = EkfVio(EkfOptions(), SmootherOptions().T_bc, camera=intrinsics_of(CameraModel()))
    k0 = int(round(T_START * 200))
    for s in imu[:k0 + 1]:
        ekf.add_imu(s)
    ekf.initialize(truth(log, float(log["t"][k0])))
    ki, poses = k0 + 1, []
    for fr in data["frames"]:
        if fr.t <= log["t"][k0]:
            continue
        while ki < len(imu) and imu[ki].t <= fr.t + 0.02:
            ekf.add_imu(imu[ki])
            ki += 1
        est = ekf.add_frame(fr)
        if est is not None:
            poses.append(est)
    return log, imu, poses


def fuse(log, imu, poses, replay: bool) -> np.ndarray:
    """200 Hz position errors (N, 3) [m] of the UKF fed every IMU sample and each pose LATENCY after its
    capture, from T_EVAL."""
    k0 = int(round(T_START * 200))
    ukf = Ukf(UkfOptions(replay=replay))
    ukf.initialize(truth(log, float(log["t"][k0])))
    pi, err = 0, []
    for s in imu[k0 + 1:]:
        out = ukf.add_imu(s)
        while pi < len(poses) and poses[pi].t + LATENCY <= s.t + 1e-9:
            out = ukf.add_pose(poses[pi])
            pi += 1
        if s.t >= T_EVAL:
            err.append(out.p_w - truth(log, s.t).p_w)
    return np.array(err)


def test_delay_compensation_beats_the_naive_ukf_on_the_ekf_poses(recorded):
    log, imu, poses = recorded
    assert len(poses) > 500  # every frame gives a pose
    rmse = {r: float(np.sqrt(np.mean(np.sum(fuse(log, imu, poses, r) ** 2, axis=1)))) for r in (True, False)}
    vio = np.array([p.p_w - truth(log, p.t).p_w for p in poses if p.t >= T_EVAL])
    rmse_vio = float(np.sqrt(np.mean(np.sum(vio ** 2, axis=1))))
    # the naive UKF pulls today's state toward a pose 60 ms old: at 0.9 m/s that is centimetres
    print(f"replay {rmse[True] * 1e3:.1f} mm, naive {rmse[False] * 1e3:.1f} mm, VIO poses {rmse_vio * 1e3:.1f} mm")
    assert rmse[True] < 0.7 * rmse[False], rmse
    # with the replay the 200 Hz state is about as good as the VIO poses themselves
    assert rmse[True] < 1.3 * rmse_vio + 1e-3, (rmse, rmse_vio)
