"""Issue 6 acceptance, hostile input on the real stack (slow): `phonepilot sim` and `phonepilot onboard` as the stack
starts them (one key for both links when signed; the sim also writes a .tlog of its link, for the replays), a
pymavlink ground station arms and takes off to 1 m, and in the hover `python -m bridge.fuzz` processes send, at the
GCS port and at the autopilot port at once (at niceness 19: the attacker's CPU is not the vehicle's), first 100 000
datagrams each at a rate the vehicle's loops can drain (10 000/s at the GCS port, 64 a 200 Hz loop; 20 000/s at the
autopilot, 64 a 500 Hz step), so that nearly all of them are parsed and handled, then 100 000 more each as fast as
they go (a flood: the kernel drops what the bounded reads leave in the socket). Signed: every kind, well-formed
unsigned commands and setpoints, wrong-key packets and replays of the captured signed traffic of each link
included. Unsigned: malformed kinds only. Either way: both processes alive and exiting 0, the GCS sees AUTO.LOITER
and armed in every HEARTBEAT, the autopilot armed and in offboard control (not failsafe) in every one of its
HEARTBEATs, and the true position within 5 cm of the hover setpoint throughout the flood; the rates reached and
the loops' health under the flood are printed."""
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time

os.environ["MAVLINK20"] = "1"

import numpy as np
import pytest

from bridge.codec import MAV
from bridge.modes import AUTO_LOITER
from bridge.signing import KEY_ENV, key_from_passphrase
from tests.test_onboard import ROOT, Gcs, _free_port, _Proc, _SimListener, _truth

COUNT = 100_000
RATES = {"gcs": 10_000, "autopilot": 20_000}
"""The sustained phase's rates [1/s], below what each port drains (GCS 64 x 200 Hz, autopilot 64 x 500 Hz)."""
HOVER = np.array([0.0, 0.0, -1.0])


class _Watch:
    """The ground station's connection read in a thread: HEARTBEATs of the vehicle (monotonic time, base_mode,
    custom_mode), LOCAL_POSITION_NED (monotonic time, time_boot_ms, x, y, z); a (signed) heartbeat every second."""

    def __init__(self, gcs: Gcs):
        self.c = gcs.c
        self.heartbeats: list = []
        self.positions: list = []
        self.texts: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        next_hb = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_hb:
                self.c.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                next_hb = time.monotonic() + 1.0
            m = self.c.recv_match(blocking=True, timeout=0.05)
            if m is None:
                continue
            k, now = m.get_type(), time.monotonic()
            if k == "HEARTBEAT" and m.get_srcSystem() == 1 and m.get_srcComponent() == 1:
                self.heartbeats.append((now, m.base_mode, m.custom_mode))
            elif k == "LOCAL_POSITION_NED":
                self.positions.append((now, m.time_boot_ms, m.x, m.y, m.z))
            elif k == "STATUSTEXT":
                self.texts.append(m.text)

    def close(self):
        self._stop.set()
        self._thread.join(5.0)


def _fuzz(port: int, target: str, seed: int, kinds: str, replay, count: int, rate: float) -> dict:
    """One `python -m bridge.fuzz` run at niceness 19; its JSON summary."""
    argv = [sys.executable, "-m", "bridge.fuzz", "--port", str(port), "--target", target, "--count", str(count),
            "--seed", str(seed), "--kinds", kinds, "--rate", str(rate)]
    if replay:
        argv += ["--replay-tlog", str(replay)]
    p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=900, preexec_fn=lambda: os.nice(19))
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def _fuzz_phases(port: int, target: str, seed: int, kinds: str, replay, count: int, out: list) -> None:
    """The sustained phase, then the flood, for one port (in a thread); their summaries appended to out."""
    out.append(_fuzz(port, target, seed, kinds, replay, count, RATES[target]))
    out.append(_fuzz(port, target, seed + 100, kinds, replay, count, 0.0))


