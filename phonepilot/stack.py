"""``phonepilot stack``: the simulated vehicle and the onboard app in one command.

Starts ``phonepilot sim`` and, once it prints its addresses, ``phonepilot onboard`` connected to it, as child
processes (each its own process group, so a Ctrl-C here reaches them only through us); prints where a ground
station connects; on Ctrl-C (or SIGTERM, or either child exiting) stops the onboard app first (SIGINT: it
closes its backend), then the sim, waiting for each, and returns the first non-zero exit status.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

START_TIMEOUT_S = 90.0


def add_stack_parser(sub) -> None:
    s = sub.add_parser("stack", help="run sim + onboard app together; print the ground-station address; Ctrl-C "
                                     "stops both")
    s.add_argument("--room", choices=("grasp_lab", "ces_stage"), default="grasp_lab")
    s.add_argument("--camera", choices=("landmarks", "render"), default="landmarks")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--estimator", choices=("smoother", "ekf"), default="smoother")
    s.add_argument("--mavlink-port", type=int, default=14580, help="sim autopilot UDP port (default 14580)")
    s.add_argument("--sensor-port", type=int, default=14590, help="sim sensor TCP port (default 14590)")
    s.add_argument("--gcs-port", type=int, default=14550, help="ground-station UDP port (default 14550)")
    s.add_argument("--gcs-host", default="127.0.0.1")
    s.add_argument("--truth", metavar="PATH", help="the sim writes the true state here")
    s.add_argument("--tlog", metavar="PATH", help="the onboard app writes a .tlog of the GCS link here")
    s.add_argument("--stats", metavar="PATH", help="the onboard app writes its loop summary (JSON) here")
    s.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C)")


class _Child:
    """A child process whose stdout lines are echoed with a prefix and scanned for ``ready_text``."""

    def __init__(self, name: str, argv: list[str], ready_text: str):
        self.name = name
        self.ready = threading.Event()
        self.lines: list[str] = []
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                                     start_new_session=True)
        self._ready_text = ready_text
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self.lines.append(line)
            print(f"[{self.name}] {line}", flush=True)
            if self._ready_text in line:
                self.ready.set()

    def stop(self, timeout_s: float = 15.0) -> int:
        """SIGINT, wait; then SIGTERM, SIGKILL. Returns the exit status."""
        p = self.proc
        for sig, wait in ((signal.SIGINT, timeout_s), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            if p.poll() is not None:
                break
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                break
            try:
                p.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        self._thread.join(timeout=2.0)
        return p.returncode if p.returncode is not None else -9


def main_stack(a) -> int:
    py = [sys.executable, "-m", "phonepilot"]
    sim_argv = py + ["sim", "--room", a.room, "--camera", a.camera, "--seed", str(a.seed), "--mavlink-port",
                     str(a.mavlink_port), "--sensor-port", str(a.sensor_port)]
    if a.truth:
        sim_argv += ["--truth", a.truth]
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    children: list[_Child] = []
    status = 0
    try:
        sim = _Child("sim", sim_argv, "phonepilot sim: MAVLink")
        children.append(sim)
        if not _wait(sim, stop):
            return _finish(children, 2, "the sim did not start")
        ob_argv = py + ["onboard", "--sensor-port", str(a.sensor_port), "--autopilot-port", str(a.mavlink_port),
                        "--gcs-port", str(a.gcs_port), "--gcs-host", a.gcs_host, "--estimator", a.estimator]
        for flag, v in (("--tlog", a.tlog), ("--stats", a.stats)):
            if v:
                ob_argv += [flag, v]
        onboard = _Child("onboard", ob_argv, "phonepilot onboard: ground stations")
        children.append(onboard)
        if not _wait(onboard, stop):
            return _finish(children, 2, "the onboard app did not start")
        print(f"phonepilot stack: connect a ground station to udp:{a.gcs_host}:{a.gcs_port} (e.g. QGroundControl "
              f"comm link UDP, server {a.gcs_host}:{a.gcs_port}; MAVSDK udpout://{a.gcs_host}:{a.gcs_port}); "
              f"Ctrl-C stops", flush=True)
        end = None if a.duration is None else time.monotonic() + a.duration
        while not stop.is_set() and (end is None or time.monotonic() < end):
            if any(c.proc.poll() is not None for c in children):
                dead = [c.name for c in children if c.proc.poll() is not None]
                print(f"phonepilot stack: {', '.join(dead)} exited; stopping", flush=True)
                status = 1
                break
            stop.wait(0.2)
        return _finish(children, status, "")
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _wait(child: _Child, stop: threading.Event) -> bool:
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline and not stop.is_set():
        if child.ready.wait(0.1):
            return True
        if child.proc.poll() is not None:
            return False
    return False


def _finish(children: list[_Child], status: int, why: str) -> int:
    if why:
        print(f"phonepilot stack: {why}; stopping", file=sys.stderr, flush=True)
    codes = [c.stop() for c in reversed(children)]  # the onboard app first: it stops sending, then the sim
    print(f"phonepilot stack: stopped ({', '.join(f'{c.name} {k}' for c, k in zip(reversed(children), codes))})",
          flush=True)
    bad = [k for k in codes if k not in (0, -signal.SIGINT, 130)]
    return status or (1 if bad else 0)
