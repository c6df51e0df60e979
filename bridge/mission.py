"""Missions: the MAVLink mission protocol (upload, download, clear) for mission type MISSION, the conversion of
mission items to room waypoints, and a box-geofence validator.

Upload: GCS MISSION_COUNT -> we MISSION_REQUEST_INT(seq 0) -> GCS MISSION_ITEM_INT(0) -> ... -> we MISSION_ACK.
Each request is re-sent after ``timeout_s`` without the expected item, up to ``max_retries`` times; then the
upload ends with MISSION_ACK(MAV_MISSION_OPERATION_CANCELLED). Items with another seq are ignored (a duplicate
of one we have, or one ahead of the one we asked for). A new MISSION_COUNT restarts the upload (a GCS retries
its COUNT when our first request is lost). The stored mission changes only when a whole upload is accepted.
Download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT(seq) -> MISSION_ITEM_INT (MISSION_REQUEST
-> MISSION_ITEM for old clients); the GCS drives it and ends with its MISSION_ACK. The items go back exactly as
they were uploaded. MISSION_CLEAR_ALL (type MISSION or ALL) -> MISSION_ACK(ACCEPTED); COUNT 0 clears too.
Fence and rally missions: every request for them is answered MISSION_ACK(MAV_MISSION_UNSUPPORTED).

Items (MISSION_ITEM_INT): commands MAV_CMD_NAV_WAYPOINT, NAV_TAKEOFF, NAV_LAND (others MAV_MISSION_UNSUPPORTED);
frames (others MAV_MISSION_UNSUPPORTED_FRAME):
- MAV_FRAME_LOCAL_NED: x, y = metres * 1e4 (int32, per the spec), z = NED z [m] (-altitude above the floor);
- MAV_FRAME_GLOBAL_RELATIVE_ALT(_INT): x, y = lat, lon * 1e7, z = altitude above home [m] (MAVSDK 4.1's
  Mission plugin sends frame 3, GLOBAL_RELATIVE_ALT, inside MISSION_ITEM_INT);
- MAV_FRAME_GLOBAL(_INT): lat, lon * 1e7, z = altitude AMSL [m].
Global items are converted about the fixed home (``GeoHome``, local tangent plane), so 1e-7 deg quantises
positions to about 1.1 cm. In global frames lat = lon = 0 means "where the vehicle is" (x, y NaN), as PX4 uses
it for TAKEOFF and LAND. Legacy MISSION_ITEM (float x, y) is accepted the same way.

Refusals (MAV_MISSION_RESULT in the MISSION_ACK, plus a STATUSTEXT with the reason): non-finite or out-of-fence
x -> INVALID_PARAM5_X, y -> INVALID_PARAM6_Y, altitude -> INVALID_PARAM7; too close to the previous waypoint
-> MAV_MISSION_INVALID; unreachable (a leg longer than the vehicle can fly) -> MAV_MISSION_ERROR; too many
items -> MAV_MISSION_NO_SPACE. The validator is the vehicle's; ``BoxGeofence`` is one ready-made.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from bridge.codec import MAV

EARTH_A = 6378137.0  # WGS84 semi-major axis [m]
EARTH_E2 = 6.69437999014e-3  # WGS84 first eccentricity squared

NAV_COMMANDS = (MAV.MAV_CMD_NAV_WAYPOINT, MAV.MAV_CMD_NAV_TAKEOFF, MAV.MAV_CMD_NAV_LAND)
LOCAL_FRAMES = (MAV.MAV_FRAME_LOCAL_NED,)
RELATIVE_FRAMES = (MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
AMSL_FRAMES = (MAV.MAV_FRAME_GLOBAL, MAV.MAV_FRAME_GLOBAL_INT)
LOCAL_SCALE = 1e4  # MISSION_ITEM_INT x, y in local frames: metres * 1e4
GLOBAL_SCALE = 1e7  # lat, lon: degrees * 1e7


@dataclass(frozen=True)
class GeoHome:
    """The fixed home: the room's floor centre (world origin) at lat_deg, lon_deg [deg], alt_m [m AMSL].

    Conversions use the local tangent plane at home (WGS84 meridian and normal radii): exact enough for a room
    (errors of micrometres over 10 m)."""

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat_deg) and abs(self.lat_deg) < 89.0):
            raise ValueError(f"home latitude {self.lat_deg} must be finite and within +-89 deg")
        if not (math.isfinite(self.lon_deg) and abs(self.lon_deg) <= 180.0 and math.isfinite(self.alt_m)):
            raise ValueError(f"home longitude {self.lon_deg} / altitude {self.alt_m} invalid")

    def _radii(self) -> tuple[float, float]:
        s = math.sin(math.radians(self.lat_deg))
        w = math.sqrt(1.0 - EARTH_E2 * s * s)
        meridian = EARTH_A * (1.0 - EARTH_E2) / w ** 3
        normal = EARTH_A / w
        return meridian, normal * math.cos(math.radians(self.lat_deg))

    def to_global(self, p_w: Sequence[float]) -> tuple[float, float, float]:
        """NED p_w (3,) [m] -> (lat [deg], lon [deg], alt [m AMSL])."""
        m, n = self._radii()
        return (self.lat_deg + math.degrees(p_w[0] / m), self.lon_deg + math.degrees(p_w[1] / n),
                self.alt_m - float(p_w[2]))

    def to_local(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> np.ndarray:
        """(lat [deg], lon [deg], alt [m AMSL]) -> NED p_w (3,) [m]."""
        m, n = self._radii()
        return np.array([math.radians(lat_deg - self.lat_deg) * m, math.radians(lon_deg - self.lon_deg) * n,
                         self.alt_m - alt_amsl_m])


@dataclass(frozen=True)
class Waypoint:
    """A mission item in the room. seq: its index in the uploaded mission; command: MAV_CMD_NAV_*;
    p_w (3,) NED [m] (x or y NaN: where the vehicle is; LAND's z is 0, the floor); hold_s [s] (WAYPOINT param1);
    acceptance_m [m] (WAYPOINT param2, 0: the vehicle's default); yaw_rad (param4, NaN: keep heading)."""

    seq: int
    command: int
    p_w: np.ndarray
    hold_s: float = 0.0
    acceptance_m: float = 0.0
    yaw_rad: float = float("nan")
    autocontinue: bool = True


@dataclass(frozen=True)
class WaypointCheck:
    """A validator's verdict: result (MAV_MISSION_RESULT, MAV_MISSION_ACCEPTED = 0 for ok) and why not."""

    result: int = MAV.MAV_MISSION_ACCEPTED
    text: str = ""

    @property
    def ok(self) -> bool:
        return self.result == MAV.MAV_MISSION_ACCEPTED


OK = WaypointCheck()
Validator = Callable[[Waypoint, "Waypoint | None"], WaypointCheck]


@dataclass(frozen=True)
class BoxGeofence:
    """Waypoints inside x in [x_min, x_max], y in [y_min, y_max] [m] (NED, about the floor centre), altitude
    (-z) in [alt_min, alt_max] [m] (LAND exempt), at least min_spacing_m from the previous waypoint and at most
    max_leg_m from it. Defaults: the 5 x 4 x 5 m grasp_lab with a 0.3 m margin."""

    x_min: float = -2.2
    x_max: float = 2.2
    y_min: float = -1.7
    y_max: float = 1.7
    alt_min: float = 0.2
    alt_max: float = 3.0
    min_spacing_m: float = 0.1
    max_leg_m: float = 20.0

    def __call__(self, wp: Waypoint, previous: Waypoint | None) -> WaypointCheck:
        x, y, z = (float(v) for v in wp.p_w)
        if not math.isnan(x) and not self.x_min <= x <= self.x_max:
            return WaypointCheck(MAV.MAV_MISSION_INVALID_PARAM5_X,
                                 f"item {wp.seq}: x {x:.2f} m outside fence [{self.x_min}, {self.x_max}]")
        if not math.isnan(y) and not self.y_min <= y <= self.y_max:
            return WaypointCheck(MAV.MAV_MISSION_INVALID_PARAM6_Y,
                                 f"item {wp.seq}: y {y:.2f} m outside fence [{self.y_min}, {self.y_max}]")
        if wp.command != MAV.MAV_CMD_NAV_LAND and not self.alt_min <= -z <= self.alt_max:
            return WaypointCheck(MAV.MAV_MISSION_INVALID_PARAM7,
                                 f"item {wp.seq}: alt {-z:.2f} m outside fence [{self.alt_min}, {self.alt_max}]")
        if previous is not None and wp.command == MAV.MAV_CMD_NAV_WAYPOINT:
            d = np.asarray(wp.p_w, float) - np.asarray(previous.p_w, float)
            if previous.command == MAV.MAV_CMD_NAV_LAND or not np.all(np.isfinite(d)):
                return OK
            dist = float(np.linalg.norm(d))
            if dist < self.min_spacing_m:
                return WaypointCheck(MAV.MAV_MISSION_INVALID,
                                     f"item {wp.seq}: {dist:.3f} m from item {previous.seq} "
                                     f"(minimum {self.min_spacing_m} m)")
            if dist > self.max_leg_m:
                return WaypointCheck(MAV.MAV_MISSION_ERROR,
                                     f"item {wp.seq}: unreachable, {dist:.1f} m leg (maximum {self.max_leg_m} m)")
        return OK


@dataclass(frozen=True)
class MissionItem:
    """One stored item, in MISSION_ITEM_INT form (x, y int32 as received)."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float


class MissionItemError(ValueError):
    """An item we cannot fly; result is the MAV_MISSION_RESULT to answer with."""

    def __init__(self, result: int, text: str):
        super().__init__(text)
        self.result = result


def item_from_message(msg) -> MissionItem:
    """A MISSION_ITEM_INT or legacy MISSION_ITEM (float x, y: scaled here to the INT form)."""
    x, y = msg.x, msg.y
    if msg.get_type() == "MISSION_ITEM":
        scale = LOCAL_SCALE if msg.frame in LOCAL_FRAMES else GLOBAL_SCALE
        for name, v, code in (("x", x, MAV.MAV_MISSION_INVALID_PARAM5_X), ("y", y, MAV.MAV_MISSION_INVALID_PARAM6_Y)):
            if not math.isfinite(v) or abs(v) * scale >= 2 ** 31:
                raise MissionItemError(code, f"item {msg.seq}: {name} = {v} not representable")
        x, y = int(round(x * scale)), int(round(y * scale))
    return MissionItem(msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue, msg.param1, msg.param2,
                       msg.param3, msg.param4, int(x), int(y), msg.z)


def item_to_waypoint(item: MissionItem, home: GeoHome) -> Waypoint:
    """Convert one item to a room waypoint; raises MissionItemError for what we do not fly."""
    if item.command not in NAV_COMMANDS:
        raise MissionItemError(MAV.MAV_MISSION_UNSUPPORTED, f"item {item.seq}: command {item.command} not supported "
                               "(NAV_WAYPOINT, NAV_TAKEOFF, NAV_LAND only)")
    if not math.isfinite(item.z) and item.command != MAV.MAV_CMD_NAV_LAND:
        raise MissionItemError(MAV.MAV_MISSION_INVALID_PARAM7, f"item {item.seq}: altitude {item.z} not finite")
    z_in = item.z if math.isfinite(item.z) else 0.0
    if item.frame in LOCAL_FRAMES:
        p = np.array([item.x / LOCAL_SCALE, item.y / LOCAL_SCALE, z_in])
    elif item.frame in RELATIVE_FRAMES + AMSL_FRAMES:
        alt_amsl = z_in + (home.alt_m if item.frame in RELATIVE_FRAMES else 0.0)
        p = home.to_local(item.x / GLOBAL_SCALE, item.y / GLOBAL_SCALE, alt_amsl)
        if item.x == 0 and item.y == 0:
            p[0] = p[1] = float("nan")
    else:
        raise MissionItemError(MAV.MAV_MISSION_UNSUPPORTED_FRAME,
                               f"item {item.seq}: frame {item.frame} not supported (LOCAL_NED, GLOBAL[_RELATIVE_ALT])")
    if item.command == MAV.MAV_CMD_NAV_LAND:
        p[2] = 0.0
    hold, accept = (item.param1, item.param2) if item.command == MAV.MAV_CMD_NAV_WAYPOINT else (0.0, 0.0)
    for i, v in ((1, hold), (2, accept)):
        if not math.isfinite(v) or v < 0:
            raise MissionItemError(MAV.MAV_MISSION_INVALID_PARAM1 + i - 1,
                                   f"item {item.seq}: param{i} = {v} must be finite and >= 0")
    yaw = math.radians(item.param4) if math.isfinite(item.param4) else float("nan")
    return Waypoint(item.seq, item.command, p, float(hold), float(accept), yaw, bool(item.autocontinue))


@dataclass(frozen=True)
class MissionOptions:
    """timeout_s [s] before re-requesting an item (the protocol's default 1.5 s); max_retries re-requests
    before the upload is cancelled; max_items the longest mission accepted."""

    timeout_s: float = 1.5
    max_retries: int = 5
    max_items: int = 200


@dataclass
class _Upload:
    partner: tuple[int, int]
    count: int
    deadline: float
    items: list[MissionItem] = field(default_factory=list)
    waypoints: list[Waypoint] = field(default_factory=list)
    retries: int = 0


class MissionService:
    """Mission protocol state. ``handle(msg, now)`` consumes a mission message and queues replies;
    ``poll(now)`` runs the timeouts and returns the queued messages to send."""

    def __init__(self, mav, home: GeoHome, validator: Validator, options: MissionOptions = MissionOptions(),
                 notify: Callable[[int, str], None] | None = None):
        self.mav = mav
        self.home = home
        self.validator = validator
        self.options = options
        self.notify = notify or (lambda severity, text: None)
        self.items: list[MissionItem] = []
        self.waypoints: list[Waypoint] = []
        self.generation = 0  # bumped on every accepted upload or clear
        self._upload: _Upload | None = None
        self._out: list = []

    @property
    def uploading(self) -> bool:
        return self._upload is not None

    def _ack(self, partner: tuple[int, int], result: int, mission_type: int = MAV.MAV_MISSION_TYPE_MISSION) -> None:
        self._out.append(self.mav.mission_ack_encode(partner[0], partner[1], result, mission_type))

    def _request(self) -> None:
        up = self._upload
        self._out.append(self.mav.mission_request_int_encode(up.partner[0], up.partner[1], len(up.items),
                                                             MAV.MAV_MISSION_TYPE_MISSION))

    def _refuse(self, partner, result: int, text: str) -> None:
        self._upload = None
        self._ack(partner, result)
        self.notify(MAV.MAV_SEVERITY_WARNING, f"mission refused: {text}")

    def _commit(self, items: list[MissionItem], waypoints: list[Waypoint]) -> None:
        self.items, self.waypoints = items, waypoints
        self.generation += 1

    def handle(self, msg, now: float) -> bool:
        """Process a MISSION_* message addressed to us; True if it was one."""
        kind = msg.get_type()
        partner = (msg.get_srcSystem(), msg.get_srcComponent())
        mtype = getattr(msg, "mission_type", MAV.MAV_MISSION_TYPE_MISSION)
        if kind == "MISSION_COUNT":
            if mtype != MAV.MAV_MISSION_TYPE_MISSION:
                self._ack(partner, MAV.MAV_MISSION_UNSUPPORTED, mtype)
            elif msg.count == 0:
                self._upload = None
                self._commit([], [])
                self._ack(partner, MAV.MAV_MISSION_ACCEPTED)
            elif msg.count > self.options.max_items:
                self._refuse(partner, MAV.MAV_MISSION_NO_SPACE,
                             f"{msg.count} items (at most {self.options.max_items})")
            else:
                self._upload = _Upload(partner, msg.count, now + self.options.timeout_s)
                self._request()
            return True
        if kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            up = self._upload
            if up is None or partner != up.partner or mtype != MAV.MAV_MISSION_TYPE_MISSION \
                    or msg.seq != len(up.items):
                return True  # not in an upload, someone else's, or not the item we asked for: ignore
            try:
                item = item_from_message(msg)
                wp = item_to_waypoint(item, self.home)
                check = self.validator(wp, up.waypoints[-1] if up.waypoints else None)
            except MissionItemError as e:
                self._refuse(partner, e.result, str(e))
                return True
            if not check.ok:
                self._refuse(partner, check.result, check.text)
                return True
            up.items.append(item)
            up.waypoints.append(wp)
            up.retries = 0
            up.deadline = now + self.options.timeout_s
            if len(up.items) == up.count:
                self._upload = None
                self._commit(up.items, up.waypoints)
                self._ack(partner, MAV.MAV_MISSION_ACCEPTED)
            else:
                self._request()
            return True
        if kind == "MISSION_REQUEST_LIST":
            if mtype != MAV.MAV_MISSION_TYPE_MISSION:
                self._ack(partner, MAV.MAV_MISSION_UNSUPPORTED, mtype)
            else:
                self._out.append(self.mav.mission_count_encode(partner[0], partner[1], len(self.items), mtype))
            return True
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if mtype != MAV.MAV_MISSION_TYPE_MISSION:
                self._ack(partner, MAV.MAV_MISSION_UNSUPPORTED, mtype)
            elif not 0 <= msg.seq < len(self.items):
                self._ack(partner, MAV.MAV_MISSION_INVALID_SEQUENCE)
            else:
                self._out.append(self._item_message(partner, self.items[msg.seq], kind == "MISSION_REQUEST_INT"))
            return True
        if kind == "MISSION_CLEAR_ALL":
            if mtype in (MAV.MAV_MISSION_TYPE_MISSION, MAV.MAV_MISSION_TYPE_ALL):
                self._upload = None
                self._commit([], [])
                self._ack(partner, MAV.MAV_MISSION_ACCEPTED, mtype)
            else:
                self._ack(partner, MAV.MAV_MISSION_UNSUPPORTED, mtype)
            return True
        if kind == "MISSION_ACK":
            return True  # the end of a download (or a GCS's answer to nothing): no state to change
        return False

    def _item_message(self, partner, it: MissionItem, as_int: bool):
        if as_int:
            return self.mav.mission_item_int_encode(partner[0], partner[1], it.seq, it.frame, it.command, it.current,
                                                    it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                                    it.x, it.y, it.z, MAV.MAV_MISSION_TYPE_MISSION)
        scale = LOCAL_SCALE if it.frame in LOCAL_FRAMES else GLOBAL_SCALE
        return self.mav.mission_item_encode(partner[0], partner[1], it.seq, it.frame, it.command, it.current,
                                            it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                            it.x / scale, it.y / scale, it.z, MAV.MAV_MISSION_TYPE_MISSION)

    def poll(self, now: float) -> list:
        """Run the upload timeout; return (and forget) the messages queued to send."""
        up = self._upload
        if up is not None and now >= up.deadline:
            up.retries += 1
            if up.retries > self.options.max_retries:
                self._refuse(up.partner, MAV.MAV_MISSION_OPERATION_CANCELLED,
                             f"upload timed out waiting for item {len(up.items)}")
            else:
                up.deadline = now + self.options.timeout_s
                self._request()
        out, self._out = self._out, []
        return out
