"""``phonepilot fly``: one configured flight -> a complete run folder (or none at all)."""
from __future__ import annotations

import json
from functools import partial
import math
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from control.params import QuadrotorParams
from evaluation.atomic import atomic_write_text
from evaluation.flight_metrics import (estimation_metrics, position_covariance_world, step_metrics,
                                       timing_metrics, tracking_metrics)
from evaluation.report import format_summary_table, write_report
from evaluation.trajectory import PoseTrajectory, rots_to_quats, write_tum
from estimator.imu_calibration import FILE_NAME as IMU_CALIBRATION_FILE
from estimator.imu_calibration import ImuCalibration
from phonepilot.config import FlightConfig
from phonepilot.experiments import GROUND_Z, build_mission
from phonepilot.run_folder import OutputError, check_can_create, staged_folder
from phonepilot.runner import PHASES, LockstepFlight
from phonepilot.seeds import sensor_rng
from sim.autopilot import AutopilotOptions
from sim.camera import CameraModel, RenderOptions
from sim.camera_sources import LandmarkSource, RenderedSource
from sim.faults import FaultSchedule, parse_faults
from sim.imu import ImuModel, ImuOptions
from sim.landmarks import LandmarkCameraOptions
from sim.world import build_room

SCHEMA_VERSION = 1
RERUN_IMAGE_EVERY = 6  # keep every 6th camera frame (5 Hz) for the recording


def _camera_factory(config: FlightConfig, model: CameraModel):
    room_name, k = config.room, config.noise_scale

    def make(client, room, seed):
        if config.camera == "landmarks":
            options = LandmarkCameraOptions()
            options = replace(options, noise_sigma_px=k * options.noise_sigma_px)
            return LandmarkSource(room, model, int(sensor_rng(seed, "camera").integers(2**31)), options)
        options = RenderOptions()
        return RenderedSource(room_name, config.room_seed, model, int(sensor_rng(seed, "camera").integers(2**31)),
                              replace(options, noise_sigma=k * options.noise_sigma))
    return make


def steady_wind_w(config: FlightConfig) -> np.ndarray | None:
    """The steady wind (3,) [m/s] NED: config.wind_mps toward a horizontal direction drawn from the seed
    (generator "wind"); None without wind."""
    if config.wind_mps <= 0.0:
        return None
    az = float(sensor_rng(config.seed, "wind").uniform(-math.pi, math.pi))
    return config.wind_mps * np.array([math.cos(az), math.sin(az), 0.0])


def fault_schedule(config: FlightConfig) -> FaultSchedule | None:
    """The flight's faults and wind (sim/faults.py), drawing from the generator "faults"; None without any."""
    wind = steady_wind_w(config)
    if not config.faults and wind is None:
        return None
    return FaultSchedule(parse_faults(config.faults), sensor_rng(config.seed, "faults"), wind)


def sim_imu_calibration(seed: int, control_hz: int = 200) -> ImuCalibration:
    """The simulator's one-time calibration of the flight's phone IMU: its true A_a, A_g (the phone IMU
    rebuilt as :class:`phonepilot.runner.LockstepFlight` builds it: default ImuOptions at control_hz, generator
    sensor_rng(seed, "phone_imu")) plus the residual error of :meth:`sim.imu.ImuModel.calibration`, drawn from
    sensor_rng(seed, "imu_calibration")."""
    imu = ImuModel(replace(ImuOptions(), rate_hz=float(control_hz)), sensor_rng(seed, "phone_imu"))
    m = imu.calibration(sensor_rng(seed, "imu_calibration"))
    return ImuCalibration(m.M_a, m.M_g, source=f"phonepilot simulator, seed {seed}", residual_std=m.residual_std)


