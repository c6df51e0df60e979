"""``phonepilot estimate``: our VIO run offline on an EuRoC ASL folder -> TUM trajectories and metrics.

The pipeline is the flight's (:class:`phonepilot.estimators.SmootherStateSource`: the OpenCV front end, the GTSAM
fixed-lag smoother at keyframes, the 200 Hz preintegration front), fed from the files instead of the simulator:

- Frames. The estimator's body is the dataset's IMU frame; the camera's pose in it is
  ``T_bc = inv(imu0 T_BS) cam0 T_BS``; the world is NED (a z-up EuRoC ground truth is rotated by
  :meth:`EurocDataset.to_ned`). Times run from the first IMU sample internally (float seconds from integer
  nanoseconds, nothing lost at 1.4e9 s); the files written carry the dataset's own times [s].
- Start. The estimate starts at ``start_time``: given (``--start-time``, seconds after the first IMU sample;
  the IMU before it is taken to be at rest), else the end of the initial rest found in the IMU
  (:func:`estimator.rest.rest_end`), else the first image (then no static initialisation). It is never before
  the first image or the ground truth's first sample. The IMU samples at rest give the biases (the state
  source's static initialisation).
- Initial state: as the paper fixes the world at take-off from the pad's known pose: the ground truth's pose
  (and velocity) at the start when the dataset has ground truth; otherwise zero position and velocity and the
  attitude of gravity (:func:`estimator.rest.gravity_attitude`, zero yaw) from the rest's mean accel (or the
  first 0.5 s of IMU when no rest was found).
- Schedule: a frame captured at t_c reaches the estimator before the first IMU sample at or after
  t_c + ``latency_s``, and never before the IMU has covered t_c (so that the smoother needs no extrapolation).
  latency_s = 0.02 replays a phonepilot flight's own schedule (its camera's processing latency).
- IMU calibration: the IMU's scale/misalignment (``estimator.imu_calibration``) from ``--imu-calibration PATH``,
  else from the dataset's ``mav0/imu0/imu_calibration.json`` when present (a phonepilot export writes one),
  else none (``--imu-calibration none`` forces none). Every IMU sample is corrected to inv(M) y before use.
- Options from the files: IMU noise densities and random walks from imu0/sensor.yaml; feature noise 0.5 px /
  fx; a keyframe every round(rate / 6) frames (6 Hz, the flight's 5 at 30 Hz).
"""
from __future__ import annotations

import json
import math
import platform
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from estimator.datasets import EurocDataset, load_euroc
from estimator.frontend import CameraIntrinsics, FrontendOptions
from estimator.imu_calibration import FILE_NAME as IMU_CALIBRATION_FILE
from estimator.imu_calibration import ImuCalibration
from estimator.rest import RestOptions, gravity_attitude, rest_end
from estimator.smoother_options import SmootherOptions
from estimator.types import ImuSample, NavEstimate
from evaluation.atomic import atomic_write_text
from evaluation.flight_metrics import estimation_metrics, position_covariance_world, timing_metrics
from evaluation.metrics import MetricsError, ate
from evaluation.trajectory import PoseTrajectory, interpolate, rots_to_quats, write_tum
from phonepilot.run_folder import check_can_create, default_out, staged_folder

SCHEMA_VERSION = 1
PIXEL_SIGMA_PX = 3.0
"""Feature noise per image coordinate [px] (KLT tracks on images: phonepilot/estimators.py
SMOOTHER_IMAGE_CHANGES, 3 px at fx = 228.5; its huber_k and gate_sigmas are taken too, so the offline estimate
of an exported flight is the in-flight one)."""
KEYFRAME_RATE_HZ = 6.0
"""Keyframe rate aimed at (keyframe_every = round(camera rate / this))."""
ESTIMATE_FILES = ("estimate.tum", "estimate_200hz.tum", "metrics.json", "config.json")


