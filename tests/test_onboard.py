"""The onboard app against the real-time sim, as separate processes over real sockets (`phonepilot stack`), flown
by a pymavlink ground station: arm, take off to 1 m, hover (the reported position against the sim's truth),
a 3-waypoint minimum-snap mission, land, disarm, and its GCS .tlog read back; by MAVSDK: the same with a figure-8
mission; the sim and the onboard app started separately: the onboard app killed in a hover, the autopilot's
failsafe lands and disarms; the stack with a signing key: PP_ESTIMATOR switched on the ground, a signed take-off,
forged setpoints counted by the sim. Plus the plans and the vehicle's mode logic without processes."""
import contextlib
import math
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
from pymavlink import mavutil

from bridge.codec import MAV
from bridge.gcs_server import default_params
from bridge.mission import Waypoint
from bridge.modes import AUTO_LAND, AUTO_LOITER, AUTO_MISSION, AUTO_TAKEOFF, POSCTL, FlightMode
from control.minsnap import Limits
from phonepilot.experiments import GROUND_Z
from phonepilot.onboard import plans
from phonepilot.onboard.vehicle import OnboardVehicle
from phonepilot.phone import StateEstimate

mavutil.set_dialect("common")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LO, HI = np.array([-2.0, -1.5, -3.0]), np.array([2.0, 1.5, 0.0])
WP, LOCAL = MAV.MAV_CMD_NAV_WAYPOINT, MAV.MAV_FRAME_LOCAL_NED


# ---------------------------------------------------------------------------------------------- plans (pure)
def _wp(seq, x, y, z, cmd=WP, hold=0.0):
    return Waypoint(seq, cmd, np.array([x, y, z], float), hold_s=hold)


def test_waypoint_plan_passes_every_item_at_its_reported_time_within_limits():
    items = [_wp(0, 0.5, 0.0, -1.0), _wp(1, 0.5, 0.5, -1.2, hold=1.0), _wp(2, 0.0, 0.5, -1.0)]
    limits = Limits(0.5, 2.0, math.radians(20.0))
    p = plans.waypoints(10.0, [0.0, 0.0, -1.0], 0.0, items, limits, LO, HI, False, 1.0)
    assert [s for _, s in p.reached] == [0, 1, 2]
    for (tr, s), it in zip(p.reached, items):
        assert np.allclose(p.sample(p.t0 + tr).p_w, it.p_w, atol=1e-6)
    t1 = p.reached[1][0]  # held for 1 s at item 1
    assert np.allclose(p.sample(p.t0 + t1 + 0.9).p_w, items[1].p_w, atol=1e-9)
    m = p.mission.maxima(("track",))
    assert m["speed"] <= 0.5 + 1e-6 and m["tilt"] <= math.radians(20.0) + 1e-6
    assert p.phase_at(p.t_end + 5.0) == "hover" and np.allclose(p.sample(p.t_end + 5.0).p_w, items[2].p_w)
    assert p.phase_at(p.t0 + 0.1) == "track"


def test_plans_refuse_paths_outside_the_fence_and_land_ends_on_the_floor():
    with pytest.raises(plans.PlanError, match="flight box"):  # the min-snap overshoot at the wall counts too
        plans.waypoints(0.0, [0.0, 0.0, -1.0], 0.0, [_wp(0, 1.99, 0.0, -1.0), _wp(1, 1.99, 1.0, -1.0)],
                        Limits(2.0, 6.0, math.radians(35.0)), LO, HI, False, 1.0)
    land = plans.land(3.0, [0.2, 0.1, -1.0], 0.3)
    assert land.phase_at(land.t_end + 1.0) == "done"
    assert land.sample(land.t_end).p_w[2] == pytest.approx(GROUND_Z, abs=1e-6)
    t = plans.takeoff(2.0, [0.2, 0.1, GROUND_Z], 0.0, 1.0)
    assert t.phase_at(1.99) == "ground" and t.phase_at(2.5) == "takeoff" and t.phase_at(t.t_end + 1) == "hover"
    assert t.sample(t.t_end).p_w == pytest.approx([0.2, 0.1, -1.0])
    e = plans.experiment(0.0, [0.0, 0.0, -1.0], 0.0, 1, 0.9, LO, HI, False)  # figure-8 from a hover
    assert e.phase_at(e.t_end + 1.0) == "done" and e.mission.phase_window("track")[1] > 40.0


