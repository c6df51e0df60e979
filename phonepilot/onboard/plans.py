"""What the onboard app flies: a Plan is a control/planner.py Mission started at a flight time t0 [s] (the sim
clock of the phone IMU), with what happens after its end and the times at which mission items are reached.

Plans: :func:`ground` (on the pad, motors off), :func:`takeoff` (min-snap climb, then hover), :func:`hover`,
:func:`land` (descent and touchdown, then on the floor), :func:`waypoints` (minimum-snap through the uploaded
items from the current hover), :func:`experiment` (the paper's step / figure8 / ces after a transit to its
first setpoint). All positions NED [m], yaw [rad].
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from bridge.codec import MAV
from bridge.mission import Waypoint
from control import trajectories
from control.minsnap import Limits, TrajectoryError, plan, rest_output
from control.planner import Hold, Mission, MissionBuilder, MissionOptions
from phonepilot.experiments import GROUND_Z

MIN_LEG_M = 0.05
"""Waypoints closer than this to the previous point are reached where they are (no segment) [m]."""


class PlanError(ValueError):
    """A plan that cannot be flown (says why: outside the fence, no feasible trajectory, ...)."""


@dataclass
class Plan:
    """mission started at t0 [s]; after its end the vehicle holds its end point in phase ``end_phase``
    ("hover" in the air, "done" on the floor). ``reached``: (flight time [s], seq) of mission items, in order;
    ``kind``: what it is ("ground", "takeoff", "hover", "mission", "land", "experiment")."""

    mission: Mission
    t0: float
    kind: str
    end_phase: str = "hover"
    reached: list[tuple[float, int]] = field(default_factory=list)

    @property
    def t_end(self) -> float:
        return self.t0 + self.mission.duration

    def sample(self, t: float):
        return self.mission.sample(t - self.t0)

    def phase_at(self, t: float) -> str:
        tau = t - self.t0
        if tau < 0.0:
            return "ground" if self.kind in ("ground", "takeoff") or self.mission.phase_at(0.0) == "takeoff" \
                else self.mission.phase_at(0.0)
        if tau > self.mission.duration:
            return self.end_phase
        return self.mission.phase_at(tau)

    def end_point(self) -> tuple[np.ndarray, float]:
        d = self.mission.sample(self.mission.duration)
        return np.asarray(d.p_w, float), float(d.yaw)


def _options(land_speed: float = 0.5) -> MissionOptions:
    o = MissionOptions(ground_z=GROUND_Z)
    return MissionOptions(ground_z=GROUND_Z, takeoff_limits=o.takeoff_limits,
                          land_limits=Limits(land_speed, o.land_limits.max_acc, o.land_limits.max_tilt))


def ground(t: float, p_w, yaw: float) -> Plan:
    """On the floor below p_w, motors off."""
    p = np.array([p_w[0], p_w[1], GROUND_Z], float)
    return Plan(Mission([("ground", 0.0, Hold(p, yaw, 1e-3))], "ground"), t, "ground", end_phase="done")


def hover(t: float, p_w, yaw: float) -> Plan:
    """Hold p_w (3,) with yaw."""
    return Plan(Mission([("hover", 0.0, Hold(np.asarray(p_w, float), yaw, 1e-3))], "hover"), t, "hover")


def takeoff(t: float, p_w, yaw: float, altitude_m: float) -> Plan:
    """From the floor below p_w: climb to altitude_m [m] above the floor, then hover."""
    b = MissionBuilder([p_w[0], p_w[1], GROUND_Z], yaw, _options())
    try:
        b.takeoff(altitude_m)
    except TrajectoryError as e:
        raise PlanError(f"take-off to {altitude_m} m: {e}") from None
    return Plan(b.build("takeoff"), t, "takeoff")


def land(t: float, p_w, yaw: float, land_speed: float = 0.5) -> Plan:
    """Straight down from p_w to the floor (min-snap to the flare height, then touchdown speed)."""
    b = MissionBuilder(np.asarray(p_w, float), yaw, _options(land_speed))
    if not b.land_from_here():
        b.hover(0.1)  # already on the floor
    return Plan(b.build("land"), t, "land", end_phase="done")


def _inside(samples: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    return bool(np.all(samples >= lo - 1e-6) and np.all(samples <= hi + 1e-6))


def _check_fence(mission: Mission, lo: np.ndarray, hi: np.ndarray, what: str) -> None:
    ts = np.linspace(0.0, mission.duration, max(50, int(mission.duration * 50)))
    P = mission.sample_many(ts).p_w
    if not _inside(P, lo, hi):
        i = int(np.argmax(np.any((P < lo - 1e-6) | (P > hi + 1e-6), axis=1)))
        raise PlanError(f"{what} leaves the flight box at ({P[i, 0]:.2f}, {P[i, 1]:.2f}, {P[i, 2]:.2f}) m "
                        f"(box {lo.round(2).tolist()} .. {hi.round(2).tolist()})")


def waypoints(t: float, p_w, yaw: float, items: Sequence[Waypoint], limits: Limits, fence_lo, fence_hi,
              on_ground: bool, takeoff_alt_m: float, land_speed: float = 0.5) -> Plan:
    """Fly ``items`` (NAV_WAYPOINT / NAV_TAKEOFF / NAV_LAND) from p_w: on the ground a take-off first (to the
    first item's altitude, else takeoff_alt_m); then minimum-snap through the waypoints (one rest-to-rest
    trajectory per leg, stopping only at items with hold_s > 0, where it holds); a NAV_LAND flies over its x, y
    (if given) and lands, ending the plan. NaN x / y: the previous point's. An item within MIN_LEG_M of the
    previous point is reached with it. Raises PlanError (leaves the fence, infeasible)."""
    lo, hi = np.asarray(fence_lo, float), np.asarray(fence_hi, float)
    hi_floor = np.array([hi[0], hi[1], GROUND_Z + 1e-3])
    items = list(items)
    if not items:
        raise PlanError("no mission items")
    b = MissionBuilder(np.array([p_w[0], p_w[1], GROUND_Z if on_ground else p_w[2]], float), yaw, _options(land_speed))
    if on_ground:
        first = items[0]
        alt = -float(first.p_w[2]) if first.command != MAV.MAV_CMD_NAV_LAND and math.isfinite(first.p_w[2]) \
            else takeoff_alt_m
        try:
            b.takeoff(alt)
        except TrajectoryError as e:
            raise PlanError(f"take-off to {alt} m: {e}") from None
    reached: list[tuple[float, int]] = []
    leg: list[tuple[np.ndarray, float, list[int]]] = []  # (point, yaw, seqs reached there) of the current leg
    at_start: list[int] = []  # seqs reached where the current leg starts
    state = {"yaw0": yaw}

    def flush() -> None:
        t_leg = b.time
        reached.extend((t_leg, s) for s in at_start)
        at_start.clear()
        if not leg:
            return
        W = np.vstack([b.position] + [q for q, _, _ in leg])
        Y = np.unwrap(np.array([state["yaw0"]] + [y for _, y, _ in leg]))
        try:
            traj = plan(W, limits, yaw=Y)
        except TrajectoryError as e:
            raise PlanError(f"no trajectory through items {[s for _, _, ss in leg for s in ss]}: {e}") from None
        knots = traj.knot_times
        b.track(traj)
        for k, (_, _, seqs) in enumerate(leg):
            reached.extend((t_leg + float(knots[k + 1]), s) for s in seqs)
        state["yaw0"] = float(Y[-1])
        leg.clear()

    prev, cur_yaw = b.position, yaw
    for it in items:
        q = np.where(np.isnan(np.asarray(it.p_w, float)), prev, np.asarray(it.p_w, float))
        if it.command == MAV.MAV_CMD_NAV_LAND:
            q[2] = prev[2]  # over the landing point at the current height, then down
        y = float(it.yaw_rad) if math.isfinite(it.yaw_rad) else cur_yaw
        seqs = [] if it.command == MAV.MAV_CMD_NAV_LAND else [it.seq]
        if float(np.linalg.norm(q - prev)) < MIN_LEG_M and abs(y - cur_yaw) < 1e-3:
            (leg[-1][2] if leg else at_start).extend(seqs)
        else:
            leg.append((q, y, seqs))
            prev, cur_yaw = q, y
        if it.command == MAV.MAV_CMD_NAV_LAND:
            flush()
            try:
                b.land()
            except TrajectoryError:
                b.touchdown()
            reached.append((b.time, it.seq))
            mission = b.build("mission")
            _check_fence(mission, lo, hi_floor, "the mission")
            return Plan(mission, t, "mission", end_phase="done", reached=reached)
        if it.hold_s > 0.0:
            flush()
            b.hover(float(it.hold_s))
    flush()
    if b.time <= 0.0:
        b.hover(0.1)
    mission = b.build("mission")
    _check_fence(mission, lo, hi_floor, "the mission")
    return Plan(mission, t, "mission", reached=sorted(reached, key=lambda r: r[0]))


EXPERIMENT_NAMES = ("step", "figure8", "ces")


def experiment(t: float, p_w, yaw: float, index: int, speed_m_s: float, fence_lo, fence_hi, on_ground: bool,
               transit_limits: Limits = Limits(0.5, 1.5, math.radians(15.0))) -> Plan:
    """The paper's experiment ``index`` (0 step, 1 figure8, 2 ces) at ``speed_m_s`` [m/s] (figure8, ces):
    a take-off (on the ground) to the experiment's first setpoint's altitude, a transit to it, then the
    experiment as control/trajectories.py flies it from the hover (it ends with a landing)."""
    name = EXPERIMENT_NAMES[index]
    o = _options()
    try:
        if name == "step":
            exp = trajectories.step(options=o, from_ground=False)
        elif name == "figure8":
            exp = trajectories.figure8(speed_m_s, options=o, from_ground=False)
        else:
            exp = trajectories.ces(options=o, max_speed=speed_m_s, from_ground=False)
    except TrajectoryError as e:
        raise PlanError(f"cannot plan the {name} experiment at {speed_m_s} m/s: {e}") from None
    d0 = exp.sample(0.0)
    p_start = np.asarray(d0.p_w, float)
    p = np.array([p_w[0], p_w[1], GROUND_Z if on_ground else p_w[2]], float)
    b = MissionBuilder(p, yaw, o)
    try:
        if on_ground:
            b.takeoff(-p_start[2])
        if float(np.linalg.norm(b.position - p_start)) >= 1e-3 or abs(yaw - d0.yaw) > 1e-3:
            W = np.vstack((b.position, p_start))
            if float(np.linalg.norm(W[1] - W[0])) < 1e-2:  # a yaw-only change: hold, then snap yaw
                b.hover(0.5)
                W[1] = W[0] + np.array([1e-2, 0.0, 0.0])
            b.track(plan(W, transit_limits, yaw=np.unwrap([yaw, d0.yaw])))
            b.hover(1.0)
    except TrajectoryError as e:
        raise PlanError(f"cannot reach the {name} experiment's start {p_start.round(2).tolist()}: {e}") from None
    pieces = list(b.build("transit").pieces) if b.time > 0.0 else []
    t_off = b.time
    for phase, t_start, piece in exp.pieces:
        pieces.append((phase, t_off + t_start, piece))
    mission = Mission(pieces, f"{exp.name}", dict(exp.metadata, transit_s=t_off))
    lo, hi = np.asarray(fence_lo, float), np.asarray(fence_hi, float)
    _check_fence(mission, lo, np.array([hi[0], hi[1], GROUND_Z + 1e-3]), f"the {name} experiment")
    return Plan(mission, t, "experiment", end_phase="done")


def rest_at(p_w, yaw: float):
    """The setpoint of a vehicle at rest at p_w (3,) with yaw."""
    return rest_output(np.asarray(p_w, float), yaw)
