"""A UDP datagram Transport (bridge.codec.Transport) on a non-blocking socket.

Server use: bind (host, port) (port 0: any free port, see ``address``); every datagram received teaches the
transport its sender, and ``write`` sends to every sender heard from in the last ``client_timeout_s`` (at most
``max_clients``, the most recent kept) plus the optional fixed ``peer``. Client use: no bind, a ``peer`` only.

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


class UdpTransport:
    """Non-blocking UDP transport. ``clock`` [s] (default time.monotonic) ages the client list."""

    def __init__(self, bind: Address | None = None, peer: Address | None = None, *, max_datagrams: int = 64,
                 max_size: int = 2048, max_clients: int = 8, client_timeout_s: float = 10.0,
                 clock: Callable[[], float] = time.monotonic):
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

    def read(self) -> list[bytes]:
        """Up to max_datagrams datagrams waiting now, oldest first (never blocks)."""
        out: list[bytes] = []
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
            self._learn(addr)
            out.append(data)
        return out

    def _learn(self, addr: Address) -> None:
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