def _vehicle():
    v = OnboardVehicle(default_params(), LO, HI, [0.0, 0.0, GROUND_Z], 0.0, on_takeoff=lambda t: starts.append(t))
    starts: list = []
    v.sensors_ok = v.estimator_ready = True
    return v, starts


def _fly(v, t0, t1, est_of=None):
    t = t0
    while t < t1:
        d = v.plan.sample(t)
        v.update(t, StateEstimate(t, d.p_w, d.v_w, np.eye(3)), np.zeros(3))  # a perfect follower
        t += 0.005
    return t


def test_vehicle_modes_takeoff_loiter_mission_land_disarm():
    v, starts = _vehicle()
    assert not v.takeoff(1.0).ok  # not armed
    assert v.arm().ok and v.armed
    assert v.takeoff(1.0).ok and v.mode == AUTO_TAKEOFF and starts == [pytest.approx(0.1)]
    t = _fly(v, 0.0, 6.0)
    assert v.mode == AUTO_LOITER and v.landed == MAV.MAV_LANDED_STATE_IN_AIR
    assert v.telemetry().p_w == pytest.approx([0.0, 0.0, -1.0], abs=1e-6)
    assert not v.disarm(False).ok
    assert not v.validate_waypoint(_wp(0, 3.0, 0.0, -1.0), None).ok  # outside grasp_lab's flight box
    assert v.start_mission([_wp(0, 0.5, 0.0, -1.0), _wp(1, 0.5, 0.5, -1.0)]).ok and v.mode == AUTO_MISSION
    assert v.mission_current == 0
    t = _fly(v, t, t + 10.0)
    assert v.mission_reached == 1 and v.mission_current == -1 and v.mode == AUTO_LOITER
    assert v.land().ok and v.mode == AUTO_LAND
    t = _fly(v, t, t + 6.0)
    assert v.landed == MAV.MAV_LANDED_STATE_ON_GROUND and v.armed  # disarms COM_DISARM_LAND (2 s) later
    _fly(v, t, t + 2.5)
    assert not v.armed and v.mode == POSCTL


def test_vehicle_failsafe_holds_lands_and_refuses_new_flights():
    v, _ = _vehicle()
    v.arm()
    v.takeoff(1.0)
    t = _fly(v, 0.0, 6.0)
    v.failsafe("no keyframe with 5 or more feature tracks for 1.6 s")
    assert v.mode == AUTO_LAND and v.status.pop(5)[0].severity == MAV.MAV_SEVERITY_CRITICAL
    assert v.plan.sample(t + 0.5).p_w == pytest.approx([0.0, 0.0, -1.0], abs=1e-6)  # holds first
    _fly(v, t, t + 8.0)
    assert v.landed == MAV.MAV_LANDED_STATE_ON_GROUND
    assert not v.arm().ok and not v.takeoff(1.0).ok