def imu_calibration_of(config: FlightConfig) -> ImuCalibration | None:
    """The calibration config.imu_calibration names: the simulator's (sim), None (none), or the file's."""
    if config.imu_calibration == "none":
        return None
    if config.imu_calibration == "sim":
        return sim_imu_calibration(config.seed, config.control_hz)
    return ImuCalibration.load(config.imu_calibration)


def run_flight(config: FlightConfig, progress: Callable[[float, float], None] | None = None,
               recorder: Callable | None = None, record_graph: bool = True):
    """Fly the configured mission in lockstep. Returns (mission, result, images kept for the recording, room,
    camera model). recorder(frame, t_available), if given, sees every camera frame too. record_graph: the
    smoother keeps its whole graph (for the batch reference of :func:`compute_metrics`; memory grows with the
    run)."""
    config.validate()
    mission = build_mission(config)
    model = CameraModel()
    params = QuadrotorParams(linear_drag=tuple(config.linear_drag))
    images: list[tuple[float, np.ndarray]] = []

    def on_frame(frame, t_available):
        gray = getattr(frame, "gray", None)
        if gray is not None and frame.frame_index % RERUN_IMAGE_EVERY == 0:
            images.append((frame.t_capture, np.repeat(gray[:, :, None], 3, axis=2)))
        if recorder is not None:
            recorder(frame, t_available)

    state_source = None
    if config.estimator == "smoother":
        from estimator.smoother import SmootherOptions
        from phonepilot.estimators import SmootherStateSource, smoother_options_for_images
        options = (smoother_options_for_images if config.camera == "render" else SmootherOptions)(
            record_graph=record_graph)
        state_source = partial(SmootherStateSource, camera_model=model, options=options,
                               start_time=mission.phase_window("takeoff")[0], images=config.camera == "render",
                               imu_calibration=imu_calibration_of(config))
    elif config.estimator == "ekf":
        from phonepilot.estimators import EkfStateSource
        state_source = partial(EkfStateSource, camera_model=model, start_time=mission.phase_window("takeoff")[0],
                               images=config.camera == "render", imu_calibration=imu_calibration_of(config))
    k = config.noise_scale  # both IMUs' white noise and bias walks
    flight = LockstepFlight(
        mission, config.seed, params=params,
        autopilot_options=AutopilotOptions(imu=ImuOptions.autopilot().noise_scaled(k)),
        room_builder=lambda c, seed: build_room(c, config.room, config.room_seed),
        camera_factory=_camera_factory(config, model), physics_hz=config.physics_hz,
        control_hz=config.control_hz, motor_lag=config.motor_lag, phone_imu=ImuOptions().noise_scaled(k),
        on_frame=on_frame, state_source_factory=state_source, faults=fault_schedule(config))
    try:
        result = flight.run(progress)
        room = flight.room
    finally:
        flight.close()
    return mission, result, images, room, model


def _vio_estimates(result) -> list:
    """The flight's keyframe NavEstimates (result.estimator["vio"]), strictly increasing in time."""
    out, t_last = [], -math.inf
    for e in (result.estimator or {}).get("vio") or []:
        if e.t > t_last:
            out.append(e)
            t_last = e.t
    return out


def vio_arrays(result) -> dict[str, np.ndarray] | None:
    """The smoother's keyframe estimates of a flight as arrays (None without any): vio_t (K,) [s], vio_p_w,
    vio_v_w (K, 3), vio_q_wxyz (K, 4), vio_b_a, vio_b_g (K, 3), vio_cov (K, 9, 9) ordered [rotation (body),
    position (body), velocity (body)] as estimator.types.NavEstimate (NaN where the smoother had none).
    Keyframes are kept in strictly increasing time."""
    out = _vio_estimates(result)
    if not out:
        return None
    nan9 = np.full((9, 9), np.nan)
    return {"vio_t": np.array([e.t for e in out], float), "vio_p_w": np.array([e.p_w for e in out], float),
            "vio_v_w": np.array([e.v_w for e in out], float),
            "vio_q_wxyz": rots_to_quats(np.array([e.R_wb for e in out], float)),
            "vio_b_a": np.array([e.b_a for e in out], float), "vio_b_g": np.array([e.b_g for e in out], float),
            "vio_cov": np.array([nan9 if e.cov is None else np.asarray(e.cov, float) for e in out])}


