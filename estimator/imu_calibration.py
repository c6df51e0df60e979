"""The IMU's scale and misalignment as a user measured them once: a small JSON file, applied to every sample.

Convention (eqs. (9)-(10) of the paper, ``sim/imu.py``): the IMU reads

    y_a = M_a f_b + b_a + n_a,    y_g = M_g omega_b + b_g + n_g

with M = I + (scale on the diagonal, axis non-orthogonality off it), in the IMU's own (= the estimator's body)
axes. :meth:`ImuCalibration.apply` returns the corrected readings ``inv(M) y``:

    inv(M_a) y_a = f_b + inv(M_a) b_a + inv(M_a) n_a

so the estimator, which estimates a bias, estimates ``inv(M) b`` (not b itself); biases are deliberately left
in (a one-time calibration cannot know today's turn-on bias). The noise is scaled by inv(M) too, a change of
well under 1 % that the noise model ignores.

File (``imu_calibration.json``)::

    {"version": 1, "M_a": [[...], [...], [...]], "M_g": [[...], [...], [...]],
     "source": "sim", "residual_std": 0.001, "convention": "..."}

``M_a`` and ``M_g`` are required (3 x 3, row-major: M[i][j] is row i); ``source`` (free text, who measured it)
and ``residual_std`` (the calibration's own error per entry, if known [-]) are optional.
"""
from __future__ import annotations

import json
import math
import os
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FILE_NAME = "imu_calibration.json"
FORMAT_VERSION = 1
SINGULAR_VALUE_RANGE = (0.5, 2.0)
"""Plausible singular values of M [-]: outside, the matrix is not a scale/misalignment calibration."""
MAX_OFFSET = 0.5
"""Largest plausible |M - I| entry [-]: a larger one is a rotation of the IMU (T_BS), not a misalignment."""
CONVENTION = ("y = M x + b + n in the IMU's axes (x: specific force f_b [m/s^2] or rate omega_b [rad/s]); "
              "corrected reading = inv(M) y, whose bias is inv(M) b")
_KEYS = {"version", "M_a", "M_g", "source", "residual_std", "convention", "comment"}


class ImuCalibrationError(ValueError):
    """A calibration that cannot be used; the message names the file (when there is one) and the field."""


def _where(path) -> str:
    return f"IMU calibration file {path}: " if path is not None else "IMU calibration: "


def _matrix(value, name: str, path=None) -> np.ndarray:
    """A validated, read-only float (3, 3) copy of ``value`` (nested lists or an array)."""
    w = _where(path)
    if isinstance(value, np.ndarray):
        rows = value.tolist() if value.ndim == 2 else None
    else:
        rows = value
    if (not isinstance(rows, (list, tuple)) or len(rows) != 3
            or any(not isinstance(r, (list, tuple)) or len(r) != 3 for r in rows)):
        shape = getattr(value, "shape", None) or _shape_of(value)
        raise ImuCalibrationError(f"{w}field {name!r}: expected a 3 x 3 matrix (three rows of three numbers), "
                                  f"got {shape}")
    for i, r in enumerate(rows):
        for j, x in enumerate(r):
            if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)):
                raise ImuCalibrationError(f"{w}field {name!r}: entry [{i}][{j}] is {x!r}, not a number")
            if not math.isfinite(float(x)):
                raise ImuCalibrationError(f"{w}field {name!r}: entry [{i}][{j}] is {x!r}, not finite")
    M = np.array(rows, dtype=float)
    s = np.linalg.svd(M, compute_uv=False)
    lo, hi = SINGULAR_VALUE_RANGE
    if s[-1] < lo or s[0] > hi:
        raise ImuCalibrationError(f"{w}field {name!r}: singular values {s[0]:.4g} .. {s[-1]:.4g} outside "
                                  f"[{lo:g}, {hi:g}]: singular or implausible as a scale/misalignment matrix")
    if np.linalg.det(M) <= 0:
        raise ImuCalibrationError(f"{w}field {name!r}: determinant {np.linalg.det(M):.4g} <= 0 (an axis "
                                  "flipped): implausible as a scale/misalignment matrix")
    off = float(np.max(np.abs(M - np.eye(3))))
    if off > MAX_OFFSET:
        raise ImuCalibrationError(f"{w}field {name!r}: an entry of M - I is {off:.4g} > {MAX_OFFSET:g}: "
                                  "implausible as a scale/misalignment matrix (a rotation of the IMU belongs "
                                  "in its extrinsic T_BS)")
    M.setflags(write=False)
    return M


def _shape_of(value) -> str:
    if isinstance(value, (list, tuple)):
        return f"a list of {len(value)} " + ("rows of " + "/".join(
            str(len(r)) if isinstance(r, (list, tuple)) else type(r).__name__ for r in value)
            if value else "rows")
    return type(value).__name__


