"""MAVLink 2 encoding/decoding over any byte transport (pymavlink's generated common dialect).

A ``MavEndpoint`` packs messages to bytes and parses received bytes back; malformed or corrupted bytes are
counted and dropped, never raised into the caller's loop.

Options: ``signing`` (bridge.signing.MessageSigner): sign what is sent, drop what arrives unsigned, badly
signed or replayed (counted by the signer, not in ``bad_packets``); ``tap(data, outgoing)``: called with the
bytes of every packet sent and of every accepted packet received (e.g. bridge.tlog.TlogWriter); a tap that
raises is counted in ``tap_errors``, never raised.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Protocol

from pymavlink.dialects.v20 import common as mavlink2

if TYPE_CHECKING:
    from bridge.signing import MessageSigner

MAV = mavlink2
Tap = Callable[[bytes, bool], None]  # (packet bytes, outgoing)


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

    def __init__(self, transport: Transport, system_id: int, component_id: int,
                 signing: "MessageSigner | None" = None, tap: Tap | None = None):
        self.transport = transport
        self.mav = mavlink2.MAVLink(_NullFile(), srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self._rx = self.mav  # the parser; its own object once signing is on (see enable_signing)
        self.signing: "MessageSigner | None" = None
        self.tap = tap
        self.tap_errors = 0
        self.bad_packets = 0
        self.received = 0
        if signing is not None:
            self.enable_signing(signing)

    def enable_signing(self, signer: "MessageSigner") -> None:
        """Sign outgoing packets and check incoming ones with ``signer``. Incoming packets are parsed by a
        MAVLink object without the key, so pymavlink's own check (which records a stream's timestamp before
        checking the signature) never runs; the signer checks instead."""
        signer.attach(self.mav)
        self._rx = mavlink2.MAVLink(_NullFile(), srcSystem=self.mav.srcSystem, srcComponent=self.mav.srcComponent)
        self._rx.robust_parsing = True
        self.signing = signer

    def _tap(self, data: bytes, outgoing: bool) -> None:
        try:
            self.tap(data, outgoing)
        except Exception:  # a full disk must not stop the vehicle's loop
            self.tap_errors += 1

    def send(self, msg: mavlink2.MAVLink_message) -> bytes:
        """Pack and send one message; returns the bytes sent."""
        if self.signing is not None:
            self.signing.before_send()
        data = msg.pack(self.mav)
        self.transport.write(data)
        if self.tap is not None:
            self._tap(data, True)
        return data

    def poll(self) -> list[mavlink2.MAVLink_message]:
        """Messages received since the last poll, in order; corrupt packets are dropped and counted.

        Each datagram is parsed on its own, so a truncated or corrupt datagram cannot swallow the next one."""
        out = []
        confirm = getattr(self.transport, "confirm", None)  # transports that learn their clients (bridge/udp.py)
        for data in self.transport.read():
            n_before = len(out)
            try:
                msgs = self._rx.parse_buffer(data) or []
            except Exception:  # pymavlink raises on some malformed input even in robust mode
                msgs = []
                self.bad_packets += 1
            if self._rx.buf_index < len(self._rx.buf):  # a partial packet left over: drop it
                self.bad_packets += 1
            self._reset_parser()
            for m in msgs:
                if m.get_type() == "BAD_DATA" or m.get_type().startswith("UNKNOWN"):
                    self.bad_packets += 1
                elif self.signing is None or self.signing.accept(m):
                    out.append(m)
                    if self.tap is not None:
                        self._tap(bytes(m.get_msgbuf()), False)
            if confirm is not None and len(out) > n_before and hasattr(data, "addr"):
                confirm(data.addr)
        self.received += len(out)
        return out

    def _reset_parser(self) -> None:
        self._rx.buf = bytearray()
        self._rx.buf_index = 0
        self._rx.expected_length = mavlink2.HEADER_LEN_V1 + 2
        self._rx.have_prefix_error = False