def _vio_metrics(vio: dict, t_lo: float, t_hi: float, gt: PoseTrajectory,
                 truth: PoseTrajectory) -> dict | None:
    """The "vio" block: keyframe estimates inside [t_lo, t_hi] (the tracking phase) against the Vicon; the
    NEES (position covariance rotated into W) against the simulator's truth."""
    sel = (vio["vio_t"] >= t_lo) & (vio["vio_t"] <= t_hi)
    if not np.any(sel):
        return None
    est = PoseTrajectory(vio["vio_t"][sel], vio["vio_p_w"][sel], vio["vio_q_wxyz"][sel], vio["vio_v_w"][sel])
    P_w = position_covariance_world(est.R_wb, vio["vio_cov"][sel])
    return estimation_metrics(gt, est, P_w, nees_reference=truth)


def _batch_metrics(result, t_lo: float, t_hi: float, gt: PoseTrajectory, truth: PoseTrajectory):
    """Batch reference (estimator/batch.py) on the recorded graph: (batch ATE [m] against the Vicon at the
    tracking-phase keyframes, as estimation.vio.ate_m; detail block with the ATEs against the truth), or
    (None, reason) without a recording."""
    recording = (result.estimator or {}).get("recording")
    if recording is None:
        return None, {"error": "no recorded graph (run_flight(record_graph=False))"}
    from estimator.batch import BatchError, batch_ate, keyframe_estimates, optimize_batch
    fixed = [e for e in _vio_estimates(result) if t_lo <= e.t <= t_hi]  # the online keyframe estimates
    # the fixed-lag's last value of each keyframe (as it left the window, smoothed by the window after it)
    smoothed = [e for e in keyframe_estimates(recording.latest, recording.keyframe_t) if t_lo <= e.t <= t_hi]
    t0 = time.perf_counter()
    try:
        res = optimize_batch(recording)
        wall = time.perf_counter() - t0
        vicon = batch_ate(recording, gt.t, gt.p_w, fixed_lag=fixed, batch=res)
        true = batch_ate(recording, truth.t, truth.p_w, fixed_lag=fixed, batch=res)
        lagged = batch_ate(recording, gt.t, gt.p_w, fixed_lag=smoothed, batch=res) if smoothed else None
    except BatchError as e:
        return None, {"error": str(e)}
    return vicon["batch_ate_m"], {
        "keyframes": vicon["keyframes"], "fixed_lag_ate_m": vicon["fixed_lag_ate_m"],
        "fixed_lag_smoothed_ate_m": None if lagged is None else lagged["fixed_lag_ate_m"],
        "fixed_lag_ate_true_m": true["fixed_lag_ate_m"], "batch_ate_true_m": true["batch_ate_m"],
        "iterations": res.iterations, "error_before": res.error_before, "error_after": res.error_after,
        "wall_s": wall}


LANDED_HEIGHT_M = 0.05
"""The vehicle ends "landed" when its centre is within this of its resting height and slower than 0.5 m/s (a
complete flight ends at touchdown, at 0.25 m/s)."""


