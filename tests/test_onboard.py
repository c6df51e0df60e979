"""The onboard app against the real-time sim, as separate processes over real sockets (`phonepilot stack`), flown
by a pymavlink ground station: arm, take off to 1 m, hover (the reported position against the sim's truth),
a 3-waypoint minimum-snap mission, land, disarm. Plus the plans and the vehicle's mode logic without processes."""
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
    def __init__(self, port: int):
        self.c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        self.positions: list = []  # LOCAL_POSITION_NED (time_boot_ms, x, y, z)
        self.reached: list[int] = []
        self.heartbeats: list = []
        self.texts: list[str] = []

    def _keep(self, m):
        k = m.get_type()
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


@pytest.fixture
def stack(tmp_path):
    ports = {"--gcs-port": _free_port(), "--mavlink-port": _free_port(),
             "--sensor-port": _free_port(socket.SOCK_STREAM)}
    truth = tmp_path / "truth.txt"
    argv = [sys.executable, "-m", "phonepilot", "stack", "--camera", "landmarks", "--truth", str(truth),
            "--stats", str(tmp_path / "stats.json"), "--tlog", str(tmp_path / "gcs.tlog")]
    for k, v in ports.items():
        argv += [k, str(v)]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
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
        yield ports["--gcs-port"], truth, tmp_path, lines, proc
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
    import json
    stats = json.loads((tmp / "stats.json").read_text())
    assert stats["failsafe"] == "" and stats["gcs_handler_errors"] == 0 and stats["anchors"] > 50, stats
    print("".join(lines[-8:]))
    print(json.dumps(stats, indent=1))


def test_stack_flight_with_mavsdk(stack):
    """The same flight as MAVSDK 4.x flies it (PX4 flavour: MIS_TAKEOFF_ALT, DO_SET_MODE(AUTO, MISSION),
    GLOBAL_RELATIVE_ALT mission items through the fixed home)."""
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
        home = GeoHome()
        legs = [(0.4, 0.0), (0.4, -0.4)]
        items = []
        for x, y in legs:
            lat, lon, _ = home.to_global([x, y, -1.0])
            items.append(MissionItem(lat, lon, 1.0, nan, True, nan, nan, MissionItem.CameraAction.NONE, nan, nan,
                                     nan, nan, nan, MissionItem.VehicleAction.NONE))
        mis.upload_mission(MissionPlan(items))
        mis.start_mission()
        assert until(lambda: mis.is_mission_finished(), 25.0), mis.mission_progress()
        p = tel.position_velocity_ned().position
        assert abs(p.north_m - 0.4) < 0.1 and abs(p.east_m + 0.4) < 0.1, p
        act.land()
        assert until(lambda: not tel.in_air(), 20.0)
        assert until(lambda: not tel.armed(), 10.0)  # COM_DISARM_LAND after touchdown
    finally:
        m.destroy()
    time.sleep(1.5)  # the truth file is flushed once a second
    _, p_true = _truth(truth)
    assert p_true[-1, 2] > GROUND_Z - 0.02 and np.max(-p_true[:, 2]) > 0.9
