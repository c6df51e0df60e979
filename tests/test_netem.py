"""The lossy, late UDP relay (bridge/netem.py) on real sockets: loss rate within binomial bounds, latency, jitter
reorders, outages drop all, the same seed the same losses, bad settings refused by name."""
from __future__ import annotations

import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from bridge.netem import LinkImpairment, NetemError, UdpRelay
from tests.test_onboard import ROOT


class _Echo:
    """A UDP server on a free port that records (arrival monotonic time, sequence number) and echoes back."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.address = self.sock.getsockname()
        self.got: list[tuple[float, int]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
            except socket.timeout:
                continue
            self.got.append((time.monotonic(), struct.unpack("<I", data[:4])[0]))
            self.sock.sendto(data, addr)

    def close(self):
        self._stop.set()
        self._t.join(2.0)
        self.sock.close()


def _send(relay: UdpRelay, n: int, period_s: float) -> tuple[socket.socket, list[float]]:
    """n datagrams (sequence numbers 0..n-1) to the relay, one every period_s; the client socket and send times."""
    c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = []
    for k in range(n):
        sent.append(time.monotonic())
        c.sendto(struct.pack("<I", k) + bytes(28), relay.address)
        time.sleep(period_s)
    return c, sent


@pytest.fixture
def echo():
    e = _Echo()
    yield e
    e.close()


def _relay(echo, **kw) -> UdpRelay:
    seed = kw.pop("seed", 0)
    return UdpRelay(("127.0.0.1", 0), echo.address, LinkImpairment(**kw), seed=seed).start()


def test_loss_rate_is_binomial_and_the_same_seed_loses_the_same_datagrams(echo):
    n, p = 2000, 0.3
    lost_sets = []
    for _ in range(2):
        echo.got.clear()
        r = _relay(echo, loss=p, seed=11)
        c, _ = _send(r, n, 0.0002)
        time.sleep(0.3)
        s = r.stop()
        c.close()
        seqs = {k for _, k in echo.got}
        assert s["counts"]["up"]["received"] == n and s["counts"]["up"]["lost"] == n - len(seqs)
        assert abs((n - len(seqs)) - n * p) < 5 * np.sqrt(n * p * (1 - p)), n - len(seqs)
        lost_sets.append(set(range(n)) - seqs)
    assert lost_sets[0] == lost_sets[1]


def test_latency_delays_both_ways_and_jitter_reorders(echo):
    r = _relay(echo, latency_s=0.04)
    c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    c.settimeout(0.5)
    sent, rtt = [], []
    for k in range(20):  # one at a time: each echo timed as it comes back
        sent.append(time.monotonic())
        c.sendto(struct.pack("<I", k) + bytes(28), r.address)
        assert struct.unpack("<I", c.recv(2048)[:4])[0] == k
        rtt.append(time.monotonic() - sent[-1])
    r.stop()
    c.close()
    rtt = np.array(rtt)
    assert rtt.min() >= 0.08 and np.median(rtt) < 0.1, rtt  # 2 x 40 ms, a few ms of scheduling
    one_way = np.array([t - sent[k] for t, k in echo.got])
    assert one_way.min() >= 0.04
    order = [k for _, k in echo.got]
    assert order == sorted(order)  # no jitter: in order

    echo.got.clear()
    r = _relay(echo, jitter_s=0.05, seed=3)
    c, _ = _send(r, 100, 0.002)
    time.sleep(0.2)
    r.stop()
    c.close()
    order = [k for _, k in echo.got]
    assert sorted(order) == list(range(100)) and order != sorted(order)


def test_an_outage_drops_everything_in_its_window_and_nothing_outside(echo):
    r = _relay(echo, outages=((0.3, 0.6),))
    c, sent = _send(r, 100, 0.01)  # about 1 s of sends
    time.sleep(0.2)
    s = r.stop()
    c.close()
    got = {k for _, k in echo.got}
    rel = np.array(sent) - r.t0
    inside = {k for k in range(100) if 0.3 + 0.005 < rel[k] < 0.6 - 0.005}
    outside = {k for k in range(100) if rel[k] < 0.3 - 0.005 or rel[k] > 0.6 + 0.005}
    assert inside and not (inside & got) and outside <= got
    assert s["counts"]["up"]["outage"] >= len(inside)


@pytest.mark.parametrize("kw, name", [({"loss": 1.5}, "loss"), ({"latency_s": -0.1}, "latency_s"),
                                      ({"jitter_s": float("nan")}, "jitter_s"),
                                      ({"outages": ((2.0, 1.0),)}, "outages")])
def test_bad_settings_are_refused_by_name(kw, name):
    with pytest.raises(NetemError, match=name):
        UdpRelay(("127.0.0.1", 0), ("127.0.0.1", 9), LinkImpairment(**kw))


def test_the_cli_refuses_a_bad_address_and_runs_for_its_duration(echo):
    bad = subprocess.run([sys.executable, "-m", "bridge.netem", "--listen", "x:y", "--to", "127.0.0.1:9"],
                         cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2 and "address" in bad.stderr
    ok = subprocess.run([sys.executable, "-m", "bridge.netem", "--listen", "127.0.0.1:0", "--to",
                         f"127.0.0.1:{echo.address[1]}", "--loss", "0.1", "--duration", "0.5"],
                        cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert ok.returncode == 0 and '"loss": 0.1' in ok.stdout.splitlines()[-1], ok.stdout + ok.stderr