def failsafe_metrics(result) -> dict:
    """metrics.json's "failsafe" block: every action with its cause, whether (and why, when) a failsafe landed
    the vehicle, and where the vehicle ended."""
    actions = list(getattr(result, "failsafe_actions", []) or [])
    landing = [a for a in actions if a["action"] == "land"
               or (a["action"] == "autopilot" and a["cause"].startswith("failsafe: no setpoint"))]
    reason = getattr(result, "failsafe", "") or (landing[0]["cause"] if landing else None)
    L = result.log
    p_end = L["p_w"][-1] if len(L["t"]) else np.full(3, np.nan)
    v_end = L["v_w"][-1] if len(L["t"]) else np.full(3, np.nan)
    landed = bool(GROUND_Z - p_end[2] < LANDED_HEIGHT_M and np.linalg.norm(v_end) < 0.5)
    return {"fired": bool(actions),
            "landing": bool(landing), "reason": reason, "t_s": landing[0]["t_s"] if landing else None,
            "actions": actions, "landed": landed, "end_p_w": [float(x) for x in p_end]}


def _status(result) -> str:
    """complete, crashed: why, failsafe: why (the divergence failsafe held, then landed), or incomplete."""
    if result.completed:
        return "complete"
    if result.crashed:
        return f"crashed: {result.crash_reason}"
    if getattr(result, "failsafe", ""):
        return f"failsafe: {result.failsafe}"
    return "incomplete"


def compute_metrics(config: FlightConfig, mission, result) -> dict:
    """metrics.json of a flight (see README): tracking, step, and for a VIO flight the estimation block
    (keyframe estimates "vio", the controller's 200 Hz state "control", the batch reference) and timing."""
    L = result.log
    mask = L["phase"] == PHASES.index("track")  # take-off, hover before/after and landing excluded
    m = {"schema_version": SCHEMA_VERSION, "experiment": config.experiment,
         "speed": config.speed if config.experiment != "step" else None,
         "estimator": config.estimator, "camera": config.camera, "seed": config.seed,
         "imu_calibration": config.imu_calibration,
         "completed": bool(result.completed), "crashed": bool(result.crashed),
         "status": _status(result), "failsafe": failsafe_metrics(result),
         "faults": {"count": len(getattr(result, "faults", []) or []), "applied": getattr(result, "faults", []) or [],
                    "steady_wind_w": None if steady_wind_w(config) is None else steady_wind_w(config).tolist()},
         "sim_duration_s": float(result.sim_duration_s), "wall_s": float(result.wall_s),
         "realtime_factor": float(result.sim_duration_s / result.wall_s) if result.wall_s > 0 else None,
         "link": result.stats}
    if mask.any():
        m["tracking"] = tracking_metrics(L["t"], L["p_w"], L["v_w"], L["q_wxyz"], L["p_d"], L["v_d"], mask)
    if config.estimator != "truth" and mask.any():
        gt = PoseTrajectory(L["t"], L["vicon_p"], L["vicon_q"], L["v_w"])
        truth = PoseTrajectory(L["t"], L["p_w"], L["q_wxyz"], L["v_w"])
        est = PoseTrajectory(L["t"][mask], L["p_est"][mask], L["q_est"][mask], L["v_est"][mask])
        t_lo, t_hi = float(L["t"][mask][0]), float(L["t"][mask][-1])
        vio = vio_arrays(result)
        block: dict = {"vio": None, "control": estimation_metrics(gt, est),  # the 200 Hz state flown on
                       "batch_ate_m": None, "batch": None}
        if vio is not None:
            block["vio"] = _vio_metrics(vio, t_lo, t_hi, gt, truth)
            if block["vio"] is not None:
                block["batch_ate_m"], block["batch"] = _batch_metrics(result, t_lo, t_hi, gt, truth)
        m["estimation"] = block
    if result.estimator is not None and "timing" in result.estimator:
        m["timing"] = timing_metrics(result.estimator["timing"])
    if config.experiment == "step" and result.completed:
        md = mission.metadata
        # the last step's window ends with the tracking phase, not with the landing
        w = L["t"] < md["track_end_s"]
        m["step"] = step_metrics(L["t"][w], L["p_w"][w], md["step_times_s"], md["step_axes"],
                                 md["step_sizes_m"], p_d=L["p_d"][w])
    return m