# ---------------------------------------------------------------------------------------------- the stack
def _free_port(kind=socket.SOCK_DGRAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


class Gcs:
    def __init__(self, port: int, key=None):
        """key: a bridge.signing.SigningKey to sign with (pymavlink's signing; it then checks what it gets)."""
        self.c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        if key is not None:
            self.c.setup_signing(key.secret, sign_outgoing=True, link_id=1)
        self.positions: list = []  # LOCAL_POSITION_NED (time_boot_ms, x, y, z)
        self.reached: list[int] = []
        self.heartbeats: list = []
        self.texts: list[str] = []
        self.kinds: set[str] = set()  # every message type received

    def _keep(self, m):
        k = m.get_type()
        self.kinds.add(k)
        if k == "LOCAL_POSITION_NED":
            self.positions.append((m.time_boot_ms, m.x, m.y, m.z))
        elif k == "MISSION_ITEM_REACHED":
            self.reached.append(m.seq)
        elif k == "HEARTBEAT" and m.get_srcSystem() == 1:
            self.heartbeats.append((m.base_mode, m.custom_mode))
        elif k == "STATUSTEXT":
            self.texts.append(m.text)

    def wait(self, kind, timeout=5.0, cond=lambda m: True):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.c.recv_match(blocking=True, timeout=0.05)
            if m is None:  # keep the server's client list fresh
                self.c.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                continue
            self._keep(m)
            if m.get_type() == kind and cond(m):
                return m
        raise AssertionError(f"no {kind} within {timeout} s; status texts: {self.texts[-5:]}")

    def command(self, cmd, *params):
        p = list(params) + [0.0] * (7 - len(params))
        self.c.mav.command_long_send(1, 1, cmd, 0, *p)
        return self.wait("COMMAND_ACK", cond=lambda m: m.command == cmd).result

    def mode(self, mode: FlightMode, timeout):
        return self.wait("HEARTBEAT", timeout, lambda m: m.get_srcSystem() == 1 and m.custom_mode == mode.custom_mode)

    def upload(self, items):
        self.c.mav.mission_count_send(1, 1, len(items), 0)
        while True:
            m = self.wait("MISSION_REQUEST_INT")
            frame, cmd, x, y, z = items[m.seq]
            self.c.mav.mission_item_int_send(1, 1, m.seq, frame, cmd, int(m.seq == 0), 1, 0.0, 0.0, 0.0,
                                             float("nan"), x, y, z, 0)
            if m.seq == len(items) - 1:
                return self.wait("MISSION_ACK").type


def _truth(path):
    rows = np.loadtxt(path)
    return rows[:, 0], rows[:, 1:4]


def _truth_rows(path):
    """The sim's truth file: t (N,) [s], p_w (N, 3) [m], v_w (N, 3) [m/s]."""
    rows = np.loadtxt(path)
    return rows[:, 0], rows[:, 1:4], rows[:, 4:7]


def _tlog_kinds(path) -> set[str]:
    """Every message type in a .tlog, read back with pymavlink (a message it cannot parse fails the test)."""
    log = mavutil.mavlink_connection(str(path))
    kinds: set[str] = set()
    while (m := log.recv_match()) is not None:
        assert m.get_type() != "BAD_DATA", m
        kinds.add(m.get_type())
    log.close()
    return kinds


@pytest.fixture
def stack(tmp_path):
    with _running_stack(tmp_path, extra=("--rerun", str(tmp_path / "live.rrd"))) as s:
        yield s[0], s[1], s[2], s[3], s[4]


@contextlib.contextmanager
def _running_stack(tmp_path, extra=(), env=None):
    """`phonepilot stack` on free ports (extra: more arguments), until the GCS line; yields (GCS port, truth
    path, tmp_path, output lines, process, sim MAVLink port); Ctrl-C (then SIGKILL) at the end."""
    ports = {"--gcs-port": _free_port(), "--mavlink-port": _free_port(),
             "--sensor-port": _free_port(socket.SOCK_STREAM)}
    truth = tmp_path / "truth.txt"
    argv = [sys.executable, "-m", "phonepilot", "stack", "--camera", "landmarks", "--truth", str(truth),
            "--stats", str(tmp_path / "stats.json"), "--tlog", str(tmp_path / "gcs.tlog"), *extra]
    for k, v in ports.items():
        argv += [k, str(v)]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, env=env)
    lines: list[str] = []
    ready = threading.Event()

    def read():
        for line in proc.stdout:
            lines.append(line)
            if "connect a ground station" in line:
                ready.set()
    threading.Thread(target=read, daemon=True).start()
    try:
        assert ready.wait(60.0), "".join(lines)
        yield ports["--gcs-port"], truth, tmp_path, lines, proc, ports["--mavlink-port"]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C at the terminal: the stack's own group
            try:
                proc.wait(30.0)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5.0)


