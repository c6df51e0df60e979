"""The vehicle's MAVLink face to ground stations (QGroundControl, MAVSDK, pymavlink): heartbeat, telemetry
streams, commands, parameters and missions, over any Transport (bridge.udp.UdpTransport in real time).

The onboard app calls ``GcsServer.step(now)`` at its loop rate; a step never blocks and does bounded work
(at most ``max_messages_per_step`` incoming messages, one of each due stream, ``max_params_per_step``
PARAM_VALUEs, ``max_status_per_step`` STATUSTEXTs).

Identity: system 1, component 1 (MAV_COMP_ID_AUTOPILOT1), HEARTBEAT type MAV_TYPE_QUADROTOR, autopilot
MAV_AUTOPILOT_PX4. We are not PX4, but announcing PX4 is what makes the tools decode our PX4-packed
custom_mode (bridge/modes.py), use DO_SET_MODE(main, sub) for mode changes and bytewise parameter encoding;
a "generic" autopilot gets none of that from MAVSDK or QGroundControl. Consequences of the PX4 flavour that we
honour: MAVSDK's take-off sends NAV_TAKEOFF with param7 NaN and expects the altitude from parameter
MIS_TAKEOFF_ALT (which we have); its mission start is DO_SET_MODE(AUTO, MISSION).

Commands (COMMAND_LONG and COMMAND_INT, each answered by one COMMAND_ACK; a retransmission with
confirmation > 0 of the command just executed is answered with the same ACK without running it again; a command
the vehicle answers later (a flight plan being computed, bridge/vehicle_api.py PendingResult) is ACKed when its
result comes, and a copy of it arriving meanwhile is neither run nor answered: the one ACK answers both):
  COMPONENT_ARM_DISARM   param1 1 arm / 0 disarm, param2 21196 force
  NAV_TAKEOFF            param7 altitude above home [m] (NaN: MIS_TAKEOFF_ALT); COMMAND_INT z in its frame
  NAV_LAND, DO_SET_MODE (param2 main, param3 sub; AUTO.MISSION starts the uploaded mission)
  SET_MESSAGE_INTERVAL   param1 message id, param2 interval [us] (0 default, -1 off, at most max_interval_s);
                         GET_MESSAGE_INTERVAL
  REQUEST_MESSAGE        param1 id: AUTOPILOT_VERSION, HOME_POSITION, or any streamed message
  REQUEST_AUTOPILOT_CAPABILITIES, MISSION_START (param1 first item: NaN or an integer >= 0; param2 last item:
                         NaN, 0 or -1 for the last, else an integer >= param1)
  MAV_CMD_USER_1 = 31010 the phonepilot experiment (bridge/vehicle_api.py)
  anything else          MAV_RESULT_UNSUPPORTED
Other messages: PARAM_* (bridge/params.py), MISSION_* (bridge/mission.py), PING requests answered; messages
addressed to another system or component are ignored.

Hostile input: a parameter that is NaN, infinite, huge or not the integer it must be is refused (DENIED and a
STATUSTEXT; a NaN means "default" only where MAVLink says so: NAV_TAKEOFF's altitude, the experiment's speed),
so no garbage value can arm, change mode, move the setpoint or silence a stream. Counters (``counters()``):
the endpoint's ``bad_packets`` by reason (bridge/codec.py), the transport's ``oversized``, ``dropped_messages``
(more arrived than ``max_messages_per_step`` a step could take, with a backlog of 4 steps' worth),
``handler_errors`` (a message whose handling raised: dropped, the server goes on), ``commands_denied``.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np

from bridge.codec import MAV, MavEndpoint, Transport
from bridge.mission import (AMSL_FRAMES, LOCAL_FRAMES, RELATIVE_FRAMES, MissionOptions, MissionService,
                            Waypoint, WaypointCheck)
from bridge.modes import AUTO_MISSION, ModeError, base_mode, mode_from_set_mode
from bridge.params import ParamSpec, ParamTable, ParamService, ParamType
from bridge.vehicle_api import (MAV_CMD_PHONEPILOT_EXPERIMENT, MAX_EXPERIMENT_SPEED, CommandResult, Experiment,
                                StatusQueue, Vehicle, VehicleTelemetry, denied)
from control.so3 import euler_zyx, quat_to_rot

if TYPE_CHECKING:
    from bridge.signing import MessageSigner

FORCE_DISARM_MAGIC = 21196
MAX_PENDING_COMMANDS = 8
"""Commands whose ACK may be withheld at once (bridge/vehicle_api.py PendingResult); more: TEMPORARILY_REJECTED."""

DEFAULT_RATES_HZ: tuple[tuple[str, float], ...] = (
    ("HEARTBEAT", 1.0), ("SYS_STATUS", 1.0), ("EXTENDED_SYS_STATE", 2.0), ("HOME_POSITION", 0.5),
    ("LOCAL_POSITION_NED", 10.0), ("ODOMETRY", 10.0), ("ATTITUDE", 10.0), ("ATTITUDE_QUATERNION", 10.0),
    ("GLOBAL_POSITION_INT", 5.0), ("MISSION_CURRENT", 1.0))

CAPABILITIES = (MAV.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | MAV.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | MAV.MAV_PROTOCOL_CAPABILITY_MISSION_INT | MAV.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | MAV.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | MAV.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET | MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2)


def default_params() -> ParamTable:
    """The parameters the server serves unless given a table (vehicles add on_change callbacks to them).

    PP_ESTIMATOR is the estimator the vehicle runs (phonepilot/onboard/app.py: initialised from --estimator;
    a change on the ground, disarmed, restarts the VIO backend with the other one; refused while armed)."""
    R, I = ParamType.REAL32, ParamType.INT32
    return ParamTable([
        ParamSpec("MIS_TAKEOFF_ALT", R, 1.0, 0.2, 3.0, "take-off altitude above home when none is given", "m"),
        ParamSpec("MPC_XY_CRUISE", R, 0.5, 0.1, 2.5, "horizontal speed between mission waypoints", "m/s"),
        ParamSpec("MPC_LAND_SPEED", R, 0.3, 0.1, 1.0, "descent speed when landing", "m/s"),
        ParamSpec("COM_DISARM_LAND", R, 2.0, 0.0, 20.0, "disarm this long after landing (0: never)", "s"),
        ParamSpec("PP_EXP_SPEED", R, 0.9, 0.1, 2.5, "default experiment maximum speed", "m/s"),
        ParamSpec("PP_ESTIMATOR", I, 0, 0, 1, "VIO estimator running: 0 smoother, 1 EKF (set when landed)"),
    ])


@dataclass(frozen=True)
class GcsOptions:
    """system_id, component_id: ours (1, 1); rates_hz: default stream rates [Hz] by message name (0: off);
    max_rate_hz: fastest rate SET_MESSAGE_INTERVAL may ask; the per-step work bounds; position_as_gps: also
    set SYS_STATUS's GPS bit from the position health (our GLOBAL_POSITION_INT is the VIO position about the
    fixed home, and tools' "global position ok" checks look at that bit); command_dedup_s [s]: how long a
    retransmitted command is recognised; max_interval_s [s]: the slowest rate SET_MESSAGE_INTERVAL may ask (a
    longer one is refused: it would silence the stream); uid: AUTOPILOT_VERSION.uid; mission: mission protocol
    timing."""

    system_id: int = 1
    component_id: int = MAV.MAV_COMP_ID_AUTOPILOT1
    rates_hz: tuple[tuple[str, float], ...] = DEFAULT_RATES_HZ
    max_rate_hz: float = 50.0
    max_messages_per_step: int = 64
    max_params_per_step: int = 16
    max_status_per_step: int = 4
    position_as_gps: bool = True
    takeoff_param: str = "MIS_TAKEOFF_ALT"
    takeoff_alt_default_m: float = 1.0
    command_dedup_s: float = 3.0
    max_interval_s: float = 100.0
    uid: int = 0x5050_494C_4F54_0001
    flight_sw_version: int = (0 << 24) | (1 << 16) | (0 << 8) | MAV.FIRMWARE_VERSION_TYPE_DEV
    mission: MissionOptions = field(default_factory=MissionOptions)


@dataclass
class _Stream:
    msg_id: int
    default_interval: float | None  # [s]; None: off by default
    interval: float | None
    next_due: float = 0.0


def _index(v: float) -> bool:
    """v is an integer >= 0 (within int32), as a float parameter naming an item or a choice."""
    return math.isfinite(v) and 0 <= v < 2 ** 31 and v == int(v)


def _i16(v: float) -> int:
    return int(max(-32768, min(32767, round(v))))


def _i32(v: float) -> int:
    return int(max(-2 ** 31, min(2 ** 31 - 1, round(v))))


class GcsServer:
    """MAVLink server for one vehicle. Counters: ``handler_errors`` (a message whose handling raised: the
    message is dropped, the server goes on), ``dropped_messages`` (backlog overflow), plus the endpoint's
    ``bad_packets``."""

    def __init__(self, vehicle: Vehicle, transport: Transport, options: GcsOptions = GcsOptions(),
                 params: ParamTable | None = None, status: StatusQueue | None = None,
                 signing: "MessageSigner | None" = None):
        """signing: a bridge.signing.MessageSigner to sign and check this link (None: unsigned)."""
        self.vehicle = vehicle
        self.options = options
        self.ep = MavEndpoint(transport, options.system_id, options.component_id, signing=signing)
        self.mav = self.ep.mav
        self.status = status if status is not None else StatusQueue()
        self.params = params if params is not None else default_params()
        self.param_service = ParamService(self.params, self.mav, options.max_params_per_step, self._notify)
        self.mission = MissionService(self.mav, vehicle.home, self._validate, options.mission, self._notify)
        self._backlog: deque = deque()
        self.handler_errors = 0
        self.dropped_messages = 0
        self.commands_handled = 0
        self.commands_denied = 0
        self.last_error = ""
        self._last_cmd: tuple | None = None  # (key, time, ack message)
        self._pending: dict[tuple, tuple] = {}  # key -> (source, command, PendingResult): ACKs withheld
        self._after: list = []  # messages to send after this step's ACKs (REQUEST_MESSAGE answers)
        self._tel: VehicleTelemetry | None = None
        self._prev_reached = -1
        self._prev_current = -2
        self._prev_state: tuple | None = None
        self._boot = None
        self._builders: dict[int, Callable[[VehicleTelemetry], object]] = {
            MAV.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            MAV.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            MAV.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            MAV.MAVLINK_MSG_ID_ODOMETRY: self._odometry,
            MAV.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            MAV.MAVLINK_MSG_ID_MISSION_CURRENT: self._mission_current,
        }
        by_name = {MAV.mavlink_map[i].msgname: i for i in self._builders}
        self._streams: dict[int, _Stream] = {i: _Stream(i, None, None) for i in self._builders}
        for name, hz in options.rates_hz:
            if name not in by_name:
                raise ValueError(f"rates_hz: {name} is not a message this server streams ({sorted(by_name)})")
            if not (math.isfinite(hz) and 0.0 <= hz <= options.max_rate_hz):
                raise ValueError(f"rates_hz: {name} rate {hz} outside [0, {options.max_rate_hz}] Hz")
            s = self._streams[by_name[name]]
            s.default_interval = s.interval = (1.0 / hz) if hz > 0 else None

    # ----------------------------------------------------------------------------------------------- loop
    def step(self, now: float) -> None:
        """Handle what arrived, then send what is due. now [s]: a monotonic clock (the app's)."""
        incoming = self.ep.poll()
        room = 4 * self.options.max_messages_per_step - len(self._backlog)
        if len(incoming) > room:
            self.dropped_messages += len(incoming) - max(room, 0)
            incoming = incoming[:max(room, 0)]
        self._backlog.extend(incoming)
        self._tel = None
        for key, (src, cmd, pending) in list(self._pending.items()):
            if pending.result is not None:
                del self._pending[key]
                self._ack(key, src, cmd, pending.result, now)
        for _ in range(min(len(self._backlog), self.options.max_messages_per_step)):
            msg = self._backlog.popleft()
            try:
                self._handle(msg, now)
            except Exception as e:  # a malformed-but-parsable message must not stop the vehicle's loop
                self.handler_errors += 1
                self.last_error = f"{msg.get_type()}: {type(e).__name__}: {e}"
        for m in self._after:
            self.ep.send(m)
        self._after = []
        tel = self._telemetry()
        self._events(tel, now)
        for s in self._streams.values():
            if s.interval is not None and now >= s.next_due:
                self.ep.send(self._builders[s.msg_id](tel))
                s.next_due = s.next_due + s.interval if now - s.next_due < s.interval else now + s.interval
        for m in self.mission.poll(now):
            self.ep.send(m)
        for m in self.param_service.pending():
            self.ep.send(m)
        for st in self.status.pop(self.options.max_status_per_step):
            self._send_statustext(st.severity, st.text)

    def counters(self) -> dict:
        """What was dropped or refused, for a summary: messages received (accepted), bad packets (total and by
        reason), oversized datagrams
        (UDP transports), messages dropped for lack of room, handler errors, commands handled / denied,
        refused parameter sets, and the signing rejections (None unsigned)."""
        ep = self.ep
        return {"received": ep.received, "bad_packets": ep.bad_packets, "drops": dict(ep.drops),
                "oversized": getattr(ep.transport, "oversized", 0), "dropped_messages": self.dropped_messages,
                "handler_errors": self.handler_errors, "commands_handled": self.commands_handled,
                "commands_denied": self.commands_denied, "params_refused": self.param_service.refused,
                "signing": None if ep.signing is None else ep.signing.counts()}

    def _telemetry(self) -> VehicleTelemetry:
        if self._tel is None:
            self._tel = self.vehicle.telemetry()
        return self._tel

    def _notify(self, severity: int, text: str) -> None:
        self.status.push(text, severity)

    def _send_statustext(self, severity: int, text: str) -> None:
        data = text.encode("ascii", errors="replace")[:200]
        if len(data) <= 50:
            self.ep.send(self.mav.statustext_encode(severity, data))
            return
        self._text_id = getattr(self, "_text_id", 0) % 65535 + 1
        chunks = [data[i:i + 50] for i in range(0, len(data), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")  # the text ends with a NUL-carrying chunk
        for k, c in enumerate(chunks):
            self.ep.send(self.mav.statustext_encode(severity, c, self._text_id, k))

    def _events(self, tel: VehicleTelemetry, now: float) -> None:
        state = (tel.armed, tel.mode)
        if self._prev_state is not None and state != self._prev_state:
            self.ep.send(self._heartbeat(tel))  # tell the GCS at once, not at the next 1 Hz beat
            if tel.armed != self._prev_state[0]:
                self._notify(MAV.MAV_SEVERITY_INFO, "Armed" if tel.armed else "Disarmed")
            if tel.mode != self._prev_state[1]:
                self._notify(MAV.MAV_SEVERITY_INFO, f"Mode {tel.mode.name}")
        self._prev_state = state
        if tel.mission_reached >= 0 and tel.mission_reached != self._prev_reached:
            self.ep.send(self.mav.mission_item_reached_encode(tel.mission_reached))
        self._prev_reached = tel.mission_reached
        if tel.mission_current != self._prev_current:
            self._prev_current = tel.mission_current
            if tel.mission_current >= 0:
                self.ep.send(self._mission_current(tel))

    # ------------------------------------------------------------------------------------------ incoming
    def _addressed_to_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.options.system_id) and tc in (0, self.options.component_id)

    def _handle(self, msg, now: float) -> None:
        kind = msg.get_type()
        if msg.get_srcSystem() == self.options.system_id and msg.get_srcComponent() == self.options.component_id:
            return  # our own echo
        if kind == "HEARTBEAT" or not self._addressed_to_us(msg):
            return
        if kind == "PING":
            if msg.target_system == 0 and msg.target_component == 0:  # a request (a reply names its target)
                self.ep.send(self.mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))
            return
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg, now)
        elif kind.startswith("PARAM_"):
            self.param_service.handle(msg)
        elif kind.startswith("MISSION_"):
            self.mission.handle(msg, now)

    def _validate(self, wp: Waypoint, previous: Waypoint | None) -> WaypointCheck:
        return self.vehicle.validate_waypoint(wp, previous)

    # ------------------------------------------------------------------------------------------ commands
    def _command(self, msg, now: float) -> None:
        if msg.get_type() == "COMMAND_LONG":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
            frame, confirmation = None, msg.confirmation
        else:
            p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
            frame, confirmation = msg.frame, 0
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        key = (src, msg.command, frame, tuple(p))
        last = self._last_cmd
        if key in self._pending:  # a copy of a command still being worked on: its ACK will answer this one too
            return
        if confirmation > 0 and last is not None and last[0] == key and now - last[1] <= self.options.command_dedup_s:
            self.ep.send(last[2])  # our ACK was lost: repeat it, do not run the command twice
            return
        try:
            res = self._execute(msg.command, p, frame)
        except Exception as e:  # the vehicle raised: report, keep going
            res = CommandResult(MAV.MAV_RESULT_FAILED, f"command {msg.command} failed: {type(e).__name__}: {e}")
        self.commands_handled += 1
        if res.pending is not None:
            if len(self._pending) < MAX_PENDING_COMMANDS:
                self._pending[key] = (src, msg.command, res.pending)
                return
            res = CommandResult(MAV.MAV_RESULT_TEMPORARILY_REJECTED, "too many commands in progress")
        self._ack(key, src, msg.command, res, now)

    def _ack(self, key: tuple, src: tuple[int, int], command: int, res: CommandResult, now: float) -> None:
        """Send the COMMAND_ACK of a command's (final) result; remember it for retransmissions."""
        self.commands_denied += not res.ok
        ack = self.mav.command_ack_encode(command, res.result, 0, 0, src[0], src[1])
        self.ep.send(ack)
        self._last_cmd = (key, now, ack)
        if res.text and not res.ok:
            self._notify(MAV.MAV_SEVERITY_WARNING, res.text)

    def _execute(self, cmd: int, p: list[float], frame: int | None) -> CommandResult:
        v = self.vehicle
        if cmd == MAV.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                return v.arm()
            if p[0] == 0.0:
                return v.disarm(force=p[1] == FORCE_DISARM_MAGIC)
            return denied(f"arm/disarm param1 = {p[0]} (1 arm, 0 disarm)")
        if cmd == MAV.MAV_CMD_NAV_TAKEOFF:
            alt = self._takeoff_altitude(p[6], frame)
            if not (math.isfinite(alt) and alt > 0.0):
                return denied(f"take-off altitude {alt} m must be finite and > 0")
            return v.takeoff(alt)
        if cmd == MAV.MAV_CMD_NAV_LAND:
            return v.land()
        if cmd == MAV.MAV_CMD_DO_SET_MODE:
            try:
                mode = mode_from_set_mode(p[0], p[1], p[2])
            except ModeError as e:
                return denied(str(e))
            if mode == AUTO_MISSION:
                if self._telemetry().mode == AUTO_MISSION:
                    return CommandResult()
                return self._start_mission(0, None)
            return v.set_mode(mode)
        if cmd == MAV.MAV_CMD_MISSION_START:
            if not (math.isnan(p[0]) or _index(p[0])):
                return denied(f"mission start: first item {p[0]} is not an integer >= 0")
            if not (math.isnan(p[1]) or p[1] in (0.0, -1.0) or _index(p[1])):
                return denied(f"mission start: last item {p[1]} is not an integer >= 0 (0 or -1: the last)")
            first = 0 if math.isnan(p[0]) else int(p[0])
            last = None if math.isnan(p[1]) or p[1] <= 0 else int(p[1])
            return self._start_mission(first, last)
        if cmd == MAV.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(p[0], p[1])
        if cmd == MAV.MAV_CMD_GET_MESSAGE_INTERVAL:
            s = self._stream_for(p[0])
            if s is None:
                return denied(f"message id {p[0]} is not streamed")
            us = -1 if s.interval is None else int(round(s.interval * 1e6))
            self._after.append(self.mav.message_interval_encode(s.msg_id, us))
            return CommandResult()
        if cmd == MAV.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(p[0])
        if cmd == MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._after.append(self._autopilot_version())
            return CommandResult()
        if cmd == MAV_CMD_PHONEPILOT_EXPERIMENT:
            if not (_index(p[0]) and int(p[0]) in set(Experiment)):
                return denied(f"experiment index {p[0]} (0 step, 1 figure8, 2 ces)")
            speed = float("nan") if math.isnan(p[1]) or p[1] == 0.0 else p[1]
            if not (math.isnan(speed) or 0.0 < speed <= MAX_EXPERIMENT_SPEED):
                return denied(f"experiment speed {p[1]} m/s must be in (0, {MAX_EXPERIMENT_SPEED:g}] (0 or NaN: "
                              "the default)")
            return v.run_experiment(int(p[0]), speed)
        return CommandResult(MAV.MAV_RESULT_UNSUPPORTED, "")

    def _takeoff_altitude(self, z: float, frame: int | None) -> float:
        """Altitude above home [m] from NAV_TAKEOFF's param7 / COMMAND_INT z (NaN: the take-off parameter; an
        infinity is no altitude: it stays infinite and is refused)."""
        if math.isnan(z):
            name = self.options.takeoff_param
            return self.params.get(name) if name in self.params else self.options.takeoff_alt_default_m
        if frame is None or frame in RELATIVE_FRAMES:
            return z
        if frame in AMSL_FRAMES:
            return z - self.vehicle.home.alt_m
        if frame in LOCAL_FRAMES:
            return -z
        return float("nan")

    def _start_mission(self, first: int, last: int | None) -> CommandResult:
        wps = self.mission.waypoints
        if not wps:
            return denied("no mission uploaded")
        last = len(wps) - 1 if last is None else last
        if not 0 <= first <= last < len(wps):
            return denied(f"mission items {first}..{last} outside 0..{len(wps) - 1}")
        return self.vehicle.start_mission(wps[first:last + 1])

    def _stream_for(self, msg_id: float) -> _Stream | None:
        if not math.isfinite(msg_id) or msg_id != int(msg_id):
            return None
        return self._streams.get(int(msg_id))

    def _set_interval(self, msg_id: float, interval_us: float) -> CommandResult:
        s = self._stream_for(msg_id)
        if s is None:
            return denied(f"message id {msg_id} is not streamed")
        if not (math.isfinite(interval_us) and -1 <= interval_us <= self.options.max_interval_s * 1e6) \
                or -1 < interval_us < 0:
            return denied(f"interval {interval_us} us (-1 off, 0 default, > 0 interval up to "
                          f"{self.options.max_interval_s:g} s)")
        if interval_us == -1:
            if s.msg_id == MAV.MAVLINK_MSG_ID_HEARTBEAT:
                return denied("the heartbeat cannot be switched off")
            s.interval = None
        elif interval_us == 0:
            s.interval = s.default_interval
        else:
            s.interval = max(interval_us * 1e-6, 1.0 / self.options.max_rate_hz)
        s.next_due = 0.0  # send soon at the new rate
        return CommandResult()

    def _request_message(self, msg_id: float) -> CommandResult:
        if msg_id == MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._after.append(self._autopilot_version())
            return CommandResult()
        s = self._stream_for(msg_id)
        if s is None:
            return denied(f"message id {msg_id} cannot be requested")
        self._after.append(self._builders[s.msg_id](self._telemetry()))
        return CommandResult()

    # ------------------------------------------------------------------------------------------ messages
    @staticmethod
    def _ms(tel: VehicleTelemetry) -> int:
        return int(max(tel.t, 0.0) * 1000.0) & 0xFFFFFFFF

    def _heartbeat(self, tel: VehicleTelemetry):
        state = MAV.MAV_STATE_ACTIVE if tel.armed else MAV.MAV_STATE_STANDBY
        return self.mav.heartbeat_encode(MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_PX4,
                                         base_mode(tel.mode, tel.armed), tel.mode.custom_mode, state, 3)

    def _sys_status(self, tel: VehicleTelemetry):
        h = tel.health
        bits = [(MAV.MAV_SYS_STATUS_SENSOR_3D_GYRO, h.gyro), (MAV.MAV_SYS_STATUS_SENSOR_3D_ACCEL, h.accel),
                (MAV.MAV_SYS_STATUS_SENSOR_3D_MAG, h.mag), (MAV.MAV_SYS_STATUS_SENSOR_VISION_POSITION, h.position),
                (MAV.MAV_SYS_STATUS_AHRS, h.gyro and h.accel),
                (MAV.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL, h.attitude_control),
                (MAV.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION, h.attitude_control),
                (MAV.MAV_SYS_STATUS_SENSOR_YAW_POSITION, h.attitude_control),
                (MAV.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL, h.position_control),
                (MAV.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL, h.position_control),
                (MAV.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS, h.motors), (MAV.MAV_SYS_STATUS_PREARM_CHECK, h.prearm)]
        if self.options.position_as_gps:
            bits.append((MAV.MAV_SYS_STATUS_SENSOR_GPS, h.position))
        if h.geofence is not None:
            bits.append((MAV.MAV_SYS_STATUS_GEOFENCE, h.geofence))
        present = 0
        healthy = 0
        for bit, ok in bits:
            present |= bit
            healthy |= bit if ok else 0
        mv = int(round(tel.battery_v * 1000.0)) if math.isfinite(tel.battery_v) else 65535
        return self.mav.sys_status_encode(present, present, healthy, 0, min(max(mv, 0), 65535), -1,
                                          int(max(-1, min(100, tel.battery_remaining))), 0, 0, 0, 0, 0, 0)

    def _extended_sys_state(self, tel: VehicleTelemetry):
        return self.mav.extended_sys_state_encode(MAV.MAV_VTOL_STATE_UNDEFINED, tel.landed_state)

    def _home_position(self, tel: VehicleTelemetry):
        h = self.vehicle.home
        return self.mav.home_position_encode(_i32(h.lat_deg * 1e7), _i32(h.lon_deg * 1e7), _i32(h.alt_m * 1e3),
                                             0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                             int(max(tel.t, 0.0) * 1e6))

    def _local_position(self, tel: VehicleTelemetry):
        p, v = tel.p_w, tel.v_w
        return self.mav.local_position_ned_encode(self._ms(tel), float(p[0]), float(p[1]), float(p[2]),
                                                  float(v[0]), float(v[1]), float(v[2]))

    def _odometry(self, tel: VehicleTelemetry):
        R_wb = quat_to_rot(np.asarray(tel.q_wxyz, float))
        v_b = R_wb.T @ np.asarray(tel.v_w, float)  # ODOMETRY's velocity is in the child frame (body FRD)
        w = tel.omega_b
        unknown = [float("nan")] + [0.0] * 20
        return self.mav.odometry_encode(int(max(tel.t, 0.0) * 1e6), MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_FRAME_BODY_FRD,
                                        float(tel.p_w[0]), float(tel.p_w[1]), float(tel.p_w[2]),
                                        [float(x) for x in tel.q_wxyz], float(v_b[0]), float(v_b[1]), float(v_b[2]),
                                        float(w[0]), float(w[1]), float(w[2]), unknown, unknown, 0,
                                        MAV.MAV_ESTIMATOR_TYPE_VIO, 100 if tel.health.position else 0)

    def _attitude(self, tel: VehicleTelemetry):
        roll, pitch, yaw = euler_zyx(quat_to_rot(np.asarray(tel.q_wxyz, float)))
        w = tel.omega_b
        return self.mav.attitude_encode(self._ms(tel), roll, pitch, yaw, float(w[0]), float(w[1]), float(w[2]))

    def _attitude_quaternion(self, tel: VehicleTelemetry):
        q, w = tel.q_wxyz, tel.omega_b
        return self.mav.attitude_quaternion_encode(self._ms(tel), float(q[0]), float(q[1]), float(q[2]),
                                                   float(q[3]), float(w[0]), float(w[1]), float(w[2]))

    def _global_position(self, tel: VehicleTelemetry):
        lat, lon, alt = self.vehicle.home.to_global(tel.p_w)
        _, _, yaw = euler_zyx(quat_to_rot(np.asarray(tel.q_wxyz, float)))
        hdg = int(round(math.degrees(yaw) * 100.0)) % 36000
        v = tel.v_w
        return self.mav.global_position_int_encode(self._ms(tel), _i32(lat * 1e7), _i32(lon * 1e7),
                                                   _i32(alt * 1e3), _i32(-float(tel.p_w[2]) * 1e3),
                                                   _i16(v[0] * 100), _i16(v[1] * 100), _i16(v[2] * 100), hdg)

    def _mission_current(self, tel: VehicleTelemetry):
        n = len(self.mission.items)
        in_mission = tel.mode == AUTO_MISSION
        if n == 0:
            state = MAV.MISSION_STATE_NO_MISSION
        elif tel.mission_reached == n - 1:
            state = MAV.MISSION_STATE_COMPLETE
        elif in_mission:
            state = MAV.MISSION_STATE_ACTIVE
        else:
            state = MAV.MISSION_STATE_NOT_STARTED if tel.mission_current < 0 else MAV.MISSION_STATE_PAUSED
        seq = max(tel.mission_current, 0)
        return self.mav.mission_current_encode(seq, n, state, 1 if in_mission else 2)

    def _autopilot_version(self):
        return self.mav.autopilot_version_encode(CAPABILITIES, self.options.flight_sw_version, 0, 0, 0,
                                                 [0] * 8, [0] * 8, [0] * 8, 0, 0, self.options.uid)