def write_run_folder(out: Path, config: FlightConfig, mission, result, images, room, model,
                     rerun_path: Path | None) -> dict:
    """Build the run folder under a temporary name and rename it when complete."""
    metrics = compute_metrics(config, mission, result)
    L = result.log
    with staged_folder(out) as tmp:
        cfg = config.to_dict()
        cfg.update({"room": config.room, "schema_version": SCHEMA_VERSION,
                    "vehicle": QuadrotorParams(linear_drag=tuple(config.linear_drag)).to_dict(),
                    "mission": mission.metadata,
                    "run": {"python": platform.python_version(), "command": " ".join(sys.argv),
                            "phonepilot": _version()}})
        atomic_write_text(tmp / "config.json", json.dumps(cfg, indent=2, default=_json_default) + "\n")
        calibration = imu_calibration_of(config)
        if calibration is not None:  # the one a smoother applies (also written on truth runs; none: no file)
            calibration.save(tmp / IMU_CALIBRATION_FILE)
        gt = PoseTrajectory(L["t"], L["vicon_p"], L["vicon_q"])
        truth = PoseTrajectory(L["t"], L["p_w"], L["q_wxyz"], L["v_w"])
        sp = PoseTrajectory(L["t"], L["p_d"], L["q_d"], L["v_d"])
        write_tum(tmp / "groundtruth.tum", gt, header="Vicon ground truth, NED world, 200 Hz")
        write_tum(tmp / "truth.tum", truth, header="simulator true pose, NED world, 200 Hz")
        write_tum(tmp / "setpoint.tum", sp, header="desired position, commanded attitude, NED world")
        vio = vio_arrays(result)
        if config.estimator != "truth":
            ctl = PoseTrajectory(L["t"], L["p_est"], L["q_est"], L["v_est"])
            write_tum(tmp / "estimate_control.tum", ctl, header=f"{config.estimator}: the 200 Hz state the "
                      "controller flew on, NED world")
        if vio is not None:
            write_tum(tmp / "estimate_vio.tum", PoseTrajectory(vio["vio_t"], vio["vio_p_w"], vio["vio_q_wxyz"]),
                      header=f"{config.estimator}: the VIO backend's estimates (keyframes; whole flight), NED world")
        est_keys = ("p_est", "v_est", "q_est")  # on true state these equal the truth: leave them out
        arrays = {k: v for k, v in L.items() if config.estimator != "truth" or k not in est_keys}
        arrays.update(vio or {})  # keyframe rows: their own length, vio_t
        np.savez_compressed(tmp / "flight.npz", phase_names=np.array(PHASES), **arrays)
        atomic_write_text(tmp / "metrics.json", json.dumps(metrics, indent=2, default=_json_default) + "\n")
        if config.faults or config.wind_mps > 0:
            faults = {"faults": metrics["faults"]["applied"], "steady_wind_w": metrics["faults"]["steady_wind_w"],
                      "failsafe_actions": metrics["failsafe"]["actions"],
                      "events": getattr(result, "fault_events", [])}
            atomic_write_text(tmp / FAULTS_FILE, json.dumps(faults, indent=1, default=_json_default) + "\n")
        write_report(tmp)
        inside = _inside(rerun_path, out) if rerun_path is not None else None
        if inside is not None:  # e.g. --rerun RUN/flight.rrd: part of the run folder
            _write_recording(tmp / inside, L, images, room, model)
    if rerun_path is not None and inside is None:
        rerun_path = Path(rerun_path)
        try:
            rerun_path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OutputError(f"run folder {out} is complete, but the rerun recording {rerun_path} cannot be "
                              f"written: {e.strerror or e}") from None
        _write_recording(rerun_path, L, images, room, model)
    return metrics


FAULTS_FILE = "faults.json"
RUN_FOLDER_FILES = ("config.json", "metrics.json", FAULTS_FILE, IMU_CALIBRATION_FILE, "groundtruth.tum", "truth.tum",
                    "setpoint.tum", "estimate_control.tum", "estimate_vio.tum", "flight.npz", "report.html")


