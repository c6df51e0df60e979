"""GcsServer.step cost: CPU time per step of the server at a 200 Hz loop over an in-memory pipe (no socket
noise), idle (streams only) and under load (a GCS sending a PARAM_REQUEST_LIST, a mission upload and a burst
of commands each second). Prints JSON with medians and 99th percentiles [us] and bytes sent per second.

Run: python benchmarks/bench_gcs.py [--seconds S]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bridge.codec import MAV, MavEndpoint  # noqa: E402
from bridge.gcs_server import GcsServer  # noqa: E402
from bridge.pipe import pipe_pair  # noqa: E402
from tests.gcs_fake_vehicle import FakeVehicle  # noqa: E402

RATE_HZ = 200.0


def run(seconds: float, load: bool) -> dict:
    a, b = pipe_pair()
    gcs = MavEndpoint(a, 255, 190)
    veh = FakeVehicle()
    srv = GcsServer(veh, b)
    dt = 1.0 / RATE_HZ
    costs = []
    n = int(seconds * RATE_HZ)
    for k in range(n):
        now = k * dt
        if load and k % int(RATE_HZ) == 0:
            gcs.send(gcs.mav.param_request_list_encode(1, 1))
            gcs.send(gcs.mav.mission_count_encode(1, 1, 3, 0))
            for _ in range(10):
                gcs.send(gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_REQUEST_MESSAGE, 0,
                                                     MAV.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0))
        if load:
            for m in gcs.poll():
                if m.get_type() == "MISSION_REQUEST_INT":
                    gcs.send(gcs.mav.mission_item_int_encode(1, 1, m.seq, MAV.MAV_FRAME_LOCAL_NED,
                                                             MAV.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                                             5000 * m.seq, 0, -1.0, 0))
        else:
            gcs.poll()
        veh.advance(dt)
        t0 = time.perf_counter()
        srv.step(now)
        costs.append(time.perf_counter() - t0)
    us = np.array(costs) * 1e6
    return {"steps": n, "median_us": round(float(np.median(us)), 1), "p99_us": round(float(np.percentile(us, 99)), 1),
            "bytes_per_s": round(b.bytes_sent / seconds), "handler_errors": srv.handler_errors}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per case")
    args = ap.parse_args()
    print(json.dumps({"loop_hz": RATE_HZ, "idle": run(args.seconds, False), "load": run(args.seconds, True)},
                     indent=2))


if __name__ == "__main__":
    main()
