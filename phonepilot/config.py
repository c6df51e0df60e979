"""The configuration of one flight: every option, validated, serialisable to the run folder's config.json."""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

EXPERIMENTS = ("step", "figure8", "ces")
ESTIMATORS = ("truth", "smoother", "ekf")
CAMERAS = ("render", "landmarks")
IMU_CALIBRATIONS = ("sim", "none")  # or a file's path
ROOM_OF = {"step": "grasp_lab", "figure8": "grasp_lab", "ces": "ces_stage"}
MAX_SPEED = 3.0
MAX_PAD_OFFSET = 1.0  # m, per axis
MAX_NOISE_SCALE = 10.0
MAX_WIND = 10.0  # m/s
MAX_BIAS_SWEEP_DEG = 90.0
AUTOPILOT_HZ = 500  # the simulated autopilot's loop rate; physics_hz must be a multiple of it
# Keys a run's config.json records beside the options; they are not options and are ignored when the file is
# read back (editing "vehicle" there changes nothing: the vehicle follows from the options).
RUN_METADATA_KEYS = ("room", "schema_version", "vehicle", "mission", "run")


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the option and the accepted values."""


@dataclass(frozen=True)
class FlightConfig:
    experiment: str = "figure8"
    """One of step, figure8, ces (the paper's Sec. V)."""
    speed: float = 0.9
    """Peak speed of the tracked trajectory [m/s], in (0, 3]; the paper flew 0.5, 0.9, 1.8, 2.3. figure8 and
    ces use it; step (raw setpoint jumps) does not."""
    estimator: str = "smoother"
    """Where the controller's state comes from: truth (the simulator's state), smoother (the GTSAM VIO
    smoother at keyframes plus the 200 Hz preintegration front) or ekf (the paper's pipeline: EKF VIO at 30 Hz
    plus the 200 Hz UKF with delay compensation)."""
    camera: str = "render"
    """render (pybullet images, distorted) or landmarks (projected landmark map, fast)."""
    seed: int = 0
    """One seed per run; each sensor draws its own generator from it."""
    motor_lag: bool = True
    """First-order motor lag (30 ms) on; off gives ideal motors."""
    linear_drag: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Body-frame linear drag coefficients [N s/m]."""
    physics_hz: int = 1000
    """Physics rate [Hz]: a multiple of the autopilot's 500 Hz and of control_hz."""
    control_hz: int = 200
    """Phone control loop and phone IMU rate [Hz]."""
    imu_calibration: str = "sim"
    """The phone IMU's scale/misalignment calibration the smoother applies: sim (the simulator's one-time
    calibration of this IMU, 0.1 % residual per entry, written to the run folder's imu_calibration.json),
    none (readings used as they are), or the path of an imu_calibration.json file."""
    faults: tuple[dict, ...] = ()
    """Fault events, one dict each (``{"kind": "camera_blackout", "t_start": 12.0, "duration": 1.0}``): kinds,
    parameters, units, ranges and worst settings in sim/faults.py. Default: none."""
    pad_offset: tuple[float, float] = (0.0, 0.0)
    """The pad's xy displacement from the experiment's own pad [m], each within +-MAX_PAD_OFFSET: the vehicle
    starts there (and the estimator is told so); it climbs above the pad, then moves to the mission's hover
    point, and flies the mission in the room as before."""
    yaw0_deg: float = 0.0
    """The pad's yaw, the start heading [deg] in [-180, 180]: the vehicle turns to the mission's yaw after the
    take-off (in the move to the hover point)."""
    texture_seed: int | None = None
    """Seed of the room's textures and landmark map (None: the flight's seed, as before)."""
    noise_scale: float = 1.0
    """Multiplies every sensor noise sigma [-] in [0, MAX_NOISE_SCALE]: both IMUs' white noise and bias walks,
    the camera's pixel noise (landmark pixels, rendered grey levels). The estimators keep their tuning."""
    wind_mps: float = 0.0
    """Steady horizontal wind [m/s] in [0, MAX_WIND], its direction drawn from the seed (generator "wind");
    wind_gust faults add to it. Force model: sim/vehicle.py Vehicle.set_wind."""
    bias_sweep_deg: float = 0.0
    """After the take-off, turn on the spot by this much [deg] in [0, MAX_BIAS_SWEEP_DEG] and back before the
    experiment (0, the default: off, the paper's missions as they are; phonepilot/experiments.py). At rest a
    horizontal accelerometer bias reads as a tilt; the turn tells them apart within about 2 s (40 deg: step and
    figure-8 orientation RMS 0.27 deg at most, seeds 0-2, rendered), but on the sparse ces stage it loses the
    landmarks (measured there)."""
    bias_sweep_s: float = 4.0
    """Duration of each leg of the turn [s] in [1, 20] (4 s for 40 deg: peak 22 deg/s; at most 1 rad/s)."""

    @property
    def room(self) -> str:
        return ROOM_OF[self.experiment]

    def validate(self) -> "FlightConfig":
        def choice(name, valid):
            v = getattr(self, name)
            if v not in valid:
                raise ConfigError(f"unknown {name} {v!r}; choose one of {', '.join(valid)}")

        choice("experiment", EXPERIMENTS)
        choice("estimator", ESTIMATORS)
        choice("camera", CAMERAS)
        s = self.speed
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not math.isfinite(s) or not 0.0 < s <= MAX_SPEED:
            raise ConfigError(f"speed must be in (0, {MAX_SPEED:g}] m/s, got {s!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        if not isinstance(self.motor_lag, bool):
            raise ConfigError(f"motor_lag must be true or false, got {self.motor_lag!r}")
        d = self.linear_drag
        if (not isinstance(d, tuple) or len(d) != 3
                or any(isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c) or c < 0
                       for c in d)):
            raise ConfigError(f"linear_drag must be three finite numbers >= 0 [N s/m], got {d!r}")
        for name in ("physics_hz", "control_hz"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ConfigError(f"{name} must be a positive integer [Hz], got {v!r}")
        if not 50 <= self.control_hz <= 1000:
            raise ConfigError(f"control_hz must be in [50, 1000] Hz (setpoints carry millisecond stamps), "
                              f"got {self.control_hz}")
        c = self.imu_calibration
        if not isinstance(c, str) or not c:
            raise ConfigError(f"imu_calibration must be sim, none or a file's path, got {c!r}")
        if c not in IMU_CALIBRATIONS:
            from estimator.imu_calibration import ImuCalibration, ImuCalibrationError
            try:
                ImuCalibration.load(c)
            except ImuCalibrationError as e:
                raise ConfigError(f"imu_calibration (sim, none or a file's path): {e}") from None
        self._validate_issue6()
        if self.physics_hz % AUTOPILOT_HZ or self.physics_hz % self.control_hz:
            raise ConfigError(f"physics_hz ({self.physics_hz}) must be a multiple of the autopilot's "
                              f"{AUTOPILOT_HZ} Hz and of control_hz ({self.control_hz})")
        return self

    def _validate_issue6(self) -> None:
        """faults, pad_offset, yaw0_deg, texture_seed, noise_scale, wind_mps, bias sweep."""
        from sim.faults import FaultError, parse_faults
        if not isinstance(self.faults, tuple):
            raise ConfigError(f"faults must be a list of fault objects, got {type(self.faults).__name__}")
        try:
            parse_faults(self.faults)
        except FaultError as e:
            raise ConfigError(str(e)) from None

        def number(v) -> bool:
            return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)

        o = self.pad_offset
        if (not isinstance(o, tuple) or len(o) != 2 or not all(number(c) and abs(c) <= MAX_PAD_OFFSET for c in o)):
            raise ConfigError(f"pad_offset must be two numbers [m] within +-{MAX_PAD_OFFSET:g}, got {o!r}")
        if not number(self.yaw0_deg) or not -180.0 <= self.yaw0_deg <= 180.0:
            raise ConfigError(f"yaw0_deg must be a number in [-180, 180] deg, got {self.yaw0_deg!r}")
        ts = self.texture_seed
        if ts is not None and (isinstance(ts, bool) or not isinstance(ts, int) or ts < 0):
            raise ConfigError(f"texture_seed must be null or a non-negative integer, got {ts!r}")
        if not number(self.noise_scale) or not 0.0 <= self.noise_scale <= MAX_NOISE_SCALE:
            raise ConfigError(f"noise_scale must be in [0, {MAX_NOISE_SCALE:g}], got {self.noise_scale!r}")
        if not number(self.wind_mps) or not 0.0 <= self.wind_mps <= MAX_WIND:
            raise ConfigError(f"wind_mps must be in [0, {MAX_WIND:g}] m/s, got {self.wind_mps!r}")
        if not number(self.bias_sweep_deg) or not 0.0 <= self.bias_sweep_deg <= MAX_BIAS_SWEEP_DEG:
            raise ConfigError(f"bias_sweep_deg must be in [0, {MAX_BIAS_SWEEP_DEG:g}] deg, got {self.bias_sweep_deg!r}")
        if not number(self.bias_sweep_s) or not 1.0 <= self.bias_sweep_s <= 20.0:
            raise ConfigError(f"bias_sweep_s must be in [1, 20] s, got {self.bias_sweep_s!r}")

    @property
    def room_seed(self) -> int:
        """The seed of the room's textures and landmark map: texture_seed, else the flight's seed."""
        return self.seed if self.texture_seed is None else self.texture_seed

    def to_dict(self) -> dict:
        d = asdict(self)
        d["linear_drag"] = list(self.linear_drag)
        d["faults"] = [dict(f) for f in self.faults]
        d["pad_offset"] = list(self.pad_offset)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FlightConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known - set(RUN_METADATA_KEYS)
        if unknown:
            raise ConfigError(f"unknown option(s) {sorted(unknown)}; known: {sorted(known)}")
        kw = {k: v for k, v in d.items() if k in known}
        for name in ("physics_hz", "control_hz"):  # 1000.0 in a hand-written file means 1000
            v = kw.get(name)
            if isinstance(v, float) and v.is_integer():
                kw[name] = int(v)
        for name in ("linear_drag", "pad_offset", "faults"):  # JSON lists -> tuples
            v = kw.get(name)
            if isinstance(v, list):
                kw[name] = tuple(v)
        if isinstance(kw.get("texture_seed"), float) and kw["texture_seed"].is_integer():
            kw["texture_seed"] = int(kw["texture_seed"])
        return cls(**kw).validate()

    @classmethod
    def from_file(cls, path: str | Path) -> "FlightConfig":
        p = Path(path)
        try:
            d = json.loads(p.read_text())
        except OSError as e:
            raise ConfigError(f"cannot read config file {p}: {e.strerror}") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ConfigError(f"config file {p} is not valid JSON: {e}") from None
        if not isinstance(d, dict):
            raise ConfigError(f"config file {p} must hold a JSON object")
        return cls.from_dict(d)


def faults_from_arg(arg: str) -> tuple[dict, ...]:
    """``--faults``: a preset name (sim.faults.PRESETS: none, or a fault kind for its worst setting at 15 s) or
    the path of a JSON file holding a list of fault objects. Returns the fault dicts (validated)."""
    from sim.faults import PRESETS, FaultError, parse_faults
    if arg in PRESETS:
        return tuple(dict(d) for d in PRESETS[arg])
    p = Path(arg)
    if not p.suffix == ".json" and not p.exists():
        raise ConfigError(f"--faults {arg!r} is neither a preset ({', '.join(PRESETS)}) nor a JSON file")
    try:
        d = json.loads(p.read_text())
    except OSError as e:
        raise ConfigError(f"cannot read faults file {p}: {e.strerror}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"faults file {p} is not valid JSON: {e}") from None
    if not isinstance(d, list):
        raise ConfigError(f"faults file {p} must hold a JSON list of fault objects")
    try:
        parse_faults(d)
    except FaultError as e:
        raise ConfigError(f"faults file {p}: {e}") from None
    return tuple(d)
