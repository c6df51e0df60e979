"""Simulator data for the estimators: flights recorded as estimator inputs (the phone IMU and the landmark
camera's tracks) with the truth beside them, rendered image sequences, and the camera intrinsics the estimator
takes (estimator/ cannot import sim/, so the translation lives here). Used by the flight, tests, benchmarks."""
from __future__ import annotations

import numpy as np

from control import so3
from estimator.frontend import CameraIntrinsics
from estimator.types import FeatureFrame, ImuSample, NavEstimate
from phonepilot.config import FlightConfig
from phonepilot.experiments import build_mission
from phonepilot.runner import LockstepFlight
from sim.camera import CameraModel, RenderedCamera, RenderOptions
from sim.camera_sources import LandmarkSource
from sim.imu import ImuOptions
from sim.landmarks import LandmarkCameraOptions
from sim.world import build_room


def fly(ideal: bool, duration: float, seed: int = 0, speed: float = 0.9, bias_sweep_deg: float = 0.0) -> dict:
    """Fly the figure-8 in lockstep (without the bias sweep unless given: the tests' windows are the paper
    mission's times); return the 200 Hz log, the camera frames as FeatureFrames and the true
    association (landmark_of: track id -> index of the room's landmark; for tests only)."""
    model = CameraModel()
    cam_opts = LandmarkCameraOptions(noise_sigma_px=0.0) if ideal else LandmarkCameraOptions()
    obs = []
    flight = LockstepFlight(build_mission(FlightConfig(experiment="figure8", speed=speed,
                                                       bias_sweep_deg=bias_sweep_deg)), seed,
                            room_builder=lambda c, s: build_room(c, "grasp_lab", s),
                            camera_factory=lambda c, room, s: LandmarkSource(room, model, s, cam_opts),
                            phone_imu=ImuOptions.ideal() if ideal else ImuOptions(),
                            on_frame=lambda frame, t_available: obs.append(frame))
    try:
        log = flight.run(duration=duration).log
    finally:
        flight.close()
    frames = [FeatureFrame(o.t_capture, o.track_ids, o.uv, model.pixels_to_normalised(o.uv), descriptors=o.descriptors)
              for o in obs]
    imu = [ImuSample(float(t), a, g) for t, a, g in zip(log["t"], log["imu_accel_b"], log["imu_gyro_b"])]
    landmark_of = {int(j): int(k) for o in obs for j, k in zip(o.track_ids, o.landmark_index)}
    return {"log": log, "frames": frames, "imu": imu, "landmark_of": landmark_of}


def replay(data: dict, smoother, t_start: float, t_end: float = float("inf"), latency: float = 0.02):
    """Feed a :func:`fly` recording to a smoother as a flight would: initialise at the truth at the IMU sample
    nearest t_start [s], then for each frame in (t_start, t_end] the IMU up to frame time + latency [s], then the
    frame. Returns ([(estimate, truth at the frame time)] per frame, [keyframe estimates])."""
    log, imu = data["log"], data["imu"]
    k0 = int(round(t_start * 200))
    for s in imu[:k0 + 1]:
        smoother.add_imu(s)
    smoother.initialize(truth(log, float(log["t"][k0])))
    ki, out, keyframes = k0 + 1, [], []
    for fr in data["frames"]:
        if fr.t <= log["t"][k0] or fr.t > t_end:
            continue
        while ki < len(imu) and imu[ki].t <= fr.t + latency:
            smoother.add_imu(imu[ki])
            ki += 1
        n = smoother.health["keyframes"]
        est = smoother.add_frame(fr)
        if smoother.health["keyframes"] > n:
            keyframes.append(est)
        out.append((est, truth(log, fr.t)))
    return out, keyframes


def perturbed_T_bc(T_bc: np.ndarray, deg: float, mm: float) -> np.ndarray:
    """T_bc (4, 4) rotated by deg about (1, 1, 1)/sqrt(3) (body frame) and moved by mm along (1, -1, 1)/sqrt(3)."""
    T = np.array(T_bc, float)
    T[:3, :3] = so3.exp(np.radians(deg) * np.ones(3) / np.sqrt(3)) @ T[:3, :3]
    T[:3, 3] += 1e-3 * mm * np.array([1.0, -1.0, 1.0]) / np.sqrt(3)
    return T


def shift_frames(data: dict, t_d: float) -> dict:
    """A :func:`fly` recording with every frame stamp moved to t - t_d (a camera clock t_d behind the IMU's:
    t_imu = t_camera + t_d)."""
    return dict(data, frames=[FeatureFrame(f.t - t_d, f.track_ids, f.uv, f.xy, descriptors=f.descriptors)
                              for f in data["frames"]])


def truth(log: dict, t: float) -> NavEstimate:
    """The true state at t (linear interpolation of the 200 Hz log; rotation of the nearest sample)."""
    k = int(np.argmin(np.abs(log["t"] - t)))
    p = np.array([np.interp(t, log["t"], log["p_w"][:, a]) for a in range(3)])
    v = np.array([np.interp(t, log["t"], log["v_w"][:, a]) for a in range(3)])
    return NavEstimate(t, so3.quat_to_rot(log["q_wxyz"][k]), p, v)


def intrinsics_of(m: CameraModel) -> CameraIntrinsics:
    """The estimator's intrinsics of the simulator's camera model."""
    return CameraIntrinsics(fx=m.fx, fy=m.fy, cx=m.cx, cy=m.cy, width=m.width, height=m.height,
                            k1=m.k1, k2=m.k2, p1=m.p1, p2=m.p2)