def test_stack_flight_with_pymavlink(stack):
    """Arm, take off to 1 m, hover: the reported position within 5 cm of the truth; a 3-waypoint mission (every
    item reached, in order, and flown over), land, disarm; Ctrl-C stops both processes cleanly."""
    port, truth, tmp, lines, proc = stack
    gcs = Gcs(port)
    gcs.wait("HEARTBEAT", 10.0, lambda m: m.get_srcSystem() == 1)
    deadline = time.monotonic() + 20.0
    while gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) != MAV.MAV_RESULT_ACCEPTED:  # estimator warming up
        assert time.monotonic() < deadline, gcs.texts
        time.sleep(0.5)
    assert gcs.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == MAV.MAV_RESULT_ACCEPTED
    gcs.mode(AUTO_TAKEOFF, 3.0)
    gcs.mode(AUTO_LOITER, 15.0)
    t_hover = time.monotonic()
    gcs.positions.clear()
    while time.monotonic() - t_hover < 3.0:
        gcs.wait("LOCAL_POSITION_NED", 2.0)
    hover = list(gcs.positions)

    items = [(LOCAL, WP, 5_000, 0, -1.0), (LOCAL, WP, 5_000, 5_000, -1.2), (LOCAL, WP, 0, 5_000, -1.0)]
    assert gcs.upload(items) == MAV.MAV_MISSION_ACCEPTED
    gcs.positions.clear()
    assert gcs.command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4) == MAV.MAV_RESULT_ACCEPTED
    gcs.mode(AUTO_MISSION, 3.0)
    gcs.wait("MISSION_ITEM_REACHED", 25.0, lambda m: m.seq == 2)
    gcs.mode(AUTO_LOITER, 3.0)
    mission_path = np.array([p[1:] for p in gcs.positions])
    assert gcs.command(MAV.MAV_CMD_NAV_LAND) == MAV.MAV_RESULT_ACCEPTED
    gcs.wait("HEARTBEAT", 20.0, lambda m: m.get_srcSystem() == 1 and not m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)
    landed = gcs.wait("EXTENDED_SYS_STATE", 3.0)
    gcs.c.close()
    time.sleep(1.5)  # the truth file is flushed once a second

    assert sorted(set(gcs.reached)) == [0, 1, 2] and gcs.reached == sorted(gcs.reached)
    assert landed.landed_state == MAV.MAV_LANDED_STATE_ON_GROUND
    t_true, p_true = _truth(truth)
    errs = []
    for ms, x, y, z in hover:
        i = int(np.searchsorted(t_true, ms * 1e-3))
        if 0 < i < len(t_true) and abs(t_true[i] - ms * 1e-3) < 0.003:
            errs.append(np.linalg.norm(p_true[i] - [x, y, z]))
    assert len(errs) > 15, len(errs)
    assert max(errs) < 0.05, (np.median(errs), max(errs))
    hover_p = np.array([h[1:] for h in hover])
    assert np.allclose(np.median(hover_p, axis=0), [0.0, 0.0, -1.0], atol=0.05)
    for x, y, z in ((0.5, 0.0, -1.0), (0.5, 0.5, -1.2), (0.0, 0.5, -1.0)):  # flown over (10 Hz telemetry)
        assert np.min(np.linalg.norm(mission_path - [x, y, z], axis=1)) < 0.08
    assert p_true[-1, 2] > GROUND_Z - 0.02  # on the floor at the end

    os.killpg(proc.pid, signal.SIGINT)
    assert proc.wait(30.0) == 0, "".join(lines[-20:])
    out = "".join(lines)
    assert "phonepilot onboard: " in out and "control steps" in out and "CRASHED" not in out
    assert re.search(r"stopped \(onboard 0, sim 0\)", out), out[-2000:]
    assert (tmp / "gcs.tlog").stat().st_size > 0
    logged = _tlog_kinds(tmp / "gcs.tlog")
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "MISSION_ITEM_REACHED", "COMMAND_ACK"} <= gcs.kinds
    assert gcs.kinds <= logged, sorted(gcs.kinds - logged)
    print(f"tlog: {len(logged)} message types, every one of the {len(gcs.kinds)} the GCS received")
    import json
    stats = json.loads((tmp / "stats.json").read_text())
    assert stats["failsafe"] == "" and stats["gcs_handler_errors"] == 0 and stats["anchors"] > 50, stats
    print("".join(lines[-8:]))
    print(json.dumps(stats, indent=1))
    # the live view (--rerun): every keyframe's pose, the camera, the path and the map, on the flown path
    from tests.test_live_view import latest, read_rrd
    rows = read_rrd(tmp / "live.rrd")
    poses = np.array([v["Transform3D:translation"][0] for t, v in rows["/world/estimate"] if t is not None])
    assert len(poses) >= 0.8 * stats["backend"]["keyframes"] > 40, (len(poses), stats["backend"])
    assert np.min(np.linalg.norm(poses - [0.5, 0.5, -1.2], axis=1)) < 0.08  # the mission's second waypoint
    assert any(k.startswith("/world/path/estimate/") for k in rows)
    assert any(v.get("Pinhole:image_from_camera") is not None for _, v in rows["/world/estimate/camera"])
    assert len(latest(rows["/world/map/current"], "Points3D:positions")) > 10
    assert len(latest(rows["/world/map/past"], "Points3D:positions")) > 10