@dataclass(frozen=True)
class EstimateOptions:
    """Options of :func:`run_estimate` (defaults: what ``phonepilot estimate`` does without options)."""

    start_time: float | None = None
    """Start of the estimate [s after the first IMU sample]; the IMU before it is taken to be at rest. None:
    the end of the initial rest found in the IMU, else the first image."""
    latency_s: float = 0.0
    """Frame processing latency replayed [s] (0.02: a phonepilot flight's; see the module docstring)."""
    seed: int = 0
    """Seed of the front end's random sampling (its 2-point RANSAC); 0 is the flight's."""
    rest: RestOptions = RestOptions()
    """Rest detection (estimator.rest)."""
    imu_calibration: str | None = None
    """The IMU's scale/misalignment calibration: the path of an imu_calibration.json file, "none", or None (the
    dataset's mav0/imu0/imu_calibration.json if present, else none)."""

    def validate(self) -> "EstimateOptions":
        if self.start_time is not None and not (math.isfinite(self.start_time) and self.start_time >= 0):
            raise ValueError(f"--start-time must be a finite number of seconds >= 0, got {self.start_time!r}")
        if not (math.isfinite(self.latency_s) and 0 <= self.latency_s <= 1.0):
            raise ValueError(f"--latency must be in [0, 1] s, got {self.latency_s!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"--seed must be a non-negative integer, got {self.seed!r}")
        c = self.imu_calibration
        if c is not None and (not isinstance(c, str) or not c):
            raise ValueError(f"--imu-calibration must be none or a file's path, got {c!r}")
        return self


@dataclass(frozen=True, eq=False)
class DatasetFrame:
    """One image as the state source takes it: capture time t_capture [s] (estimator clock), gray (H, W) uint8."""

    t_capture: float
    gray: np.ndarray


@dataclass(frozen=True, eq=False)
class EstimateRun:
    """What :func:`run_estimate` produced. Times are on the estimator clock (seconds after ``t0_ns``)."""

    t0_ns: int
    """Dataset time of the estimator clock's zero [ns] (the first IMU sample)."""
    start: dict
    """How the estimate started: t_s (estimator clock), how ('option' | 'rest' | 'first_image'), rest_end_s
    (None if no rest), initial ('groundtruth' | 'gravity'), static_samples."""
    keyframes: list[NavEstimate]
    """The smoother's keyframe estimates (with covariance)."""
    front: PoseTrajectory
    """The 200 Hz front's state at every IMU sample from the start (with velocity)."""
    groundtruth: PoseTrajectory | None
    """The IMU frame's true pose in the NED world (with velocity when the file has it), or None."""
    records: dict
    """The state source's records(): timing lists, health."""
    counts: dict
    wall_s: float
    options: SmootherOptions = field(repr=False)
    """The smoother's options used (from the dataset's calibration)."""
    imu_calibration: dict | None = None
    """The IMU calibration applied (see :func:`resolve_imu_calibration`)."""


# --------------------------------------------------------------------------------------------------------------
# from the dataset to the estimator's inputs
# --------------------------------------------------------------------------------------------------------------
def camera_intrinsics(ds: EurocDataset) -> CameraIntrinsics:
    """The estimator's intrinsics of cam0/sensor.yaml."""
    c = ds.cam
    k1, k2, p1, p2 = (float(x) for x in c.distortion)
    return CameraIntrinsics(fx=c.fx, fy=c.fy, cx=c.cx, cy=c.cy, width=c.width, height=c.height,
                            k1=k1, k2=k2, p1=p1, p2=p2)


def smoother_options(ds: EurocDataset) -> SmootherOptions:
    """The smoother's options for a dataset: its IMU noise, its camera extrinsic, rate and focal length."""
    from phonepilot.estimators import smoother_options_for_images  # heavy (GTSAM, OpenCV): only when running
    T_bc = np.linalg.inv(ds.imu_calib.T_bi) @ ds.cam.T_bc  # camera in the IMU frame (the estimator's body)
    return replace(smoother_options_for_images(), T_bc=T_bc,
                   gyro_noise_density=ds.imu_calib.gyro_noise_density,
                   accel_noise_density=ds.imu_calib.accel_noise_density,
                   gyro_bias_walk=max(ds.imu_calib.gyro_random_walk, 1e-6),  # >= 1e-6: see SmootherOptions
                   accel_bias_walk=ds.imu_calib.accel_random_walk,
                   pixel_sigma=PIXEL_SIGMA_PX / ds.cam.fx,
                   keyframe_every=max(1, int(round(ds.cam.rate_hz / KEYFRAME_RATE_HZ))))


def imu_groundtruth(ds: EurocDataset, t0_ns: int) -> PoseTrajectory | None:
    """The ground truth as the IMU frame's pose in NED (estimator clock), or None without ground truth.

    EuRoC's ground truth is the body pose; with imu0 T_BS = T_bi the IMU's is R_wi = R_wb R_bi,
    p_wi = p_wb + R_wb p_bi (velocity kept as the body's: exact for T_BS = identity, as in EuRoC and ours)."""
    g = ds.to_ned().groundtruth
    if g is None:
        return None
    t = (g.t_ns - t0_ns) * 1e-9
    R_wb = PoseTrajectory(t, g.p_w, g.q_wxyz).R_wb
    R_bi, p_bi = ds.imu_calib.T_bi[:3, :3], ds.imu_calib.T_bi[:3, 3]
    p = g.p_w + R_wb @ p_bi
    return PoseTrajectory(t, p, rots_to_quats(R_wb @ R_bi), g.v_w)


def _velocity_at(gt: PoseTrajectory, t: float) -> np.ndarray:
    if gt.v_w is not None:
        return interpolate(gt, np.array([t])).v_w[0]
    h = 0.05  # no velocity column: a central difference of the interpolated positions
    a, b = max(gt.t[0], t - h), min(gt.t[-1], t + h)
    if b <= a:
        return np.zeros(3)
    pa, pb = interpolate(gt, np.array([a, b])).p_w
    return (pb - pa) / (b - a)


def choose_start(ds: EurocDataset, t_imu: np.ndarray, t_img: np.ndarray, gt: PoseTrajectory | None,
                 options: EstimateOptions) -> dict:
    """The start (see the module docstring): {'t_s', 'how', 'rest_end_s', 'static_until_s'} (estimator clock);
    IMU samples before static_until_s go to the static initialisation, those between it and t_s are skipped."""
    r = rest_end(t_imu, ds.imu.accel_b, ds.imu.gyro_b, options.rest)
    earliest = max(float(t_img[0]), float(t_imu[0]), float(gt.t[0]) if gt is not None else -math.inf)
    if options.start_time is not None:
        t, how, static_until = float(options.start_time), "option", float(options.start_time)
    elif r is not None:
        t, how, static_until = r, "rest", r
    else:
        t, how, static_until = earliest, "first_image", -math.inf
    t = max(t, earliest)
    if t >= t_img[-1] or t >= t_imu[-1]:
        raise ValueError(f"start time {t:.3f} s (after the first IMU sample) leaves no images or IMU samples "
                         f"to estimate on (the last image is at {t_img[-1]:.3f} s, the last IMU sample at "
                         f"{t_imu[-1]:.3f} s)")
    if gt is not None and t > gt.t[-1]:
        raise ValueError(f"start time {t:.3f} s is after the ground truth's end ({gt.t[-1]:.3f} s after the "
                         "first IMU sample)")
    return {"t_s": t, "how": how, "rest_end_s": r, "static_until_s": static_until}


def resolve_imu_calibration(mav0: Path, choice: str | None) -> tuple[ImuCalibration | None, dict]:
    """The calibration to apply and how it was chosen: choice a file's path, "none", or None (the dataset's
    ``mav0/imu0/imu_calibration.json`` if present). Returns (calibration or None, {"how": "option" | "dataset"
    | "none", "path", and the file's fields}); raises ImuCalibrationError (a ValueError) for a bad file."""
    if choice == "none":
        return None, {"how": "none", "path": None}
    if choice is None:
        path = Path(mav0) / "imu0" / IMU_CALIBRATION_FILE
        if not path.exists():
            return None, {"how": "none", "path": None}
        how = "dataset"
    else:
        path, how = Path(choice), "option"
    cal = ImuCalibration.load(path)
    return cal, {"how": how, "path": str(path.resolve()), **cal.to_dict()}


def initial_state(ds: EurocDataset, t_imu: np.ndarray, gt: PoseTrajectory | None, start: dict,
                  imu_calibration: ImuCalibration | None = None) -> NavEstimate:
    """The state the estimate starts from (see the module docstring); biases zero (the rest gives them).
    imu_calibration: corrects the accelerometer before gravity gives the attitude (no ground truth)."""
    t = start["t_s"]
    if gt is not None:
        s = interpolate(gt, np.array([t]))
        return NavEstimate(t, s.R_wb[0], s.p_w[0].copy(), _velocity_at(gt, t))
    static = t_imu < start["static_until_s"]
    if static.sum() < 10:  # no rest found: the first 0.5 s, assumed roughly level
        static = t_imu <= t_imu[0] + 0.5
    acc = ds.imu.accel_b[static]
    if imu_calibration is not None:
        acc = imu_calibration.apply(acc, np.zeros_like(acc))[0]
    return NavEstimate(t, gravity_attitude(acc), np.zeros(3), np.zeros(3))


# --------------------------------------------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------------------------------------------
def run_estimate(ds: EurocDataset, options: EstimateOptions = EstimateOptions(),
                 progress: Callable[[float, float], None] | None = None) -> EstimateRun:
    """Run the VIO on a loaded dataset. progress(t, T) is called about every second of data.
    Raises DatasetError (an image unreadable or of the wrong size), ValueError (no data after the start, a bad
    IMU calibration file)."""
    from phonepilot.estimators import SmootherStateSource  # heavy (GTSAM, OpenCV): only when running

    options.validate()
    calibration, calibration_info = resolve_imu_calibration(ds.root, options.imu_calibration)
    t0_ns = int(ds.imu.t_ns[0])
    t_imu = (ds.imu.t_ns - t0_ns) * 1e-9
    t_img = (ds.images.t_ns - t0_ns) * 1e-9
    gt = imu_groundtruth(ds, t0_ns)
    start = choose_start(ds, t_imu, t_img, gt, options)
    init = initial_state(ds, t_imu, gt, start, calibration)
    start["initial"] = "groundtruth" if gt is not None else "gravity"
    sm_opts = smoother_options(ds)
    source = SmootherStateSource(init, camera_intrinsics(ds), sm_opts, start_time=start["t_s"], images=True,
                                 frontend_options=FrontendOptions(seed=options.seed), imu_calibration=calibration)
    wall0 = time.perf_counter()
    n_img, j, fed_t = len(t_img), 0, -math.inf
    front_t, front_p, front_v, front_R = [], [], [], []
    static_n, next_progress = 0, 0.0
    acc, gyr = ds.imu.accel_b, ds.imu.gyro_b
    for i in range(len(t_imu)):
        t = float(t_imu[i])
        # frames due before this sample: captured, latency passed, and the IMU already covers them
        while j < n_img and t_img[j] + options.latency_s <= t + 1e-9 and fed_t >= t_img[j] - 1e-9:
            gray = ds.images.read(j)  # every image is read (and checked), also those before the start
            source.on_frame(DatasetFrame(float(t_img[j]), gray))
            j += 1
        if start["static_until_s"] <= t < start["t_s"]:
            continue  # neither at rest nor estimated yet
        static_n += t < start["t_s"]
        est = source.on_imu(ImuSample(t, acc[i], gyr[i]))
        fed_t = t
        if t >= start["t_s"]:
            front_t.append(t)
            front_p.append(est.p_w)
            front_v.append(est.v_w)
            front_R.append(est.R_wb)
        if progress is not None and t >= next_progress:
            progress(t, float(t_imu[-1]))
            next_progress = t + 1.0
    while j < n_img and t_img[j] <= fed_t + 1e-9:  # frames the last samples cover
        gray = ds.images.read(j)
        source.on_frame(DatasetFrame(float(t_img[j]), gray))
        j += 1
    for k in range(j, n_img):  # frames after the IMU's end: read (checked) but not used
        ds.images.read(k)
    wall = time.perf_counter() - wall0
    rec = source.records()
    rec["health"] = {**rec["health"], "diverged": getattr(source, "diverged", None)}  # the failsafe's verdict
    keyframes, t_last = [], -math.inf
    for e in rec["vio"]:  # strictly increasing in time (a guarded-update reset may repeat one)
        if e.t > t_last:
            keyframes.append(e)
            t_last = e.t
    start["static_samples"] = int(static_n)
    front = PoseTrajectory(np.array(front_t), np.array(front_p).reshape(-1, 3),
                           rots_to_quats(np.array(front_R).reshape(-1, 3, 3)), np.array(front_v).reshape(-1, 3))
    counts = {"frames": n_img, "frames_used": len(rec["timing"]["frontend_ms"]),  # through the front end
              "frames_after_imu_end": int(n_img - j), "imu_samples": len(t_imu), "keyframes": len(keyframes),
              "resets": int(rec["health"].get("resets", 0))}
    return EstimateRun(t0_ns, start, keyframes, front, gt, rec, counts, wall, sm_opts, calibration_info)


# --------------------------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------------------------
def keyframe_trajectory(keyframes: list[NavEstimate]) -> PoseTrajectory:
    """The keyframe estimates as a trajectory (with velocity)."""
    return PoseTrajectory(np.array([e.t for e in keyframes]), np.array([e.p_w for e in keyframes]).reshape(-1, 3),
                          rots_to_quats(np.array([e.R_wb for e in keyframes]).reshape(-1, 3, 3)),
                          np.array([e.v_w for e in keyframes]).reshape(-1, 3))


def accuracy(gt: PoseTrajectory, est: PoseTrajectory, keyframes: list[NavEstimate] | None = None) -> dict:
    """evaluation.flight_metrics.estimation_metrics (no alignment: the world is fixed at the start; ate_m
    without alignment; the position NEES when the keyframes' covariances are given) plus ate_se3_m, the ATE
    after a least-squares rigid alignment as usually quoted on EuRoC (None if degenerate)."""
    P_w = None
    if keyframes is not None:
        nan9 = np.full((9, 9), np.nan)
        cov = np.array([nan9 if k.cov is None else np.asarray(k.cov, float) for k in keyframes]).reshape(-1, 9, 9)
        P_w = position_covariance_world(est.R_wb, cov)
    m = estimation_metrics(gt, est, P_w)
    keep = (est.t >= gt.t[0]) & (est.t <= gt.t[-1])
    try:
        e = est.select(keep)
        m["ate_se3_m"] = ate(interpolate(gt, e.t), e, "se3").stats.rmse
    except (MetricsError, ValueError):
        m["ate_se3_m"] = None
    return m


def compute_metrics(run: EstimateRun) -> dict:
    """metrics.json: estimation {"vio": keyframes, "front": 200 Hz} (None without ground truth), timing,
    counts, start, health."""
    est = None
    if run.groundtruth is not None:
        est = {}
        for name, traj, kfs in (("vio", keyframe_trajectory(run.keyframes), run.keyframes),
                                ("front", run.front, None)):
            try:
                est[name] = accuracy(run.groundtruth, traj, kfs)
            except MetricsError as e:  # e.g. no estimate inside the ground truth's span
                est[name] = {"error": str(e)}
    timing = timing_metrics(run.records["timing"])
    data_s = float(run.front.t[-1] - run.front.t[0]) if len(run.front) > 1 else 0.0
    timing.update(wall_s=run.wall_s, realtime_factor=data_s / run.wall_s if run.wall_s > 0 else None)
    health = {k: v for k, v in run.records["health"].items()}
    return {"schema_version": SCHEMA_VERSION, "estimation": est, "timing": timing, "counts": dict(run.counts),
            "start": _absolute_start(run), "health": health, "imu_calibration": _calibration_summary(run)}


def _calibration_summary(run: EstimateRun) -> dict | None:
    c = run.imu_calibration
    return None if c is None else {k: c.get(k) for k in ("how", "path", "source", "residual_std")}


def _absolute_start(run: EstimateRun) -> dict:
    s = dict(run.start)
    off = run.t0_ns * 1e-9
    s["t_dataset_s"] = off + s["t_s"]
    if not math.isfinite(s["static_until_s"]):
        s["static_until_s"] = None
    return s


# --------------------------------------------------------------------------------------------------------------
# the output folder
# --------------------------------------------------------------------------------------------------------------
def _shifted(traj: PoseTrajectory, t0_ns: int) -> PoseTrajectory:
    return PoseTrajectory(traj.t + t0_ns * 1e-9, traj.p_w, traj.q_wxyz, traj.v_w)


def _clean(o):
    """JSON-ready: numpy -> Python, non-finite floats -> None."""
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, np.ndarray):
        return _clean(o.tolist())
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return _clean(o.item())
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, Path):
        return str(o)
    return o


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version(), "numpy": np.__version__}
    for name in ("phonepilot", "gtsam", "opencv-python-headless"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "source tree" if name == "phonepilot" else None
    return out


def write_estimate_folder(out: Path, dataset: Path, ds: EurocDataset, options: EstimateOptions, run: EstimateRun,
                          metrics: dict) -> None:
    """Write the output folder atomically (built under a temporary name, renamed when complete)."""
    with staged_folder(out) as tmp:
        write_tum(tmp / "estimate.tum", _shifted(keyframe_trajectory(run.keyframes), run.t0_ns) if run.keyframes
                  else PoseTrajectory(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4))),
                  header="VIO keyframe estimates (GTSAM fixed-lag smoother), IMU frame in the NED world, "
                         "dataset time [s]")
        write_tum(tmp / "estimate_200hz.tum", _shifted(run.front, run.t0_ns),
                  header="the 200 Hz front's state at every IMU sample, IMU frame in the NED world, dataset time [s]")
        if run.groundtruth is not None:
            write_tum(tmp / "groundtruth.tum", _shifted(run.groundtruth, run.t0_ns),
                      header=f"dataset ground truth of the IMU frame, NED world (dataset's world: "
                             f"{ds.world_frame}), dataset time [s]")
        cfg = {"schema_version": SCHEMA_VERSION, "command": "estimate", "dataset": str(Path(dataset).resolve()),
               "world_frame": ds.world_frame, "options": asdict(options),
               "smoother": asdict(run.options), "camera": {"width": ds.cam.width, "height": ds.cam.height,
                                                           "rate_hz": ds.cam.rate_hz},
               "imu_calibration": run.imu_calibration, "run": {"argv": sys.argv, **_versions()}}
        atomic_write_text(tmp / "config.json", json.dumps(_clean(cfg), indent=2) + "\n")
        atomic_write_text(tmp / "metrics.json", json.dumps(_clean(metrics), indent=2) + "\n")


