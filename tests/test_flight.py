"""Closed-loop flights on true state: determinism, sensor independence, and the acceptance numbers."""
import math
from dataclasses import replace

import numpy as np
import pytest

from phonepilot.config import FlightConfig
from phonepilot.experiments import build_mission
from phonepilot.fly import compute_metrics, run_flight
from phonepilot.runner import LockstepFlight
from sim.camera import CameraModel
from sim.camera_sources import LandmarkSource
from sim.vicon import ViconOptions
from sim.world import build_room


def short_flight(seed=0, vicon=ViconOptions(), duration=9.0):
    mission = build_mission(FlightConfig(experiment="figure8", speed=2.3))
    f = LockstepFlight(mission, seed, room_builder=lambda c, s: build_room(c, "grasp_lab", s),
                       camera_factory=lambda c, room, s: LandmarkSource(room, CameraModel(), s), vicon=vicon)
    try:
        return f.run(duration=duration)
    finally:
        f.close()


def test_a_flight_is_deterministic_given_its_seed():
    a, b = short_flight(seed=3), short_flight(seed=3)
    for k in ("p_w", "v_w", "q_wxyz", "vicon_p", "motor_f"):
        assert np.array_equal(a.log[k], b.log[k]), k
    c = short_flight(seed=4)
    assert not np.array_equal(a.log["vicon_p"], c.log["vicon_p"])  # the seed matters


def test_each_sensor_has_its_own_generator():
    """Removing the camera (whose pixel noise draws from a generator) must leave every IMU's noise and so the
    whole flight bit-identical; a shared generator would shift them all."""
    a = short_flight(seed=5)
    mission = build_mission(FlightConfig(experiment="figure8", speed=2.3))
    f = LockstepFlight(mission, 5, room_builder=lambda c, s: build_room(c, "grasp_lab", s))
    try:
        b = f.run(duration=9.0)
    finally:
        f.close()
    for k in ("p_w", "imu_accel_b", "imu_gyro_b", "vicon_p"):
        assert np.array_equal(a.log[k], b.log[k]), k
    assert a.stats["camera_frames"] > 200 and b.stats["camera_frames"] == 0


def test_a_hard_touch_down_is_a_crash():
    """A mission that cuts the motors at 1.5 m: the vehicle falls and hits the floor at about 5 m/s."""
    mission = build_mission(FlightConfig(experiment="figure8", speed=2.3))

    class CutAt:
        duration = mission.duration

        def phase_at(self, t):
            return "done" if 9.0 < t < 20.0 else mission.phase_at(t)

        def sample(self, t):
            d = mission.sample(t)
            if t < 9.0:
                d.p_w = d.p_w + np.array([0.0, 0.0, -0.8 * min(max(t - 7.0, 0.0), 1.0)])
            return d

    f = LockstepFlight(CutAt(), 0, room_builder=lambda c, s: build_room(c, "grasp_lab", s))
    try:
        r = f.run(duration=12.0)
    finally:
        f.close()
    assert r.crashed and "hit the floor" in r.crash_reason


def fly_metrics(**kw):
    config = FlightConfig(camera="landmarks", **{"estimator": "truth", **kw})
    mission, result, _, _, _ = run_flight(config)
    return compute_metrics(config, mission, result)


def test_figure8_at_2p3_mps_tracks_within_3_cm_with_tilt_near_30_degrees():
    m = fly_metrics(experiment="figure8", speed=2.3)
    assert m["completed"] and not m["crashed"], m["status"]
    assert m["tracking"]["position_rmse_m"]["norm"] <= 0.03
    assert 25.0 <= m["tracking"]["tilt_max_deg"] <= 35.0


@pytest.mark.parametrize("speed", [0.5, 0.9, 1.8])
def test_figure8_tracks_within_2_cm(speed):
    m = fly_metrics(experiment="figure8", speed=speed)
    assert m["completed"], m["status"]
    assert m["tracking"]["position_rmse_m"]["norm"] <= 0.02


def test_step_response_reaches_within_10_cm_in_1p2_s_with_little_overshoot():
    m = fly_metrics(experiment="step")
    assert m["completed"], m["status"]
    for axis in "xyz":
        assert m["step"]["rise_time_s"][axis] is not None and m["step"]["rise_time_s"][axis] <= 1.2, m["step"]
        assert m["step"]["overshoot"][axis] <= 0.10, m["step"]


def test_ces_mission_completes():
    m = fly_metrics(experiment="ces", speed=1.0)
    assert m["completed"], m["status"]
    assert m["tracking"]["position_rmse_m"]["norm"] <= 0.02


