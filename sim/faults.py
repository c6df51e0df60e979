"""Sensor and environment faults of a lockstep flight, scheduled in sim time and drawn from their own generator.

A fault is a small frozen dataclass of its parameters (SI units; windows are flight times [s]); a flight's
faults come as JSON-like dicts (``{"kind": "camera_blackout", "t_start": 12.0, "duration": 1.0}``), parsed and
validated by :func:`parse_faults`. :class:`FaultSchedule` applies them: camera faults transform the stream of
frames the phone receives, IMU faults the phone IMU's samples (the autopilot's own IMU is not faulted), wind
faults give the air's velocity that sim/vehicle.py turns into a force. Camera windows select frames by their
true capture time. Every fault draws from its own generator (spawned in list order from the schedule's), so
adding a fault changes no other fault's draws and no sensor's noise.

Kinds, their parameters [unit] (default) and ranges; **worst**: the documented worst setting, which the fault
matrix (tests/test_fault_matrix.py) flies from 15 s into the step experiment, and which the vehicle survives:
it completes the flight, or (camera_blackout, imu_dropout, frame_duplicate) a failsafe lands it (README:
Faults and failsafes, for what happens at each):

- camera_blackout: t_start [s], duration [s] in (0, 30] (the issue's range: 0.2-2), mode "none" or "black"
  ("none"). **Worst: 2.0 s, black.**
- frame_drop: t_start, duration, rate [-] in [0, 1] (0.5). **Worst: rate 0.7 for 10 s.**
- frame_duplicate: t_start, duration, rate (0.5), restamp (false). **Worst: rate 0.5, restamp, 10 s.**
- frame_reorder: t_start, duration, window [frames] in 2-10 (3). **Worst: window 5 for 10 s.**
- frame_time_error: t_start, duration, rate (0.2), max_error_s [s] in [0, 0.5] (0.05). **Worst: rate 0.3,
  0.1 s, for 10 s.**
- imu_spike: t_start, samples in 1-20 (1), accel_mps2 [m/s^2] in [0, 500] (50), gyro_radps [rad/s] in [0, 50]
  (5). **Worst: 5 samples of 100 m/s^2 and 20 rad/s.**
- imu_saturation: accel_range_g [g] in [1, 32] (4), gyro_range_dps [deg/s] in [100, 4000] (500), t_start (0),
  duration (null: to the end). **Worst: 2 g and 250 deg/s for the whole flight.**
- imu_dropout: t_start, duration in (0, 30]. **Worst: 2.0 s.**
- camera_imu_offset: offset_s [s] in [-0.2, 0.2], t_start (0). **Worst: +-0.05 s for the whole flight.**
- wind_gust: t_start, duration in (0, 60], speed_mps [m/s] in [0, 15], direction_deg [deg from north toward
  east] (null: random). **Worst: 5 m/s over 2 s.**

What they do:

- camera_blackout: no frame captured in the window reaches the phone (mode "none"), or each arrives black (a
  rendered image of zeros; a landmark frame without tracks).
- frame_drop / frame_duplicate: each frame in the window is lost / delivered twice with probability ``rate``;
  with ``restamp`` the copy replaces the next frame, carrying the next frame's stamp (a stalled camera buffer),
  and the next frame is lost.
- frame_reorder: frames of the window are held in consecutive groups of ``window`` and released in a random
  order (never the original one), each group when it is full or the window ends: later frames wait for it.
- frame_time_error: each frame of the window, with probability ``rate``, carries a stamp off by U(-e, e),
  e = ``max_error_s``.
- imu_spike: the first ``samples`` phone IMU samples from ``t_start`` get an additive impulse of accel_mps2
  and gyro_radps along fixed random unit directions (one per fault).
- imu_saturation: readings clipped per axis at +-accel_range_g * 9.80665 m/s^2 and +-gyro_range_dps (2 g and
  250 deg/s are an MPU-6500 class IMU's smallest full-scale ranges; phones typically run 8 g / 2000 deg/s).
- imu_dropout: samples in the window are lost (the phone gets none).
- camera_imu_offset: every frame stamp from ``t_start`` on is ``offset_s`` later than its capture (t_stamp =
  t_capture + offset: an uncalibrated camera-IMU time offset).
- wind_gust: a 1-cosine gust (0 -> speed_mps -> 0 over the window) of horizontal wind, added to the steady wind.

Order of application per frame: blackout, drop, duplicate, time error, offset, reorder; per IMU sample:
dropout, spike, saturation (the sensor's range clips a spike).
"""
from __future__ import annotations

