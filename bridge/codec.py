"""MAVLink 2 encoding/decoding over any byte transport (pymavlink's generated common dialect).

A ``MavEndpoint`` packs messages to bytes and parses received bytes back; malformed or corrupted bytes are
counted and dropped, never raised into the caller's loop.
"""
from __future__ import annotations

from typing import Protocol

from pymavlink.dialects.v20 import common as mavlink2

MAV = mavlink2


class Transport(Protocol):
    """A datagram link: ``write`` sends one datagram, ``read`` returns the datagrams received since the last
    read, oldest first."""

    def write(self, data: bytes) -> None: ...

    def read(self) -> list[bytes]: ...


class _NullFile:
    def write(self, data: bytes) -> None:  # pymavlink wants a file for its *_send helpers; we do not use it
        pass


class MavEndpoint:
    """One MAVLink system/component on a transport."""

    def __init__(self, transport: Transport, system_id: int, component_id: int):
        self.transport = transport
        self.mav = mavlink2.MAVLink(_NullFile(), srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.bad_packets = 0
        self.received = 0

    def send(self, msg: mavlink2.MAVLink_message) -> bytes:
        """Pack and send one message; returns the bytes sent."""
        data = msg.pack(self.mav)
        self.transport.write(data)
        return data

    def poll(self) -> list[mavlink2.MAVLink_message]:
        """Messages received since the last poll, in order; corrupt packets are dropped and counted.

        Each datagram is parsed on its own, so a truncated or corrupt datagram cannot swallow the next one."""
        out = []
        for data in self.transport.read():
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception:  # pymavlink raises on some malformed input even in robust mode
                msgs = []
                self.bad_packets += 1
            if self.mav.buf_index < len(self.mav.buf):  # a partial packet left over: drop it
                self.bad_packets += 1
            self._reset_parser()
            for m in msgs:
                if m.get_type() == "BAD_DATA" or m.get_type().startswith("UNKNOWN"):
                    self.bad_packets += 1
                else:
                    out.append(m)
        self.received += len(out)
        return out

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        self.mav.have_prefix_error = False
