"""A UDP datagram Transport (bridge.codec.Transport) on a non-blocking socket.

Server use: bind (host, port) (port 0: any free port, see ``address``); ``write`` sends to every client heard
from in the last ``client_timeout_s`` (at most ``max_clients``, the most recent kept) plus the optional fixed
``peer``. A sender becomes a client only when its datagram is confirmed: the datagrams ``read`` returns are
``Datagram`` objects (bytes with the sender's ``addr``), and the endpoint calls ``confirm(addr)`` for those that
held an accepted MAVLink message (bridge.codec.MavEndpoint does), so garbage, bad signatures and floods from
spoofed addresses never take a client's place. ``learn_unconfirmed=True`` learns every sender (the old way).
A client is *trusted* unless confirmed with ``trusted=False`` (on a signed link: it sent only unsigned
HEARTBEATs); when the list is full, an expired client goes first, then the oldest untrusted one, and only then
the oldest trusted one, so a flood of unsigned HEARTBEATs from many addresses cannot push out a ground
station that signs.
Client use: no bind, a ``peer`` only. ``peer_only=True`` (client use only) drops datagrams from any address
but the peer's, counted in ``foreign`` (the port is ephemeral, but whoever finds it could otherwise write into
the link).

``read`` is bounded: at most ``max_datagrams`` per call (the rest wait in the socket for the next call, whose
kernel buffer drops what overflows); datagrams longer than ``max_size`` bytes are dropped and counted
(``oversized``; they count towards ``max_datagrams``, so a flood of them costs a bounded read too). Socket errors
on send (no route, buffer full, ICMP port unreachable from a gone client) are counted, never raised: a GCS going
away must not stop the loop.
"""
from __future__ import annotations

import socket
import time
from collections import OrderedDict
from typing import Callable

Address = tuple[str, int]


class Datagram(bytes):
    """A received datagram: its bytes, and ``addr`` (host, port), its sender."""

    addr: Address

    def __new__(cls, data: bytes, addr: Address) -> "Datagram":
        d = super().__new__(cls, data)
        d.addr = addr
        return d


class UdpTransport:
    """Non-blocking UDP transport. ``clock`` [s] (default time.monotonic) ages the client list."""

    def __init__(self, bind: Address | None = None, peer: Address | None = None, *, max_datagrams: int = 64,
                 max_size: int = 2048, max_clients: int = 8, client_timeout_s: float = 10.0,
                 clock: Callable[[], float] = time.monotonic, learn_unconfirmed: bool = False,
                 peer_only: bool = False):
        if bind is None and peer is None:
            raise ValueError("UdpTransport needs a bind address, a peer, or both")
        if max_datagrams < 1 or max_size < 1 or max_clients < 0:
            raise ValueError("max_datagrams and max_size must be >= 1, max_clients >= 0")
        if peer_only and (peer is None or bind is not None):
            raise ValueError("peer_only needs a peer and no bind address (client use)")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        if bind is not None:
            self.sock.bind(bind)
        self.peer = peer
        self.max_datagrams = max_datagrams
        self.max_size = max_size
        self.max_clients = max_clients
        self.client_timeout_s = client_timeout_s
        self.clock = clock
        self.learn_unconfirmed = learn_unconfirmed
        self._clients: OrderedDict[Address, tuple[float, bool]] = OrderedDict()  # addr -> (last heard, trusted)
        self._peer_only = None
        if peer_only:  # client use: only the peer may write to us
            try:
                self._peer_only = (socket.gethostbyname(peer[0]), int(peer[1]))
            except OSError:
                self._peer_only = (peer[0], int(peer[1]))
        self.oversized = 0
        self.foreign = 0
        self.send_errors = 0
        self.datagrams_in = 0
        self.datagrams_out = 0

    @property
    def address(self) -> Address:
        """The local (host, port) the socket is bound to."""
        return self.sock.getsockname()

    @property
    def clients(self) -> list[Address]:
        """Senders heard from within client_timeout_s, oldest first."""
        now = self.clock()
        return [a for a, (t, _) in self._clients.items() if now - t <= self.client_timeout_s]

    def read(self) -> list[Datagram]:
        """Up to max_datagrams datagrams waiting now, oldest first (never blocks)."""
        out: list[Datagram] = []
        for _ in range(self.max_datagrams):
            try:
                data, addr = self.sock.recvfrom(self.max_size + 1)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port-unreachable reported on the next recv (Linux): skip it
                continue
            if len(data) > self.max_size:
                self.oversized += 1
                continue
            if self._peer_only is not None and addr[:2] != self._peer_only:
                self.foreign += 1
                continue
            self.datagrams_in += 1
            if self.learn_unconfirmed:
                self.confirm(addr)
            out.append(Datagram(data, addr))
        return out

    def confirm(self, addr: Address, trusted: bool = True) -> None:
        """Make addr a client (refresh it): its datagram held a valid, accepted message; ``trusted`` False: an
        unauthenticated one (see the module doc). A trusted client stays trusted until it expires."""
        if self.max_clients == 0 or addr == self.peer:
            return
        now = self.clock()
        old = self._clients.pop(addr, None)
        if old is not None and now - old[0] <= self.client_timeout_s:
            trusted = trusted or old[1]
        self._clients[addr] = (now, trusted)
        while len(self._clients) > self.max_clients:
            self._clients.pop(self._evictee(now))

    def _evictee(self, now: float) -> Address:
        """The client to forget: an expired one, else the oldest untrusted one, else the oldest."""
        oldest_untrusted = None
        for a, (t, trusted) in self._clients.items():  # oldest first
            if now - t > self.client_timeout_s:
                return a
            if not trusted and oldest_untrusted is None:
                oldest_untrusted = a
        return oldest_untrusted if oldest_untrusted is not None else next(iter(self._clients))

    def write(self, data: bytes) -> None:
        """Send one datagram to the fixed peer and every live client."""
        targets = self.clients
        if self.peer is not None and self.peer not in targets:
            targets.append(self.peer)
        for addr in targets:
            try:
                self.sock.sendto(data, addr)
                self.datagrams_out += 1
            except OSError:
                self.send_errors += 1

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> "UdpTransport":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
