"""Write a flight as an EuRoC ASL folder (images, IMU, ground truth, calibration) that other VIO systems can read.

Frames (stated in the export's README.txt and in ``mav0/phonepilot.yaml``): the world is NED (z down, gravity
+9.81 z), the body is FRD and is the IMU frame (imu0 T_BS = identity); cam0's T_BS is our ``T_bc`` (the camera's
pose in the body, optical camera frame x right, y down, z forward). Nothing is converted, so
``estimator.datasets.load_euroc`` gives back our arrays exactly (floats are written with 17 significant digits;
times go through integer nanoseconds, round(t * 1e9)).

The ground-truth bias columns hold the IMU's true biases when the log has them (``imu_b_g``, ``imu_b_a``, (N, 3)),
zeros otherwise (the flight log does not record them today).

With a calibration given, ``mav0/imu0/imu_calibration.json`` holds the IMU's scale/misalignment as a user
measured it once (``estimator.imu_calibration``); ``phonepilot estimate`` applies it when present.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from estimator.imu_calibration import FILE_NAME as IMU_CALIBRATION_FILE
from estimator.imu_calibration import ImuCalibration
from sim.camera import CameraImage, CameraModel
from sim.imu import ImuOptions


class ExportError(ValueError):
    """Flight data that cannot be written as a dataset (names what is wrong)."""


IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
              "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
CAM_HEADER = "#timestamp [ns],filename"
GT_HEADER = ("#timestamp,p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z [],"
             "v_RS_R_x [m s^-1],v_RS_R_y [m s^-1],v_RS_R_z [m s^-1],b_w_RS_S_x [rad s^-1],b_w_RS_S_y [rad s^-1],"
             "b_w_RS_S_z [rad s^-1],b_a_RS_S_x [m s^-2],b_a_RS_S_y [m s^-2],b_a_RS_S_z [m s^-2]")

README = """phonepilot flight exported as an EuRoC ASL dataset.

