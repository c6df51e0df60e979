"""The paper's experiments (Sec. V) as missions: ``step``, ``figure8(max_speed)``, ``ces``.

World NED, origin on the floor centre, altitude h -> z = -h; yaw 0 faces +x (the textured wall / backdrop).
grasp_lab: 5 m (x) by 4 m (y) by 5 m tall, walls at x = +-2.5, y = +-2.0; every path keeps >= 0.5 m from them.
Each function returns a :class:`control.planner.Mission` whose ``metadata`` describes the experiment; metrics
should use ``mission.phase_window("track")`` (take-off and landing excluded).
"""
from __future__ import annotations

import functools
import math
from typing import Callable

import numpy as np

from control.minsnap import Limits, TrajectoryError, allocate_times, minimum_snap, plan, trajectory_maxima
from control.planner import Hold, Mission, MissionBuilder, MissionOptions, StepSequence

GRASP_LAB = {"x": (-2.5, 2.5), "y": (-2.0, 2.0), "height": 5.0}
WALL_MARGIN = 0.5  # m

# ---- step -----------------------------------------------------------------------------------------------------


def step(*, options: MissionOptions = MissionOptions(), start_xy=(-0.5, -0.5), altitude: float = 1.0,
         step_size: float = 1.0, from_ground: bool = True) -> Mission:
    """Fig. 6: hover at ``altitude`` [m] (1.0), then raw setpoint jumps of ``step_size`` [m] (1.0) up (-z), +x,
    +y at track times 3, 13, 23 s; the track phase ends at 33 s. Then hover 2 s and land.

    Mission: ground 2 s, take-off, hover 3 s, track (33 s), hover 2 s, land. from_ground=False starts in hover
    (3 s) at the first setpoint instead of on the floor.
    """
    x0, y0 = float(start_xy[0]), float(start_xy[1])
    p0 = np.array([x0, y0, -altitude])
    jumps = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -step_size], [step_size, 0.0, 0.0], [0.0, step_size, 0.0]])
    positions = p0 + np.cumsum(jumps, axis=0)
    _check_room(positions, "step")
    steps = StepSequence([0.0, 3.0, 13.0, 23.0], positions, np.zeros(4), 33.0)
    b = _start(options, p0, from_ground, altitude, takeoff_duration=None, ground_time=2.0)
    b.hover(3.0).track(steps).hover(2.0).land()
    return b.build("step", {
        "experiment": "step", "paper": "Sec. V-A, Fig. 6-7, Table I", "room": "grasp_lab",
        "altitude_m": altitude, "step_m": step_size, "axes": ["z", "x", "y"],
        "step_times_in_track_s": [3.0, 13.0, 23.0], "track_duration_s": 33.0,
        "setpoints_w": positions.tolist(), "from_ground": from_ground})


# ---- figure 8 ---------------------------------------------------------------------------------------------------

FIG8_CENTRE_XY = (0.0, 0.0)
FIG8_HALF_LENGTH_X = 1.8  # m: x = cx + 1.8 sin(phi)
FIG8_HALF_WIDTH_Y = 1.1  # m: y = cy + 1.1 sin(2 phi)
FIG8_ALTITUDES = (0.7, 1.2)  # m
FIG8_WAYPOINTS_PER_8 = 8
FIG8_LIMITS_ACC = 8.0  # m/s^2
FIG8_LIMITS_TILT = math.radians(35.0)
FIG8_MAX_SPEED = 3.0  # m/s, upper bound accepted


