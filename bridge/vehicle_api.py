"""The vehicle behind the GCS server: what the onboard app implements, and the data it hands over.

The server (bridge/gcs_server.py) calls these methods from its ``step`` on the app's loop thread; each must
return at once (start the action, do not wait for it to finish) with a CommandResult, which becomes the
COMMAND_ACK. Long actions (take-off, landing, missions) then show up in the telemetry. A command whose answer
takes work that must not stall the loop (a flight plan) returns a CommandResult with a ``pending``
PendingResult: the server withholds the COMMAND_ACK until the vehicle sets its ``result`` (not an ACK with
MAV_RESULT_IN_PROGRESS first: MAVSDK's Action plugin takes that for the final answer).

The phonepilot experiment command (not in MAVLink's common set; MAV_CMD_USER_1 = 31010, in the user range):
  param1 = experiment index (0 step, 1 figure8, 2 ces); param2 = maximum speed [m/s] (figure8's 0.5, 0.9, 1.8,
  2.3; NaN or 0: the experiment's default; at most MAX_EXPERIMENT_SPEED); other params unused. The server checks
  the index and the speed and calls ``Vehicle.run_experiment``; answered like any command.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Protocol, Sequence

import numpy as np

from bridge.codec import MAV
from bridge.mission import GeoHome, Waypoint, WaypointCheck
from bridge.modes import FlightMode

MAV_CMD_PHONEPILOT_EXPERIMENT = MAV.MAV_CMD_USER_1  # 31010
MAX_EXPERIMENT_SPEED = 5.0
"""The fastest experiment speed a command may ask [m/s] (the paper flies up to 2.3)."""


class Experiment(IntEnum):
    """param1 of MAV_CMD_PHONEPILOT_EXPERIMENT: the paper's experiments (Sec. V)."""

    STEP = 0
    FIGURE8 = 1
    CES = 2


@dataclass(frozen=True)
class VehicleHealth:
    """What works, for SYS_STATUS's health bits (True = present, enabled and healthy). ``position`` is the
    phone's VIO estimate (VISION_POSITION bit; also GPS bit if the server option says so); ``prearm`` that the
    vehicle would arm now (PREARM_CHECK bit); ``geofence`` None: the vehicle has no fence (GEOFENCE bit absent),
    True inside it, False outside (a breach: ground stations such as MAVProxy say so)."""

    gyro: bool = True
    accel: bool = True
    mag: bool = True
    position: bool = True
    attitude_control: bool = True
    position_control: bool = True
    motors: bool = True
    prearm: bool = True
    geofence: bool | None = None


@dataclass(frozen=True)
class VehicleTelemetry:
    """The vehicle's state now. t [s] since vehicle boot; p_w (3,) NED [m] about the floor centre (z = -altitude);
    v_w (3,) [m/s]; q_wxyz (4,) R_wb; omega_b (3,) [rad/s] body FRD; armed; landed_state (MAV_LANDED_STATE_*);
    mode; health; mission_current: seq of the mission item being flown (-1: none); mission_reached: seq of the
    last item reached (-1: none); battery_v [V] (NaN: unknown), battery_remaining [%] (-1: unknown)."""

    t: float
    p_w: np.ndarray
    v_w: np.ndarray
    q_wxyz: np.ndarray
    omega_b: np.ndarray
    armed: bool
    landed_state: int
    mode: FlightMode
    health: VehicleHealth = field(default_factory=VehicleHealth)
    mission_current: int = -1
    mission_reached: int = -1
    battery_v: float = float("nan")
    battery_remaining: int = -1


class PendingResult:
    """The final result of a command still being worked on: ``result`` is None until the vehicle (on the loop
    thread) sets it to a CommandResult."""

    def __init__(self) -> None:
        self.result: CommandResult | None = None


@dataclass(frozen=True)
class CommandResult:
    """result: MAV_RESULT_*; text: why (sent as STATUSTEXT when the command is not accepted); pending: the final
    result to come (result is then MAV_RESULT_IN_PROGRESS and no ACK is sent yet)."""

    result: int = MAV.MAV_RESULT_ACCEPTED
    text: str = ""
    pending: PendingResult | None = field(default=None, compare=False)

    @property
    def ok(self) -> bool:
        return self.result == MAV.MAV_RESULT_ACCEPTED


ACCEPTED = CommandResult()


def denied(text: str) -> CommandResult:
    return CommandResult(MAV.MAV_RESULT_DENIED, text)


class Vehicle(Protocol):
    """What the server drives. All methods non-blocking."""

    home: GeoHome  # the fixed home: lat, lon, alt of the floor centre

    def telemetry(self) -> VehicleTelemetry:
        """The current state."""
        ...

    def arm(self) -> CommandResult: ...

    def disarm(self, force: bool) -> CommandResult:
        """force: disarm even in the air (MAVLink's 21196 magic in param2)."""
        ...

    def takeoff(self, altitude_m: float) -> CommandResult:
        """Climb to altitude_m [m] above home (the floor) and hold there."""
        ...

    def land(self) -> CommandResult: ...

    def set_mode(self, mode: FlightMode) -> CommandResult:
        """Enter a mode from modes.SUPPORTED_MODES other than AUTO.MISSION (which is ``start_mission``)."""
        ...

    def run_experiment(self, experiment: int, speed_m_s: float) -> CommandResult:
        """Fly an experiment (Experiment index; speed [m/s], NaN: default)."""
        ...

    def start_mission(self, waypoints: Sequence[Waypoint]) -> CommandResult:
        """Fly validated waypoints in order (their seq numbers are what mission_current reports)."""
        ...

    def validate_waypoint(self, wp: Waypoint, previous: Waypoint | None) -> WaypointCheck:
        """Can this waypoint follow ``previous`` (None: first)? e.g. inside the geofence, reachable."""
        ...


@dataclass(frozen=True)
class StatusText:
    severity: int  # MAV_SEVERITY_*
    text: str


class StatusQueue:
    """Bounded queue of STATUSTEXTs to send (oldest dropped when full; ``dropped`` counts them). The vehicle
    pushes events here; the server drains a few per step."""

    def __init__(self, maxlen: int = 32):
        self._q: deque[StatusText] = deque(maxlen=maxlen)
        self.dropped = 0

    def push(self, text: str, severity: int = MAV.MAV_SEVERITY_INFO) -> None:
        if len(self._q) == self._q.maxlen:
            self.dropped += 1
        self._q.append(StatusText(int(severity), str(text)))

    def pop(self, n: int) -> list[StatusText]:
        out = []
        while self._q and len(out) < n:
            out.append(self._q.popleft())
        return out

    def __len__(self) -> int:
        return len(self._q)