Frames (differ from EuRoC's, nothing converted):
- world W: NED (x north, y east, z down); gravity is +9.81 m/s^2 along +z. The room's origin is the floor centre,
  so an altitude h above the floor is z = -h. (EuRoC's world is z-up.)
- body B: FRD (x forward, y right, z down); it is the IMU frame (imu0 T_BS = identity), as in EuRoC.
- cam0: optical frame (x right, y down, z forward), looking along body x; T_BS is the camera's pose in the body
  (p_B = T_BS p_C), EuRoC's convention.
- ground truth: simulated truth of the body pose q_RS (body -> world, w x y z), position p_RS_R and velocity
  v_RS_R in W; bias columns: the IMU's true biases if logged, else zeros.
- imu0: the phone IMU, specific force and rate means over each {dt_ms:.1f} ms interval ending at the timestamp.
  Raw readings y = M x + b + n; imu0/imu_calibration.json (if present) holds M_a, M_g as a user measured them
  once (corrected reading = inv(M) y).
Timestamps: simulation time in nanoseconds from the flight's start.
Camera: pinhole, radial-tangential (OpenCV k1 k2 p1 p2), pixel (0, 0) is the centre of the top-left pixel.
"""


def _fmt(a: np.ndarray) -> list[str]:
    """Each row of a (N, k) float array as comma-joined shortest round-trip reprs."""
    return [",".join(repr(float(x)) for x in row) for row in a]


def _times_ns(t: np.ndarray, what: str) -> np.ndarray:
    t = np.asarray(t, float).reshape(-1)
    if not np.all(np.isfinite(t)) or np.any(t < 0):
        raise ExportError(f"{what}: times must be finite and >= 0")
    t_ns = np.round(t * 1e9).astype(np.int64)
    bad = np.flatnonzero(np.diff(t_ns) <= 0)
    if len(bad):
        raise ExportError(f"{what}: times must strictly increase (sample {bad[0] + 1} at {t[bad[0] + 1]!r} s "
                          f"after {t[bad[0]]!r} s, at nanosecond resolution)")
    return t_ns


def _array(log: dict, key: str, shape: tuple[int, ...]) -> np.ndarray:
    if key not in log:
        raise ExportError(f"log: key {key!r} missing")
    a = np.asarray(log[key], float)
    if a.shape != shape:
        raise ExportError(f"log[{key!r}]: shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise ExportError(f"log[{key!r}]: NaN or infinite values")
    return a


def _matrix_yaml(T: np.ndarray) -> str:
    rows = [", ".join(repr(float(x)) for x in r) for r in np.asarray(T, float)]
    return "T_BS:\n  cols: 4\n  rows: 4\n  data: [" + ",\n         ".join(rows) + "]\n"


def camera_yaml(model: CameraModel) -> str:
    """cam0/sensor.yaml text for a camera model."""
    return ("%YAML:1.0\n# General sensor definitions.\nsensor_type: camera\ncomment: phonepilot phone camera "
            "(simulated)\n\n# Sensor extrinsics wrt. the body-frame (FRD body = IMU frame).\n"
            + _matrix_yaml(model.T_bc)
            + f"\n# Camera specific definitions.\nrate_hz: {model.rate_hz!r}\n"
            f"resolution: [{model.width}, {model.height}]\ncamera_model: pinhole\n"
            f"intrinsics: [{model.fx!r}, {model.fy!r}, {model.cx!r}, {model.cy!r}] #fu, fv, cu, cv\n"
            f"distortion_model: radial-tangential\n"
            f"distortion_coefficients: [{model.k1!r}, {model.k2!r}, {model.p1!r}, {model.p2!r}]\n")


def imu_yaml(options: ImuOptions, rate_hz: float) -> str:
    """imu0/sensor.yaml text (Kalibr noise densities of the phone IMU)."""
    return ("#Default imu sensor yaml file\nsensor_type: imu\ncomment: phonepilot phone IMU (simulated, "
            "MPU-6500 class)\n\n# Sensor extrinsics wrt. the body-frame.\n" + _matrix_yaml(np.eye(4))
            + f"rate_hz: {rate_hz!r}\n\n# inertial sensor noise model parameters (static)\n"
            f"gyroscope_noise_density: {float(options.gyro_noise_density)!r}     # [ rad / s / sqrt(Hz) ]\n"
            f"gyroscope_random_walk: {float(options.gyro_bias_walk)!r}       # [ rad / s^2 / sqrt(Hz) ]\n"
            f"accelerometer_noise_density: {float(options.accel_noise_density)!r}  # [ m / s^2 / sqrt(Hz) ]\n"
            f"accelerometer_random_walk: {float(options.accel_bias_walk)!r}    # [ m / s^3 / sqrt(Hz) ]\n")


def groundtruth_yaml() -> str:
    return ("sensor_type: visual-inertial\ncomment: simulated truth of the FRD body in the NED world\n\n"
            + _matrix_yaml(np.eye(4)))


class FrameRecorder:
    """An ``on_frame`` callback for :class:`phonepilot.runner.LockstepFlight` that keeps the rendered frames:
    ``recorder.images`` is a list of (t_capture [s], gray (H, W) uint8). Frames without a grey image
    (landmark camera) are counted in ``skipped``."""

    def __init__(self) -> None:
        self.images: list[tuple[float, np.ndarray]] = []
        self.skipped = 0

    def __call__(self, frame, t_available: float) -> None:
        if isinstance(frame, CameraImage):
            self.images.append((float(frame.t_capture), np.asarray(frame.gray)))
        else:
            self.skipped += 1


def export_euroc(out_dir: str | os.PathLike[str], log: dict, images: list[tuple[float, np.ndarray]],
                 camera_model: CameraModel, imu_options: ImuOptions, overwrite: bool = False,
                 imu_calibration: ImuCalibration | None = None) -> Path:
    """Write a flight as an EuRoC ASL folder ``out_dir/mav0/...`` plus ``out_dir/README.txt``; returns out_dir.

    log: the flight's arrays (``FlightResult.log``): ``t`` (N,) [s], ``imu_accel_b``, ``imu_gyro_b`` (N, 3),
    ``p_w``, ``v_w`` (N, 3), ``q_wxyz`` (N, 4); optional ``imu_b_g``, ``imu_b_a`` (N, 3) true biases.
    images: (t_capture [s], gray (H, W) uint8) in time order, H x W as camera_model.
    imu_options: the phone IMU's noise densities; the IMU rate written is the log's (median spacing).
    The folder is staged next to out_dir and renamed into place, so a reader never sees half an export.
    out_dir must not exist unless overwrite=True (then it is replaced). Raises ExportError on bad input.
    imu_calibration: written as mav0/imu0/imu_calibration.json when given.
    """
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise ExportError(f"{out}: already exists (pass overwrite=True to replace it)")
    t = np.asarray(log.get("t", np.empty(0)), float).reshape(-1)
    n = len(t)
    if n < 2:
        raise ExportError(f"log: needs at least 2 samples of 't', got {n}")
    t_ns = _times_ns(t, "log['t']")
    acc, gyro = _array(log, "imu_accel_b", (n, 3)), _array(log, "imu_gyro_b", (n, 3))
    p, v, q = _array(log, "p_w", (n, 3)), _array(log, "v_w", (n, 3)), _array(log, "q_wxyz", (n, 4))
    b_g = _array(log, "imu_b_g", (n, 3)) if "imu_b_g" in log else np.zeros((n, 3))
    b_a = _array(log, "imu_b_a", (n, 3)) if "imu_b_a" in log else np.zeros((n, 3))
    if not images:
        raise ExportError("images: empty (a dataset needs camera frames; fly with the rendered camera)")
    t_img_ns = _times_ns(np.array([ti for ti, _ in images]), "images")
    shape = (camera_model.height, camera_model.width)
    for i, (ti, img) in enumerate(images):
        img = np.asarray(img)
        if img.dtype != np.uint8 or img.shape != shape:
            raise ExportError(f"images[{i}] (t = {ti} s): {img.dtype} {img.shape}, expected uint8 {shape}")
    dt = float(np.median(np.diff(t)))
    rate_hz = float(round(1.0 / dt, 6))

    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(stage, 0o777 & ~umask)  # mkdtemp makes it private; the export is an ordinary folder
        mav0 = stage / "mav0"
        for sub in ("cam0/data", "imu0", "state_groundtruth_estimate0"):
            (mav0 / sub).mkdir(parents=True)
        (stage / "README.txt").write_text(README.format(dt_ms=1e3 * dt))
        (mav0 / "phonepilot.yaml").write_text("# phonepilot export: frames of the data (see ../README.txt)\n"
                                              "world_frame: NED\nbody_frame: FRD\n")
        (mav0 / "body.yaml").write_text("comment: FRD body = IMU frame (phonepilot)\n")
        (mav0 / "cam0" / "sensor.yaml").write_text(camera_yaml(camera_model))
        (mav0 / "imu0" / "sensor.yaml").write_text(imu_yaml(imu_options, rate_hz))
        if imu_calibration is not None:
            imu_calibration.save(mav0 / "imu0" / IMU_CALIBRATION_FILE)
        (mav0 / "state_groundtruth_estimate0" / "sensor.yaml").write_text(groundtruth_yaml())
        rows = _fmt(np.hstack([gyro, acc]))
        (mav0 / "imu0" / "data.csv").write_text(
            "\n".join([IMU_HEADER] + [f"{k},{r}" for k, r in zip(t_ns, rows)]) + "\n")
        rows = _fmt(np.hstack([p, q, v, b_g, b_a]))
        (mav0 / "state_groundtruth_estimate0" / "data.csv").write_text(
            "\n".join([GT_HEADER] + [f"{k},{r}" for k, r in zip(t_ns, rows)]) + "\n")
        lines = [CAM_HEADER]
        for k, (_, img) in zip(t_img_ns, images):
            name = f"{k}.png"
            if not cv2.imwrite(str(mav0 / "cam0" / "data" / name), np.ascontiguousarray(img)):
                raise ExportError(f"cv2.imwrite failed for {name}")
            lines.append(f"{k},{name}")
        (mav0 / "cam0" / "data.csv").write_text("\n".join(lines) + "\n")
        if out.exists():  # overwrite: move the old one aside, put the new one in, then delete the old
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.rename(out, trash / out.name)
            os.rename(stage, out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.rename(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return out
