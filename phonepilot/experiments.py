"""From a FlightConfig to the mission the phone flies (control/trajectories.py), with the metadata the
metrics need (absolute step times, the tracking window).

A displaced or turned pad (``pad_offset``, ``yaw0_deg``) keeps the experiment's path in the room: the vehicle
waits on its pad for the usual time, climbs straight up to the usual altitude over the usual time, then moves
(min-snap, within the take-off limits, turning to the mission's yaw at most 1 rad/s) to the experiment's hover
point, a "hover" phase; everything after is the experiment as before, later by that move's duration.

The bias sweep (``bias_sweep_deg``, ``bias_sweep_s``; off by default): right after the climb, at the hover point,
the vehicle turns on the spot by that angle and back (two "hover" pieces) before the experiment, which starts
that much later. Why one would: on the pad the estimators take roll and pitch from the accelerometer, so its
horizontal bias (0.05 m/s^2 on the phone IMU) becomes a tilt error of up to 0.3 deg (seed 0: 0.40 / 0.25 deg
roll / pitch = -b_y / g, b_x / g), and the experiments (small tilts, constant yaw) barely separate the two on
the rendered camera (the landmark camera's figure-8 does, by about 15 s). Turned, the bias turns with the body
and the tilt does not. Measured closed loop, rendered camera with anchored tracks and the mid-interval IMU
integration, smoother, seeds 0-2, 40 deg and 4 s each way (``phonepilot compare --suite paper --seeds 0,1,2
--pipelines smoother --camera render --bias-sweep 40``, against the same command without it): orientation RMS
at most 0.27 deg on every step and figure-8 flight (without: up to 0.57), worst position RMSE per axis 6.7 /
13.9 / 8.6 / 6.4 / 9.1 mm on the step and the figure-8 at 0.5 / 0.9 / 1.8 / 2.3 m/s (without: 14.0 / 10.9 /
8.1 / 10.2 / 6.6), mean ATE of those 15 flights 10.1 against 11.5 mm. The slow figure-8 of seed 0 is the
exception: ATE 22.8 against 15.4 mm, a horizontal scale error left after the turn's hover (the scale is weakly
observed at 0.27 m/s^2; on the landmark camera a batch on the data up to 33 s is as far off). On the ces stage
the turn loses the few landmarks: one of three seeds lands by the failsafe (too few tracks used for 4 s; two of
three before the mid-interval integration). A 90 deg turn loses every track in the lab too. (Before the
anchored tracks the turn cost position: step ATE 19.3 -> 31.1 mm.)
"""
from __future__ import annotations

import math

import numpy as np

from control import trajectories
from control.flat import FlatOutput
from control.minsnap import FlatSamples, TrajectoryError, allocate_times, check_limits, minimum_snap
from control.planner import Mission, MissionBuilder, MissionOptions
from phonepilot.config import ConfigError, FlightConfig
from sim.vehicle import FRAME_HALF_HEIGHT
from sim.world import flight_box

GROUND_Z = -FRAME_HALF_HEIGHT  # NED z of the body's centre resting on the floor
PAD_MARGIN = 0.3  # m: a pad keeps this far inside the room's flight box
MAX_YAW_RATE = 1.0  # rad/s: the peak yaw rate of the move from a turned pad
_PEAK_OVER_MEAN = 2.2  # a rest-to-rest min-snap piece's peak rate over its mean rate (35/16 = 2.19)


def build_mission(config: FlightConfig):
    options = MissionOptions(ground_z=GROUND_Z)
    try:
        if config.experiment == "step":
            mission = trajectories.step(options=options)
        elif config.experiment == "figure8":
            mission = trajectories.figure8(config.speed, options=options)
        else:
            mission = trajectories.ces(options=options, max_speed=config.speed)
    except TrajectoryError as e:
        raise ConfigError(f"cannot plan the {config.experiment} mission at {config.speed} m/s: {e}") from None
    if config.bias_sweep_deg > 0.0:
        mission = with_bias_sweep(mission, math.radians(config.bias_sweep_deg), config.bias_sweep_s)
    if tuple(config.pad_offset) != (0.0, 0.0) or config.yaw0_deg != 0.0:
        mission = from_pad(mission, config, options)
    t0, t1 = mission.phase_window("track")
    mission.metadata["track_start_s"] = t0
    mission.metadata["track_end_s"] = t1
    if config.experiment == "step":
        md = mission.metadata
        md["step_times_s"] = [t0 + s for s in md["step_times_in_track_s"]]
        md["step_axes"] = list(md["axes"])
        md["step_sizes_m"] = [-md["step_m"] if a == "z" else md["step_m"] for a in md["axes"]]
    return mission


