"""The configuration of one flight: every option, validated, serialisable to the run folder's config.json."""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

EXPERIMENTS = ("step", "figure8", "ces")
ESTIMATORS = ("truth",)
CAMERAS = ("render", "landmarks")
ROOM_OF = {"step": "grasp_lab", "figure8": "grasp_lab", "ces": "ces_stage"}
MAX_SPEED = 3.0


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the option and the accepted values."""


@dataclass(frozen=True)
class FlightConfig:
    experiment: str = "figure8"
    """One of step, figure8, ces (the paper's Sec. V)."""
    speed: float = 0.9
    """Peak speed of the tracked trajectory [m/s], in (0, 3]; the paper flew 0.5, 0.9, 1.8, 2.3."""
    estimator: str = "truth"
    """Where the controller's state comes from: truth (the simulator's state)."""
    camera: str = "render"
    """render (pybullet images, distorted) or landmarks (projected landmark map, fast)."""
    seed: int = 0
    """One seed per run; each sensor draws its own generator from it."""
    motor_lag: bool = True
    """First-order motor lag (30 ms) on; off gives ideal motors."""
    linear_drag: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Body-frame linear drag coefficients [N s/m]."""
    physics_hz: float = 1000.0
    control_hz: float = 200.0
    rerun: str | None = None
    """Write a rerun recording to this .rrd path (None: no recording)."""

    @property
    def room(self) -> str:
        return ROOM_OF[self.experiment]

    def validate(self) -> "FlightConfig":
        if self.experiment not in EXPERIMENTS:
            raise ConfigError(f"unknown experiment {self.experiment!r}; choose one of {', '.join(EXPERIMENTS)}")
        if self.estimator not in ESTIMATORS:
            raise ConfigError(f"unknown estimator {self.estimator!r}; choose one of {', '.join(ESTIMATORS)}")
        if self.camera not in CAMERAS:
            raise ConfigError(f"unknown camera {self.camera!r}; choose one of {', '.join(CAMERAS)}")
        if not isinstance(self.speed, (int, float)) or not math.isfinite(self.speed) or not (
                0.0 < self.speed <= MAX_SPEED):
            raise ConfigError(f"speed must be in (0, {MAX_SPEED:g}] m/s, got {self.speed!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        if len(self.linear_drag) != 3 or any((not math.isfinite(c)) or c < 0 for c in self.linear_drag):
            raise ConfigError(f"linear_drag must be three finite values >= 0, got {self.linear_drag!r}")
        if self.physics_hz < 200 or self.control_hz <= 0 or self.physics_hz % self.control_hz:
            raise ConfigError("physics_hz must be >= 200 and a multiple of control_hz")
        return self

    def to_dict(self) -> dict:
        d = asdict(self)
        d["linear_drag"] = list(self.linear_drag)
        d["room"] = self.room
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FlightConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known - {"room", "schema_version", "vehicle", "autopilot", "gains", "version"}
        if unknown:
            raise ConfigError(f"unknown option(s) {sorted(unknown)}; known: {sorted(known)}")
        kw = {k: v for k, v in d.items() if k in known}
        if "linear_drag" in kw:
            kw["linear_drag"] = tuple(float(x) for x in kw["linear_drag"])
        return cls(**kw).validate()

    @classmethod
    def from_file(cls, path: str | Path) -> "FlightConfig":
        p = Path(path)
        try:
            d = json.loads(p.read_text())
        except OSError as e:
            raise ConfigError(f"cannot read config file {p}: {e.strerror}") from None
        except json.JSONDecodeError as e:
            raise ConfigError(f"config file {p} is not valid JSON: {e}") from None
        if not isinstance(d, dict):
            raise ConfigError(f"config file {p} must hold a JSON object")
        return cls.from_dict(d)
