"""MAVLink 2 encoding/decoding over any byte transport (pymavlink's generated common dialect).

A ``MavEndpoint`` packs messages to bytes and parses received bytes back; malformed or corrupted bytes are
counted and dropped, never raised into the caller's loop.

Framing (hostile input): each datagram must hold whole MAVLink 1/2 packets back to back, the first at byte 0
(as every UDP MAVLink sender writes them). The header alone says where a packet ends, so the datagram is split
without scanning: bytes that do not start a packet (no 0xFD/0xFE magic where a packet must start), a packet
cut short, a MAVLink 2 packet with unknown incompatibility flags, one whose CRC or length is wrong, or an
unknown message id drop the rest of the datagram (or that packet) and count one ``bad_packets``, by reason in
``drops`` ("junk", "truncated", "flags", "crc", "unknown"). The cost of a junk datagram is a few byte
compares, whatever its length.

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
DROP_REASONS = ("junk", "truncated", "flags", "crc", "unknown")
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
        """Packets (or junk stretches) dropped before they could be used: the sum of ``drops``."""
        self.drops: dict[str, int] = {k: 0 for k in DROP_REASONS}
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

        Each datagram is parsed on its own, so a truncated or corrupt datagram cannot swallow the next one. The
        sender of an accepted message becomes a client of a learning transport (bridge/udp.py ``confirm``);
        with signing on, a sender of unsigned messages only (a HEARTBEAT: a ground station without the key
        watching) is an untrusted client, which never takes the place of one that signs."""
        out = []
        confirm = getattr(self.transport, "confirm", None)  # transports that learn their clients (bridge/udp.py)
        signing = self.signing
        for data in self.transport.read():
            accepted = trusted = False
            for m in self._decode_datagram(data):
                if signing is None or signing.accept(m):
                    out.append(m)
                    accepted = True
                    trusted = trusted or signing is None or m.get_signed()
                    if self.tap is not None:
                        self._tap(bytes(m.get_msgbuf()), False)
            if confirm is not None and accepted and hasattr(data, "addr"):
                if trusted:
                    confirm(data.addr)
                else:
                    confirm(data.addr, False)
        self.received += len(out)
        return out

    def _drop(self, reason: str) -> None:
        self.drops[reason] += 1
        self.bad_packets += 1

    def _decode_datagram(self, data: bytes) -> list[mavlink2.MAVLink_message]:
        """The packets of one datagram, decoded; what is bad is counted and dropped (see the module doc)."""
        msgs = []
        pos, n = 0, len(data)
        if n == 0:
            self._drop("junk")
        while pos < n:
            magic = data[pos]
            if magic == mavlink2.PROTOCOL_MARKER_V2:
                if pos + 3 > n:
                    self._drop("truncated")
                    break
                flags = data[pos + 2]
                if flags & ~mavlink2.MAVLINK_IFLAG_SIGNED:
                    self._drop("flags")
                    break
                size = mavlink2.HEADER_LEN_V2 + 2 + data[pos + 1] + (
                    mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN if flags & mavlink2.MAVLINK_IFLAG_SIGNED else 0)
            elif magic == mavlink2.PROTOCOL_MARKER_V1:
                if pos + 2 > n:
                    self._drop("truncated")
                    break
                size = mavlink2.HEADER_LEN_V1 + 2 + data[pos + 1]
            else:
                self._drop("junk")  # no packet starts here: the rest of the datagram is not MAVLink
                break
            if pos + size > n:
                self._drop("truncated")
                break
            try:
                m = self._rx.decode(bytearray(data[pos:pos + size]))
            except Exception:  # MAVError (CRC, length), or anything pymavlink raises on a hostile packet
                self._drop("crc")
            else:
                if isinstance(m, mavlink2.MAVLink_unknown) or m.get_type() == "BAD_DATA":
                    self._drop("unknown")
                else:
                    msgs.append(m)
            pos += size
        return msgs
