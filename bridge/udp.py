"""A UDP datagram Transport (bridge.codec.Transport) on a non-blocking socket.

Server use: bind (host, port) (port 0: any free port, see ``address``); ``write`` sends to every client heard
from in the last ``client_timeout_s`` (at most ``max_clients``, the most recent kept) plus the optional fixed
``peer``. A sender becomes a client only when its datagram is confirmed: the datagrams ``read`` returns are
``Datagram`` objects (bytes with the sender's ``addr``), and the endpoint calls ``confirm(addr)`` for those that
held an accepted MAVLink message (bridge.codec.MavEndpoint does), so garbage, bad signatures and floods from
spoofed addresses never take a client's place. ``learn_unconfirmed=True`` learns every sender (the old way).
Client use: no bind, a ``peer`` only.

``read`` is bounded: at most ``max_datagrams`` per call (the rest wait in the socket for the next call);
datagrams longer than ``max_size`` bytes are dropped and counted. Socket errors on send (no route, buffer full,
ICMP port unreachable from a gone client) are counted, never raised: a GCS going away must not stop the loop.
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
                 clock: Callable[[], float] = time.monotonic, learn_unconfirmed: bool = False):
        if bind is None and peer is None:
            raise ValueError("UdpTransport needs a bind address, a peer, or both")
        if max_datagrams < 1 or max_size < 1 or max_clients < 0:
            raise ValueError("max_datagrams and max_size must be >= 1, max_clients >= 0")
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
        self._clients: OrderedDict[Address, float] = OrderedDict()
        self.oversized = 0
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
        return [a for a, t in self._clients.items() if now - t <= self.client_timeout_s]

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
            self.datagrams_in += 1
            if self.learn_unconfirmed:
                self.confirm(addr)
            out.append(Datagram(data, addr))
        return out

    def confirm(self, addr: Address) -> None:
        """Make addr a client (refresh it): its datagram held a valid, accepted message."""
        if self.max_clients == 0 or addr == self.peer:
            return
        self._clients[addr] = self.clock()
        self._clients.move_to_end(addr)
        while len(self._clients) > self.max_clients:
            self._clients.popitem(last=False)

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