def test_signed_stack_switches_estimator_and_takes_off(tmp_path):
    """`phonepilot stack --signing-key-file` (one key, both links; the environment's key cleared): the ground
    station signs; PP_ESTIMATOR reads 1 (--estimator ekf), set to 0 on the ground the smoother takes over; forged
    setpoints to the sim's autopilot (unsigned, wrong key) are dropped and counted in the sim's summary; arm and
    take off to 1 m (the truth); the autopilot's replies all verified by the phone; the key never printed."""
    from bridge.attitude_link import send_attitude_target
    from bridge.codec import MavEndpoint
    from bridge.params import ParamType, decode_wire, encode_wire
    from bridge.signing import KEY_ENV, MessageSigner, key_from_passphrase
    from bridge.udp import UdpTransport
    key, wrong = key_from_passphrase("phonepilot stack test"), key_from_passphrase("another vehicle")
    keyfile = tmp_path / "vehicle.key"
    keyfile.write_text(key.secret.hex())
    keyfile.chmod(0o600)
    env = {k: v for k, v in os.environ.items() if k != KEY_ENV}
    with _running_stack(tmp_path, ["--signing-key-file", str(keyfile), "--estimator", "ekf"], env) as s:
        port, truth, tmp, lines, proc, sim_port = s
        gcs = Gcs(port, key)
        gcs.wait("HEARTBEAT", 10.0, lambda m: m.get_srcSystem() == 1)

        def estimator(cond=lambda v: True):
            m = gcs.wait("PARAM_VALUE", 5.0, lambda m: m.param_id == "PP_ESTIMATOR"
                         and cond(decode_wire(ParamType.INT32, m.param_value)))
            return decode_wire(ParamType.INT32, m.param_value)
        gcs.c.mav.param_request_read_send(1, 1, b"PP_ESTIMATOR", -1)
        assert estimator() == 1
        gcs.c.mav.param_set_send(1, 1, b"PP_ESTIMATOR", encode_wire(ParamType.INT32, 0), MAV.MAV_PARAM_TYPE_INT32)
        assert estimator(lambda v: v == 0) == 0
        gcs.wait("STATUSTEXT", 30.0, lambda m: "estimator smoother running" in m.text)

        plain = MavEndpoint(UdpTransport(peer=("127.0.0.1", sim_port)), 1, 191)
        forger = MavEndpoint(UdpTransport(peer=("127.0.0.1", sim_port)), 1, 191, signing=MessageSigner(wrong))
        for k in range(20):
            send_attitude_target(plain, 0.01 * k, [1.0, 0, 0, 0], [0, 0, 0], 1.0)
            if k < 10:
                send_attitude_target(forger, 0.01 * k, [1.0, 0, 0, 0], [0, 0, 0], 1.0)
        plain.transport.close()
        forger.transport.close()

        deadline = time.monotonic() + 20.0
        while gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) != MAV.MAV_RESULT_ACCEPTED:
            assert time.monotonic() < deadline, gcs.texts
            time.sleep(0.5)
        assert gcs.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == MAV.MAV_RESULT_ACCEPTED
        gcs.mode(AUTO_LOITER, 15.0)
        gcs.positions.clear()
        t_hover = time.monotonic()
        while time.monotonic() - t_hover < 1.5:
            gcs.wait("LOCAL_POSITION_NED", 2.0)
        assert gcs.c.mav.signing.badsig_count == 0 and gcs.c.mav.signing.goodsig_count > 50
        gcs.c.close()
        time.sleep(1.2)  # the truth file is flushed once a second
        t_true, p_true = _truth(truth)
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(30.0) == 0, "".join(lines[-20:])
    out = "".join(lines)
    hover = p_true[t_true > t_true[-1] - 1.0]
    assert np.allclose(np.median(hover, axis=0), [0.0, 0.0, -1.0], atol=0.05), np.median(hover, axis=0)
    assert np.median([p[3] for p in gcs.positions]) == pytest.approx(-1.0, abs=0.05)
    assert out.count(f"signed, key {key.fingerprint}") == 2 and f"signed (key {key.fingerprint})" in out
    assert "rejected 30 (unsigned 20, bad signature 10, replayed 0)" in out, out[-3000:]
    assert key.secret.hex() not in out.lower()
    import json
    stats = json.loads((tmp / "stats.json").read_text())
    ap, gl = stats["autopilot_link"], stats["gcs_link"]
    assert ap["key"] == gl["key"] == key.fingerprint
    assert (ap["unsigned"], ap["bad_signature"], ap["replayed"]) == (0, 0, 0) and ap["accepted_signed"] > 500
    assert gl["unsigned"] == gl["bad_signature"] == 0 and gl["accepted_signed"] > 10
    assert stats["estimator"] == "smoother" and stats["estimator_switches"] == 1 and stats["failsafe"] == ""


