"""EuRoC ASL dataset folders: read IMU, images, calibration and ground truth, with clear errors on bad input.

Layout read (``path`` is the folder that holds ``mav0/``, or ``mav0`` itself)::

    mav0/cam0/data.csv                       #timestamp [ns],filename
    mav0/cam0/data/<timestamp_ns>.png        8-bit grayscale
    mav0/cam0/sensor.yaml                    intrinsics [fu, fv, cu, cv], distortion_coefficients [k1, k2, p1, p2],
                                             resolution [w, h], T_BS, rate_hz
    mav0/imu0/data.csv                       timestamp [ns], w_RS_S_x,y,z [rad/s], a_RS_S_x,y,z [m/s^2]
    mav0/imu0/sensor.yaml                    noise densities, random walks, T_BS, rate_hz
    mav0/state_groundtruth_estimate0/data.csv  (optional) timestamp, p_RS_R xyz, q_RS wxyz, v_RS_R xyz, b_w, b_a
    mav0/phonepilot.yaml                     (optional, written by phonepilot's exporter) world_frame: NED

Frames. EuRoC's convention: a sensor's ``T_BS`` maps points from the sensor frame S into the body frame B,
p_B = T_BS p_S, i.e. it is the sensor's pose in the body (our ``T_bc`` for the camera). EuRoC's body frame is the
IMU frame (imu0's T_BS is the identity); its ground truth is the body pose in a world R that is z-up (gravity -z).
This reader keeps the body frame as the dataset gives it: the estimator's body is the IMU sensor frame, whatever
its axes (FRD for our exports, the ADIS16448's axes for EuRoC); the estimator needs only a right-handed body and
finds gravity in it from the accelerometer while static. The world frame of the ground truth is reported in
``EurocDataset.world_frame``: ``"z_up"`` (EuRoC) or ``"ned"`` (a phonepilot export, marked by
``mav0/phonepilot.yaml``). Our estimator's world is NED (gravity +g e3): :meth:`EurocDataset.to_ned` (or
:func:`euroc_to_ned`) rotates a z-up ground truth by 180 degrees about x (x -> x, y -> -y, z -> -z), which makes
gravity +z and leaves the yaw origin where the dataset put it.

Checks. Required files missing, malformed CSV rows (too few/many fields, unparsable numbers), NaN or infinite
values, timestamps that do not strictly increase, images listed but absent, images whose size differs from
``resolution``, non-unit quaternions: each raises :class:`DatasetError` naming the file and the 1-based line.
Image sizes are checked eagerly for the first and last image when loading, and lazily for every image on read.

Times: ``t_ns`` int64 [ns] as stored (nothing lost) and ``t`` float64 [s] = t_ns * 1e-9.
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from estimator.types import ImuSample


class DatasetError(ValueError):
    """A dataset folder that cannot be read as given; the message names the file and, where it applies, the
    1-based line."""


# --------------------------------------------------------------------------------------------------------------
# a small YAML reader for the subset EuRoC's sensor.yaml files use
# --------------------------------------------------------------------------------------------------------------
def _strip_comment(line: str) -> str:
    """Drop a ``#`` comment that starts the line or follows whitespace (outside quotes)."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            return line[:i].rstrip()
    return line.rstrip()


def _scalar(text: str):
    s = text.strip()
    if s.startswith("!!"):  # an OpenCV tag such as !!opencv-matrix
        s = s.split(None, 1)[1] if " " in s else ""
    if len(s) >= 2 and s[0] == s[-1] and s[0] in "'\"":
        return s[1:-1]
    low = s.lower()
    if low in ("true", "yes"):
        return True
    if low in ("false", "no"):
        return False
    if low in ("null", "~", ""):
        return None
    try:
        return int(s)
    except ValueError:
        pass
    try:
        return float(s)
    except ValueError:
        return s


def _flow(text: str):
    """Parse a flow sequence ``[a, b, [c, d]]`` (or a scalar)."""
    s = text.strip()
    if not s.startswith("["):
        return _scalar(s)
    if not s.endswith("]"):
        raise ValueError(f"unterminated list {s!r}")
    body = s[1:-1]
    items, depth, start = [], 0, 0
    for i, ch in enumerate(body):
        if ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append(body[start:i])
            start = i + 1
    if body[start:].strip() or items:
        items.append(body[start:])
    if any(not x.strip() for x in items):
        raise ValueError(f"empty item in list {s!r}")
    return [_flow(x) for x in items]


