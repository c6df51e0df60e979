"""``phonepilot stack``: the simulated vehicle and the onboard app in one command.

Starts ``phonepilot sim`` and, once it prints its addresses, ``phonepilot onboard`` connected to it, as child
processes (each its own process group, so a Ctrl-C here reaches them only through us); prints where a ground
station connects; on Ctrl-C (or SIGTERM, or either child exiting) stops the onboard app first (SIGINT: it
closes its backend), then the sim, waiting for each, and returns the first non-zero exit status.

Signing: one key for the whole vehicle, ``--signing-key-file PATH`` (or $PHONEPILOT_MAVLINK_KEY), signs both
links: ground station <-> onboard app and onboard app <-> sim autopilot. ``--autopilot-key-file PATH`` gives the
autopilot link a key of its own (a ground station holding the vehicle key then cannot talk to the autopilot
directly, nor replay onto it what it captured on the ground link). The keys are loaded here once, to fail early
with a clear message; the children get the files' paths (or inherit the environment variable), never the key,
and only the keys' fingerprints are printed.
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
    s.add_argument("--rerun", metavar="PATH_OR_URL", help="the onboard app's live view: an .rrd path or a rerun "
                                                          "viewer URL (rerun+http://HOST:PORT/proxy)")
    s.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    s.add_argument("--signing-key-file", metavar="PATH",
                   help="the vehicle's MAVLink signing key, for both links (64 hex digits or 32 bytes, mode 600; "
                        "default: $PHONEPILOT_MAVLINK_KEY if set, else unsigned)")
    s.add_argument("--autopilot-key-file", metavar="PATH",
                   help="a separate key for the onboard <-> autopilot link (default: the vehicle's key)")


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


def _key_args(a) -> tuple[list[str], list[str], str]:
    """(sim arguments, onboard arguments, a line saying which keys sign what): key file paths only."""
    from bridge.signing import KEY_ENV, key_from_file_or_env, load_key_file
    key = key_from_file_or_env(a.signing_key_file)  # raises SigningError (names the source) before any child
    ap_key = load_key_file(a.autopilot_key_file) if a.autopilot_key_file else key
    sim, onboard = [], []
    if a.signing_key_file:
        path = os.path.abspath(a.signing_key_file)
        onboard += ["--signing-key-file", path]
        sim += [] if a.autopilot_key_file else ["--signing-key-file", path]
    if a.autopilot_key_file:
        path = os.path.abspath(a.autopilot_key_file)
        onboard += ["--autopilot-key-file", path]
        sim += ["--signing-key-file", path]
    source = "" if a.signing_key_file or key is None else f" (from ${KEY_ENV})"
    text = (f"GCS link {'unsigned' if key is None else 'signed, key ' + key.fingerprint + source}; autopilot link "
            f"{'unsigned' if ap_key is None else 'signed, key ' + ap_key.fingerprint}")
    return sim, onboard, text


def main_stack(a) -> int:
    py = [sys.executable, "-m", "phonepilot"]
    sim_keys, onboard_keys, key_text = _key_args(a)
    sim_argv = py + ["sim", "--room", a.room, "--camera", a.camera, "--seed", str(a.seed), "--mavlink-port",
                     str(a.mavlink_port), "--sensor-port", str(a.sensor_port)] + sim_keys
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
        ob_argv += onboard_keys
        for flag, v in (("--tlog", a.tlog), ("--stats", a.stats), ("--rerun", a.rerun)):
            if v:
                ob_argv += [flag, v]
        onboard = _Child("onboard", ob_argv, "phonepilot onboard: ground stations")
        children.append(onboard)
        if not _wait(onboard, stop):
            return _finish(children, 2, "the onboard app did not start")
        print(f"phonepilot stack: connect a ground station to udp:{a.gcs_host}:{a.gcs_port} (e.g. QGroundControl "
              f"comm link UDP, server {a.gcs_host}:{a.gcs_port}; MAVSDK udpout://{a.gcs_host}:{a.gcs_port}); "
              f"Ctrl-C stops", flush=True)
        print(f"phonepilot stack: {key_text}", flush=True)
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
