"""Telemetry logs (bridge/tlog.py): a GcsServer session logged both ways and read back by pymavlink (mavutil and
the mavlogdump.py script); a killed writer; appending, refusing to overwrite, concurrent writers."""
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"

import pytest
from pymavlink import mavutil

from bridge.codec import MAV, MavEndpoint
from bridge.pipe import pipe_pair
from bridge.tlog import TlogError, TlogWriter, complete_length
from tests.gcs_fake_vehicle import FakeVehicle, ServerThread

mavutil.set_dialect("common")
ROOT = Path(__file__).resolve().parents[1]
MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"


def read_tlog(path) -> list:
    """Every message pymavlink's tlog reader gives (it must not raise)."""
    log = mavutil.mavlink_connection(str(path))
    out = []
    while True:
        m = log.recv_match()
        if m is None:
            break
        out.append(m)
    log.close()
    return out


class Recorder:
    """Wraps the server's transport: every datagram in and out, in the order the server handles them."""

    def __init__(self, inner):
        self.inner = inner
        self.seq: list[tuple[bool, bytes]] = []

    def write(self, data: bytes) -> None:
        self.seq.append((True, bytes(data)))
        self.inner.write(data)

    def read(self) -> list[bytes]:
        got = self.inner.read()
        self.seq += [(False, bytes(d)) for d in got]
        return got

    def confirm(self, addr) -> None:
        self.inner.confirm(addr)


def test_gcs_session_logged_both_ways_and_read_back(tmp_path):
    path = tmp_path / "session.tlog"
    writer = TlogWriter(path)
    st = ServerThread(FakeVehicle(time_scale=4.0))
    with st.server_lock:
        rec = Recorder(st.server.ep.transport)
        st.server.ep.transport = rec
        st.server.ep.tap = writer
    t0 = time.time()
    with st:
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{st.port}", source_system=255, source_component=190)
        gcs.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert gcs.recv_match(type="ATTITUDE", blocking=True, timeout=3.0) is not None
        gcs.mav.command_long_send(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=3.0).result == 0
        gcs.mav.command_long_send(1, 1, MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 1.0)
        assert gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=3.0).result == 0
        gcs.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
        assert gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=3.0) is not None
        gcs.mav.ping_send(int(time.time() * 1e6), 7, 0, 0)
        assert gcs.recv_match(type="PING", blocking=True, timeout=3.0) is not None
        gcs.mav.mission_request_list_send(1, 1, 0)
        assert gcs.recv_match(type="MISSION_COUNT", blocking=True, timeout=3.0) is not None
        time.sleep(0.3)
    writer.close()
    gcs.close()
    t1 = time.time()
    sent_types = {"HEARTBEAT", "COMMAND_LONG", "PARAM_REQUEST_READ", "PING", "MISSION_REQUEST_LIST"}
    # exactly the packets the server sent and accepted, in order, byte for byte
    msgs = read_tlog(path)
    assert [bytes(m.get_msgbuf()) for m in msgs] == [d for _, d in rec.seq]
    assert writer.records == len(rec.seq) and writer.write_errors == 0
    types = {m.get_type() for m in msgs}
    received_by_server = {m.get_type() for m, (out, _) in zip(msgs, rec.seq) if not out}
    assert received_by_server == sent_types
    server_sent = {m.get_type() for m, (out, _) in zip(msgs, rec.seq) if out}
    assert {"HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "COMMAND_ACK", "PARAM_VALUE", "PING", "MISSION_COUNT",
            "STATUSTEXT", "SYS_STATUS"} <= server_sent
    stamps = [m._timestamp for m in msgs]
    assert all(b >= a for a, b in zip(stamps, stamps[1:])) and t0 - 1 <= stamps[0] and stamps[-1] <= t1 + 1
    # pymavlink's mavlogdump.py script, as a user would run it
    env = dict(os.environ, MAVLINK20="1")
    out = subprocess.run([sys.executable, str(MAVLOGDUMP), "--dialect", "common", "--format", "json", str(path)],
                         capture_output=True, text=True, env=env, timeout=60, check=True).stdout
    rows = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert len(rows) == len(msgs) and {r["meta"]["type"] for r in rows} == types
    dump_t = [r["meta"]["timestamp"] for r in rows]
    assert all(b >= a for a, b in zip(dump_t, dump_t[1:]))


CHILD = """
import sys, time
sys.path.insert(0, sys.argv[2])
from bridge.codec import MavEndpoint
from bridge.pipe import pipe_pair
from bridge.tlog import TlogWriter
a, b = pipe_pair()
ep = MavEndpoint(a, 1, 1, tap=TlogWriter(sys.argv[1], flush_interval_s=float(sys.argv[3])))
print("ready", flush=True)
i = 0
while True:
    ep.send(ep.mav.system_time_encode(int(time.time() * 1e6), i))
    print(i, time.time(), flush=True)
    b.read()
    i += 1
    time.sleep(0.002)
"""