def parse_simple_yaml(text: str, name: str = "<yaml>") -> dict:
    """Parse the YAML subset of EuRoC/Kalibr sensor files into a dict.

    Supported: ``%YAML`` directives and ``---``, comments, ``key: scalar``, ``key: [flow, list]`` (may span
    lines), nested mappings by indentation (``T_BS:`` with ``cols``/``rows``/``data``), ``- item`` block lists
    of scalars. Raises :class:`DatasetError` naming ``name`` and the line on anything else.
    """
    lines: list[tuple[int, int, str]] = []  # (line number, indent, content)
    raw = text.lstrip("\ufeff").splitlines()
    i = 0
    while i < len(raw):
        lineno, line = i + 1, _strip_comment(raw[i].replace("\t", "    "))
        i += 1
        if not line.strip() or line.lstrip().startswith("%") or line.strip() in ("---", "..."):
            continue
        # join a flow list spanning several lines
        while line.count("[") > line.count("]"):
            if i >= len(raw):
                raise DatasetError(f"{name} line {lineno}: unterminated '[' list")
            line = line + " " + _strip_comment(raw[i]).strip()
            i += 1
        lines.append((lineno, len(line) - len(line.lstrip(" ")), line.strip()))

    def block(k: int, indent: int):
        if k < len(lines) and lines[k][2].startswith("- "):
            out_l = []
            while k < len(lines) and lines[k][1] == indent and lines[k][2].startswith("- "):
                out_l.append(_flow_at(lines[k][2][2:], lines[k][0]))
                k += 1
            return out_l, k
        out: dict = {}
        while k < len(lines):
            lineno, ind, content = lines[k]
            if ind < indent:
                break
            if ind > indent:
                raise DatasetError(f"{name} line {lineno}: unexpected indentation")
            m = re.match(r"^([^:\[\]{}]+?)\s*:(?:\s+(.*))?$", content)
            if not m:
                raise DatasetError(f"{name} line {lineno}: expected 'key: value', got {content!r}")
            key, value = m.group(1).strip(), (m.group(2) or "").strip()
            if key in out:
                raise DatasetError(f"{name} line {lineno}: duplicate key {key!r}")
            k += 1
            if value and not value.startswith("!!"):
                out[key] = _flow_at(value, lineno)
            elif k < len(lines) and (lines[k][1] > indent or (lines[k][1] == indent
                                                              and lines[k][2].startswith("- "))):
                out[key], k = block(k, lines[k][1])
            else:
                out[key] = None
        return out, k

    def _flow_at(value: str, lineno: int):
        try:
            return _flow(value)
        except ValueError as e:
            raise DatasetError(f"{name} line {lineno}: {e}") from None

    result, k = block(0, lines[0][1] if lines else 0)
    if k != len(lines):
        raise DatasetError(f"{name} line {lines[k][0]}: unexpected indentation")
    return result if isinstance(result, dict) else {}


# --------------------------------------------------------------------------------------------------------------
# calibration
# --------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class CameraCalibration:
    """cam0/sensor.yaml. Pinhole with radial-tangential (OpenCV plumb-bob, 4 coefficient) distortion."""

    width: int
    """Image width [px]."""
    height: int
    """Image height [px]."""
    fx: float
    """Focal length fu [px]."""
    fy: float
    """Focal length fv [px]."""
    cx: float
    """Principal point cu [px]."""
    cy: float
    """Principal point cv [px]."""
    distortion: np.ndarray
    """(k1, k2, p1, p2), shape (4,)."""
    T_bc: np.ndarray
    """EuRoC T_BS (4, 4): the camera's pose in the body (IMU) frame, p_b = T_bc p_c."""
    rate_hz: float
    """Frame rate [Hz]."""
    distortion_model: str = "radial-tangential"
    camera_model: str = "pinhole"

    @property
    def K(self) -> np.ndarray:
        """Camera matrix (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def intrinsics(self) -> np.ndarray:
        """[fu, fv, cu, cv] (4,)."""
        return np.array([self.fx, self.fy, self.cx, self.cy])


@dataclass(frozen=True, eq=False)
class ImuCalibration:
    """imu0/sensor.yaml: continuous-time noise densities (Kalibr convention) and the IMU's pose in the body."""

    rate_hz: float
    """Sample rate [Hz]."""
    gyro_noise_density: float
    """[rad/s/sqrt(Hz)]."""
    gyro_random_walk: float
    """[rad/s^2/sqrt(Hz)]."""
    accel_noise_density: float
    """[m/s^2/sqrt(Hz)]."""
    accel_random_walk: float
    """[m/s^3/sqrt(Hz)]."""
    T_bi: np.ndarray
    """EuRoC T_BS (4, 4): the IMU's pose in the body frame (the identity in EuRoC and in our exports)."""