@dataclass(frozen=True, eq=False)
class ImuCalibration:
    """Measured scale/misalignment matrices of one IMU (see the module docstring for the convention).

    M_a (3, 3): accelerometer [-]; M_g (3, 3): gyroscope [-]. source: who measured it (free text).
    residual_std: the calibration's own error per entry [-], if known. Validated on construction
    (:class:`ImuCalibrationError`)."""

    M_a: np.ndarray
    M_g: np.ndarray
    source: str = ""
    residual_std: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "M_a", _matrix(self.M_a, "M_a"))
        object.__setattr__(self, "M_g", _matrix(self.M_g, "M_g"))
        _check_metadata(self.source, self.residual_std, None)
        object.__setattr__(self, "_Mi_a", np.linalg.inv(self.M_a))
        object.__setattr__(self, "_Mi_g", np.linalg.inv(self.M_g))

    @staticmethod
    def identity() -> "ImuCalibration":
        """No correction (M_a = M_g = I)."""
        return ImuCalibration(np.eye(3), np.eye(3), source="identity")

    def apply(self, accel_b, gyro_b) -> tuple[np.ndarray, np.ndarray]:
        """Corrected readings (inv(M_a) y_a, inv(M_g) y_g), biases kept; accel_b [m/s^2] and gyro_b [rad/s]
        each (3,) or (N, 3); returns float arrays of the same shapes."""
        a, g = np.asarray(accel_b, float), np.asarray(gyro_b, float)
        if a.shape[-1:] != (3,) or g.shape[-1:] != (3,) or a.ndim > 2 or g.ndim > 2:
            raise ValueError(f"ImuCalibration.apply: accel_b {a.shape} and gyro_b {g.shape} must be (3,) or (N, 3)")
        return a @ self._Mi_a.T, g @ self._Mi_g.T

    def __eq__(self, other) -> bool:
        if not isinstance(other, ImuCalibration):
            return NotImplemented
        return (np.array_equal(self.M_a, other.M_a) and np.array_equal(self.M_g, other.M_g)
                and self.source == other.source and self.residual_std == other.residual_std)

    __hash__ = None

    def to_dict(self) -> dict:
        """The file's JSON object."""
        return {"version": FORMAT_VERSION, "convention": CONVENTION, "source": self.source,
                "residual_std": self.residual_std, "M_a": self.M_a.tolist(), "M_g": self.M_g.tolist()}

    @classmethod
    def from_dict(cls, d, path=None) -> "ImuCalibration":
        """From the file's JSON object; errors name ``path`` (if given) and the field."""
        w = _where(path)
        if not isinstance(d, dict):
            raise ImuCalibrationError(f"{w}expected a JSON object with fields 'M_a' and 'M_g', "
                                      f"got {type(d).__name__}")
        unknown = sorted(set(d) - _KEYS)
        if unknown:
            raise ImuCalibrationError(f"{w}unknown field(s) {unknown}; known: {sorted(_KEYS)}")
        for key in ("M_a", "M_g"):
            if key not in d:
                raise ImuCalibrationError(f"{w}field {key!r} missing")
        v = d.get("version", FORMAT_VERSION)
        if v != FORMAT_VERSION or isinstance(v, bool):
            raise ImuCalibrationError(f"{w}field 'version': {v!r} is not supported (this reader knows "
                                      f"version {FORMAT_VERSION})")
        source, residual = d.get("source", ""), d.get("residual_std")
        _check_metadata(source, residual, path)
        return cls(_matrix(d["M_a"], "M_a", path), _matrix(d["M_g"], "M_g", path), source,
                   None if residual is None else float(residual))

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the JSON file atomically (a temporary file beside it, then renamed); returns the path. Floats
        are written exactly (shortest round-trip repr)."""
        path = Path(path)
        d = self.to_dict()
        lines = [f"  {json.dumps(k)}: {json.dumps(v)}," for k, v in d.items() if k not in ("M_a", "M_g")]
        for k in ("M_a", "M_g"):  # one matrix row per line
            rows = ",\n    ".join(json.dumps(r) for r in d[k])
            lines.append(f"  {json.dumps(k)}: [\n    {rows}\n  ],")
        _atomic_write_text(path, "{\n" + "\n".join(lines)[:-1] + "\n}\n")
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> "ImuCalibration":
        """Read and validate a calibration file; raises :class:`ImuCalibrationError` naming the file and the
        field (missing file, bad JSON, missing or unknown fields, wrong shapes, non-finite values, singular or
        implausible matrices)."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as e:
            raise ImuCalibrationError(f"{_where(path)}cannot read: {e.strerror or e}") from None
        except UnicodeDecodeError as e:
            raise ImuCalibrationError(f"{_where(path)}not UTF-8 text: {e}") from None
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise ImuCalibrationError(f"{_where(path)}not valid JSON: {e}") from None
        return cls.from_dict(d, path)


def _check_metadata(source, residual, path) -> None:
    w = _where(path)
    if not isinstance(source, str):
        raise ImuCalibrationError(f"{w}field 'source': expected text, got {source!r}")
    if residual is not None and (isinstance(residual, bool) or not isinstance(residual, (int, float))
                                 or not math.isfinite(residual) or residual < 0):
        raise ImuCalibrationError(f"{w}field 'residual_std': expected a finite number >= 0 or null, "
                                  f"got {residual!r}")


def _atomic_write_text(path: Path, text: str) -> None:
    """Write to a hidden temporary file in path's folder, fsync, then os.replace onto path (estimator/ does
    not import evaluation/, whose atomic.py does the same)."""
    tmp = path.parent / f".{path.name}.{uuid.uuid4().hex[:12]}.tmp"
    try:
        with open(tmp, "x", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
