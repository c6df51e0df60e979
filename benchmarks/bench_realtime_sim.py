"""The real-time sim's loop health: lateness of each 1 kHz wake-up past its step's deadline (p50/p99/max [ms]),
overruns (more than 20 ms behind: resync), CPU share of the sim process (all its threads) and of its render
workers, with the landmark camera and with the rendered camera.

A separate "onboard" process reads the sensor link and sends 200 Hz zero-thrust SET_ATTITUDE_TARGETs and 50 Hz
ATT_POS_MOCAPs over UDP (so the sockets carry their real load; the vehicle stays on its pad). Prints JSON.

Run: python benchmarks/bench_realtime_sim.py [--seconds S] [--cases landmarks,render]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from phonepilot.seeds import sensor_rng  # noqa: E402
from sim.realtime import RealtimeOptions, RealtimeSim  # noqa: E402

ONBOARD = r'''
import sys, time
from bridge.attitude_link import send_attitude_target, send_external_pose
from bridge.codec import MavEndpoint
from bridge.udp import UdpTransport
from sim.sensor_link import SensorClient, ImuRecord
mport, sport, seconds = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
ep = MavEndpoint(UdpTransport(peer=("127.0.0.1", mport)), 1, 191)
cli = SensorClient("127.0.0.1", sport)
n = {"imu": 0, "other": 0}
t0 = time.monotonic(); k = 0
while time.monotonic() - t0 < seconds:
    for r in cli.poll(0.002):
        n["imu" if isinstance(r, ImuRecord) else "other"] += 1
    t = time.monotonic() - t0
    if t >= k * 0.005:
        send_attitude_target(ep, t, [1, 0, 0, 0], [0, 0, 0], 0.0)
        if k % 4 == 0:
            send_external_pose(ep, t, [1, 0, 0, 0], [0, 0, -0.04])
        k += 1
    ep.poll()
print(n["imu"], n["other"], cli.errors)
'''


def _proc_cpu_s(pid: int) -> float:
    """utime + stime of a process [s] (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def run(camera: str, seconds: float, render_processes: int = 1) -> dict:
    sim = RealtimeSim(RealtimeOptions(camera=camera, mavlink_port=0, sensor_port=0,
                                      render_processes=render_processes), partial(sensor_rng, 0),
                      record_lateness=True)
    try:
        workers = [p.pid for p in getattr(getattr(sim.camera, "worker", None), "_procs", [])]
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        onboard = subprocess.Popen([sys.executable, "-c", ONBOARD, str(sim.mavlink_address[1]),
                                    str(sim.sensor_address[1]), str(seconds + 1.0)], env=env, cwd=ROOT,
                                   stdout=subprocess.PIPE, text=True)
        sim.run(0.5)  # let the reader connect
        sim.stats.lateness.clear()
        cpu0, wall0 = time.process_time(), time.perf_counter()
        w0 = sum(_proc_cpu_s(p) for p in workers)
        result = sim.run(seconds)
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        w_cpu = sum(_proc_cpu_s(p) for p in workers) - w0
        imu_rx, other_rx, client_errors = onboard.communicate(timeout=30)[0].split()
    finally:
        sim.close()
    late_ms = np.array(result.stats.lateness) * 1e3
    st = result.stats
    return {"camera": camera + (f" ({render_processes} processes)" if camera == "render" else ""),
            "sim_s": round(result.sim_duration_s, 3), "wall_s": round(wall, 3),
            "wakeups": len(late_ms), "lateness_p50_ms": round(float(np.percentile(late_ms, 50)), 3),
            "lateness_p99_ms": round(float(np.percentile(late_ms, 99)), 3),
            "lateness_max_ms": round(float(late_ms.max()), 3), "overruns": st.overruns,
            "steps_lost": st.steps_lost, "cpu_share_sim_process": round(cpu / wall, 3),
            "cpu_share_render_workers": round(w_cpu / wall, 3), "render_skipped": st.render_skipped,
            "sensor": result.sensor, "onboard_received": {"imu": int(imu_rx), "other": int(other_rx),
                                                          "errors": int(client_errors)},
            "mavlink_received": result.mavlink["received"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0, help="sim seconds per case")
    ap.add_argument("--cases", default="landmarks,render,render2",
                    help="comma separated: landmarks, render (1 render process, the default), render2 (2)")
    args = ap.parse_args()
    cases = []
    for c in (c.strip() for c in args.cases.split(",") if c.strip()):
        cases.append(run("render", args.seconds, 2) if c == "render2" else run(c, args.seconds))
    out = {"physics_hz": 1000, "cpus": os.cpu_count(), "load_avg_1m": round(os.getloadavg()[0], 2),
           "cases": cases}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