def dataset_name(dataset: Path) -> str:
    """The folder's name (the parent's when it is mav0 itself)."""
    p = Path(dataset).resolve()
    return p.parent.name if p.name == "mav0" else p.name


def default_out_for(dataset: Path, root: Path = Path("runs")) -> Path:
    """runs/estimate-<dataset name> (or -2, -3 ... if taken), as ``phonepilot fly`` names its runs."""
    return default_out(root, f"estimate-{dataset_name(dataset)}")


def print_progress(t: float, T: float) -> None:
    if sys.stderr.isatty():
        sys.stderr.write(f"\r  estimating: {t:6.1f} / {T:6.1f} s of data")
        sys.stderr.flush()
    elif int(t) % 10 == 0:
        sys.stderr.write(f"  estimating: {t:6.1f} / {T:6.1f} s of data\n")


def format_summary(metrics: dict) -> str:
    """A few lines for the terminal."""
    c, tm = metrics["counts"], metrics["timing"]
    lines = [f"frames {c['frames']} (used {c['frames_used']}), keyframes {c['keyframes']}, resets {c['resets']}; "
             f"start {metrics['start']['how']} at {metrics['start']['t_s']:.2f} s"]
    cal = metrics.get("imu_calibration")
    if cal is not None:
        lines.append(_calibration_line(cal))
    e = metrics["estimation"]
    if e is None:
        lines.append("no ground truth: no accuracy")
    else:
        for name in ("vio", "front"):
            if "error" in e[name]:
                lines.append(f"{name:5s} no accuracy: {e[name]['error']}")
                continue
            r = e[name]["position_rmse_m"]
            lines.append(f"{name:5s} pos RMSE x {1e3 * r['x']:.1f}  y {1e3 * r['y']:.1f}  z {1e3 * r['z']:.1f} mm, "
                         f"ATE {1e3 * e[name]['ate_m']:.1f} mm, angle RMS {e[name]['orientation_rms_deg']:.2f} deg")
    fe, be = tm["frontend_ms"]["median"], tm["backend_keyframe_ms"]["median"]
    lines.append(f"timing: front end {fe if fe is None else round(fe, 1)} ms, keyframe update "
                 f"{be if be is None else round(be, 1)} ms (medians), {tm['wall_s']:.1f} s wall")
    return "\n".join(lines)