import math
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from typing import ClassVar, Sequence

import numpy as np

from sim.imu import ImuSample

STANDARD_GRAVITY = 9.80665  # m/s^2: the g of an accelerometer's full-scale range
MAX_EVENTS = 20000  # per schedule: the events log stops growing there (counts go on)


class FaultError(ValueError):
    """A fault is invalid; the message names the fault's index and field."""


def _p(default=MISSING, *, lo=None, hi=None, unit="", kind=float, choices=None, optional=False, lo_open=False):
    """A fault parameter: its default, range [lo, hi] (lo excluded with lo_open), unit, type."""
    return field(default=default, metadata=dict(lo=lo, hi=hi, unit=unit, kind=kind, choices=choices,
                                                optional=optional, lo_open=lo_open))


def _t_start():
    return _p(lo=0.0, hi=1e5, unit="s")


@dataclass(frozen=True)
class CameraBlackout:
    """No frames (mode "none") or black frames (mode "black") for ``duration`` [s] from ``t_start`` [s]."""

    kind: ClassVar[str] = "camera_blackout"
    side: ClassVar[str] = "camera"
    t_start: float = _t_start()
    duration: float = _p(lo=0.0, hi=30.0, unit="s", lo_open=True)
    mode: str = _p("none", kind=str, choices=("none", "black"))


@dataclass(frozen=True)
class FrameDrop:
    """Each frame captured in the window is lost with probability ``rate``."""

    kind: ClassVar[str] = "frame_drop"
    side: ClassVar[str] = "camera"
    t_start: float = _t_start()
    duration: float = _p(lo=0.0, hi=1e5, unit="s", lo_open=True)
    rate: float = _p(0.5, lo=0.0, hi=1.0)


@dataclass(frozen=True)
class FrameDuplicate:
    """Each frame of the window is delivered twice with probability ``rate``; with ``restamp`` the copy
    replaces the next frame under that frame's stamp."""

    kind: ClassVar[str] = "frame_duplicate"
    side: ClassVar[str] = "camera"
    t_start: float = _t_start()
    duration: float = _p(lo=0.0, hi=1e5, unit="s", lo_open=True)
    rate: float = _p(0.5, lo=0.0, hi=1.0)
    restamp: bool = _p(False, kind=bool)


@dataclass(frozen=True)
class FrameReorder:
    """Frames of the window delivered in a random order within consecutive groups of ``window`` frames."""

    kind: ClassVar[str] = "frame_reorder"
    side: ClassVar[str] = "camera"
    t_start: float = _t_start()
    duration: float = _p(lo=0.0, hi=1e5, unit="s", lo_open=True)
    window: int = _p(3, lo=2, hi=10, unit="frames", kind=int)


@dataclass(frozen=True)
class FrameTimeError:
    """With probability ``rate`` a frame of the window carries a stamp off by U(-max_error_s, max_error_s)."""

    kind: ClassVar[str] = "frame_time_error"
    side: ClassVar[str] = "camera"
    t_start: float = _t_start()
    duration: float = _p(lo=0.0, hi=1e5, unit="s", lo_open=True)
    rate: float = _p(0.2, lo=0.0, hi=1.0)
    max_error_s: float = _p(0.05, lo=0.0, hi=0.5, unit="s")


@dataclass(frozen=True)
class CameraImuOffset:
    """Frame stamps ``offset_s`` [s] later than the capture (negative: earlier), from ``t_start`` on."""

    kind: ClassVar[str] = "camera_imu_offset"
    side: ClassVar[str] = "camera"
    offset_s: float = _p(lo=-0.2, hi=0.2, unit="s")
    t_start: float = _p(0.0, lo=0.0, hi=1e5, unit="s")


@dataclass(frozen=True)
class ImuSpike:
    """An additive impulse on ``samples`` consecutive phone IMU samples from ``t_start``."""

    kind: ClassVar[str] = "imu_spike"
    side: ClassVar[str] = "imu"
    t_start: float = _t_start()
    samples: int = _p(1, lo=1, hi=20, unit="samples", kind=int)
    accel_mps2: float = _p(50.0, lo=0.0, hi=500.0, unit="m/s^2")
    gyro_radps: float = _p(5.0, lo=0.0, hi=50.0, unit="rad/s")