def _figure8(n: int = 8, length: float = 1.6, width: float = 0.8, z: float = -1.0) -> np.ndarray:
    """n waypoints (n, 3) NED [m] on a lemniscate of Gerono (length along x, width along y) through the origin,
    from just after the origin round both lobes back to it (at s = 2 pi k / n, k = 1..n)."""
    s = 2.0 * math.pi * np.arange(1, n + 1) / n
    return np.column_stack([0.5 * length * np.sin(s), 0.5 * width * np.sin(2.0 * s), np.full(n, z)])


def test_figure8_waypoints_lie_in_the_flight_box_and_pass_through_home():
    from sim.world import flight_box
    lo, hi = flight_box("grasp_lab")
    w = _figure8()
    assert np.all(w > lo + 0.3) and np.all(w < hi)
    assert np.ptp(w[:, 0]) == pytest.approx(1.6, abs=0.05) and np.ptp(w[:, 1]) == pytest.approx(0.8, abs=1e-9)
    assert np.allclose(w[-1], [0.0, 0.0, -1.0]) and np.allclose(w[len(w) // 2 - 1], [0.0, 0.0, -1.0])


def test_stack_flight_with_mavsdk(stack):
    """The issue's acceptance flight as MAVSDK 4.x flies it (PX4 flavour: MIS_TAKEOFF_ALT, DO_SET_MODE(AUTO,
    MISSION), GLOBAL_RELATIVE_ALT mission items through the fixed home): connect, arm, take off to 1 m, hover
    (ODOMETRY within 5 cm of the sim's truth at the same time), a figure-8 mission of 8 waypoints (every one
    passed by the true vehicle), land, disarm."""
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.action import Action, ActionError
    from mavsdk.plugins.mission import Mission, MissionItem, MissionPlan
    from mavsdk.plugins.telemetry import FlightMode, Telemetry

    from bridge.mission import GeoHome

    mavsdk.log_subscribe(lambda level, message, file, line: level.value < 2)
    port, truth, tmp, lines, proc = stack
    nan = float("nan")

    def until(pred, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if pred():
                return True
            time.sleep(0.1)
        return False

    waypoints = _figure8()
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        m.add_any_connection(f"udpout://127.0.0.1:{port}")
        system = m.first_autopilot(10.0)
        assert system is not None
        tel, act, mis = Telemetry(system), Action(system), Mission(system)
        assert until(lambda: tel.health_all_ok(), 20.0), tel.health()
        act.set_takeoff_altitude(1.0)
        for _ in range(20):
            try:
                act.arm()
                break
            except ActionError:
                time.sleep(0.5)
        assert until(lambda: tel.armed(), 5.0)
        act.takeoff()
        assert until(lambda: tel.in_air() and tel.flight_mode() == FlightMode.HOLD, 15.0), tel.flight_mode()
        assert until(lambda: abs(tel.position().relative_altitude_m - 1.0) < 0.05, 5.0), tel.position()
        hover = {}  # ODOMETRY time [us] (the onboard clock, the sim's) -> position NED [m], 3 s of the hover
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            o = tel.odometry()
            hover[o.time_usec] = (o.position_body.x_m, o.position_body.y_m, o.position_body.z_m)
            time.sleep(0.02)
        home = GeoHome()
        items = []
        for x, y, z in waypoints:
            lat, lon, _ = home.to_global([x, y, z])
            items.append(MissionItem(lat, lon, -z, nan, True, nan, nan, MissionItem.CameraAction.NONE, nan, nan,
                                     nan, nan, nan, MissionItem.VehicleAction.NONE))
        mis.upload_mission(MissionPlan(items))
        t_start = tel.odometry().time_usec * 1e-6
        mis.start_mission()
        assert until(lambda: mis.is_mission_finished(), 40.0), mis.mission_progress()
        t_done = tel.odometry().time_usec * 1e-6
        progress = mis.mission_progress()
        p = tel.position_velocity_ned().position
        assert abs(p.north_m) < 0.1 and abs(p.east_m) < 0.1, p  # the figure-8 ends at home
        act.land()
        assert until(lambda: not tel.in_air(), 20.0)
        assert until(lambda: not tel.armed(), 10.0)  # COM_DISARM_LAND after touchdown
    finally:
        m.destroy()
    time.sleep(1.5)  # the truth file is flushed once a second
    t_true, p_true = _truth(truth)
    assert p_true[-1, 2] > GROUND_Z - 0.02 and np.max(-p_true[:, 2]) > 0.9
    assert progress.current == progress.total == len(waypoints), progress

    errs = []  # hover: telemetry against the truth at the same time
    for us, xyz in hover.items():
        i = int(np.argmin(np.abs(t_true - us * 1e-6)))
        if abs(t_true[i] - us * 1e-6) < 0.003:
            errs.append(np.linalg.norm(p_true[i] - xyz))
    assert len(errs) > 15, len(errs)
    assert max(errs) <= 0.05, (np.median(errs), max(errs))

    flown = p_true[(t_true >= t_start) & (t_true <= t_done)]  # the mission, as the vehicle truly flew it
    assert len(flown) > 200 * 5
    miss = [float(np.min(np.linalg.norm(flown - w, axis=1))) for w in waypoints]
    assert max(miss) < 0.06, miss  # every waypoint passed
    assert np.ptp(flown[:, 0]) > 1.5 and np.min(flown[:, 1]) < -0.35 and np.max(flown[:, 1]) > 0.35  # both lobes
    assert np.all(flown[:, 2] < -0.85) and np.all(flown[:, 2] > -1.15)  # at 1 m throughout
    print(f"MAVSDK: hover error median {1000 * np.median(errs):.1f} mm, max {1000 * max(errs):.1f} mm; figure-8 "
          f"in {t_done - t_start:.1f} s, waypoint misses [mm] {[round(1000 * e, 1) for e in miss]}")


# ---------------------------------------------------------------------------------------------- offboard loss
class _Proc:
    """A `python -m phonepilot ...` child in its own process group, its output lines kept; ready once a line
    contains ``ready_text``."""

    def __init__(self, args: list[str], ready_text: str, timeout: float = 60.0):
        self.proc = subprocess.Popen([sys.executable, "-m", "phonepilot", *args], cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, start_new_session=True)
        self.lines: list[str] = []
        ready = threading.Event()

        def read():
            for line in self.proc.stdout:
                self.lines.append(line)
                if ready_text in line:
                    ready.set()
        threading.Thread(target=read, daemon=True).start()
        assert ready.wait(timeout), "".join(self.lines)

    def stop(self) -> int:
        """SIGINT to the group, wait; SIGKILL the group (children left over too). The exit status."""
        try:
            if self.proc.poll() is None:
                os.killpg(self.proc.pid, signal.SIGINT)
                try:
                    self.proc.wait(30.0)
                except subprocess.TimeoutExpired:
                    pass
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        return self.proc.wait(5.0)


class _SimListener:
    """pymavlink on the sim's autopilot port (as a second client): keeps the autopilot's HEARTBEATs (sim-free
    wall time, base_mode, custom_mode), STATUSTEXTs and the newest ATTITUDE time (the sim clock) [s]."""

    def __init__(self, port: int):
        self.c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=191)
        self.heartbeats: list = []
        self.texts: list[str] = []
        self.t_sim = float("nan")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        next_hb = 0.0
        while not self._stop.is_set():
            if time.monotonic() >= next_hb:  # the sim forgets clients silent for 10 s
                self.c.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                next_hb = time.monotonic() + 1.0
            m = self.c.recv_match(blocking=True, timeout=0.05)
            if m is None:
                continue
            k = m.get_type()
            if k == "HEARTBEAT" and m.get_srcSystem() == 1:
                self.heartbeats.append((time.monotonic(), m.base_mode, m.custom_mode))
            elif k == "STATUSTEXT":
                self.texts.append(m.text)
            elif k == "ATTITUDE":
                self.t_sim = m.time_boot_ms * 1e-3

    def close(self):
        self._stop.set()
        self._thread.join(5.0)
        self.c.close()


def test_onboard_killed_in_a_hover_the_autopilot_failsafe_lands_and_disarms(tmp_path):
    """The sim and the onboard app as separate processes; pymavlink arms and takes off to 1 m; the onboard app
    is killed (SIGKILL: no goodbye) in the hover. The sim's autopilot, without setpoints, descends: touchdown at
    <= 0.5 m/s (the truth file), no crash (the sim runs on, exits 0 on Ctrl-C), HEARTBEAT disarmed and the
    STATUSTEXT "failsafe: landed, disarmed" on the sim's own MAVLink port."""
    mav_port, sensor_port, gcs_port = _free_port(), _free_port(socket.SOCK_STREAM), _free_port()
    truth = tmp_path / "truth.txt"
    sim = _Proc(["sim", "--camera", "landmarks", "--mavlink-port", str(mav_port), "--sensor-port",
                 str(sensor_port), "--truth", str(truth)], "phonepilot sim: MAVLink")
    onboard = listener = None
    try:
        onboard = _Proc(["onboard", "--sensor-port", str(sensor_port), "--autopilot-port", str(mav_port),
                         "--gcs-port", str(gcs_port)], "phonepilot onboard: ground stations")
        listener = _SimListener(mav_port)
        gcs = Gcs(gcs_port)
        gcs.wait("HEARTBEAT", 10.0, lambda m: m.get_srcSystem() == 1)
        deadline = time.monotonic() + 20.0
        while gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) != MAV.MAV_RESULT_ACCEPTED:
            assert time.monotonic() < deadline, gcs.texts
            time.sleep(0.5)
        assert gcs.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == MAV.MAV_RESULT_ACCEPTED
        gcs.mode(AUTO_LOITER, 15.0)
        t_hover = time.monotonic()
        while time.monotonic() - t_hover < 2.0:
            gcs.wait("LOCAL_POSITION_NED", 2.0)
        gcs.c.close()
        assert any(b & MAV.MAV_MODE_FLAG_SAFETY_ARMED and c == 0 for _, b, c in listener.heartbeats)  # offboard
        t_kill = listener.t_sim
        onboard.proc.send_signal(signal.SIGKILL)
        assert onboard.proc.wait(5.0) == -signal.SIGKILL
        wall_kill = time.monotonic()
        deadline = wall_kill + 25.0
        while time.monotonic() < deadline and not any(
                t > wall_kill and not b & MAV.MAV_MODE_FLAG_SAFETY_ARMED for t, b, _ in listener.heartbeats):
            time.sleep(0.2)
        after = [(b, c) for t, b, c in listener.heartbeats if t > wall_kill]
        assert after and not after[-1][0] & MAV.MAV_MODE_FLAG_SAFETY_ARMED, (after[-5:], listener.texts)
        assert any(b & MAV.MAV_MODE_FLAG_SAFETY_ARMED and c == 1 for b, c in after)  # the failsafe landing
        t_disarmed = time.monotonic() - wall_kill
        time.sleep(1.5)  # the truth file is flushed once a second
        assert sim.proc.poll() is None, "".join(sim.lines[-10:])  # no crash stopped it
    finally:
        if listener is not None:
            listener.close()
        if onboard is not None:
            onboard.stop()  # its backend child, if the kill left it
        status = sim.stop()
    out = "".join(sim.lines)
    assert status == 0 and "CRASHED" not in out, out[-2000:]
    assert any("landing" in x for x in listener.texts) and "failsafe: landed, disarmed" in listener.texts

    t, p, v = _truth_rows(truth)
    at_kill = p[np.argmin(np.abs(t - t_kill))]
    assert at_kill[2] == pytest.approx(-1.0, abs=0.1) and np.hypot(*at_kill[:2]) < 0.1, at_kill  # hovering
    near_floor = (t > t_kill) & (p[:, 2] > GROUND_Z - 0.15)  # the last 15 cm of the descent and after
    v_td = float(np.max(v[near_floor, 2]))
    drift = float(np.hypot(*(p[-1, :2] - at_kill[:2])))
    t_td = float(t[near_floor][0] - t_kill)
    print(f"offboard loss: touchdown {v_td:.2f} m/s, 15 cm above the floor {t_td:.1f} s after the kill (sim clock), disarmed "
          f"{t_disarmed:.1f} s after it (wall), horizontal drift {100 * drift:.0f} cm")
    assert 0.05 < v_td <= 0.5, v_td
    from sim.world import flight_box
    lo, hi = flight_box("grasp_lab")  # the failsafe has no position (the phone's poses stopped): it drifts
    assert p[-1, 2] > GROUND_Z - 0.02 and np.all(p[-1, :2] > lo[:2]) and np.all(p[-1, :2] < hi[:2]), p[-1]
