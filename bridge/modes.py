"""PX4-style flight modes packed into HEARTBEAT.custom_mode, so that QGroundControl, MAVSDK and pymavlink
decode our vehicle's modes as they decode PX4's.

Packing (PX4's px4_custom_mode.h): custom_mode = (main << 16) | (sub << 24); bits 0-15 are zero. The server
announces MAV_AUTOPILOT_PX4 in its HEARTBEAT, which is what tells the tools to use this table.
DO_SET_MODE carries the same numbers: param1 = base mode (MAV_MODE_FLAG_CUSTOM_MODE_ENABLED set),
param2 = main mode, param3 = sub mode.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

from bridge.codec import MAV


class MainMode(IntEnum):
    """PX4 main modes (bits 16-23 of custom_mode)."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class AutoSubMode(IntEnum):
    """PX4 AUTO sub modes (bits 24-31 of custom_mode; 0 for every other main mode)."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


class ModeError(ValueError):
    """A mode our vehicle does not have, or a DO_SET_MODE that does not name one."""


@dataclass(frozen=True)
class FlightMode:
    """One flight mode: PX4 main mode and sub mode (sub is 0 unless main is AUTO)."""

    main: int
    sub: int = 0

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode (uint32)."""
        return ((self.main & 0xFF) << 16) | ((self.sub & 0xFF) << 24)

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> "FlightMode":
        return cls((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)

    @property
    def name(self) -> str:
        """PX4 / QGroundControl style name, e.g. "POSCTL", "AUTO.MISSION"; "MODE(main.sub)" if unknown."""
        try:
            main = MainMode(self.main).name
        except ValueError:
            return f"MODE({self.main}.{self.sub})"
        if self.main != MainMode.AUTO:
            return main if self.sub == 0 else f"{main}.{self.sub}"
        try:
            return f"AUTO.{AutoSubMode(self.sub).name}"
        except ValueError:
            return f"AUTO.{self.sub}"

    def __str__(self) -> str:
        return self.name


POSCTL = FlightMode(MainMode.POSCTL)  # position hold: the vehicle holds where it is (PX4's "Hold" is AUTO.LOITER)
OFFBOARD = FlightMode(MainMode.OFFBOARD)
AUTO_TAKEOFF = FlightMode(MainMode.AUTO, AutoSubMode.TAKEOFF)
AUTO_LOITER = FlightMode(MainMode.AUTO, AutoSubMode.LOITER)
AUTO_MISSION = FlightMode(MainMode.AUTO, AutoSubMode.MISSION)
AUTO_LAND = FlightMode(MainMode.AUTO, AutoSubMode.LAND)
AUTO_READY = FlightMode(MainMode.AUTO, AutoSubMode.READY)

SUPPORTED_MODES: frozenset[FlightMode] = frozenset(
    {POSCTL, OFFBOARD, AUTO_TAKEOFF, AUTO_LOITER, AUTO_MISSION, AUTO_LAND})
"""The modes our vehicle flies. No manual modes: the phone has no stick input; no RTL (the room is home)."""


def base_mode(mode: FlightMode, armed: bool) -> int:
    """HEARTBEAT.base_mode: CUSTOM_MODE_ENABLED always, SAFETY_ARMED when armed, and the legacy category flags
    PX4 sets (STABILIZE for all our modes; GUIDED | AUTO for AUTO and OFFBOARD; MANUAL_INPUT for POSCTL)."""
    flags = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MAV.MAV_MODE_FLAG_STABILIZE_ENABLED
    if mode.main in (MainMode.AUTO, MainMode.OFFBOARD):
        flags |= MAV.MAV_MODE_FLAG_GUIDED_ENABLED | MAV.MAV_MODE_FLAG_AUTO_ENABLED
    elif mode.main == MainMode.POSCTL:
        flags |= MAV.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    if armed:
        flags |= MAV.MAV_MODE_FLAG_SAFETY_ARMED
    return flags


def mode_from_set_mode(param1: float, param2: float, param3: float) -> FlightMode:
    """The mode a DO_SET_MODE command asks for (param1 base mode, param2 main, param3 sub).

    Raises ModeError if the custom-mode flag is not set, a number is not a small non-negative integer,
    or the mode is not in SUPPORTED_MODES."""
    for name, v in (("param1 (base mode)", param1), ("param2 (main mode)", param2), ("param3 (sub mode)", param3)):
        if not math.isfinite(v) or v < 0 or v > 255 or v != int(v):
            raise ModeError(f"DO_SET_MODE {name} = {v!r} is not an integer in [0, 255]")
    if not int(param1) & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        raise ModeError("DO_SET_MODE without MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in param1: only custom modes exist")
    main, sub = int(param2), int(param3)
    mode = FlightMode(main, sub if main == MainMode.AUTO else 0)
    if mode not in SUPPORTED_MODES:
        raise ModeError(f"flight mode {mode.name} is not supported "
                        f"(supported: {', '.join(sorted(m.name for m in SUPPORTED_MODES))})")
    return mode