def _hover_under_fuzz(tmp_path, signed: bool, count: int = COUNT) -> dict:
    mav_port, sensor_port, gcs_port = _free_port(), _free_port(socket.SOCK_STREAM), _free_port()
    truth, sim_tlog, gcs_tlog, stats = (tmp_path / n for n in ("truth.txt", "sim.tlog", "gcs.tlog", "stats.json"))
    key = key_from_passphrase("phonepilot fuzz stack") if signed else None
    keys = []
    if signed:
        keyfile = tmp_path / "vehicle.key"
        keyfile.write_text(key.secret.hex())
        keyfile.chmod(0o600)
        keys = ["--signing-key-file", str(keyfile)]
    os.environ.pop(KEY_ENV, None)
    sim = _Proc(["sim", "--camera", "landmarks", "--mavlink-port", str(mav_port), "--sensor-port", str(sensor_port),
                 "--truth", str(truth), "--tlog", str(sim_tlog)] + keys, "phonepilot sim: MAVLink")
    onboard = listener = watch = None
    try:
        onboard = _Proc(["onboard", "--sensor-port", str(sensor_port), "--autopilot-port", str(mav_port),
                         "--gcs-port", str(gcs_port), "--stats", str(stats), "--tlog", str(gcs_tlog)] + keys,
                        "phonepilot onboard: ground stations")
        listener = _SimListener(mav_port)
        gcs = Gcs(gcs_port, key)
        gcs.wait("HEARTBEAT", 10.0, lambda m: m.get_srcSystem() == 1)
        deadline = time.monotonic() + 30.0
        while gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) != MAV.MAV_RESULT_ACCEPTED:
            assert time.monotonic() < deadline, gcs.texts
            time.sleep(0.5)
        assert gcs.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == MAV.MAV_RESULT_ACCEPTED
        gcs.mode(AUTO_LOITER, 20.0)
        watch = _Watch(gcs)
        time.sleep(3.0)  # settle in the hover; the tlogs flush once a second
        kinds = "all" if signed else "malformed"
        outs: list[dict] = []
        threads = [threading.Thread(target=_fuzz_phases, args=(gcs_port, "gcs", 1, kinds, gcs_tlog if signed else None,
                                                                count, outs)),
                   threading.Thread(target=_fuzz_phases, args=(mav_port, "autopilot", 2, kinds,
                                                                sim_tlog if signed else None, count, outs))]
        for th in threads:
            th.start()
        for th in threads:
            th.join(1800)
        assert len(outs) == 4, outs
        time.sleep(2.0)
        assert sim.proc.poll() is None and onboard.proc.poll() is None, "".join(sim.lines[-5:] + onboard.lines[-5:])
        watch.close()
        t_sim_end = listener.t_sim
        time.sleep(1.5)  # the truth file is flushed once a second
        t_true, p_true = _truth(truth)
    finally:
        if watch is not None:
            watch.close()
        if listener is not None:
            listener.close()
        codes = [onboard.stop() if onboard is not None else None, sim.stop()]
    assert codes == [0, 0], (codes, "".join(sim.lines[-5:] + onboard.lines[-5:]))
    w0 = min(o["t_start_monotonic"] for o in outs)
    w1 = max(o["t_end_monotonic"] for o in outs)
    beats = [(b, c) for t, b, c in watch.heartbeats if w0 - 1.0 <= t <= w1 + 1.0]
    ap_beats = [(b, c) for t, b, c in listener.heartbeats if w0 - 1.0 <= t <= w1 + 1.0]
    # the flood's window on the sim clock, from the telemetry's stamps (time_boot_ms: the sim clock)
    pos = [(t, ms) for t, ms, *_ in watch.positions]
    ms = [m for t, m in pos if w0 <= t <= w1]
    assert ms, "no telemetry during the flood"
    s0, s1 = ms[0] * 1e-3 - 0.2, ms[-1] * 1e-3 + 0.2
    flood = (t_true >= s0) & (t_true <= s1)
    err = np.linalg.norm(p_true[flood] - HOVER, axis=1)
    est = []  # the GCS's position telemetry against the truth at the same time, during the flood
    for t, ms_i, x, y, z in watch.positions:
        if w0 <= t <= w1:
            i = int(np.argmin(np.abs(t_true - ms_i * 1e-3)))
            if abs(t_true[i] - ms_i * 1e-3) < 0.003:
                est.append(np.linalg.norm(p_true[i] - [x, y, z]))
    arrivals = np.array([t for t, *_ in watch.positions])  # 10 Hz LOCAL_POSITION_NED: the onboard loop's pulse
    gaps = np.diff(arrivals)
    in_flood = (arrivals[1:] >= w0) & (arrivals[:-1] <= w1)
    summary = json.loads(stats.read_text())
    sim_line = next(x for x in sim.lines if "MAVLink received" in x)
    result = {"signed": signed, "fuzz": [{k: o[k] for k in ("target", "sent", "errors", "wall_s", "rate_per_s")}
                                         for o in sorted(outs, key=lambda o: (o["target"], o["t_start_monotonic"]))],
              "flood_wall_s": round(w1 - w0, 1), "flood_sim_s": round(s1 - s0, 1),
              "hover_error_max_m": float(err.max()), "hover_error_median_m": float(np.median(err)),
              "telemetry_vs_truth_max_m": float(max(est)) if est else None, "n_estimates": len(est),
              "telemetry_gap_max_s": {"before": float(gaps[arrivals[1:] < w0].max()),
                                      "flood": float(gaps[in_flood].max())},
              "gcs_heartbeats": len(beats), "autopilot_heartbeats": len(ap_beats),
              "onboard": {k: summary[k] for k in ("missed_periods", "jitter_ms", "period_ms", "control_steps",
                                                  "cpu_percent", "gcs_counters", "busy_refusals", "failsafe",
                                                  "autopilot_bad_packets", "gcs_link", "autopilot_link")},
              "sim": sim_line.strip(), "onboard_line": next(x for x in onboard.lines if "control steps" in x).strip()}
    print(json.dumps(result, indent=1, default=str))
    assert all(o["sent"] + o["errors"] == count for o in outs), outs
    gc = summary["gcs_counters"]
    sg = gc["signing"] or {}
    m = re.search(r"MAVLink received (\d+)(?:, rejected (\d+))?.*dropped (\d+) bad and (\d+) oversized", sim_line)
    seen = {"gcs": gc["received"] + gc["bad_packets"] + gc["oversized"]
            + sum(sg.get(k, 0) for k in ("unsigned", "bad_signature", "replayed")),
            "autopilot": sum(int(x or 0) for x in m.groups())}
    result["seen"] = seen
    print("datagrams the vehicle parsed or dropped itself (the rest the kernel dropped):", seen)
    # most of the sustained phase at least (on a loaded 2-core machine the kernel drops some: 88 % seen once)
    assert seen["gcs"] > 0.75 * count and seen["autopilot"] > 0.75 * count, seen
    assert len(beats) >= int(w1 - w0) and len(ap_beats) >= int(w1 - w0), (len(beats), len(ap_beats))
    for b, c in beats:  # armed, AUTO.LOITER
        assert b & MAV.MAV_MODE_FLAG_SAFETY_ARMED and c == AUTO_LOITER.custom_mode, (b, c)
    for b, c in ap_beats:  # armed, offboard (custom_mode 0; 1 is the failsafe landing)
        assert b & MAV.MAV_MODE_FLAG_SAFETY_ARMED and c == 0, (b, c)
    assert err.max() < 0.05, result
    assert est and max(est) < 0.05, result
    assert summary["failsafe"] == "" and summary["gcs_counters"]["handler_errors"] == 0
    assert "message errors" in sim_line and ", 0 message errors" in sim_line and "CRASHED" not in sim_line
    assert not any("failsafe" in x for x in listener.texts), listener.texts
    return result


@pytest.mark.slow
def test_signed_stack_hover_survives_100000_hostile_packets_at_each_port(tmp_path):
    r = _hover_under_fuzz(tmp_path, signed=True)
    gc = r["onboard"]["gcs_counters"]
    assert gc["commands_handled"] - gc["commands_denied"] == 2  # the ground station's own arm and take-off
    assert gc["signing"]["unsigned"] > 1000 and gc["signing"]["bad_signature"] > 1000
    assert re.search(r"rejected \d{4,}", r["sim"]), r["sim"]


@pytest.mark.slow
def test_unsigned_stack_hover_survives_100000_malformed_packets_at_each_port(tmp_path):
    r = _hover_under_fuzz(tmp_path, signed=False)
    gc = r["onboard"]["gcs_counters"]
    assert gc["commands_handled"] - gc["commands_denied"] == 2  # all garbage denied: only the arm and take-off acted
    assert gc["bad_packets"] > 10000
