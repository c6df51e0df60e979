"""``phonepilot fly``: one configured flight -> a complete run folder (or none at all)."""
from __future__ import annotations

import json
from functools import partial
import math
import platform
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from control.params import QuadrotorParams
from evaluation.atomic import atomic_write_text
from evaluation.flight_metrics import estimation_metrics, step_metrics, tracking_metrics
from evaluation.report import format_summary_table, write_report
from evaluation.trajectory import PoseTrajectory, write_tum
from phonepilot.config import FlightConfig
from phonepilot.experiments import build_mission
from phonepilot.run_folder import OutputError, check_can_create, staged_folder
from phonepilot.runner import PHASES, LockstepFlight
from phonepilot.seeds import sensor_rng
from sim.camera import CameraModel
from sim.camera_sources import LandmarkSource, RenderedSource
from sim.world import build_room

SCHEMA_VERSION = 1
RERUN_IMAGE_EVERY = 6  # keep every 6th camera frame (5 Hz) for the recording


def _camera_factory(config: FlightConfig, model: CameraModel):
    room_name = config.room

    def make(client, room, seed):
        if config.camera == "landmarks":
            return LandmarkSource(room, model, int(sensor_rng(seed, "camera").integers(2**31)))
        return RenderedSource(room_name, seed, model, int(sensor_rng(seed, "camera").integers(2**31)))
    return make


def run_flight(config: FlightConfig, progress: Callable[[float, float], None] | None = None,
               recorder: Callable | None = None):
    """Fly the configured mission in lockstep. Returns (mission, result, images kept for the recording, room,
    camera model). recorder(frame, t_available), if given, sees every camera frame too."""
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
        from phonepilot.estimators import SmootherStateSource
        state_source = partial(SmootherStateSource, camera_model=model,
                               start_time=mission.phase_window("takeoff")[0], images=config.camera == "render")
    flight = LockstepFlight(
        mission, config.seed, params=params,
        room_builder=lambda c, seed: build_room(c, config.room, seed),
        camera_factory=_camera_factory(config, model), physics_hz=config.physics_hz,
        control_hz=config.control_hz, motor_lag=config.motor_lag, on_frame=on_frame,
        state_source_factory=state_source)
    try:
        result = flight.run(progress)
        room = flight.room
    finally:
        flight.close()
    return mission, result, images, room, model


def compute_metrics(config: FlightConfig, mission, result) -> dict:
    L = result.log
    mask = L["phase"] == PHASES.index("track")  # take-off, hover before/after and landing excluded
    m = {"schema_version": SCHEMA_VERSION, "experiment": config.experiment,
         "speed": config.speed if config.experiment != "step" else None,
         "estimator": config.estimator, "camera": config.camera, "seed": config.seed,
         "completed": bool(result.completed), "crashed": bool(result.crashed),
         "status": "complete" if result.completed else (
             f"crashed: {result.crash_reason}" if result.crashed else "incomplete"),
         "sim_duration_s": float(result.sim_duration_s), "wall_s": float(result.wall_s),
         "realtime_factor": float(result.sim_duration_s / result.wall_s) if result.wall_s > 0 else None,
         "link": result.stats}
    if mask.any():
        m["tracking"] = tracking_metrics(L["t"], L["p_w"], L["v_w"], L["q_wxyz"], L["p_d"], L["v_d"], mask)
    if config.estimator != "truth" and mask.any():
        gt = PoseTrajectory(L["t"], L["vicon_p"], L["vicon_q"], L["v_w"])
        est = PoseTrajectory(L["t"][mask], L["p_est"][mask], L["q_est"][mask], L["v_est"][mask])
        m["estimation"] = {"control": estimation_metrics(gt, est)}  # the 200 Hz state the controller flew on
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
        gt = PoseTrajectory(L["t"], L["vicon_p"], L["vicon_q"])
        truth = PoseTrajectory(L["t"], L["p_w"], L["q_wxyz"], L["v_w"])
        sp = PoseTrajectory(L["t"], L["p_d"], L["q_d"], L["v_d"])
        write_tum(tmp / "groundtruth.tum", gt, header="Vicon ground truth, NED world, 200 Hz")
        write_tum(tmp / "truth.tum", truth, header="simulator true pose, NED world, 200 Hz")
        write_tum(tmp / "setpoint.tum", sp, header="desired position, commanded attitude, NED world")
        if config.estimator != "truth":
            ctl = PoseTrajectory(L["t"], L["p_est"], L["q_est"], L["v_est"])
            write_tum(tmp / "estimate_control.tum", ctl, header=f"{config.estimator}: the 200 Hz state the "
                      "controller flew on, NED world")
        est_keys = ("p_est", "v_est", "q_est")  # on true state these equal the truth: leave them out
        arrays = {k: v for k, v in L.items() if config.estimator != "truth" or k not in est_keys}
        np.savez_compressed(tmp / "flight.npz", phase_names=np.array(PHASES), **arrays)
        atomic_write_text(tmp / "metrics.json", json.dumps(metrics, indent=2, default=_json_default) + "\n")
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


RUN_FOLDER_FILES = ("config.json", "metrics.json", "groundtruth.tum", "truth.tum", "setpoint.tum",
                    "flight.npz", "report.html")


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
        export_dir: Path | None = None) -> dict:
    """Fly, write the run folder, and optionally a rerun recording and an EuRoC export of the flight."""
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
    mission, result, images, room, model = run_flight(config, None if quiet else print_progress, recorder)
    if not quiet and sys.stderr.isatty():
        sys.stderr.write("\n")
    metrics = write_run_folder(out, config, mission, result, images, room, model, rerun_path)
    if export_dir is not None:
        from phonepilot.export_dataset import export_euroc
        from sim.imu import ImuOptions
        export_euroc(export_dir, result.log, recorder.images, model, ImuOptions())
    if not quiet:
        print(format_summary_table(metrics))
        print(f"run folder: {out}  ({time.perf_counter() - t0:.1f} s)")
        if export_dir is not None:
            print(f"EuRoC dataset: {export_dir}  ({len(recorder.images)} images)")
    return metrics