@dataclass(frozen=True)
class ImuSaturation:
    """Readings clipped per axis at +-accel_range_g [g] and +-gyro_range_dps [deg/s] (duration None: to the
    end of the flight)."""

    kind: ClassVar[str] = "imu_saturation"
    side: ClassVar[str] = "imu"
    accel_range_g: float = _p(4.0, lo=1.0, hi=32.0, unit="g")
    gyro_range_dps: float = _p(500.0, lo=100.0, hi=4000.0, unit="deg/s")
    t_start: float = _p(0.0, lo=0.0, hi=1e5, unit="s")
    duration: float | None = _p(None, lo=0.0, hi=1e5, unit="s", optional=True, lo_open=True)


@dataclass(frozen=True)
class ImuDropout:
    """No phone IMU samples for ``duration`` [s] from ``t_start``."""

    kind: ClassVar[str] = "imu_dropout"
    side: ClassVar[str] = "imu"
    t_start: float = _t_start()
    duration: float = _p(lo=0.0, hi=30.0, unit="s", lo_open=True)


@dataclass(frozen=True)
class WindGust:
    """A 1-cosine gust of horizontal wind peaking at ``speed_mps`` [m/s] mid-window, blowing toward
    ``direction_deg`` [deg, from north (x) toward east (y)]; None: a random direction."""

    kind: ClassVar[str] = "wind_gust"
    side: ClassVar[str] = "wind"
    t_start: float = _t_start()
    duration: float = _p(lo=0.0, hi=60.0, unit="s", lo_open=True)
    speed_mps: float = _p(lo=0.0, hi=15.0, unit="m/s")
    direction_deg: float | None = _p(None, lo=-360.0, hi=360.0, unit="deg", optional=True)


KINDS: dict[str, type] = {c.kind: c for c in (CameraBlackout, FrameDrop, FrameDuplicate, FrameReorder,
                                              FrameTimeError, ImuSpike, ImuSaturation, ImuDropout,
                                              CameraImuOffset, WindGust)}
Fault = (CameraBlackout | FrameDrop | FrameDuplicate | FrameReorder | FrameTimeError | ImuSpike | ImuSaturation
         | ImuDropout | CameraImuOffset | WindGust)

_WORST: dict[str, dict] = {
    "camera_blackout": {"duration": 2.0, "mode": "black"},
    "frame_drop": {"duration": 10.0, "rate": 0.7},
    "frame_duplicate": {"duration": 10.0, "rate": 0.5, "restamp": True},
    "frame_reorder": {"duration": 10.0, "window": 5},
    "frame_time_error": {"duration": 10.0, "rate": 0.3, "max_error_s": 0.1},
    "imu_spike": {"samples": 5, "accel_mps2": 100.0, "gyro_radps": 20.0},
    "imu_saturation": {"accel_range_g": 2.0, "gyro_range_dps": 250.0, "t_start": 0.0, "duration": None},
    "imu_dropout": {"duration": 2.0},
    "camera_imu_offset": {"offset_s": 0.05, "t_start": 0.0},
    "wind_gust": {"duration": 2.0, "speed_mps": 5.0},
}
"""Each kind's documented worst setting (the list above), without its start time."""


def worst_setting(kind: str, t_start: float = 15.0) -> dict:
    """The documented worst fault dict of ``kind``, starting at ``t_start`` [s] where the kind has a start
    (15 s: inside the tracking phase of every experiment); imu_saturation and camera_imu_offset last the whole
    flight."""
    if kind not in KINDS:
        raise FaultError(f"unknown fault kind {kind!r}; choose one of {', '.join(KINDS)}")
    d = {"kind": kind, **_WORST[kind]}
    if kind not in ("imu_saturation", "camera_imu_offset"):
        d = {"kind": kind, "t_start": float(t_start), **_WORST[kind]}
    return d


PRESETS: dict[str, list[dict]] = {"none": [], **{k: [worst_setting(k)] for k in KINDS}}
"""``phonepilot fly --faults NAME``: "none", or a kind's name for its worst setting at 15 s."""


