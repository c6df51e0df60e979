"""Hostile-input cost: CPU time per datagram [us] of MavEndpoint.poll (bridge/codec.py) for each fuzz kind
(bridge/fuzz.py), of a GcsServer step taking 64 of them (a 200 Hz loop under a flood it can drain), and of the
fuzzer generating them. In-memory pipes (no socket noise); medians of ``--repeats`` runs. Prints JSON.

Run: python benchmarks/bench_fuzz.py [--count N] [--repeats R]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bridge.codec import MavEndpoint  # noqa: E402
from bridge.fuzz import KINDS, FuzzOptions, MavlinkFuzzer  # noqa: E402
from bridge.gcs_server import GcsServer  # noqa: E402
from bridge.pipe import pipe_pair  # noqa: E402
from tests.gcs_fake_vehicle import FakeVehicle  # noqa: E402


def _poll_cost(packets: list[bytes]) -> float:
    """CPU [us] per datagram of MavEndpoint.poll, fed 64 at a time."""
    a, b = pipe_pair()
    rx = MavEndpoint(b, 1, 1)
    t0 = time.process_time()
    for i in range(0, len(packets), 64):
        for d in packets[i:i + 64]:
            a.write(d)
        rx.poll()
    return 1e6 * (time.process_time() - t0) / len(packets)


def _server_cost(packets: list[bytes]) -> float:
    """CPU [us] per datagram of GcsServer.step (parse, handle, answer), fed 64 a step."""
    a, b = pipe_pair()
    srv = GcsServer(FakeVehicle(), b)
    t, t0 = 0.0, time.process_time()
    for i in range(0, len(packets), 64):
        for d in packets[i:i + 64]:
            a.write(d)
        srv.step(t)
        a.read()
        t += 0.005
    return 1e6 * (time.process_time() - t0) / len(packets)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--count", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    out: dict = {"count": a.count, "repeats": a.repeats, "poll_us": {}, "server_step_us": {}, "generate_us": {}}
    for kind in KINDS:
        if kind == "replay":
            continue
        poll, server, gen = [], [], []
        for r in range(a.repeats):
            fz = MavlinkFuzzer(r, FuzzOptions(kinds=(kind,)))
            t0 = time.process_time()
            packets = [d for _, d in fz.packets(a.count)]
            gen.append(1e6 * (time.process_time() - t0) / a.count)
            if kind != "oversized":  # (bridge/udp.py drops those before the endpoint sees them)
                poll.append(_poll_cost(packets))
                server.append(_server_cost(packets))
        out["poll_us"][kind] = round(float(np.median(poll)), 2) if poll else None
        out["server_step_us"][kind] = round(float(np.median(server)), 2) if server else None
        out["generate_us"][kind] = round(float(np.median(gen)), 2)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