class YawTurn:
    """A turn on the spot at p_w (3,) [m] from yaw0 to yaw1 [rad] over ``duration`` [s], rest to rest with the
    septic smoothstep s = 35 u^4 - 84 u^5 + 70 u^6 - 20 u^7, u = t / duration (zero rate, acceleration and
    jerk at both ends; peak rate 35/16 of the mean)."""

    _C = np.array([0, 0, 0, 0, 35, -84, 70, -20], float)  # s(u), coefficients of u^0 .. u^7

    def __init__(self, p_w, yaw0: float, yaw1: float, duration: float):
        self.p_w, self.yaw0, self.yaw1 = np.array(p_w, float), float(yaw0), float(yaw1)
        self.duration = float(duration)

    def _yaw(self, ts: np.ndarray) -> np.ndarray:
        """(3, n): yaw, yaw rate, yaw acceleration at times ts (n,) [s]."""
        T, dy = self.duration, self.yaw1 - self.yaw0
        u = np.clip(np.asarray(ts, float) / T, 0.0, 1.0)
        c = self._C
        d1 = np.polyder(c[::-1])
        d2 = np.polyder(d1)
        return np.vstack((self.yaw0 + dy * np.polyval(c[::-1], u), dy * np.polyval(d1, u) / T,
                          dy * np.polyval(d2, u) / T ** 2))

    def sample(self, t: float) -> FlatOutput:
        y, r, a = self._yaw(np.array([t]))[:, 0]
        return FlatOutput(p_w=self.p_w.copy(), yaw=float(y), yaw_rate=float(r), yaw_acc=float(a))

    def sample_many(self, ts) -> FlatSamples:
        ts = np.asarray(ts, dtype=float).reshape(-1)
        V = np.zeros((ts.size, 5, 4))
        V[:, 0, :3] = self.p_w
        V[:, :3, 3] = self._yaw(ts).T
        return FlatSamples.from_table(ts, V)

    def end(self) -> tuple[np.ndarray, float]:
        return self.p_w.copy(), self.yaw1


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _ground_and_takeoff(mission: Mission):
    """(ground piece, take-off start [s], take-off piece, the take-off's end sample) of a mission that starts
    with one ground and one take-off piece; ConfigError otherwise."""
    names = [p[0] for p in mission.pieces]
    if names[:2] != ["ground", "takeoff"] or names[2] == "takeoff":
        raise ConfigError(f"the {mission.name} mission does not start with one ground and one take-off piece")
    (_, _, ground), (_, t_to, takeoff) = mission.pieces[0], mission.pieces[1]
    return ground, t_to, takeoff, takeoff.sample(takeoff.duration)


def with_bias_sweep(mission: Mission, angle: float, leg_s: float) -> Mission:
    """The mission with a turn on the spot by ``angle`` [rad] and back (``leg_s`` [s] each) at the hover point
    right after its take-off; the rest of the mission follows, later by 2 leg_s."""
    pieces = mission.pieces
    _, t_to, takeoff, top = _ground_and_takeoff(mission)
    if _PEAK_OVER_MEAN * abs(angle) / leg_s > MAX_YAW_RATE:
        raise ConfigError(f"a bias sweep of {math.degrees(angle):g} deg in {leg_s:g} s turns faster than "
                          f"{MAX_YAW_RATE:g} rad/s at its peak: give bias_sweep_s >= "
                          f"{_PEAK_OVER_MEAN * abs(angle) / MAX_YAW_RATE:.1f}")
    y0 = float(top.yaw)
    t = t_to + takeoff.duration
    out = pieces[:2] + [("hover", t, YawTurn(top.p_w, y0, y0 + angle, leg_s)),
                        ("hover", t + leg_s, YawTurn(top.p_w, y0 + angle, y0, leg_s))]
    out += [(n, t0 + 2 * leg_s, p) for n, t0, p in pieces[2:]]
    md = dict(mission.metadata)
    md.update({"bias_sweep_deg": math.degrees(angle), "bias_sweep_s": 2 * leg_s})
    return Mission(out, mission.name, md)


def from_pad(mission: Mission, config: FlightConfig, options: MissionOptions) -> Mission:
    """The mission flown from the displaced / turned pad (see the module's docstring)."""
    pieces = mission.pieces
    ground, t_to, takeoff, top = _ground_and_takeoff(mission)
    home = ground.p_w
    pad = np.array([home[0] + config.pad_offset[0], home[1] + config.pad_offset[1], home[2]])
    lo, hi = flight_box(config.room)
    if np.any(pad[:2] < lo[:2] + PAD_MARGIN) or np.any(pad[:2] > hi[:2] - PAD_MARGIN):
        raise ConfigError(f"pad_offset {list(config.pad_offset)} puts the pad at ({pad[0]:.2f}, {pad[1]:.2f}) m, "
                          f"closer than {PAD_MARGIN} m to the edge of the {config.room} flight box "
                          f"x [{lo[0]:g}, {hi[0]:g}], y [{lo[1]:g}, {hi[1]:g}]")
    yaw_m = float(top.yaw)
    yaw0 = yaw_m - _wrap(yaw_m - math.radians(config.yaw0_deg))  # the pad's heading, within pi of the mission's
    b = MissionBuilder(pad, yaw0, options).ground(ground.duration).takeoff(-top.p_w[2], takeoff.duration)
    start = b.build().pieces
    above = b.position
    W = np.vstack((above, top.p_w))
    T = max(1.0, _PEAK_OVER_MEAN * abs(yaw_m - yaw0) / MAX_YAW_RATE)
    if np.linalg.norm(W[1] - W[0]) > 1e-3:
        T = max(T, float(np.sum(allocate_times(W, options.takeoff_limits))))
        move = minimum_snap(W, [T], yaw=[yaw0, yaw_m])
        check_limits(move, options.takeoff_limits)
    else:  # the pad is turned, not moved: turn on the spot
        move = YawTurn(top.p_w, yaw0, yaw_m, T)
    end = move.sample(move.duration)
    if np.linalg.norm(end.p_w - top.p_w) > 1e-6:
        raise ConfigError(f"the move from the pad ends at {end.p_w}, not at the hover point {top.p_w}")
    shift = t_to + takeoff.duration  # where the original hover begins, and the move does now
    out = start + [("hover", shift, move)]
    out += [(n, t0 + move.duration, p) for n, t0, p in pieces[2:]]
    md = dict(mission.metadata)
    md.update({"pad_w": pad.tolist(), "pad_yaw_deg": math.degrees(yaw0), "pad_move_s": move.duration})
    return Mission(out, mission.name, md)

