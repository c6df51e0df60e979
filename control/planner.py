"""Mission sequencing: ground, take-off, hover, track, land, as one composite Trajectory.

A :class:`Mission` is a list of timed pieces (each with its own local clock from 0) labelled with a phase name in
{"ground", "takeoff", "hover", "track", "land"}; after the last piece the phase is "done" (at rest on the
floor). Build one with :class:`MissionBuilder`; pieces must join in position (checked).
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from control.flat import FlatOutput
from control.minsnap import (FlatSamples, Limits, PolynomialTrajectory, TrajectoryError, check_limits,
                             minimum_snap, plan, rest_output, trajectory_maxima)

PHASES = ("ground", "takeoff", "hover", "track", "land", "done")
_JOIN_TOL = 1e-6  # m


class Hold:
    """Constant setpoint p_w (3,) [m], yaw [rad] for ``duration`` [s]; all derivatives zero."""

    def __init__(self, p_w, yaw: float, duration: float) -> None:
        self.p_w = np.array(p_w, dtype=float)
        self.yaw = float(yaw)
        self.duration = float(duration)

    def sample(self, t: float) -> FlatOutput:
        return rest_output(self.p_w, self.yaw)

    def sample_many(self, ts) -> FlatSamples:
        ts = np.asarray(ts, dtype=float).reshape(-1)
        V = np.zeros((ts.size, 5, 4))
        V[:, 0, :3] = self.p_w
        V[:, 0, 3] = self.yaw
        return FlatSamples.from_table(ts, V)

    def end(self) -> tuple[np.ndarray, float]:
        return self.p_w, self.yaw


class StepSequence:
    """Raw setpoint jumps (no smoothing): positions[k] (K, 3) [m] and yaws[k] (K,) [rad] hold from times[k] [s]
    (times[0] == 0, increasing) until the next jump or ``duration``; derivatives are zero."""

    def __init__(self, times, positions, yaws, duration: float) -> None:
        self.times = np.asarray(times, dtype=float)
        self.positions = np.asarray(positions, dtype=float)
        self.yaws = np.asarray(yaws, dtype=float)
        K = self.times.size
        if self.positions.shape != (K, 3) or self.yaws.shape != (K,) or K == 0:
            raise TrajectoryError("StepSequence: need times (K,), positions (K, 3), yaws (K,), K >= 1")
        if not (np.all(np.isfinite(self.times)) and np.all(np.isfinite(self.positions))
                and np.all(np.isfinite(self.yaws)) and math.isfinite(duration)):
            raise TrajectoryError("StepSequence: non-finite values")
        if self.times[0] != 0.0 or np.any(np.diff(self.times) <= 0.0) or duration <= self.times[-1]:
            raise TrajectoryError(f"StepSequence: times must start at 0, increase, and end before duration "
                                  f"{duration}: {self.times}")
        self.duration = float(duration)
        self._t = self.times.tolist()

    def sample(self, t: float) -> FlatOutput:
        k = max(bisect.bisect_right(self._t, t) - 1, 0)
        return rest_output(self.positions[k], self.yaws[k])

    def sample_many(self, ts) -> FlatSamples:
        ts = np.asarray(ts, dtype=float).reshape(-1)
        k = np.clip(np.searchsorted(self.times, ts, side="right") - 1, 0, self.times.size - 1)
        V = np.zeros((ts.size, 5, 4))
        V[:, 0, :3] = self.positions[k]
        V[:, 0, 3] = self.yaws[k]
        return FlatSamples.from_table(ts, V)

    def end(self) -> tuple[np.ndarray, float]:
        return self.positions[-1], float(self.yaws[-1])


class Ramp:
    """Constant velocity v_w (3,) [m/s] from p0_w (3,) [m] for ``duration`` [s] (the touchdown)."""

    def __init__(self, p0_w, v_w, yaw: float, duration: float) -> None:
        self.p0_w, self.v_w = np.array(p0_w, dtype=float), np.array(v_w, dtype=float)
        self.yaw, self.duration = float(yaw), float(duration)

    def sample(self, t: float) -> FlatOutput:
        t = min(max(t, 0.0), self.duration)
        return FlatOutput(p_w=self.p0_w + self.v_w * t, v_w=self.v_w.copy(), yaw=self.yaw)

    def sample_many(self, ts) -> FlatSamples:
        ts = np.asarray(ts, dtype=float).reshape(-1)
        tc = np.clip(ts, 0.0, self.duration)
        V = np.zeros((ts.size, 5, 4))
        V[:, 0, :3] = self.p0_w + tc[:, None] * self.v_w
        V[:, 1, :3] = self.v_w
        V[:, 0, 3] = self.yaw
        return FlatSamples.from_table(ts, V)

    def end(self) -> tuple[np.ndarray, float]:
        return self.p0_w + self.v_w * self.duration, self.yaw


def _end_of(piece) -> tuple[np.ndarray, float]:
    if isinstance(piece, PolynomialTrajectory):
        o = piece.sample(piece.duration)
        return o.p_w, o.yaw
    return piece.end()


def _start_of(piece) -> tuple[np.ndarray, float]:
    o = piece.sample(0.0)
    return o.p_w, o.yaw


class Mission:
    """A composite trajectory (control.flat.Trajectory) with phases.

    ``pieces``: list of (phase, t_start [s], piece); ``phases``: list of (name, t_start, t_end) merging
    consecutive pieces of one phase; ``duration`` [s]; ``name``; ``metadata`` (dict, JSON-friendly).
    Before 0 the start is held, after ``duration`` the end at rest (phase "done").
    """

    def __init__(self, pieces: list[tuple[str, float, object]], name: str = "", metadata: Optional[dict] = None):
        if not pieces:
            raise TrajectoryError("a mission needs at least one piece")
        self.pieces = pieces
        self.name = name
        self.metadata = dict(metadata or {})
        self._starts = [p[1] for p in pieces]
        last = pieces[-1]
        self.duration = float(last[1] + last[2].duration)
        self._objs = [p[2] for p in pieces]
        self._names = [p[0] for p in pieces]
        self._start_state = _start_of(pieces[0][2])
        self._end_state = _end_of(last[2])
        phases: list[list] = []
        for name_, t0, obj in pieces:
            if phases and phases[-1][0] == name_:
                phases[-1][2] = t0 + obj.duration
            else:
                phases.append([name_, t0, t0 + obj.duration])
        self.phases = [tuple(p) for p in phases]

    def _index(self, t: float) -> int:
        return max(bisect.bisect_right(self._starts, t) - 1, 0)

    def sample(self, t: float) -> FlatOutput:
        """Desired flat output at mission time t [s]."""
        if t < 0.0:
            return rest_output(*self._start_state)
        if t > self.duration:
            return rest_output(*self._end_state)
        i = self._index(t)
        return self._objs[i].sample(t - self._starts[i])

    def sample_many(self, ts) -> FlatSamples:
        """Vectorised :meth:`sample`, ts (n,) [s]."""
        ts = np.asarray(ts, dtype=float).reshape(-1)
        tc = np.clip(ts, 0.0, self.duration)
        idx = np.clip(np.searchsorted(self._starts, tc, side="right") - 1, 0, len(self._objs) - 1)
        V = np.zeros((ts.size, 5, 4))
        for i in np.unique(idx):
            sel = idx == i
            s = self._objs[i].sample_many(tc[sel] - self._starts[i])
            V[sel, 0, :3], V[sel, 1, :3], V[sel, 2, :3], V[sel, 3, :3], V[sel, 4, :3] = \
                s.p_w, s.v_w, s.a_w, s.j_w, s.s_w
            V[sel, 0, 3], V[sel, 1, 3], V[sel, 2, 3] = s.yaw, s.yaw_rate, s.yaw_acc
        V[(ts < 0.0) | (ts > self.duration), 1:, :] = 0.0
        return FlatSamples.from_table(ts, V)

    def phase_at(self, t: float) -> str:
        """Phase name at time t [s]: one of PHASES ("ground" before 0, "done" after ``duration``)."""
        if t < 0.0:
            return self._names[0]
        if t > self.duration:
            return "done"
        return self._names[self._index(t)]

    def phase_window(self, name: str) -> tuple[float, float]:
        """(t_start, t_end) [s] spanning all pieces of phase ``name`` (e.g. "track" for the metrics)."""
        w = [(a, b) for n, a, b in self.phases if n == name]
        if not w:
            raise KeyError(f"mission {self.name!r} has no phase {name!r}")
        return w[0][0], w[-1][1]

    def polynomials(self, phases: Sequence[str] = PHASES) -> list[tuple[float, PolynomialTrajectory]]:
        """(t_start, PolynomialTrajectory) pieces within the given phases."""
        return [(t0, o) for n, t0, o in self.pieces if n in phases and isinstance(o, PolynomialTrajectory)]

    def maxima(self, phases: Sequence[str] = ("track",)) -> dict:
        """Exact speed [m/s], acc [m/s^2], tilt [rad] maxima over the polynomial pieces of the given phases
        (steps have none: zero derivatives; ramps add their constant speed)."""
        out = {"speed": 0.0, "acc": 0.0, "tilt": 0.0}
        for n, t0, o in self.pieces:
            if n not in phases:
                continue
            if isinstance(o, PolynomialTrajectory):
                m = trajectory_maxima(o)
                for k in out:
                    out[k] = max(out[k], m[k])
            elif isinstance(o, Ramp):
                out["speed"] = max(out["speed"], float(np.linalg.norm(o.v_w)))
        return out


@dataclass(frozen=True)
class MissionOptions:
    """How take-off and landing are flown.

    ground_z: NED z [m] of the vehicle's p_wb resting on the floor (0.0 = origin on the floor; set it to
    -(CoM height over the feet) to match the simulated body). takeoff_limits / land_limits: limits of the
    min-snap take-off and descent (default 0.5 m/s, 1.5 m/s^2, 15 deg). touchdown_speed [m/s] (0.25): constant
    descent speed over the last flare_height [m] (0.3) above the floor.
    """

    ground_z: float = 0.0
    takeoff_limits: Limits = field(default_factory=lambda: Limits(0.5, 1.5, math.radians(15.0)))
    land_limits: Limits = field(default_factory=lambda: Limits(0.5, 1.5, math.radians(15.0)))
    touchdown_speed: float = 0.25
    flare_height: float = 0.3


class MissionBuilder:
    """Append phases one after another, starting at rest at ``start_p_w`` (3,) [m] with ``start_yaw`` [rad]."""

    def __init__(self, start_p_w, start_yaw: float = 0.0, options: MissionOptions = MissionOptions()) -> None:
        p = np.asarray(start_p_w, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)) or not math.isfinite(start_yaw):
            raise TrajectoryError(f"start_p_w must be 3 finite values, got {start_p_w!r}")
        if not (options.touchdown_speed > 0 and options.flare_height > 0 and math.isfinite(options.ground_z)):
            raise TrajectoryError("MissionOptions: touchdown_speed and flare_height must be > 0")
        self.options = options
        self._pieces: list[tuple[str, float, object]] = []
        self._t = 0.0
        self._p = p.copy()
        self._yaw = float(start_yaw)

    @property
    def position(self) -> np.ndarray:
        """Where the mission is at its current end (3,) [m]."""
        return self._p.copy()

    @property
    def time(self) -> float:
        return self._t

    def _append(self, phase: str, piece) -> "MissionBuilder":
        if piece.duration <= 0.0 or not math.isfinite(piece.duration):
            raise TrajectoryError(f"{phase}: duration must be finite and > 0, got {piece.duration}")
        p0, _ = _start_of(piece)
        if np.linalg.norm(p0 - self._p) > _JOIN_TOL:
            raise TrajectoryError(f"{phase} piece starts at {p0} but the mission is at {self._p}")
        self._pieces.append((phase, self._t, piece))
        self._t += piece.duration
        p_end, yaw_end = _end_of(piece)
        self._p, self._yaw = np.array(p_end, dtype=float), float(yaw_end)
        return self

    def ground(self, duration: float) -> "MissionBuilder":
        """Wait on the floor (motors may spin up) for duration [s]."""
        return self._append("ground", Hold(self._p, self._yaw, duration))

    def hover(self, duration: float) -> "MissionBuilder":
        return self._append("hover", Hold(self._p, self._yaw, duration))

    def takeoff(self, altitude: float, duration: Optional[float] = None) -> "MissionBuilder":
        """Rest-to-rest min-snap climb to ``altitude`` [m above the floor] (z = -altitude); ``duration`` [s]
        default: the fastest within options.takeoff_limits (an explicit one must respect them too)."""
        if not (math.isfinite(altitude) and altitude > 0.0):
            raise TrajectoryError(f"takeoff altitude must be > 0 m, got {altitude}")
        target = np.array([self._p[0], self._p[1], -altitude])
        traj = self._vertical(target, self.options.takeoff_limits, duration)
        return self._append("takeoff", traj)

    def _vertical(self, target: np.ndarray, limits: Limits, duration: Optional[float], end_v=None):
        W = np.vstack((self._p, target))
        cons = None if end_v is None else {1: {1: end_v, 2: np.zeros(3), 3: np.zeros(3)}}
        if duration is None:
            return plan(W, limits, yaw=[self._yaw, self._yaw], constraints=cons)
        traj = minimum_snap(W, [duration], yaw=[self._yaw, self._yaw], constraints=cons)
        check_limits(traj, limits)
        return traj

    def track(self, piece) -> "MissionBuilder":
        """A PolynomialTrajectory or StepSequence (or Hold) starting where the mission is."""
        return self._append("track", piece)

    def land(self, duration: Optional[float] = None) -> "MissionBuilder":
        """Descend to options.flare_height above the floor (min-snap, arriving at touchdown_speed), then
        straight down at touchdown_speed to ground_z. ``duration`` [s] of the min-snap part (default fastest
        within options.land_limits)."""
        o = self.options
        z_flare = o.ground_z - o.flare_height
        if self._p[2] >= z_flare - 1e-3:
            raise TrajectoryError(f"land: must start above the flare height ({o.flare_height} m above the floor)")
        v_td = np.array([0.0, 0.0, o.touchdown_speed])
        target = np.array([self._p[0], self._p[1], z_flare])
        self._append("land", self._vertical(target, o.land_limits, duration, end_v=v_td))
        return self._append("land", Ramp(self._p, v_td, self._yaw, o.flare_height / o.touchdown_speed))

    def touchdown(self) -> "MissionBuilder":
        """Straight down at options.touchdown_speed to ground_z (from below the flare height, e.g. a failsafe
        close to the floor)."""
        o = self.options
        h = o.ground_z - self._p[2]
        if h <= 1e-3:
            raise TrajectoryError("touchdown: already on the floor")
        return self._append("land", Ramp(self._p, np.array([0.0, 0.0, o.touchdown_speed]), self._yaw,
                                         h / o.touchdown_speed))

    def land_from_here(self) -> bool:
        """Land straight below from wherever the mission is: the full landing above the flare height, touchdown
        speed below it, nothing on the floor. Returns whether a landing piece was added."""
        o = self.options
        if self._p[2] < o.ground_z - o.flare_height - 1e-2:
            self.land()
        elif self._p[2] < o.ground_z - 1e-2:
            self.touchdown()
        else:
            return False
        return True

    def build(self, name: str = "", metadata: Optional[dict] = None) -> Mission:
        return Mission(list(self._pieces), name, metadata)