def test_rendered_camera_pipeline_is_deterministic_and_delivers_every_frame_after_its_latency():
    from sim.camera_sources import RenderedSource
    config = FlightConfig(experiment="figure8", speed=2.3)
    mission = build_mission(config)

    def fly():
        frames = []
        f = LockstepFlight(mission, 2, room_builder=lambda c, s: build_room(c, "grasp_lab", s),
                           camera_factory=lambda c, room, s: RenderedSource("grasp_lab", s, CameraModel(), 11),
                           on_frame=lambda frame, t: frames.append((frame, t)))
        try:
            result = f.run(duration=1.0)
        finally:
            f.close()
        return result, frames

    (ra, da), (rb, db) = fly(), fly()
    fa, fb = [f for f, _ in da], [f for f, _ in db]
    assert [x.frame_index for x in fa] == list(range(len(fa))) and len(fa) >= 29
    latency = CameraModel().latency_s
    for frame, t_available in da:  # delivered at capture + latency, on the next 5 ms control step
        assert frame.t_capture + latency - 1e-9 <= t_available < frame.t_capture + latency + 5e-3
    assert all(np.array_equal(x.gray, y.gray) for x, y in zip(fa, fb))
    assert np.array_equal(ra.log["p_w"], rb.log["p_w"])
    assert fa[0].gray.shape == (240, 320) and fa[0].gray.std() > 10  # a textured image, not a blank one


@pytest.mark.slow
def test_whole_figure8_with_the_rendered_camera_completes():
    config = FlightConfig(experiment="figure8", speed=0.9, camera="render", estimator="truth")
    mission, result, _, _, _ = run_flight(config)
    m = compute_metrics(config, mission, result)
    assert m["completed"], m["status"]
    assert m["link"]["camera_frames"] >= 30 * 60



def test_closed_loop_on_the_smoother_flies_the_fast_figure8(tmp_path):
    """The controller flies on the VIO state (smoother + front, landmark camera) through the 2.3 m/s figure-8:
    the estimate stays within 3 cm per axis of Vicon, and tracking stays close to the truth-state flight's.
    The run folder carries the keyframe estimates and the estimation and timing blocks of issue 3."""
    import json
    from phonepilot.fly import write_run_folder
    from evaluation.trajectory import read_tum
    config = FlightConfig(camera="landmarks", experiment="figure8", speed=2.3, estimator="smoother")
    mission, result, images, room, model = run_flight(config)
    write_run_folder(tmp_path / "run", config, mission, result, images, room, model, None)
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["completed"], m["status"]
    est = m["estimation"]
    for name in ("vio", "control"):
        e = est[name]
        for key in ("position_rmse_m", "position_std_m", "velocity_rmse_mps", "velocity_std_mps"):
            assert set("xyz") <= set(e[key]), (name, key)
        for key in ("orientation_psi_rmse", "orientation_psi_std", "orientation_rms_deg", "ate_m"):
            assert e[key] is not None and e[key] >= 0.0, (name, key)
        assert max(e["position_rmse_m"][a] for a in "xyz") <= 0.03, (name, e["position_rmse_m"])
        assert max(e["velocity_rmse_mps"][a] for a in "xyz") <= 0.04, (name, e["velocity_rmse_mps"])
        assert e["orientation_rms_deg"] <= 0.5
    assert est["control"]["nees_position_mean"] is None  # the 200 Hz state carries no covariance
    vio = est["vio"]
    assert vio["nees_position_mean"] > 0.0 and vio["nees_samples"] == vio["n_samples"] > 100
    assert est["batch_ate_m"] > 0.0 and est["batch"]["keyframes"] == vio["n_samples"]
    assert est["batch"]["fixed_lag_ate_m"] == pytest.approx(vio["ate_m"], rel=1e-9)  # same keyframes, same Vicon
    assert est["batch"]["error_after"] <= est["batch"]["error_before"]
    assert 0.0 < est["batch"]["fixed_lag_smoothed_ate_m"] < 0.03
    tm = m["timing"]
    assert tm["frontend_ms"] == {"median": None, "p99": None}  # the landmark camera has no front end
    for key in ("backend_keyframe_ms", "front_us"):
        assert 0.0 < tm[key]["median"] <= tm[key]["p99"], key
    assert tm["backend_ms_per_frame_mean"] > 0.0
    assert 0 < tm["n"]["backend_keyframe_ms"] < tm["n"]["backend_frame_ms"] <= m["link"]["camera_frames"]
    assert m["tracking"]["position_rmse_m"]["norm"] <= 0.04
    # the keyframe estimates in the run folder: the TUM file and flight.npz rows agree with the smoother's
    kf = read_tum(tmp_path / "run" / "estimate_vio.tum")
    with np.load(tmp_path / "run" / "flight.npz") as z:
        assert np.array_equal(z["vio_t"], kf.t) and z["vio_cov"].shape == (len(kf), 9, 9)
        assert np.allclose(z["vio_p_w"], kf.p_w, atol=1e-6)
    assert len(kf) == len(result.estimator["vio"]) and len(kf) > vio["n_samples"]  # whole flight in the file
    page = (tmp_path / "run" / "report.html").read_text()
    assert "Position estimate error" in page and "Optimality" in page
