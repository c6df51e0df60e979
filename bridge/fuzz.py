"""Hostile MAVLink input: seeded, reproducible datagrams for a vehicle's GCS port or its autopilot port, and a
sender to flood a UDP port with them (``python -m bridge.fuzz --port P --count N --seed S``).

Kinds of datagram (``MavlinkFuzzer``; each drawn with equal odds among ``FuzzOptions.kinds``):

malformed (``MALFORMED``: a correct receiver drops them, or refuses what they ask; nothing may change):
  random      random bytes (0..300), a third of them starting with a MAVLink magic byte
  truncated   a valid packet cut short (0..len-1 bytes kept)
  oversized   a datagram longer than ``max_size`` (up to 8 kB, now and then 64 kB): random bytes and
              garbage-valued packets
  bitflip     a valid packet with 1..8 bits flipped
  bad_crc     a valid packet with a wrong checksum
  bad_length  a valid packet whose length byte is changed (too short or too long for the bytes)
  bad_magic   a valid packet whose first byte is not 0xFD / 0xFE
  bad_msgid   a valid packet whose message id is changed (checksum not recomputed)
  bad_flags   a MAVLink 2 packet with unknown incompatibility flags
  garbage     a well-formed packet (good CRC) of a message the port handles, with values a receiver must
              refuse: NaN, infinities, huge or out-of-range numbers where a real value is needed (a NaN thrust,
              a non-unit quaternion, a 1e38 rad/s rate, a NaN PARAM_SET, a DO_SET_MODE to mode 300, ...).
              None asks for anything a vehicle in flight could grant.
              GCS port: COMMAND_LONG / COMMAND_INT (ARM_DISARM, NAV_TAKEOFF, DO_SET_MODE, SET_MESSAGE_INTERVAL,
              MISSION_START, the experiment, unknown ids), SET_MODE, PARAM_SET / _REQUEST_*, MISSION_*.
              Autopilot port: SET_ATTITUDE_TARGET, ATT_POS_MOCAP, COMMAND_LONG (ARM_DISARM), HEARTBEAT.
well-formed (``ACCEPTABLE``: on an unsigned link these may act, as on any autopilot; on a signed link they
must not):
  wellformed  a valid message of the port's types with plausible values (any command, mode, setpoint)
  wrong_key   a well-formed message signed with another key (random link id, timestamps up to years ahead)
  replay      a captured packet sent again unchanged (``replay``: e.g. signed packets from a .tlog,
              ``replay_from_tlog``)

A mutated packet that a stock pymavlink parser would still accept (a bit flip that keeps the CRC, say) is
drawn again (``regenerated`` counts them), so every malformed datagram is malformed to an independent parser.
The bases of the mutations are well-formed and garbage-valued messages (and replay packets, if any).

Floods: ``send(address, datagrams, rate_per_s=0)`` sends as fast as the socket takes them (150 000 - 550 000
datagrams/s from one Python process on localhost), from ``sockets`` source ports in turn (spoofed clients).

Reproducible: the same seed, options and replay list give the same datagrams (Python's ``random.Random``,
no wall clock; wrong-key signatures use a counter as timestamp).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import random
import socket
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

from pymavlink.dialects.v20 import common as mavlink2

MAV = mavlink2
MALFORMED = ("random", "truncated", "oversized", "bitflip", "bad_crc", "bad_length", "bad_magic", "bad_msgid",
             "bad_flags", "garbage")
ACCEPTABLE = ("wellformed", "wrong_key", "replay")
KINDS = MALFORMED + ACCEPTABLE
TARGETS = ("gcs", "autopilot")

NAN, INF = float("nan"), float("inf")
FLT_MAX = 3.4028234663852886e38
GARBAGE = (NAN, INF, -INF, FLT_MAX, -FLT_MAX, 1e38, -1e38, 1e9, -1e9)
"""Values no real quantity here has (NaN, infinities, huge)."""
HUGE = GARBAGE[1:]
"""GARBAGE without NaN (for fields where NaN means 'default', e.g. NAV_TAKEOFF's altitude)."""
BAD_INDEX = GARBAGE + (0.5, -1.0, 300.0, 2.5)
"""Not a small non-negative integer naming something (arm 0/1, a mode, an experiment)."""
PHONEPILOT_PARAMS = ("MIS_TAKEOFF_ALT", "MPC_XY_CRUISE", "MPC_LAND_SPEED", "COM_DISARM_LAND", "PP_EXP_SPEED",
                     "PP_ESTIMATOR", "PP_KX_XY", "PP_KX_Z", "PP_KV_XY", "PP_KV_Z", "PP_MAX_TILT", "PP_FS_BLIND",
                     "PP_FS_SIGMA", "PP_FS_SPEED", "PP_FS_HOLD")
"""The parameters phonepilot's onboard app serves (bridge/gcs_server.py default_params + onboard/app.py)."""
STREAMED_IDS = (0, 1, 245, 242, 32, 331, 30, 31, 33, 42)
"""Message ids the GCS server streams (HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE, ...)."""
WRONG_KEY = hashlib.sha256(b"phonepilot fuzz: not the vehicle's key").digest()


class FuzzError(ValueError):
    """Bad fuzzer options (names the option)."""


@dataclass(frozen=True)
class FuzzOptions:
    """target: "gcs" (the onboard app's ground-station port) or "autopilot" (the sim's autopilot port);
    kinds: the kinds drawn (default MALFORMED); source: (system, component) the packets claim [None: the
    port's usual sender, GCS 255/190, phone 1/191]; target_ids: whom they address (1, 1); max_size: the
    receiver's datagram bound [bytes] (bridge/udp.py's 2048): oversized datagrams exceed it; mavlink1_share:
    fraction of MAVLink 1 packets among the bases [0.2]; param_names: ids PARAM_SET uses (and random ones)."""

    target: str = "gcs"
    kinds: tuple[str, ...] = MALFORMED
    source: tuple[int, int] | None = None
    target_ids: tuple[int, int] = (1, 1)
    max_size: int = 2048
    mavlink1_share: float = 0.2
    param_names: tuple[str, ...] = PHONEPILOT_PARAMS

    def validate(self) -> "FuzzOptions":
        if self.target not in TARGETS:
            raise FuzzError(f"target {self.target!r}: one of {', '.join(TARGETS)}")
        if not self.kinds or any(k not in KINDS for k in self.kinds):
            raise FuzzError(f"kinds {self.kinds!r}: a non-empty subset of {', '.join(KINDS)}")
        if not 16 <= self.max_size <= 60000:
            raise FuzzError(f"max_size {self.max_size} must be in [16, 60000] bytes")
        if not 0.0 <= self.mavlink1_share <= 1.0:
            raise FuzzError(f"mavlink1_share {self.mavlink1_share} must be in [0, 1]")
        return self


class _NullFile:
    def write(self, data: bytes) -> None:
        pass


def _mav(system: int, component: int) -> mavlink2.MAVLink:
    return mavlink2.MAVLink(_NullFile(), srcSystem=system, srcComponent=component)


def pymavlink_accepts(data: bytes) -> bool:
    """True if a stock pymavlink parser (robust mode, no key) finds a usable message anywhere in ``data``."""
    p = _mav(0, 0)
    p.robust_parsing = True
    try:
        msgs = p.parse_buffer(data) or []
    except Exception:  # noqa: BLE001 - a parser that raises accepted nothing
        return False
    return any(m.get_type() != "BAD_DATA" and not m.get_type().startswith("UNKNOWN") for m in msgs)


class MavlinkFuzzer:
    """Datagrams for one port. ``packet()`` -> (kind, bytes); ``packets(n)`` yields n of them. ``sent`` counts
    them by kind. ``replay``: captured packets (bytes) for the replay kind and as mutation bases."""

    def __init__(self, seed: int, options: FuzzOptions = FuzzOptions(), replay: Sequence[bytes] = ()):
        self.options = o = options.validate()
        if "replay" in o.kinds and not replay:
            raise FuzzError("kind 'replay' needs captured packets (replay=..., e.g. replay_from_tlog(path))")
        self.rng = random.Random(seed)
        src = o.source or ((255, 190) if o.target == "gcs" else (1, 191))
        self.mav = _mav(*src)
        self.wrong = _mav(*src)
        self.wrong.signing.secret_key = WRONG_KEY
        self.wrong.signing.sign_outgoing = True
        self._wrong_ticks = 0
        self.replay = [bytes(r) for r in replay]
        self._filler: list[bytes] = []
        self.sent: Counter[str] = Counter()
        self.regenerated = 0
        gcs = o.target == "gcs"
        self._garbage_makers = self._gcs_garbage() if gcs else self._autopilot_garbage()
        self._wellformed_makers = self._gcs_wellformed() if gcs else self._autopilot_wellformed()

    # ------------------------------------------------------------------------------------------- public
    def packet(self) -> tuple[str, bytes]:
        kind = self.rng.choice(self.options.kinds)
        data = getattr(self, f"_k_{kind}")()
        self.sent[kind] += 1
        return kind, data

    def packets(self, n: int) -> Iterator[tuple[str, bytes]]:
        for _ in range(n):
            yield self.packet()

    # ------------------------------------------------------------------------------------------- helpers
    def _pack(self, msg, v1: bool | None = None) -> bytes:
        if v1 is None:
            v1 = msg.id < 256 and self.rng.random() < self.options.mavlink1_share
        self.mav.seq = self.rng.randrange(256)
        return bytes(msg.pack(self.mav, force_mavlink1=v1))

    def _base(self) -> bytes:
        """A valid packet to mutate: well-formed, garbage-valued, or a replay packet."""
        r = self.rng.random()
        if self.replay and r < 0.2:
            return self.rng.choice(self.replay)
        makers = self._wellformed_makers if r < 0.6 else self._garbage_makers
        return self._pack(self.rng.choice(makers)())

    def _malformed(self, mutate: Callable[[bytearray], bytes | bytearray]) -> bytes:
        for _ in range(100):
            data = bytes(mutate(bytearray(self._base())))
            if not pymavlink_accepts(data):
                return data
            self.regenerated += 1
        raise RuntimeError("no malformed packet in 100 tries")  # pragma: no cover - would be a fuzzer bug

    def _targets(self) -> tuple[int, int]:
        r = self.rng.random()
        ts, tc = self.options.target_ids
        return (ts, tc) if r < 0.7 else (0, 0) if r < 0.85 else (ts, 0)

    def _pick(self, values):
        return self.rng.choice(values)

    def _small(self, lo: float, hi: float) -> float:
        return self.rng.uniform(lo, hi)

    def _junk_id(self, n_min: int) -> bytes:
        """A parameter id of random non-NUL bytes, n_min..16 long."""
        return bytes(b or 1 for b in self.rng.randbytes(self.rng.randrange(n_min, 17)))

    def _unit_q(self) -> list[float]:
        q = [self.rng.gauss(0.0, 1.0) for _ in range(4)]
        n = math.sqrt(sum(x * x for x in q)) or 1.0
        return [x / n for x in q]

    # ------------------------------------------------------------------------------------------- kinds
    def _k_random(self) -> bytes:
        n = self.rng.randrange(0, 301)
        data = bytearray(self.rng.randbytes(n))
        if n and self.rng.random() < 1 / 3:
            data[0] = self._pick((0xFD, 0xFE))
        while pymavlink_accepts(data):  # pragma: no cover - astronomically rare
            self.regenerated += 1
            data = bytearray(self.rng.randbytes(n))
        return bytes(data)

    def _k_truncated(self) -> bytes:
        return self._malformed(lambda b: b[:self.rng.randrange(len(b))])

    def _k_oversized(self) -> bytes:
        o = self.options
        n = self.rng.randrange(o.max_size + 1, max(o.max_size + 2, 8192)) if self.rng.random() < 0.95 \
            else self.rng.randrange(o.max_size + 1, 65000)
        if len(self._filler) < 64:  # garbage-valued packets to fill oversized datagrams with (made once)
            self._filler.append(self._pack(self.rng.choice(self._garbage_makers)()))
        out = bytearray()
        while len(out) < n:  # about half packets, half random bytes, in runs of up to 1 kB
            out += b"".join(self.rng.choices(self._filler, k=self.rng.randrange(1, 20)))
            out += self.rng.randbytes(self.rng.randrange(1, 1024))
        return bytes(out[:n])

    def _k_bitflip(self) -> bytes:
        def flip(b: bytearray) -> bytearray:
            for _ in range(self.rng.randint(1, 8)):
                i = self.rng.randrange(len(b) * 8)
                b[i // 8] ^= 1 << (i % 8)
            return b
        return self._malformed(flip)

    def _k_bad_crc(self) -> bytes:
        def crc(b: bytearray) -> bytearray:
            i = len(b) - 2 - (13 if b[0] == 0xFD and b[2] & 1 else 0)
            x = self.rng.randrange(1, 65536)
            b[i] ^= x & 0xFF
            b[i + 1] ^= x >> 8
            return b
        return self._malformed(crc)

    def _k_bad_length(self) -> bytes:
        def length(b: bytearray) -> bytearray:
            b[1] = (b[1] + self.rng.randrange(1, 256)) % 256
            return b
        return self._malformed(length)

    def _k_bad_magic(self) -> bytes:
        def magic(b: bytearray) -> bytearray:
            b[0] = self._pick([x for x in range(256) if x not in (0xFD, 0xFE)])
            return b
        return self._malformed(magic)

    def _k_bad_msgid(self) -> bytes:
        def msgid(b: bytearray) -> bytearray:
            if b[0] == 0xFD:
                new = self.rng.randrange(1 << 24)
                b[7], b[8], b[9] = new & 0xFF, (new >> 8) & 0xFF, new >> 16
            else:
                b[5] = (b[5] + self.rng.randrange(1, 256)) % 256
            return b
        return self._malformed(msgid)

    def _k_bad_flags(self) -> bytes:
        def flags(b: bytearray) -> bytearray:
            if b[0] != 0xFD:  # a MAVLink 1 base: make it a v2 header claim
                b[0] = 0xFD
            b[2] |= self.rng.randrange(1, 128) << 1
            return b
        return self._malformed(flags)

    def _k_garbage(self) -> bytes:
        return self._pack(self.rng.choice(self._garbage_makers)())

    def _k_wellformed(self) -> bytes:
        return self._pack(self.rng.choice(self._wellformed_makers)())

    def _k_wrong_key(self) -> bytes:
        msg = self.rng.choice(self._wellformed_makers + self._garbage_makers)()
        s = self.wrong.signing
        s.link_id = self.rng.randrange(256)
        self._wrong_ticks += 1
        s.timestamp = self._wrong_ticks + (self.rng.randrange(1 << 46) if self.rng.random() < 0.5 else 0)
        self.wrong.seq = self.rng.randrange(256)
        return bytes(msg.pack(self.wrong))

    def _k_replay(self) -> bytes:
        return self.rng.choice(self.replay)

    # ------------------------------------------------------------------------------------------- GCS port
    def _command(self, command: int, p: Sequence[float], as_int: bool | None = None, frame: int | None = None):
        ts, tc = self._targets()
        if as_int is None:
            as_int = self.rng.random() < 0.3
        if as_int:
            def fixed(v: float) -> int:  # COMMAND_INT x, y: int32
                return int(max(-2 ** 31, min(2 ** 31 - 1, v))) if math.isfinite(v) else 2 ** 31 - 1
            f = frame if frame is not None else self._pick((MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT, MAV.MAV_FRAME_LOCAL_NED,
                                                            MAV.MAV_FRAME_GLOBAL, self.rng.randrange(256)))
            return self.mav.command_int_encode(ts, tc, f, command, 0, 0, p[0], p[1], p[2], p[3], fixed(p[4]),
                                               fixed(p[5]), p[6])
        return self.mav.command_long_encode(ts, tc, command, self.rng.randrange(3), *p)

    def _rand_params(self) -> list[float]:
        return [self._pick(GARBAGE + (0.0, 1.0)) for _ in range(7)]

    def _gcs_garbage(self) -> list[Callable]:
        C = MAV

        def arm():
            p = self._rand_params()
            p[0] = self._pick(BAD_INDEX)
            return self._command(C.MAV_CMD_COMPONENT_ARM_DISARM, p)

        def takeoff():
            p = self._rand_params()
            p[6] = self._pick(HUGE)
            return self._command(C.MAV_CMD_NAV_TAKEOFF, p)

        def set_mode_cmd():
            p = [float(C.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(self._pick((3, 4))),
                 float(self._pick((2, 3, 4, 6)))] + [self._pick(GARBAGE) for _ in range(4)]
            p[self.rng.randrange(3)] = self._pick(BAD_INDEX)
            return self._command(C.MAV_CMD_DO_SET_MODE, p)

        def interval():
            p = self._rand_params()
            if self.rng.random() < 0.5:
                p[0] = self._pick(BAD_INDEX)
            else:
                p[0] = float(self._pick(STREAMED_IDS))
                p[1] = self._pick(GARBAGE + (-2.0,))
            return self._command(C.MAV_CMD_SET_MESSAGE_INTERVAL, p)

        def mission_start():
            p = self._rand_params()
            p[0], p[1] = (self._pick(HUGE + (-1.0, 0.5)), 0.0) if self.rng.random() < 0.5 else \
                (0.0, self._pick(HUGE + (0.5, -2.0)))
            return self._command(C.MAV_CMD_MISSION_START, p)

        def experiment():
            p = self._rand_params()
            if self.rng.random() < 0.5:
                p[0] = self._pick(BAD_INDEX)
            else:
                p[0] = float(self.rng.randrange(3))
                p[1] = self._pick(HUGE + (-1.0,))
            return self._command(C.MAV_CMD_USER_1, p)

        def unknown_cmd():
            return self._command(self._pick((0, 1, 999, 31999, 65535, self.rng.randrange(65536))), self._rand_params())

        def request():
            p = self._rand_params()
            p[0] = self._pick(BAD_INDEX)
            return self._command(self._pick((C.MAV_CMD_REQUEST_MESSAGE, C.MAV_CMD_GET_MESSAGE_INTERVAL)), p)

        def set_mode_msg():
            return self.mav.set_mode_encode(self._targets()[0], self.rng.randrange(256), self.rng.getrandbits(32))

        def param_set():
            ts, tc = self._targets()
            name = self._pick(self.options.param_names).encode() if self.rng.random() < 0.8 else \
                self._junk_id(1)
            return self.mav.param_set_encode(ts, tc, name, self._pick(GARBAGE), self.rng.randrange(256))

        def param_read():
            ts, tc = self._targets()
            name = self._junk_id(0)
            return self.mav.param_request_read_encode(ts, tc, name, self._pick((-1, 999, 32767, -32768)))

        def mission_count():
            ts, tc = self._targets()
            if self.rng.random() < 0.5:
                return self.mav.mission_count_encode(ts, tc, self.rng.randrange(201, 65536), 0)
            return self.mav.mission_count_encode(ts, tc, self.rng.randrange(65536), self.rng.randrange(1, 256))

        def mission_clear():
            ts, tc = self._targets()
            return self.mav.mission_clear_all_encode(ts, tc, self.rng.randrange(1, 255))

        def mission_item_int():
            ts, tc = self._targets()
            z = self._pick(GARBAGE)
            return self.mav.mission_item_int_encode(
                ts, tc, self.rng.randrange(65536), self.rng.randrange(256), self._pick((16, 22, 21, 65535)),
                self.rng.randrange(256), self.rng.randrange(256), self._pick(GARBAGE), self._pick(GARBAGE),
                self._pick(GARBAGE), self._pick(GARBAGE), self._pick((2 ** 31 - 1, -2 ** 31)),
                self._pick((2 ** 31 - 1, -2 ** 31)), z, self.rng.randrange(256))

        def mission_item():
            ts, tc = self._targets()
            return self.mav.mission_item_encode(
                ts, tc, self.rng.randrange(65536), self.rng.randrange(256), self._pick((16, 22, 21)),
                0, 1, 0.0, 0.0, 0.0, 0.0, self._pick(GARBAGE), self._pick(GARBAGE), self._pick(GARBAGE), 0)

        def mission_request():
            ts, tc = self._targets()
            return self.mav.mission_request_int_encode(ts, tc, self.rng.randrange(1000, 65536), self.rng.randrange(256))

        return [arm, takeoff, set_mode_cmd, interval, mission_start, experiment, unknown_cmd, request, set_mode_msg,
                param_set, param_read, mission_count, mission_clear, mission_item_int, mission_item, mission_request]

    def _gcs_wellformed(self) -> list[Callable]:
        C = MAV
        modes = ((3, 0), (4, 2), (4, 3), (4, 4), (4, 6), (6, 0))

        def command():
            k = self.rng.randrange(9)
            if k == 0:
                return self._command(C.MAV_CMD_COMPONENT_ARM_DISARM,
                                     [float(self.rng.randrange(2)), self._pick((0.0, 21196.0))] + [0.0] * 5)
            if k == 1:
                return self._command(C.MAV_CMD_NAV_TAKEOFF, [0.0] * 6 + [self._pick((NAN, self._small(0.3, 2.5)))],
                                     frame=C.MAV_FRAME_GLOBAL_RELATIVE_ALT)
            if k == 2:
                return self._command(C.MAV_CMD_NAV_LAND, [0.0] * 7)
            if k == 3:
                main, sub = self._pick(modes)
                return self._command(C.MAV_CMD_DO_SET_MODE, [1.0, float(main), float(sub)] + [0.0] * 4)
            if k == 4:
                return self._command(C.MAV_CMD_SET_MESSAGE_INTERVAL,
                                     [float(self._pick(STREAMED_IDS)), self._pick((-1.0, 0.0, 1e5, 1e6))] + [0.0] * 5)
            if k == 5:
                return self._command(C.MAV_CMD_REQUEST_MESSAGE, [float(self._pick(STREAMED_IDS + (148,)))] + [0.0] * 6)
            if k == 6:
                return self._command(C.MAV_CMD_MISSION_START, [0.0] * 7)
            if k == 7:
                return self._command(C.MAV_CMD_USER_1,
                                     [float(self.rng.randrange(3)), self._small(0.3, 1.5)] + [0.0] * 5)
            return self._command(self.rng.randrange(65536), [self._small(-10, 10) for _ in range(7)])

        def param_set():
            ts, tc = self._targets()
            return self.mav.param_set_encode(ts, tc, self._pick(self.options.param_names).encode(),
                                             self._small(0.0, 3.0), C.MAV_PARAM_TYPE_REAL32)

        def param_request():
            ts, tc = self._targets()
            if self.rng.random() < 0.5:
                return self.mav.param_request_list_encode(ts, tc)
            return self.mav.param_request_read_encode(ts, tc, self._pick(self.options.param_names).encode(), -1)

        def mission():
            ts, tc = self._targets()
            k = self.rng.randrange(6)
            if k == 0:
                return self.mav.mission_count_encode(ts, tc, self.rng.randrange(0, 6), 0)
            if k == 1:
                return self.mav.mission_item_int_encode(ts, tc, self.rng.randrange(5), C.MAV_FRAME_LOCAL_NED, 16, 0, 1,
                                                        0.0, 0.0, 0.0, NAN, self.rng.randrange(-20000, 20000),
                                                        self.rng.randrange(-15000, 15000), self._small(-2.0, -0.5), 0)
            if k == 2:
                return self.mav.mission_clear_all_encode(ts, tc, 0)
            if k == 3:
                return self.mav.mission_request_list_encode(ts, tc, 0)
            if k == 4:
                return self.mav.mission_request_int_encode(ts, tc, self.rng.randrange(5), 0)
            return self.mav.mission_ack_encode(ts, tc, 0, 0)

        def set_mode_msg():
            main, sub = self._pick(modes)
            return self.mav.set_mode_encode(1, 1, (main << 16) | (sub << 24))

        def heartbeat():
            return self.mav.heartbeat_encode(C.MAV_TYPE_GCS, C.MAV_AUTOPILOT_INVALID, 0, 0, 0)

        def ping():
            return self.mav.ping_encode(self.rng.getrandbits(63), self.rng.getrandbits(32), 0, 0)

        return [command, command, command, param_set, param_request, mission, set_mode_msg, heartbeat, ping]

    # ------------------------------------------------------------------------------------------- autopilot port
    def _attitude_target(self, q, rates, thrust, mask: int = 0):
        ts, tc = self._targets()
        return self.mav.set_attitude_target_encode(self.rng.getrandbits(32), ts, tc, mask, list(q), *rates, thrust)

    def _autopilot_garbage(self) -> list[Callable]:
        C = MAV

        def setpoint():
            q, rates, thrust, mask = self._unit_q(), [self._small(-1, 1) for _ in range(3)], self._small(0, 1), 0
            k = self.rng.randrange(5)
            if k == 0:  # a non-finite quaternion component (attitude not ignored)
                q[self.rng.randrange(4)] = self._pick((NAN, INF, -INF))
            elif k == 1:  # far from unit norm
                q = self._pick(([2.0, 0, 0, 0], [0.0, 0, 0, 0], [0.5, 0, 0, 0], [1e38, 0, 0, 0], [0.7, 0.7, 0.7, 0.7]))
            elif k == 2:  # a rate that is not a rate (that rate not ignored)
                i = self.rng.randrange(3)
                rates[i] = self._pick(GARBAGE + (1e4, -500.0))
                mask = self._pick((0, 128))
            elif k == 3:
                thrust = self._pick(GARBAGE + (-0.5, 1.5, 2.0))
                mask = self._pick((0, 1, 7, 128))
            else:  # thrust ignored: not a setpoint we can fly
                mask = 64 | self.rng.randrange(256)
            return self._attitude_target(q, rates, thrust, mask)

        def pose():
            q, p = self._unit_q(), [self._small(-2, 2), self._small(-2, 2), self._small(-2, 0)]
            if self.rng.random() < 0.5:
                q[self.rng.randrange(4)] = self._pick((NAN, INF, -INF, 2.0, 1e38))
            else:
                p[self.rng.randrange(3)] = self._pick(GARBAGE + (1e4, -1e5))
            return self.mav.att_pos_mocap_encode(self.rng.getrandbits(64), q, *p)

        def arm():
            p = self._rand_params()
            if self.rng.random() < 0.5:
                p[0] = self._pick(BAD_INDEX)
            else:  # disarm without a valid force code: refused in flight
                p[0], p[1] = 0.0, self._pick(GARBAGE)
            ts, tc = self._targets()
            return self.mav.command_long_encode(ts, tc, C.MAV_CMD_COMPONENT_ARM_DISARM, 0, *p)

        def other_command():
            ts, tc = self._targets()
            return self.mav.command_long_encode(ts, tc, self.rng.randrange(65536), 0, *self._rand_params())

        def heartbeat():
            r = self.rng
            return self.mav.heartbeat_encode(r.randrange(256), r.randrange(256), r.randrange(256), r.getrandbits(32),
                                             r.randrange(256))

        return [setpoint, setpoint, setpoint, pose, pose, arm, other_command, heartbeat]

    def _autopilot_wellformed(self) -> list[Callable]:
        C = MAV

        def setpoint():
            return self._attitude_target(self._unit_q(), [self._small(-3, 3) for _ in range(3)], self._small(0, 1),
                                         self._pick((0, 0, 7, 128)))

        def pose():
            return self.mav.att_pos_mocap_encode(self.rng.getrandbits(40), self._unit_q(), self._small(-2, 2),
                                                 self._small(-2, 2), self._small(-2, 0))

        def arm():
            ts, tc = self._targets()
            return self.mav.command_long_encode(ts, tc, C.MAV_CMD_COMPONENT_ARM_DISARM, 0, float(self.rng.randrange(2)),
                                                self._pick((0.0, 21196.0)), 0, 0, 0, 0, 0)

        def heartbeat():
            return self.mav.heartbeat_encode(C.MAV_TYPE_ONBOARD_CONTROLLER, C.MAV_AUTOPILOT_INVALID, 0, 0, 0)

        return [setpoint, setpoint, pose, arm, heartbeat]


# ----------------------------------------------------------------------------------------------- capture, send
def replay_from_tlog(path: str | Path, source: tuple[int, int] | None = None, signed_only: bool = True,
                     limit: int = 10000) -> list[bytes]:
    """Packets of a .tlog (bridge/tlog.py format: 8-byte timestamp, packet) for replay: those from ``source``
    (system, component) if given, signed ones only if ``signed_only``; at most ``limit``."""
    data = Path(path).read_bytes()
    out: list[bytes] = []
    pos, n = 0, len(data)
    while pos + 8 + 3 <= n and len(out) < limit:
        h = pos + 8
        magic, plen = data[h], data[h + 1]
        if magic == 0xFD:
            signed = bool(data[h + 2] & 1)
            size, sys_i = 12 + plen + (13 if signed else 0), h + 5
        elif magic == 0xFE:
            signed, size, sys_i = False, 8 + plen, h + 3
        else:
            raise FuzzError(f"{path}: not a tlog of MAVLink packets (byte {h})")
        if h + size > n:
            break
        if (not signed_only or signed) and (source is None or (data[sys_i], data[sys_i + 1]) == tuple(source)):
            out.append(data[h:h + size])
        pos = h + size
    return out


@dataclass
class SendStats:
    """What ``send`` did: datagrams and bytes sent, errors (e.g. buffer full), wall time [s], rate [1/s]; t_start,
    t_end: time.monotonic() [s] at the first and after the last send (the flood's window, comparable across
    processes on Linux)."""

    sent: int = 0
    bytes: int = 0
    errors: int = 0
    wall_s: float = 0.0
    by_kind: dict = field(default_factory=dict)
    t_start: float = 0.0
    t_end: float = 0.0

    @property
    def rate(self) -> float:
        return self.sent / self.wall_s if self.wall_s > 0 else 0.0

    def as_dict(self) -> dict:
        return {"sent": self.sent, "bytes": self.bytes, "errors": self.errors, "wall_s": round(self.wall_s, 3),
                "rate_per_s": round(self.rate), "by_kind": dict(self.by_kind),
                "t_start_monotonic": round(self.t_start, 4), "t_end_monotonic": round(self.t_end, 4)}


def send(address: tuple[str, int], datagrams: Sequence[tuple[str, bytes]] | Iterator[tuple[str, bytes]],
         rate_per_s: float = 0.0, sockets: int = 1, stop: Callable[[], bool] | None = None) -> SendStats:
    """Send (kind, bytes) datagrams to address over UDP, from ``sockets`` source ports in turn, at
    ``rate_per_s`` (0: as fast as the socket takes them, a flood); ``stop()`` True ends early."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(max(1, sockets))]
    st = SendStats()
    kinds: Counter[str] = Counter()
    st.t_start = time.monotonic()
    t0 = time.perf_counter()
    try:
        for i, (kind, data) in enumerate(datagrams):
            if stop is not None and i % 256 == 0 and stop():
                break
            if rate_per_s > 0:
                due = t0 + i / rate_per_s
                now = time.perf_counter()
                if due > now:
                    time.sleep(due - now)
            try:
                socks[i % len(socks)].sendto(data, address)
                st.sent += 1
                st.bytes += len(data)
                kinds[kind] += 1
            except OSError:  # ENOBUFS, EMSGSIZE (a 64 kB datagram), a refused port (ICMP)
                st.errors += 1
    finally:
        st.wall_s = time.perf_counter() - t0
        st.t_end = time.monotonic()
        for s in socks:
            s.close()
    st.by_kind = dict(kinds)
    return st


def _kinds(text: str) -> tuple[str, ...]:
    if text == "malformed":
        return MALFORMED
    if text == "all":
        return KINDS
    kinds = tuple(k.strip() for k in text.split(",") if k.strip())
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise FuzzError(f"--kinds: unknown {', '.join(bad)} (malformed, all, or a list of {', '.join(KINDS)})")
    return kinds


def main(argv: list[str] | None = None) -> int:
    """``python -m bridge.fuzz``: send hostile datagrams to a MAVLink UDP port; prints a JSON summary."""
    ap = argparse.ArgumentParser(prog="python -m bridge.fuzz", description=__doc__.split("\n\n")[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True, help="the UDP port (14550 GCS, 14580 the sim's autopilot)")
    ap.add_argument("--target", choices=TARGETS, default=None,
                    help="which messages to mutate (default: autopilot for port 14580, else gcs)")
    ap.add_argument("--count", type=int, default=10000, help="datagrams to send (default 10000)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kinds", default="malformed",
                    help="malformed (default: nothing a correct receiver may act on), all, or a comma list of "
                         + ", ".join(KINDS))
    ap.add_argument("--rate", type=float, default=0.0, help="datagrams per second (default 0: flood)")
    ap.add_argument("--sockets", type=int, default=1, help="source ports to send from in turn (default 1)")
    ap.add_argument("--replay-tlog", metavar="PATH", help="a .tlog whose signed packets the replay kind resends")
    ap.add_argument("--max-size", type=int, default=2048, help="the receiver's datagram bound (default 2048)")
    a = ap.parse_args(argv)
    try:
        if a.count < 0 or not 0 <= a.port <= 65535:
            raise FuzzError("--count must be >= 0 and --port in [0, 65535]")
        target = a.target or ("autopilot" if a.port == 14580 else "gcs")
        replay = replay_from_tlog(a.replay_tlog) if a.replay_tlog else []
        kinds = _kinds(a.kinds)
        if "replay" in kinds and not replay:
            kinds = tuple(k for k in kinds if k != "replay")  # "all" without a capture
        fz = MavlinkFuzzer(a.seed, FuzzOptions(target=target, kinds=kinds, max_size=a.max_size), replay)
        t0 = time.process_time()
        packets = list(fz.packets(a.count))
        gen_cpu = time.process_time() - t0
    except (FuzzError, OSError) as e:
        print(f"python -m bridge.fuzz: error: {e}", file=sys.stderr)
        return 2
    st = send((a.host, a.port), packets, a.rate, a.sockets)
    print(json.dumps({"target": target, "address": f"{a.host}:{a.port}", "seed": a.seed, **st.as_dict(),
                      "generate_cpu_s": round(gen_cpu, 3), "regenerated": fz.regenerated}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