def _calibration_line(info: dict) -> str:
    if info["how"] == "none":
        return "IMU calibration: none (readings used as they are)"
    where = "the dataset's" if info["how"] == "dataset" else "--imu-calibration"
    return f"IMU calibration: {where} {info['path']} (source: {info.get('source') or 'not stated'})"


def estimate(dataset: Path, out: Path | None = None, options: EstimateOptions = EstimateOptions(),
             quiet: bool = False) -> tuple[Path, dict]:
    """Load the dataset, run the VIO, write the output folder; returns (folder, metrics). Nothing is written
    unless everything succeeds. Raises DatasetError / ValueError on bad input, OutputError if out exists."""
    options.validate()
    out = Path(out) if out is not None else default_out_for(dataset)
    check_can_create(out)
    ds = load_euroc(dataset)
    if not quiet:  # which calibration, before the long run (a bad file fails here, before any work)
        _, info = resolve_imu_calibration(ds.root, options.imu_calibration)
        print(f"phonepilot estimate: {_calibration_line(info)}", file=sys.stderr)
    run = run_estimate(ds, options, None if quiet else print_progress)
    if not quiet and sys.stderr.isatty():
        sys.stderr.write("\n")
    metrics = compute_metrics(run)
    write_estimate_folder(out, dataset, ds, options, run, metrics)
    if not quiet:
        print(format_summary(metrics))
        print(f"estimate folder: {out}")
    return out, metrics