def _check(cls, name: str, meta: dict, v, where: str):
    unit = f" [{meta['unit']}]" if meta["unit"] else ""
    if v is None:
        if meta["optional"]:
            return None
        raise FaultError(f"{where}.{name}: must not be null")
    k = meta["kind"]
    if k is bool:
        if not isinstance(v, bool):
            raise FaultError(f"{where}.{name}: must be true or false, got {v!r}")
        return v
    if k is str:
        if v not in meta["choices"]:
            raise FaultError(f"{where}.{name}: must be one of {', '.join(meta['choices'])}, got {v!r}")
        return v
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise FaultError(f"{where}.{name}: must be a finite number{unit}, got {v!r}")
    if k is int:
        if isinstance(v, float) and not v.is_integer():
            raise FaultError(f"{where}.{name}: must be a whole number{unit}, got {v!r}")
        v = int(v)
    else:
        v = float(v)
    lo, hi = meta["lo"], meta["hi"]
    if (lo is not None and (v < lo or (meta["lo_open"] and v == lo))) or (hi is not None and v > hi):
        lb = "(" if meta["lo_open"] else "["
        raise FaultError(f"{where}.{name}: must be in {lb}{lo:g}, {hi:g}]{unit}, got {v!r}")
    return v


def parse_fault(d, index: int = 0) -> Fault:
    """One fault from its dict (``kind`` plus the kind's parameters); FaultError names ``faults[index]`` and the
    field on bad input."""
    where = f"faults[{index}]"
    if not isinstance(d, dict):
        raise FaultError(f"{where}: must be an object with a 'kind', got {type(d).__name__}")
    kind = d.get("kind")
    if kind not in KINDS:
        raise FaultError(f"{where}.kind: unknown fault kind {kind!r}; choose one of {', '.join(KINDS)}")
    cls = KINDS[kind]
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(d) - set(known) - {"kind"})
    if unknown:
        raise FaultError(f"{where}: unknown field(s) {unknown} for {kind}; known: {sorted(known)}")
    kw = {}
    for name, f in known.items():
        if name not in d:
            if f.default is MISSING:
                raise FaultError(f"{where}.{name}: required for {kind}")
            continue
        kw[name] = _check(cls, name, f.metadata, d[name], where)
    return cls(**kw)


def parse_faults(dicts: Sequence) -> tuple[Fault, ...]:
    """Every fault of a flight (a list of dicts) -> fault objects, validated."""
    if isinstance(dicts, (str, bytes, dict)) or not isinstance(dicts, (list, tuple)):
        raise FaultError(f"faults must be a list of fault objects, got {type(dicts).__name__}")
    return tuple(parse_fault(d, i) for i, d in enumerate(dicts))


def fault_dict(f: Fault) -> dict:
    """The fault as its full dict (every parameter, defaults filled in): parse_fault(fault_dict(f)) == f."""
    return {"kind": f.kind, **asdict(f)}


def _end(f) -> float:
    d = getattr(f, "duration", None)
    return math.inf if d is None else f.t_start + d


def _inside(f, t: float) -> bool:
    return f.t_start - 1e-9 <= t < _end(f) - 1e-9


def blank_frame(frame):
    """The frame as a blacked-out camera delivers it: a black image, or a landmark frame without tracks."""
    if getattr(frame, "gray", None) is not None:
        rgb = getattr(frame, "rgb", None)
        return replace(frame, gray=np.zeros_like(frame.gray), rgb=None if rgb is None else np.zeros_like(rgb))
    kw = {"track_ids": np.zeros(0, np.int64), "uv": np.zeros((0, 2))}
    if hasattr(frame, "landmark_index"):
        kw["landmark_index"] = np.zeros(0, np.int64)
    if getattr(frame, "descriptors", None) is not None:
        kw["descriptors"] = np.zeros((0,) + frame.descriptors.shape[1:], frame.descriptors.dtype)
    return replace(frame, **kw)


def restamped(frame, t: float):
    """The frame with its stamp t_capture set to t [s]."""
    return replace(frame, t_capture=float(t))


_CAMERA_ORDER = ("camera_blackout", "frame_drop", "frame_duplicate", "frame_time_error", "camera_imu_offset",
                 "frame_reorder")
_IMU_ORDER = ("imu_dropout", "imu_spike", "imu_saturation")