def _read_yaml(path: Path, rel: str) -> dict:
    if not path.is_file():
        raise DatasetError(f"{rel}: file missing")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{rel}: cannot read ({e})") from None
    return parse_simple_yaml(text, rel)


def _key(d: dict, key: str, rel: str, n: int | None = None) -> object:
    if key not in d:
        raise DatasetError(f"{rel}: key {key!r} missing")
    v = d[key]
    if n is not None:
        if not isinstance(v, list) or len(v) != n or not all(isinstance(x, (int, float)) and not isinstance(
                x, bool) and math.isfinite(x) for x in v):
            raise DatasetError(f"{rel}: {key!r} must be a list of {n} finite numbers, got {v!r}")
    elif not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
        raise DatasetError(f"{rel}: {key!r} must be a finite number >= 0, got {v!r}")
    return v


def _transform(d: dict, rel: str) -> np.ndarray:
    T = d.get("T_BS")
    if not isinstance(T, dict):
        raise DatasetError(f"{rel}: 'T_BS' block (cols, rows, data) missing")
    if T.get("rows") != 4 or T.get("cols") != 4:
        raise DatasetError(f"{rel}: T_BS must be 4 x 4, got rows={T.get('rows')!r} cols={T.get('cols')!r}")
    M = np.array(_key(T, "data", rel + " T_BS", 16), float).reshape(4, 4)
    R = M[:3, :3]
    if (np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-9 or np.abs(R.T @ R - np.eye(3)).max() > 1e-3
            or np.linalg.det(R) < 0):
        raise DatasetError(f"{rel}: T_BS is not a rigid transform (rotation not orthonormal or last row not "
                           f"[0 0 0 1])")
    return M


def read_camera_yaml(path: Path, rel: str = "mav0/cam0/sensor.yaml") -> CameraCalibration:
    """Parse cam0/sensor.yaml."""
    d = _read_yaml(path, rel)
    model = str(d.get("camera_model", "pinhole"))
    dist_model = str(d.get("distortion_model", "radial-tangential"))
    if model != "pinhole":
        raise DatasetError(f"{rel}: camera_model {model!r} not supported (pinhole only)")
    if dist_model not in ("radial-tangential", "radtan", "plumb_bob"):
        raise DatasetError(f"{rel}: distortion_model {dist_model!r} not supported (radial-tangential only)")
    fu, fv, cu, cv = _key(d, "intrinsics", rel, 4)
    w, h = _key(d, "resolution", rel, 2)
    if int(w) != w or int(h) != h or w < 1 or h < 1 or fu <= 0 or fv <= 0:
        raise DatasetError(f"{rel}: resolution must be positive integers and focal lengths > 0")
    dist = np.array(_key(d, "distortion_coefficients", rel, 4), float)
    rate = float(_key(d, "rate_hz", rel))
    if rate <= 0:
        raise DatasetError(f"{rel}: rate_hz must be > 0, got {rate}")
    return CameraCalibration(int(w), int(h), float(fu), float(fv), float(cu), float(cv), dist, _transform(d, rel),
                             rate, "radial-tangential", model)


def read_imu_yaml(path: Path, rel: str = "mav0/imu0/sensor.yaml") -> ImuCalibration:
    """Parse imu0/sensor.yaml."""
    d = _read_yaml(path, rel)
    if float(_key(d, "rate_hz", rel)) <= 0:
        raise DatasetError(f"{rel}: rate_hz must be > 0")
    return ImuCalibration(float(_key(d, "rate_hz", rel)), float(_key(d, "gyroscope_noise_density", rel)),
                          float(_key(d, "gyroscope_random_walk", rel)),
                          float(_key(d, "accelerometer_noise_density", rel)),
                          float(_key(d, "accelerometer_random_walk", rel)), _transform(d, rel))