def figure8_waypoints() -> np.ndarray:
    """(21, 3) waypoints [m, NED] of the figure-8 path (see :func:`figure8`)."""
    n = FIG8_WAYPOINTS_PER_8
    phi = np.arange(0, 2 * n + n // 2 + 1) * (2.0 * math.pi / n)
    h1, h2 = FIG8_ALTITUDES
    k = np.arange(phi.size) - n  # the climb spans waypoints n .. n + n/2 (half an 8)
    h = h1 + (h2 - h1) * np.clip(k / (n // 2), 0.0, 1.0)
    return np.column_stack((FIG8_CENTRE_XY[0] + FIG8_HALF_LENGTH_X * np.sin(phi),
                            FIG8_CENTRE_XY[1] + FIG8_HALF_WIDTH_Y * np.sin(2.0 * phi), -h))


@functools.lru_cache(maxsize=1)
def _figure8_relative_times() -> tuple[float, ...]:
    """Fixed relative segment times (speed-balanced once); the path is therefore the same at every speed."""
    W = figure8_waypoints()
    rel = allocate_times(W, Limits(1.0, 100.0, math.radians(80.0)), exact_speed=True, balance_iters=15)
    return tuple((rel / rel.max()).tolist())


def figure8_track(max_speed: float):
    """The figure-8 PolynomialTrajectory alone, timed so that its exact peak speed equals max_speed [m/s]."""
    if not isinstance(max_speed, (int, float)) or not math.isfinite(max_speed) or not 0.0 < max_speed <= FIG8_MAX_SPEED:
        raise TrajectoryError(f"figure8 max_speed must be in (0, {FIG8_MAX_SPEED}] m/s, got {max_speed!r}")
    W = figure8_waypoints()
    limits = Limits(float(max_speed), FIG8_LIMITS_ACC, FIG8_LIMITS_TILT)
    times = allocate_times(W, limits, relative_times=_figure8_relative_times(), exact_speed=True)
    return minimum_snap(W, times), limits


def figure8(max_speed: float, *, options: MissionOptions = MissionOptions(), from_ground: bool = True) -> Mission:
    """The paper's figure-8 (Sec. V-B, Fig. 8-10), peak speed norm exactly ``max_speed`` in (0, 3] m/s.

    Geometry (fixed for every speed; only the timing scales): a lemniscate of Gerono centred at (0, 0),
    x = 1.8 sin(phi) (lobes along x, +-1.8 m, about +-1.82 m with the min-snap overshoot),
    y = 1.1 sin(2 phi) (+-1.1 m, about +-1.22 m), 8 waypoints per 8 (every 45 deg of phi), 20 segments:
    one 8 at 0.7 m altitude, half an 8 climbing linearly (per waypoint) to 1.2 m, one 8 at 1.2 m, stopping at
    rest at the centre. Peak tilt is about 30 deg at 2.3 m/s. Limits: acc 8 m/s^2, tilt 35 deg (raises
    TrajectoryError if the speed needs more).
    Mission: ground 3 s, take-off to 0.7 m over 4 s (3-7 s), hover to 10 s, track, hover 3 s, land.
    """
    track, limits = figure8_track(max_speed)
    p0 = track.sample(0.0).p_w
    b = _start(options, p0, from_ground, FIG8_ALTITUDES[0], takeoff_duration=4.0, ground_time=3.0)
    b.hover(3.0).track(track).hover(3.0).land()
    m = trajectory_maxima(track)
    return b.build(f"figure8_{max_speed:g}", {
        "experiment": "figure8", "paper": "Sec. V-B, Fig. 8-10, Tables II-III", "room": "grasp_lab",
        "max_speed_mps": float(max_speed), "centre_xy_m": list(FIG8_CENTRE_XY),
        "half_length_x_m": FIG8_HALF_LENGTH_X, "half_width_y_m": FIG8_HALF_WIDTH_Y,
        "altitudes_m": list(FIG8_ALTITUDES), "segments": track.n_segments,
        "track_duration_s": track.duration, "peak_speed_mps": m["speed"], "peak_acc_mps2": m["acc"],
        "peak_tilt_deg": math.degrees(m["tilt"]), "limits": {"max_acc": limits.max_acc,
                                                             "max_tilt_deg": math.degrees(limits.max_tilt)},
        "from_ground": from_ground})


# ---- CES ----------------------------------------------------------------------------------------------------

CES_BOX_MIN = np.array([-1.0, -1.5, -2.0])  # m, NED: 2 m deep (x), 3 m wide (y), 2 m tall
CES_BOX_MAX = np.array([1.0, 1.5, 0.0])
CES_MARGIN = 0.2  # m kept inside the box by the whole path
CES_PAUSE = 0.5  # s of hover between moves (part of the track phase)


def ces_waypoints() -> tuple[np.ndarray, np.ndarray]:
    """CES demo moves (waypoints (N, 3) [m], yaw (N,) [rad]): sway left-right, a vertical rectangle facing the
    backdrop, a dash toward it and back, a gentle yaw look-around; all at 0.7-1.5 m altitude. The vehicle stops
    at every waypoint: each move is its own rest-to-rest min-snap piece (a straight line), with a short pause.
    (Stops cannot sit inside one min-snap trajectory: rest + snap continuity over-constrain a 7th-order segment.)"""
    W = np.array([
        [0.0, 0.0, -1.0],
        [0.0, -1.0, -1.0], [0.0, 1.0, -1.0],          # sway
        [0.0, 1.0, -1.5], [0.0, -1.0, -1.5],          # vertical rectangle
        [0.0, -1.0, -0.7], [0.0, 0.0, -0.7],
        [0.6, 0.0, -1.0], [-0.5, 0.0, -1.0],          # dash toward the backdrop and back
        [0.0, 0.5, -1.2], [0.0, -0.5, -1.2],          # look-around with yaw
        [0.0, 0.0, -1.0],
    ])
    yaw = np.zeros(len(W))
    yaw[9], yaw[10] = 0.35, -0.35
    return W, yaw


def ces(*, options: MissionOptions = MissionOptions(), max_speed: float = 1.0, from_ground: bool = True) -> Mission:
    """CES 2015 demo (Sec. V): take-off to 1.0 m, hover, the moves of :func:`ces_waypoints` at peak speed
    ``max_speed`` [m/s] (1.0; limits acc 4 m/s^2, tilt 25 deg) inside a 3 x 2 x 2 m box (x in [-1, 1],
    y in [-1.5, 1.5], altitude 0-2 m) facing the backdrop at +x, hover, land."""
    W, yaw = ces_waypoints()
    limits = Limits(max_speed, 4.0, math.radians(25.0))
    moves = [plan(W[k:k + 2], limits, yaw=yaw[k:k + 2]) for k in range(len(W) - 1)]
    for mv in moves:
        S = mv.sample_many(np.linspace(0.0, mv.duration, 200))
        if np.any(S.p_w < CES_BOX_MIN + CES_MARGIN) or np.any(S.p_w > CES_BOX_MAX - CES_MARGIN):
            raise TrajectoryError("ces path leaves its box")  # a design error, caught by the tests
    b = _start(options, W[0], from_ground, 1.0, takeoff_duration=None, ground_time=2.0)
    b.hover(2.0)
    for k, mv in enumerate(moves):
        b.track(mv)
        if k < len(moves) - 1:
            b.track(Hold(mv.sample(mv.duration).p_w, yaw[k + 1], CES_PAUSE))
    b.hover(2.0).land()
    t0, t1 = b.build().phase_window("track")
    m = {k: max(trajectory_maxima(mv)[k] for mv in moves) for k in ("speed", "acc", "tilt")}
    return b.build("ces", {
        "experiment": "ces", "paper": "Sec. V (CES 2015 demonstrations)", "room": "ces_stage",
        "box_min_w": CES_BOX_MIN.tolist(), "box_max_w": CES_BOX_MAX.tolist(), "max_speed_mps": max_speed,
        "track_duration_s": t1 - t0, "moves": len(moves), "peak_speed_mps": m["speed"],
        "peak_tilt_deg": math.degrees(m["tilt"]),
        "from_ground": from_ground})


# ---- helpers ------------------------------------------------------------------------------------------------


def _start(options: MissionOptions, p_hover, from_ground: bool, altitude: float, takeoff_duration,
           ground_time: float) -> MissionBuilder:
    p_hover = np.asarray(p_hover, dtype=float)
    if not from_ground:
        return MissionBuilder(p_hover, 0.0, options)
    b = MissionBuilder([p_hover[0], p_hover[1], options.ground_z], 0.0, options)
    return b.ground(ground_time).takeoff(altitude, takeoff_duration)


def _check_room(P_w: np.ndarray, what: str) -> None:
    x, y = GRASP_LAB["x"], GRASP_LAB["y"]
    ok = (np.all(P_w[:, 0] >= x[0] + WALL_MARGIN) and np.all(P_w[:, 0] <= x[1] - WALL_MARGIN)
          and np.all(P_w[:, 1] >= y[0] + WALL_MARGIN) and np.all(P_w[:, 1] <= y[1] - WALL_MARGIN)
          and np.all(-P_w[:, 2] <= GRASP_LAB["height"] - WALL_MARGIN))
    if not ok:
        raise TrajectoryError(f"{what}: setpoints closer than {WALL_MARGIN} m to a wall")


EXPERIMENTS: dict[str, Callable[..., Mission]] = {"step": step, "figure8": figure8, "ces": ces}


def make(name: str, **kwargs) -> Mission:
    """Mission by experiment name ("step", "figure8" (needs max_speed=...), "ces")."""
    if name not in EXPERIMENTS:
        raise TrajectoryError(f"unknown experiment {name!r}; known: {sorted(EXPERIMENTS)}")
    return EXPERIMENTS[name](**kwargs)