def render_sequence(room: str, poses, model: CameraModel = CameraModel(), seed: int = 0) -> list[np.ndarray]:
    """Grey images (H, W) uint8 of ``room`` from each camera pose (R_wc, p_wc) in ``poses``, rendered
    in-process in a pybullet client of its own."""
    import pybullet as pb
    cid = pb.connect(pb.DIRECT)
    try:
        build_room(cid, room)
        cam = RenderedCamera(cid, model, RenderOptions(), seed=seed)
        return [cam.render(R_wc, p_wc)[0] for R_wc, p_wc in poses]
    finally:
        pb.disconnect(cid)


def true_points(room: str, poses, uv: np.ndarray, model: CameraModel = CameraModel()) -> np.ndarray:
    """World points (N, 3) [m] of ``room`` hit by rays through distorted pixels uv (N, 2) from the camera poses
    (N of (R_wc, p_wc)); NaN where a ray hits nothing (the room's own geometry, in a pybullet client of its own)."""
    import pybullet as pb

    from sim.frames import D
    from sim.world import RAY_GROUP

    cid = pb.connect(pb.DIRECT)
    try:
        build_room(cid, room)
        xy = model.pixels_to_normalised(np.asarray(uv, float).reshape(-1, 2))
        starts, ends = [], []
        for (R_wc, p_wc), r in zip(poses, xy):
            d = np.asarray(R_wc) @ np.array([r[0], r[1], 1.0])
            starts.append((D @ p_wc).tolist())
            ends.append((D @ (p_wc + 30.0 * d / np.linalg.norm(d))).tolist())
        out = np.full((len(xy), 3), np.nan)
        for k in range(0, len(xy), 1000):  # pybullet's batch limit is larger; 1000 keeps each call short
            hits = pb.rayTestBatch(starts[k:k + 1000], ends[k:k + 1000], collisionFilterMask=RAY_GROUP,
                                   physicsClientId=cid)
            for i, h in enumerate(hits):
                if h[0] >= 0:
                    out[k + i] = D @ np.asarray(h[3])
        return out
    finally:
        pb.disconnect(cid)


def track_errors(room: str, poses, frames: list[FeatureFrame], model: CameraModel = CameraModel()) -> np.ndarray:
    """How far tracks are off their true points: rows (age [frames], frame index, error [px]) (M, 3) for every
    observation after a track's first, against the point a ray through that first observation hits in ``room``
    (:func:`true_points`). frames[k] was seen from the camera pose poses[k] (R_wc, p_wc)."""
    obs: dict[int, list] = {}
    for k, f in enumerate(frames):
        for j, uv in zip(np.asarray(f.track_ids).tolist(), np.asarray(f.uv, float)):
            obs.setdefault(j, []).append((k, uv))
    ids = [j for j in obs if len(obs[j]) > 1]
    if not ids:
        return np.zeros((0, 3))
    P = true_points(room, [poses[obs[j][0][0]] for j in ids], np.array([obs[j][0][1] for j in ids]), model)
    rows = []
    for j, p_w in zip(ids, P):
        if not np.all(np.isfinite(p_w)):
            continue
        k0 = obs[j][0][0]
        for k, uv in obs[j][1:]:
            uv_true, z = model.project_world(p_w[None], *poses[k])
            if z[0] > 0:
                rows.append((k - k0, k, float(np.linalg.norm(uv - uv_true[0]))))
    return np.array(rows).reshape(-1, 3)


def fly_rendered(duration: float, seed: int = 0, speed: float = 0.9, bias_sweep_deg: float = 0.0) -> dict:
    """Fly the figure-8 on the truth with the rendered camera (without the bias sweep unless given); return the 200 Hz log, the frames as
    (t_capture [s], gray (H, W) uint8) and the take-off time [s]."""
    from phonepilot.export_dataset import FrameRecorder
    from phonepilot.seeds import sensor_rng
    from sim.camera_sources import RenderedSource

    model, rec = CameraModel(), FrameRecorder()
    mission = build_mission(FlightConfig(experiment="figure8", speed=speed, bias_sweep_deg=bias_sweep_deg))
    flight = LockstepFlight(mission, seed, room_builder=lambda c, s: build_room(c, "grasp_lab", s),
                            camera_factory=lambda c, room, s: RenderedSource(
                                "grasp_lab", s, model, int(sensor_rng(s, "camera").integers(2 ** 31))),
                            on_frame=rec)
    try:
        log = flight.run(duration=duration).log
    finally:
        flight.close()
    return {"log": log, "images": rec.images, "takeoff": mission.phase_window("takeoff")[0]}


def replay_images(data: dict, options, latency: float = 0.02) -> tuple[list[NavEstimate], dict]:
    """Feed a :func:`fly_rendered` recording through the phone's VIO (front end, smoother, front) as the flight
    does: every IMU sample, each frame once the IMU reached its capture time + latency [s]. Returns (keyframe
    estimates, the smoother's health)."""
    from types import SimpleNamespace

    from phonepilot.estimators import SmootherStateSource

    log, images = data["log"], data["images"]
    src = SmootherStateSource(truth(log, 0.0), CameraModel(), options, start_time=data["takeoff"], images=True)
    fi = 0
    for k, t in enumerate(log["t"]):
        src.on_imu(ImuSample(float(t), log["imu_accel_b"][k], log["imu_gyro_b"][k]))
        while fi < len(images) and images[fi][0] + latency <= t + 1e-9:
            src.on_frame(SimpleNamespace(t_capture=images[fi][0], gray=images[fi][1], frame_index=fi))
            fi += 1
    return src.vio_estimates, dict(src.smoother.health)
