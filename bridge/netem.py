"""A lossy, late UDP link: a relay that sits between a MAVLink client and its server and impairs what it carries
(as Linux netem would, without root): each datagram is lost with a probability, delayed by a latency plus a
uniform jitter (so late datagrams can overtake each other, as on a radio link), and everything is dropped during
outage windows (a link loss). Both directions are impaired alike, each with its own seeded generator.

Put it in front of any link of the stack: ``phonepilot sim --mavlink-port A``, ``python -m bridge.netem --listen
B --to 127.0.0.1:A --loss 0.2 --latency 0.03``, ``phonepilot onboard --autopilot-port B``; or between a ground
station and the onboard app's GCS port. The relay serves one client, the last address that sent to it.

Run: python -m bridge.netem --listen [HOST:]PORT --to HOST:PORT [--loss P] [--latency S] [--jitter S]
                            [--outage T0:T1 ...] [--seed N] [--duration S]
(outage times in seconds from the relay's start; it prints a JSON summary of what it carried when it stops)
"""
from __future__ import annotations

import argparse
import heapq
import json
import math
import selectors
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

Address = tuple[str, int]


class NetemError(ValueError):
    """An impairment setting is invalid; the message names it."""


@dataclass(frozen=True)
class LinkImpairment:
    """What the relay does to each datagram, in either direction."""

    loss: float = 0.0
    """Probability that a datagram is dropped [-], in [0, 1]."""
    latency_s: float = 0.0
    """Fixed delay added to every datagram [s], >= 0."""
    jitter_s: float = 0.0
    """Extra delay drawn uniformly in [0, jitter_s] per datagram [s], >= 0 (reorders datagrams closer than it)."""
    outages: tuple[tuple[float, float], ...] = field(default_factory=tuple)
    """Windows (t0, t1) [s] from the relay's start in which every datagram is dropped (link loss)."""

    def validate(self) -> None:
        for name in ("loss", "latency_s", "jitter_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise NetemError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.loss > 1:
            raise NetemError(f"loss must be in [0, 1], got {self.loss}")
        for k, w in enumerate(self.outages):
            if len(w) != 2 or not all(math.isfinite(x) for x in w) or not 0 <= w[0] < w[1]:
                raise NetemError(f"outages[{k}] must be (t0, t1) with 0 <= t0 < t1 [s], got {w!r}")

    def in_outage(self, t: float) -> bool:
        return any(t0 <= t < t1 for t0, t1 in self.outages)


class UdpRelay:
    """Relay datagrams between the client of ``listen`` and the server at ``target`` through the impairment, in a
    thread (:meth:`start`, :meth:`stop`). ``counts`` per direction ("up": client to server, "down": back):
    received, lost (loss draws), outage (dropped in an outage), sent."""

    def __init__(self, listen: Address, target: Address, impairment: LinkImpairment = LinkImpairment(),
                 seed: int = 0):
        impairment.validate()
        self.impairment, self.target = impairment, target
        self._rng = {d: np.random.default_rng([seed, k]) for k, d in enumerate(("up", "down"))}
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the client's side
        self._front.bind(listen)
        self._back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the server's side (an ephemeral port)
        self._back.bind((listen[0], 0))
        for s in (self._front, self._back):
            s.setblocking(False)
        self.address: Address = self._front.getsockname()
        self.client: Address | None = None
        self.counts = {d: {"received": 0, "lost": 0, "outage": 0, "sent": 0} for d in ("up", "down")}
        self._queue: list[tuple[float, int, str, bytes]] = []  # (due [monotonic s], tie, direction, data)
        self._n = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.t0 = time.monotonic()
        self._cut_until = -math.inf  # a link loss begun by cut() [monotonic s]

    def start(self) -> "UdpRelay":
        self.t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="udp-relay", daemon=True)
        self._thread.start()
        return self

    def cut(self, duration_s: float) -> None:
        """Lose the link from now for duration_s [s] (an outage scheduled at run time; both directions)."""
        self._cut_until = time.monotonic() + float(duration_s)

    def stop(self) -> dict:
        """Stop the thread, close the sockets; the summary (settings and counts)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        for s in (self._front, self._back):
            s.close()
        return self.summary()

    def summary(self) -> dict:
        i = self.impairment
        return {"listen": list(self.address), "target": list(self.target), "loss": i.loss, "latency_s": i.latency_s,
                "jitter_s": i.jitter_s, "outages": [list(w) for w in i.outages], "counts": self.counts}

    def _admit(self, direction: str, data: bytes, now: float) -> None:
        c, i = self.counts[direction], self.impairment
        c["received"] += 1
        if now < self._cut_until or i.in_outage(now - self.t0):
            c["outage"] += 1
            return
        rng = self._rng[direction]
        if i.loss > 0 and rng.random() < i.loss:
            c["lost"] += 1
            return
        delay = i.latency_s + (rng.uniform(0.0, i.jitter_s) if i.jitter_s > 0 else 0.0)
        self._n += 1
        heapq.heappush(self._queue, (now + delay, self._n, direction, data))

    def _send_due(self, now: float) -> None:
        while self._queue and self._queue[0][0] <= now:
            _, _, direction, data = heapq.heappop(self._queue)
            try:
                if direction == "up":
                    self._back.sendto(data, self.target)
                elif self.client is not None:
                    self._front.sendto(data, self.client)
                else:
                    continue
                self.counts[direction]["sent"] += 1
            except OSError:  # the far end is gone: a real link would lose it too
                pass

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._front, selectors.EVENT_READ, "up")
        sel.register(self._back, selectors.EVENT_READ, "down")
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                wait = 0.05 if not self._queue else max(0.0, min(0.05, self._queue[0][0] - now))
                for key, _ in sel.select(wait):
                    for _ in range(256):  # bounded per wake-up
                        try:
                            data, addr = key.fileobj.recvfrom(65535)
                        except (BlockingIOError, InterruptedError):
                            break
                        except OSError:
                            break
                        if key.data == "up":
                            self.client = addr
                        elif addr != self.target:
                            continue  # only the server's replies go back
                        self._admit(key.data, data, time.monotonic())
                self._send_due(time.monotonic())
        finally:
            sel.close()


def _address(text: str, default_host: str = "127.0.0.1") -> Address:
    host, _, port = text.rpartition(":")
    try:
        return (host or default_host, int(port))
    except ValueError:
        raise NetemError(f"address must be [HOST:]PORT, got {text!r}") from None


def _outage(text: str) -> tuple[float, float]:
    try:
        a, b = text.split(":")
        return (float(a), float(b))
    except ValueError:
        raise NetemError(f"--outage must be T0:T1 [s], got {text!r}") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bridge.netem", description=__doc__.split("\n\n")[0])
    ap.add_argument("--listen", required=True, help="[HOST:]PORT the client sends to")
    ap.add_argument("--to", required=True, help="HOST:PORT of the server")
    ap.add_argument("--loss", type=float, default=0.0, help="drop probability per datagram (default 0)")
    ap.add_argument("--latency", type=float, default=0.0, help="delay per datagram [s] (default 0)")
    ap.add_argument("--jitter", type=float, default=0.0, help="extra uniform delay up to this [s] (default 0)")
    ap.add_argument("--outage", action="append", default=[], metavar="T0:T1",
                    help="drop everything from T0 to T1 [s] after the start (repeatable)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=None, help="stop after S seconds (default: Ctrl-C)")
    a = ap.parse_args(argv)
    try:
        imp = LinkImpairment(a.loss, a.latency, a.jitter, tuple(_outage(w) for w in a.outage))
        relay = UdpRelay(_address(a.listen), _address(a.to), imp, a.seed)
    except (NetemError, OSError) as e:
        print(f"bridge.netem: error: {e}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    relay.start()
    print(f"bridge.netem: {relay.address[0]}:{relay.address[1]} -> {a.to} (loss {a.loss}, latency {a.latency} s, "
          f"jitter {a.jitter} s, outages {list(imp.outages)})", flush=True)
    stop.wait(a.duration)
    print(json.dumps(relay.stop()), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