class FaultSchedule:
    """Applies a flight's faults. ``frames(t, frames)`` at every control step (also with no frames: a reorder
    group is released when its window ends), ``imu(sample)`` for every phone IMU sample, ``wind_w(t)`` at every
    physics step when ``has_wind``. ``applied()`` and ``events`` record what each fault did, with sim times.

    rng: the schedule's generator (each fault gets its own child, in list order); steady_wind_w (3,) [m/s]: a
    constant wind added to the gusts (None: none)."""

    def __init__(self, faults: Sequence[Fault] = (), rng: np.random.Generator | None = None,
                 steady_wind_w: np.ndarray | None = None):
        self.faults = tuple(faults)
        rng = rng if rng is not None else np.random.default_rng(0)
        self._rngs = rng.spawn(len(self.faults)) if self.faults else []
        self._records = [{"count": 0, "first_s": None, "last_s": None} for _ in self.faults]
        self.events: list[dict] = []
        order = {k: i for i, k in enumerate(_CAMERA_ORDER + _IMU_ORDER)}
        idx = sorted(range(len(self.faults)), key=lambda i: (order.get(self.faults[i].kind, 99), i))
        self._camera = [i for i in idx if self.faults[i].side == "camera"]
        self._imu = [i for i in idx if self.faults[i].side == "imu"]
        self._gusts = [i for i in range(len(self.faults)) if self.faults[i].side == "wind"]
        self._state: dict[int, dict] = {}
        for i, f in enumerate(self.faults):  # per-fault constants, drawn once from the fault's own generator
            r = self._rngs[i]
            if f.kind == "imu_spike":
                a, g = r.normal(size=3), r.normal(size=3)
                self._state[i] = {"left": f.samples, "u_a": a / np.linalg.norm(a), "u_g": g / np.linalg.norm(g)}
            elif f.kind == "wind_gust":
                az = math.radians(f.direction_deg) if f.direction_deg is not None else r.uniform(-math.pi, math.pi)
                self._state[i] = {"u": np.array([math.cos(az), math.sin(az), 0.0]), "peak": 0.0}
            elif f.kind == "frame_duplicate":
                self._state[i] = {"stale": None}
            elif f.kind == "frame_reorder":
                self._state[i] = {"held": []}
        self.steady_wind_w = None if steady_wind_w is None else np.asarray(steady_wind_w, float)

    # ------------------------------------------------------------------ what there is
    def __bool__(self) -> bool:
        return bool(self.faults) or self.has_wind

    @property
    def has_camera(self) -> bool:
        return bool(self._camera)

    @property
    def has_imu(self) -> bool:
        return bool(self._imu)

    @property
    def has_wind(self) -> bool:
        return bool(self._gusts) or (self.steady_wind_w is not None and bool(np.any(self.steady_wind_w)))

    def _record(self, i: int, t: float, action: str, n: int = 1, **extra) -> None:
        r = self._records[i]
        r["count"] += n
        if r["first_s"] is None:
            r["first_s"] = float(t)
        r["last_s"] = float(t)
        if action and len(self.events) < MAX_EVENTS:
            self.events.append({"t_s": round(float(t), 6), "index": i, "kind": self.faults[i].kind,
                                "action": action, **extra})

    # ------------------------------------------------------------------ camera
    def frames(self, t: float, frames: list) -> list:
        """The frames the phone gets at control time t [s] from those the camera delivered (in order)."""
        if not self._camera:
            return frames
        items = [(float(f.t_capture), f) for f in frames]  # (true capture time, frame as it is now)
        for i in self._camera:
            items = getattr(self, "_" + self.faults[i].kind)(i, t, items)
        return [f for _, f in items]

    def _camera_blackout(self, i, t, items):
        f, out = self.faults[i], []
        for tc, fr in items:
            if not _inside(f, tc):
                out.append((tc, fr))
                continue
            self._record(i, t, "lost" if f.mode == "none" else "black", frame_t_s=tc)
            if f.mode == "black":
                out.append((tc, blank_frame(fr)))
        return out

    def _frame_drop(self, i, t, items):
        f, out = self.faults[i], []
        for tc, fr in items:
            if _inside(f, tc) and self._rngs[i].random() < f.rate:
                self._record(i, t, "dropped", frame_t_s=tc)
            else:
                out.append((tc, fr))
        return out

    def _frame_duplicate(self, i, t, items):
        f, st, out = self.faults[i], self._state[i], []
        for tc, fr in items:
            if st["stale"] is not None:  # a stalled buffer: the last frame again, under this frame's stamp
                out.append((tc, restamped(st["stale"], fr.t_capture)))
                st["stale"] = None
                self._record(i, t, "replaced by the previous frame", frame_t_s=tc)
                continue
            out.append((tc, fr))
            if _inside(f, tc) and self._rngs[i].random() < f.rate:
                if f.restamp:
                    st["stale"] = fr
                else:
                    out.append((tc, fr))
                    self._record(i, t, "duplicated", frame_t_s=tc)
        return out

    def _frame_time_error(self, i, t, items):
        f, out = self.faults[i], []
        for tc, fr in items:
            if _inside(f, tc) and self._rngs[i].random() < f.rate:
                e = float(self._rngs[i].uniform(-f.max_error_s, f.max_error_s))
                fr = restamped(fr, fr.t_capture + e)
                self._record(i, t, "stamp error", frame_t_s=tc, error_s=round(e, 6))
            out.append((tc, fr))
        return out

    def _camera_imu_offset(self, i, t, items):
        f, out = self.faults[i], []
        for tc, fr in items:
            if tc >= f.t_start - 1e-9:
                fr = restamped(fr, fr.t_capture + f.offset_s)
                self._record(i, t, "")  # every frame: counted, not listed
            out.append((tc, fr))
        return out

    def _frame_reorder(self, i, t, items):
        f, held, out = self.faults[i], self._state[i]["held"], []

        def release():
            if not held:
                return
            n = len(held)
            perm = self._rngs[i].permutation(n)
            if n > 1 and np.all(perm == np.arange(n)):  # never the original order
                perm[[0, 1]] = perm[[1, 0]]
            out.extend(held[k] for k in perm)
            self._record(i, t, "reordered", n=n, frame_t_s=[round(held[k][0], 6) for k in perm])
            held.clear()

        for tc, fr in items:
            if _inside(f, tc):
                held.append((tc, fr))
                if len(held) >= f.window:
                    release()
            else:
                release()
                out.append((tc, fr))
        if held and t >= _end(f) + 0.1:  # the window is over: no more frames join the group
            release()
        return out

    # ------------------------------------------------------------------ IMU
    def imu(self, s: ImuSample) -> ImuSample | None:
        """The phone IMU sample as the phone gets it (None: lost)."""
        if not self._imu:
            return s
        a, g = np.array(s.accel_b, float), np.array(s.gyro_b, float)
        for i in self._imu:
            f = self.faults[i]
            if f.kind == "imu_dropout":
                if _inside(f, s.t):
                    self._record(i, s.t, "lost")
                    return None
            elif f.kind == "imu_spike":
                st = self._state[i]
                if st["left"] > 0 and s.t >= f.t_start - 1e-9:
                    st["left"] -= 1
                    a = a + f.accel_mps2 * st["u_a"]
                    g = g + f.gyro_radps * st["u_g"]
                    self._record(i, s.t, "spike")
            elif _inside(f, s.t):  # saturation
                ra, rg = f.accel_range_g * STANDARD_GRAVITY, math.radians(f.gyro_range_dps)
                a2, g2 = np.clip(a, -ra, ra), np.clip(g, -rg, rg)
                if np.any(a2 != a) or np.any(g2 != g):
                    self._record(i, s.t, "clipped")
                a, g = a2, g2
        return ImuSample(s.t, a, g)

    # ------------------------------------------------------------------ wind
    def wind_w(self, t: float) -> np.ndarray:
        """The air's velocity (3,) [m/s] NED at time t [s]: the steady wind plus the gusts."""
        w = np.zeros(3) if self.steady_wind_w is None else self.steady_wind_w.copy()
        for i in self._gusts:
            f = self.faults[i]
            if _inside(f, t):
                s = 0.5 * f.speed_mps * (1.0 - math.cos(2.0 * math.pi * (t - f.t_start) / f.duration))
                w += s * self._state[i]["u"]
                st = self._state[i]
                st["peak"] = max(st["peak"], s)
                self._record(i, t, "")
        return w

    # ------------------------------------------------------------------ records
    def applied(self) -> list[dict]:
        """Per fault: its full parameters, then count (frames / IMU samples it changed; wind: physics steps),
        first_s and last_s (sim times of its first and last action, None if it never acted); gusts add their
        direction and the peak speed reached."""
        out = []
        for i, f in enumerate(self.faults):
            d = {"index": i, **fault_dict(f), **self._records[i]}
            if f.kind == "wind_gust":
                u = self._state[i]["u"]
                d["direction_applied_deg"] = math.degrees(math.atan2(u[1], u[0]))
                d["peak_speed_reached_mps"] = self._state[i]["peak"]
            out.append(d)
        return out