# --------------------------------------------------------------------------------------------------------------
# CSV
# --------------------------------------------------------------------------------------------------------------
def _parse_int(s: str) -> int:
    s = s.strip()
    try:
        return int(s)
    except ValueError:
        v = float(s)  # a timestamp written as 1.4e18 or 123.0
        if not math.isfinite(v) or v != int(v):
            raise ValueError(s) from None
        return int(v)


def read_csv(path: Path, rel: str, n_fields: tuple[int, ...], string_last: bool = False
             ) -> tuple[np.ndarray, np.ndarray | list[str], np.ndarray]:
    """Read an EuRoC CSV: ``#`` header lines, then rows ``timestamp_ns, values...``.

    n_fields: accepted field counts per row (timestamp included); every row must have the first row's count.
    string_last: the last field is a string (cam0's file name) instead of a number.
    Returns (t_ns (N,) int64, values (N, n-1) float64 or a list of strings, line numbers (N,)).
    Raises DatasetError on a missing file, a malformed row, a non-finite value or a timestamp that does not
    strictly increase, naming the file and the 1-based line.
    """
    if not path.is_file():
        raise DatasetError(f"{rel}: file missing")
    t_ns: list[int] = []
    vals: list = []
    linenos: list[int] = []
    n_expected = None
    header_skipped = False
    try:
        fh = open(path, "r", newline="")
    except OSError as e:
        raise DatasetError(f"{rel}: cannot read ({e})") from None
    with fh:
        for lineno, line in enumerate(fh, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            fields = s.split(",")
            if not linenos and n_expected is None and not header_skipped and re.match(r"^[A-Za-z_]", s):
                header_skipped = True  # a header without the leading '#'
                continue
            n = len(fields)
            if n_expected is None:
                if n not in n_fields:
                    raise DatasetError(f"{rel} line {lineno}: {n} fields, expected "
                                       f"{' or '.join(map(str, n_fields))}")
                n_expected = n
            elif n != n_expected:
                raise DatasetError(f"{rel} line {lineno}: {n} fields, expected {n_expected} (as the rows above)")
            try:
                t = _parse_int(fields[0])
            except ValueError:
                raise DatasetError(f"{rel} line {lineno}: timestamp {fields[0].strip()!r} is not an integer "
                                   f"[ns]") from None
            if linenos and t <= t_ns[-1]:
                raise DatasetError(f"{rel} line {lineno}: timestamp {t} ns does not increase (previous "
                                   f"{t_ns[-1]} ns on line {linenos[-1]})")
            if string_last:
                name = fields[-1].strip()
                if not name:
                    raise DatasetError(f"{rel} line {lineno}: empty file name")
                vals.append(name)
            else:
                try:
                    row = [float(x) for x in fields[1:]]
                except ValueError:
                    raise DatasetError(f"{rel} line {lineno}: a field is not a number: {s!r}") from None
                if not all(math.isfinite(x) for x in row):
                    raise DatasetError(f"{rel} line {lineno}: NaN or infinite value: {s!r}")
                vals.append(row)
            t_ns.append(t)
            linenos.append(lineno)
    if not t_ns:
        raise DatasetError(f"{rel}: no data rows")
    t_arr = np.array(t_ns, dtype=np.int64)
    if string_last:
        return t_arr, vals, np.array(linenos)
    return t_arr, np.array(vals, dtype=np.float64).reshape(len(t_ns), -1), np.array(linenos)


# --------------------------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ImuData:
    """imu0/data.csv as arrays."""

    t_ns: np.ndarray
    """(N,) int64 [ns]."""
    t: np.ndarray
    """(N,) float64 [s]."""
    gyro_b: np.ndarray
    """(N, 3) angular rate w_RS_S [rad/s] in the IMU frame."""
    accel_b: np.ndarray
    """(N, 3) specific force a_RS_S [m/s^2] in the IMU frame."""

    def __len__(self) -> int:
        return len(self.t)

    def samples(self) -> list[ImuSample]:
        """The rows as :class:`ImuSample` (t [s], accel_b, gyro_b)."""
        return [ImuSample(float(t), a, g) for t, a, g in zip(self.t, self.accel_b, self.gyro_b)]


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """state_groundtruth_estimate0/data.csv: the body (IMU) pose in the dataset's world frame."""

    t_ns: np.ndarray
    """(N,) int64 [ns]."""
    t: np.ndarray
    """(N,) float64 [s]."""
    p_w: np.ndarray
    """(N, 3) position p_RS_R [m]."""
    q_wxyz: np.ndarray
    """(N, 4) orientation q_RS (body -> world), scalar first."""
    v_w: np.ndarray | None
    """(N, 3) velocity v_RS_R [m/s], or None when the file has pose columns only."""
    b_g: np.ndarray | None
    """(N, 3) gyro bias [rad/s], or None."""
    b_a: np.ndarray | None
    """(N, 3) accelerometer bias [m/s^2], or None."""

    def __len__(self) -> int:
        return len(self.t)


class ImageList:
    """cam0's images: timestamps and paths, read lazily; each read checks the size against the calibration."""

    def __init__(self, t_ns: np.ndarray, paths: list[Path], linenos: np.ndarray, width: int, height: int,
                 csv_rel: str = "mav0/cam0/data.csv"):
        self.t_ns = t_ns
        self.t = t_ns * 1e-9
        self.paths = paths
        self.linenos = linenos
        self.width, self.height = width, height
        self._csv_rel = csv_rel

    def __len__(self) -> int:
        return len(self.paths)

    def read(self, i: int) -> np.ndarray:
        """Image i as grayscale (H, W) uint8. Raises DatasetError if unreadable or not width x height."""
        import cv2  # local: reading the CSVs and calibration needs no OpenCV

        path = self.paths[i]
        where = f"{path.name} (listed on {self._csv_rel} line {int(self.linenos[i])})"
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DatasetError(f"image {where}: cannot be read")
        if img.dtype != np.uint8:
            raise DatasetError(f"image {where}: dtype {img.dtype}, expected 8-bit")
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
        if img.shape != (self.height, self.width):
            raise DatasetError(f"image {where}: size {img.shape[1]} x {img.shape[0]}, sensor.yaml resolution "
                               f"is {self.width} x {self.height}")
        return img

    def __iter__(self) -> Iterator[tuple[float, np.ndarray]]:
        """Yields (t [s], gray (H, W) uint8) in time order, reading each file on demand."""
        for i in range(len(self)):
            yield float(self.t[i]), self.read(i)


def quat_mul(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product q1 (x) q2 of wxyz quaternions, (4,) or (N, 4) each."""
    w1, x1, y1, z1 = np.moveaxis(np.asarray(q1, float), -1, 0)
    w2, x2, y2, z2 = np.moveaxis(np.asarray(q2, float), -1, 0)
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], axis=-1)


R_NED_ZUP = np.diag([1.0, -1.0, -1.0])
"""Rotation z-up world -> z-down world: 180 degrees about x (x -> x, y -> -y, z -> -z)."""
Q_NED_ZUP = np.array([0.0, 1.0, 0.0, 0.0])
"""The same rotation as a wxyz quaternion."""


def euroc_to_ned(p_w: np.ndarray, q_wxyz: np.ndarray, v_w: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A body trajectory in EuRoC's z-up world R -> the same in a z-down (NED-like) world W = R rotated 180 deg
    about x. p_w (N, 3) [m], q_wxyz (N, 4) body -> world, v_w (N, 3) [m/s] or None.

    p_W = R_WR p_R, v_W = R_WR v_R, q_WB = q_WR (x) q_RB. The body frame is unchanged; gravity becomes +g e3.
    North is the dataset's x axis (EuRoC's world has no geographic meaning).
    """
    p = np.asarray(p_w, float) @ R_NED_ZUP.T
    q = quat_mul(Q_NED_ZUP, q_wxyz)
    v = None if v_w is None else np.asarray(v_w, float) @ R_NED_ZUP.T
    return p, q, v


@dataclass(frozen=True, eq=False)
class EurocDataset:
    """A loaded EuRoC ASL folder (see the module docstring for frames and checks)."""

    root: Path
    """The mav0 folder."""
    cam: CameraCalibration
    imu_calib: ImuCalibration
    imu: ImuData
    images: ImageList
    groundtruth: GroundTruth | None
    """None when the folder has no state_groundtruth_estimate0/."""
    world_frame: str
    """'z_up' (EuRoC's convention) or 'ned' (a phonepilot export)."""

    def imu_samples(self) -> list[ImuSample]:
        """IMU rows as :class:`ImuSample`."""
        return self.imu.samples()

    def to_ned(self) -> "EurocDataset":
        """The same dataset with its ground truth in a NED world (see :func:`euroc_to_ned`); self if already."""
        if self.world_frame == "ned":
            return self
        gt = None
        if self.groundtruth is not None:
            g = self.groundtruth
            p, q, v = euroc_to_ned(g.p_w, g.q_wxyz, g.v_w)
            gt = GroundTruth(g.t_ns, g.t, p, q, v, g.b_g, g.b_a)
        return EurocDataset(self.root, self.cam, self.imu_calib, self.imu, self.images, gt, "ned")


IMU_CSV = "mav0/imu0/data.csv"
CAM_CSV = "mav0/cam0/data.csv"
GT_CSV = "mav0/state_groundtruth_estimate0/data.csv"


def _find_mav0(path: Path) -> Path:
    if not path.exists():
        raise DatasetError(f"{path}: dataset folder missing")
    if not path.is_dir():
        raise DatasetError(f"{path}: not a folder")
    if (path / "mav0").is_dir():
        return path / "mav0"
    if path.name == "mav0" or ((path / "cam0").is_dir() and (path / "imu0").is_dir()):
        return path
    raise DatasetError(f"{path}: no mav0/ folder (an EuRoC ASL dataset holds mav0/cam0, mav0/imu0)")


def _world_frame(mav0: Path) -> str:
    marker = mav0 / "phonepilot.yaml"
    if not marker.is_file():
        return "z_up"
    d = parse_simple_yaml(marker.read_text(), "mav0/phonepilot.yaml")
    wf = str(d.get("world_frame", "z_up")).lower()
    if wf not in ("ned", "z_up"):
        raise DatasetError(f"mav0/phonepilot.yaml: world_frame {wf!r} must be NED or z_up")
    return wf


def load_euroc(path: str | os.PathLike[str]) -> EurocDataset:
    """Load an EuRoC ASL folder (``path`` holds ``mav0/``, or is ``mav0``).

    Reads and checks every CSV and sensor.yaml eagerly, checks that every listed image exists, and reads the
    first and last image to check their size; the other images are read (and checked) lazily through
    ``dataset.images``. Raises :class:`DatasetError` naming the file and line on any bad input.
    """
    mav0 = _find_mav0(Path(path))
    for sub in ("cam0", "imu0"):
        if not (mav0 / sub).is_dir():
            raise DatasetError(f"mav0/{sub}: folder missing")
    cam = read_camera_yaml(mav0 / "cam0" / "sensor.yaml")
    imu_calib = read_imu_yaml(mav0 / "imu0" / "sensor.yaml")

    t_imu, v_imu, _ = read_csv(mav0 / "imu0" / "data.csv", IMU_CSV, (7,))
    imu = ImuData(t_imu, t_imu * 1e-9, v_imu[:, 0:3].copy(), v_imu[:, 3:6].copy())

    t_cam, names, lines = read_csv(mav0 / "cam0" / "data.csv", CAM_CSV, (2,), string_last=True)
    data_dir = mav0 / "cam0" / "data"
    if not data_dir.is_dir():
        raise DatasetError("mav0/cam0/data: image folder missing")
    present = set(os.listdir(data_dir))
    for name, ln in zip(names, lines):
        if name not in present:
            raise DatasetError(f"{CAM_CSV} line {ln}: image mav0/cam0/data/{name} missing")
    images = ImageList(t_cam, [data_dir / n for n in names], lines, cam.width, cam.height, CAM_CSV)
    images.read(0)
    images.read(len(images) - 1)

    gt = None
    if (mav0 / "state_groundtruth_estimate0").is_dir():
        t_gt, v_gt, lines_gt = read_csv(mav0 / "state_groundtruth_estimate0" / "data.csv", GT_CSV, (17, 8))
        q = v_gt[:, 3:7]
        bad = np.flatnonzero(np.abs(np.linalg.norm(q, axis=1) - 1.0) > 1e-2)
        if len(bad):
            raise DatasetError(f"{GT_CSV} line {lines_gt[bad[0]]}: quaternion norm "
                               f"{np.linalg.norm(q[bad[0]]):.4f} is not 1")
        full = v_gt.shape[1] == 16
        gt = GroundTruth(t_gt, t_gt * 1e-9, v_gt[:, 0:3].copy(), q.copy(),
                         v_gt[:, 7:10].copy() if full else None, v_gt[:, 10:13].copy() if full else None,
                         v_gt[:, 13:16].copy() if full else None)
    return EurocDataset(mav0, cam, imu_calib, imu, images, gt, _world_frame(mav0))
