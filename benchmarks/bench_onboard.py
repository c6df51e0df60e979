"""The onboard app's loop against the real-time sim, all real processes (`phonepilot stack`): a pymavlink ground
station arms, takes off to 1 m and hovers for ``--hover`` seconds; then Ctrl-C. Prints one JSON object: the
onboard app's loop summary (control period and |period - 5 ms| jitter p50/p99/max [ms], missed periods, CPU of
the main and VIO processes [% of one core]) and each process's CPU over the run from /proc.

    /work/venv/bin/python benchmarks/bench_onboard.py [--hover 20] [--camera landmarks]
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pymavlink import mavutil  # noqa: E402

from bridge.codec import MAV  # noqa: E402

mavutil.set_dialect("common")


def _free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _cpu_s(pid: int) -> float:
    """utime + stime of a process [s] (Linux /proc)."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if int((p / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(p.name))
            except OSError:
                pass
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--hover", type=float, default=20.0)
    ap.add_argument("--camera", default="landmarks", choices=("landmarks", "render"))
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_onboard_"))
    gcs_port = _free_port()
    argv = [sys.executable, "-m", "phonepilot", "stack", "--camera", a.camera, "--gcs-port", str(gcs_port),
            "--mavlink-port", str(_free_port()), "--sensor-port", str(_free_port(socket.SOCK_STREAM)),
            "--stats", str(tmp / "stats.json")]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    ready = threading.Event()
    lines: list[str] = []

    def read():
        for line in proc.stdout:
            lines.append(line)
            if "connect a ground station" in line:
                ready.set()
    threading.Thread(target=read, daemon=True).start()
    try:
        if not ready.wait(90.0):
            raise SystemExit("the stack did not start:\n" + "".join(lines))
        c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gcs_port}", source_system=255, source_component=190)
        c.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        c.recv_match(type="HEARTBEAT", blocking=True, timeout=10.0)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            c.mav.command_long_send(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
            if m is not None and m.result == MAV.MAV_RESULT_ACCEPTED:
                break
            time.sleep(0.5)
        c.mav.command_long_send(1, 1, MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 1.0)
        procs = {}
        for child in _children(proc.pid):
            cmd = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
            name = "sim" if b"sim" in cmd else "onboard"
            procs[name] = child
            if name == "onboard":
                for g in _children(child):
                    procs["vio"] = g
        cpu0, w0 = {k: _cpu_s(p) for k, p in procs.items()}, time.monotonic()
        end = time.monotonic() + 5.0 + a.hover
        while time.monotonic() < end:
            c.recv_match(blocking=True, timeout=0.1)
        cpu = {k: round(100.0 * (_cpu_s(p) - cpu0[k]) / (time.monotonic() - w0), 1) for k, p in procs.items()}
        c.close()
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(60.0)
    stats = json.loads((tmp / "stats.json").read_text())
    print(json.dumps({"camera": a.camera, "hover_s": a.hover, "cpu_percent_by_process": cpu,
                      "onboard": {k: stats[k] for k in ("period_ms", "jitter_ms", "step_ms", "control_steps",
                                                        "missed_periods", "startup_backlog", "cpu_percent", "backend_cpu_percent",
                                                        "frames_forwarded", "frames_dropped", "anchors",
                                                        "failsafe")},
                      "backend_frame_ms": {k: stats["backend"].get(k) for k in ("frame_ms_median", "frame_ms_p99")},
                      "load_avg": os.getloadavg()}, indent=1))


if __name__ == "__main__":
    main()