def test_killed_writer_leaves_a_readable_log_up_to_its_last_flush(tmp_path):
    path = tmp_path / "killed.tlog"
    interval = 0.5
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(path), str(ROOT), str(interval)],
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    time.sleep(1.5)
    t_kill = time.time()
    p.send_signal(signal.SIGKILL)
    rest = p.communicate(timeout=10)[0]
    written = [(int(i), float(t)) for i, t in (line.split() for line in rest.splitlines())]
    msgs = read_tlog(path)
    idx = [m.time_boot_ms for m in msgs]
    assert idx == list(range(len(idx)))  # a prefix of what was written, nothing garbled
    assert all(m.get_type() == "SYSTEM_TIME" for m in msgs)
    size = path.stat().st_size
    assert complete_length(path.read_bytes()) == size  # whole-record flushes
    # everything written more than a flush interval (plus scheduling slack) before the kill is on disk
    must = [i for i, t in written if t < t_kill - interval - 0.5]
    assert must and len(idx) > must[-1]
    # a truncated trailing record (as a crash inside a write could leave) is tolerated by the readers
    for cut in (3, 8 + 5):
        copy = tmp_path / f"cut{cut}.tlog"
        shutil.copy(path, copy)
        with open(copy, "ab") as f:
            f.write(path.read_bytes()[:cut])
        assert [m.time_boot_ms for m in read_tlog(copy)] == idx
        if cut == 3:
            dump = subprocess.run([sys.executable, str(MAVLOGDUMP), "--dialect", "common", "--format", "json",
                                   str(copy)], capture_output=True, text=True, timeout=60,
                                  env=dict(os.environ, MAVLINK20="1"))
            assert dump.returncode == 0 and dump.stdout.count('"SYSTEM_TIME"') == len(idx), dump.stderr
        # appending cuts the partial record first, so new records stay aligned
        with TlogWriter(copy, "append") as w:
            ep = MavEndpoint(pipe_pair()[0], 1, 1, tap=w)
            ep.send(ep.mav.system_time_encode(0, 99999))
        assert [m.time_boot_ms for m in read_tlog(copy)] == idx + [99999]


def test_open_modes_refuse_to_clobber(tmp_path):
    path = tmp_path / "x.tlog"
    a, b = pipe_pair()
    with TlogWriter(path) as w:
        ep = MavEndpoint(a, 1, 1, tap=w)
        ep.send(ep.mav.heartbeat_encode(2, 12, 0, 0, 0))
    size = path.stat().st_size
    with pytest.raises(TlogError, match="exists"):
        TlogWriter(path)
    assert path.stat().st_size == size
    with TlogWriter(path, "append") as w:
        w.write(bytes(ep.send(ep.mav.heartbeat_encode(2, 12, 0, 0, 0))))
    assert len(read_tlog(path)) == 2
    TlogWriter(path, "overwrite").close()
    assert path.stat().st_size == 0
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(b"\x00" * 8 + b"not mavlink at all")
    with pytest.raises(TlogError, match="not a tlog"):
        TlogWriter(junk, "append")
    with pytest.raises(TlogError, match="cannot open"):
        TlogWriter(tmp_path / "no" / "dir.tlog")
    with pytest.raises(TlogError, match="mode"):
        TlogWriter(tmp_path / "y.tlog", "replace")


def test_concurrent_writers_idle_flush_and_monotonic_stamps(tmp_path):
    path = tmp_path / "threads.tlog"
    clock_t = [1.7e9]
    w = TlogWriter(path, flush_interval_s=0.2, clock=lambda: clock_t[0])
    eps = [MavEndpoint(pipe_pair()[0], 1, c, tap=w) for c in range(1, 5)]

    def run(ep):
        for i in range(300):
            ep.send(ep.mav.system_time_encode(0, i))

    threads = [threading.Thread(target=run, args=(ep,)) for ep in eps]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    clock_t[0] -= 10.0  # the wall clock steps back: the log's timestamps do not
    eps[0].send(eps[0].mav.system_time_encode(0, 300))
    assert w.records == 1201
    deadline = time.monotonic() + 5.0
    while len(read_tlog(path)) < 1201 and time.monotonic() < deadline:  # an idle writer flushes by itself
        time.sleep(0.05)
    assert len(read_tlog(path)) == 1201
    w.close()
    msgs = read_tlog(path)
    for c in range(1, 5):
        seq = [m.time_boot_ms for m in msgs if m.get_srcComponent() == c]
        assert seq[:300] == list(range(300))
    stamps = [m._timestamp for m in msgs]
    assert all(b >= a for a, b in zip(stamps, stamps[1:])) and stamps[-1] == pytest.approx(1.7e9)