def _write_recording(path: Path, L: dict, images, room, model) -> None:
    from evaluation.rerun_log import RerunCamera, write_rerun
    path.parent.mkdir(parents=True, exist_ok=True)
    cam = RerunCamera(model.width, model.height, model.fx, model.fy, model.cx, model.cy, model.T_bc, tuple(images))
    flight = {"t": L["t"], "p_w": L["p_w"], "q_wxyz": L["q_wxyz"], "p_d": L["p_d"]}
    try:
        write_rerun(path, flight, room.boxes if room is not None else (), cam)
    except RuntimeError as e:  # rerun reports I/O failures as RuntimeError
        raise OutputError(f"cannot write the rerun recording {path}: {e}") from None


def _inside(path: Path, folder: Path) -> Path | None:
    """path relative to folder if it lies inside it (symlinks and .. resolved), else None."""
    try:
        return Path(path).resolve().relative_to(Path(folder).resolve())
    except ValueError:
        return None


def check_rerun_path(rerun_path: Path, out: Path) -> None:
    """Before the flight: the recording must be a new .rrd file, inside the run folder or outside it."""
    if Path(rerun_path).suffix != ".rrd":
        raise OutputError(f"--rerun wants a .rrd file name, got {rerun_path}")
    inside = _inside(rerun_path, out)
    if inside is None:
        check_can_create(Path(rerun_path), "rerun recording")
    elif str(inside) in ("", ".") or str(inside) in RUN_FOLDER_FILES:
        raise OutputError(f"--rerun {rerun_path} would overwrite the run folder or one of its files; "
                          f"choose another name, e.g. {Path(out) / 'flight.rrd'}")


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("phonepilot")
    except PackageNotFoundError:
        return "source tree"


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def print_progress(t: float, T: float) -> None:
    if sys.stderr.isatty():
        sys.stderr.write(f"\r  flying: {t:5.1f} / {T:5.1f} s sim")
        sys.stderr.flush()
    elif int(t) % 10 == 0:
        sys.stderr.write(f"  flying: {t:5.1f} / {T:5.1f} s sim\n")


def fly(config: FlightConfig, out: Path, rerun_path: Path | None = None, quiet: bool = False,
        export_dir: Path | None = None, batch: bool = True) -> dict:
    """Fly, write the run folder, and optionally a rerun recording and an EuRoC export of the flight. batch:
    record the smoother's whole graph and compute the batch reference (metrics ``batch_ate_m``)."""
    check_can_create(out)
    if rerun_path is not None:
        check_rerun_path(rerun_path, out)
    recorder = None
    if export_dir is not None:
        if config.camera != "render":
            raise OutputError("--export-dataset needs the rendered camera's images: add --camera render")
        check_can_create(Path(export_dir), "dataset folder")
        from phonepilot.export_dataset import FrameRecorder
        recorder = FrameRecorder()
    t0 = time.perf_counter()
    mission, result, images, room, model = run_flight(config, None if quiet else print_progress, recorder,
                                                       record_graph=batch)
    if not quiet and sys.stderr.isatty():
        sys.stderr.write("\n")
    metrics = write_run_folder(out, config, mission, result, images, room, model, rerun_path)
    if export_dir is not None:
        from phonepilot.export_dataset import export_euroc
        # the dataset carries the simulated IMU's own calibration file, whatever this flight applied
        export_euroc(export_dir, result.log, recorder.images, model, ImuOptions(),
                     imu_calibration=sim_imu_calibration(config.seed, config.control_hz))
    if not quiet:
        print(format_summary_table(metrics))
        print(f"run folder: {out}  ({time.perf_counter() - t0:.1f} s)")
        if export_dir is not None:
            print(f"EuRoC dataset: {export_dir}  ({len(recorder.images)} images)")
    return metrics
