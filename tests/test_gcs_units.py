"""GCS protocol pieces on their own: modes, parameters, geodesy, mission items and timeouts, UDP transport."""
import math
import os
import socket
import struct
import time

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest
from pymavlink import mavutil

from bridge.codec import MAV, MavEndpoint
from bridge.gcs_server import GcsOptions, GcsServer
from bridge.mission import (BoxGeofence, GeoHome, MissionItem, MissionItemError, MissionOptions, MissionService,
                            Waypoint, item_to_waypoint)
from bridge.modes import (AUTO_LAND, AUTO_LOITER, AUTO_MISSION, AUTO_TAKEOFF, OFFBOARD, POSCTL, SUPPORTED_MODES,
                          FlightMode, ModeError, base_mode, mode_from_set_mode)
from bridge.params import INT32_LIMIT, ParamError, ParamService, ParamSpec, ParamTable, ParamType, decode_wire, \
    encode_wire
from bridge.pipe import pipe_pair
from bridge.udp import UdpTransport
from tests.gcs_fake_vehicle import FakeVehicle


# ------------------------------------------------------------------------------------------------- modes
def test_custom_mode_packing_matches_px4_and_pymavlink():
    assert AUTO_MISSION.custom_mode == (4 << 16) | (4 << 24)
    assert POSCTL.custom_mode == 3 << 16
    names = {POSCTL: "POSCTL", OFFBOARD: "OFFBOARD", AUTO_TAKEOFF: "TAKEOFF", AUTO_LOITER: "LOITER",
             AUTO_MISSION: "MISSION", AUTO_LAND: "LAND"}
    for mode, pymav_name in names.items():
        assert FlightMode.from_custom_mode(mode.custom_mode) == mode
        assert mavutil.interpret_px4_mode(base_mode(mode, False), mode.custom_mode) == pymav_name
    assert AUTO_MISSION.name == "AUTO.MISSION" and POSCTL.name == "POSCTL"


def test_base_mode_flags():
    assert base_mode(POSCTL, True) & MAV.MAV_MODE_FLAG_SAFETY_ARMED
    assert not base_mode(POSCTL, False) & MAV.MAV_MODE_FLAG_SAFETY_ARMED
    assert all(base_mode(m, False) & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED for m in SUPPORTED_MODES)


def test_set_mode_parsing():
    assert mode_from_set_mode(MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4) == AUTO_MISSION
    assert mode_from_set_mode(MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | 128, 3, 7) == POSCTL  # sub ignored
    for p in [(0, 3, 0), (1, 1, 0), (1, 4, 5), (1, float("nan"), 0), (1, 3.5, 0), (1, 300, 0)]:
        with pytest.raises(ModeError):
            mode_from_set_mode(*p)


# ------------------------------------------------------------------------------------------------ params
@pytest.mark.parametrize("v", [0, 1, 30, -1, -7, INT32_LIMIT, -INT32_LIMIT])
def test_int32_bytewise_round_trip_through_float32(v):
    wire = encode_wire(ParamType.INT32, v)
    packed = struct.unpack("<f", struct.pack("<f", wire))[0]  # what a MAVLink float field carries
    assert decode_wire(ParamType.INT32, packed) == v


def test_param_spec_validation():
    for bad in [dict(name=""), dict(name="X" * 17), dict(default=5.0), dict(min=float("nan")),
                dict(type=ParamType.INT32, default=0.5), dict(type=ParamType.INT32, max=2.0 ** 30)]:
        kw = dict(name="A", type=ParamType.REAL32, default=0.0, min=-1.0, max=1.0)
        kw.update(bad)
        with pytest.raises(ParamError):
            ParamSpec(**kw)


def test_param_set_refusals_keep_value_and_callback_fires_on_change():
    seen = []
    t = ParamTable()
    t.add(ParamSpec("GAIN", ParamType.REAL32, 1.0, 0.0, 2.0, "a gain"), lambda n, v: seen.append((n, v)))
    t.add(ParamSpec("COUNT", ParamType.INT32, 3, 0, 10))
    for name, bad in [("GAIN", float("nan")), ("GAIN", float("inf")), ("GAIN", 2.5), ("COUNT", 1.5), ("COUNT", -1)]:
        with pytest.raises(ParamError):
            t.set(name, bad)
    assert t.get("GAIN") == 1.0 and t.get("COUNT") == 3 and seen == []
    t.set("GAIN", 1.0)
    assert seen == []  # no change, no callback
    assert t.set("GAIN", 0.3) == pytest.approx(0.3, abs=1e-7)
    assert seen == [("GAIN", t.get("GAIN"))]
    with pytest.raises(ParamError):
        t.get("NOPE")


def test_param_service_streams_list_in_bounded_chunks():
    t = ParamTable([ParamSpec(f"P{i}", ParamType.REAL32, 0.0, -1.0, 1.0) for i in range(10)])
    a, _ = pipe_pair()
    ep = MavEndpoint(a, 1, 1)
    svc = ParamService(t, ep.mav, max_per_step=4)
    svc.handle(ep.mav.param_request_list_encode(1, 1))
    sizes = [len(svc.pending()) for _ in range(4)]
    assert sizes == [4, 4, 2, 0]


# ------------------------------------------------------------------------------------------------ geodesy
def test_home_local_global_round_trip():
    home = GeoHome()
    p = np.array([2.0, -1.5, -1.2])
    lat, lon, alt = home.to_global(p)
    assert alt == pytest.approx(home.alt_m + 1.2)
    assert np.allclose(home.to_local(lat, lon, alt), p, atol=1e-9)
    # 1 m north is about 1 / 111.2 km of latitude
    assert (lat - home.lat_deg) == pytest.approx(2.0 / 111_200.0, rel=5e-3)
    with pytest.raises(ValueError):
        GeoHome(lat_deg=95.0)


def _item(seq=0, frame=MAV.MAV_FRAME_LOCAL_NED, command=MAV.MAV_CMD_NAV_WAYPOINT, x=0, y=0, z=-1.0, p1=0.0):
    return MissionItem(seq, frame, command, 0, 1, p1, 0.0, 0.0, float("nan"), x, y, z)


def test_item_conversion_local_and_global():
    home = GeoHome()
    wp = item_to_waypoint(_item(x=12_345, y=-5_000, z=-1.5), home)
    assert np.allclose(wp.p_w, [1.2345, -0.5, -1.5]) and math.isnan(wp.yaw_rad)
    lat, lon, _ = home.to_global([1.0, 0.5, 0.0])
    wp = item_to_waypoint(_item(frame=MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, x=round(lat * 1e7),
                                y=round(lon * 1e7), z=1.0), home)
    assert np.allclose(wp.p_w, [1.0, 0.5, -1.0], atol=0.012)  # 1e-7 deg quantisation
    with pytest.raises(MissionItemError) as e:
        item_to_waypoint(_item(frame=MAV.MAV_FRAME_BODY_FRD), home)
    assert e.value.result == MAV.MAV_MISSION_UNSUPPORTED_FRAME
    with pytest.raises(MissionItemError) as e:
        item_to_waypoint(_item(command=MAV.MAV_CMD_DO_SET_SERVO), home)
    assert e.value.result == MAV.MAV_MISSION_UNSUPPORTED
    with pytest.raises(MissionItemError) as e:
        item_to_waypoint(_item(z=float("nan")), home)
    assert e.value.result == MAV.MAV_MISSION_INVALID_PARAM7


def test_box_geofence_result_codes():
    fence = BoxGeofence()
    wp = lambda seq, x, y, z, cmd=MAV.MAV_CMD_NAV_WAYPOINT: Waypoint(seq, cmd, np.array([x, y, z]))
    assert fence(wp(0, 0.0, 0.0, -1.0), None).ok
    assert fence(wp(0, 3.0, 0.0, -1.0), None).result == MAV.MAV_MISSION_INVALID_PARAM5_X
    assert fence(wp(0, 0.0, -2.0, -1.0), None).result == MAV.MAV_MISSION_INVALID_PARAM6_Y
    assert fence(wp(0, 0.0, 0.0, -4.0), None).result == MAV.MAV_MISSION_INVALID_PARAM7
    assert fence(wp(1, 0.0, 0.0, -1.02), wp(0, 0.0, 0.0, -1.0)).result == MAV.MAV_MISSION_INVALID
    assert fence(wp(1, 0.0, 0.0, 0.0, MAV.MAV_CMD_NAV_LAND), wp(0, 0.0, 0.0, -1.0)).ok
    short = BoxGeofence(max_leg_m=1.0)
    assert short(wp(1, 2.0, 0.0, -1.0), wp(0, 0.0, 0.0, -1.0)).result == MAV.MAV_MISSION_ERROR


# ----------------------------------------------------------------------------------- mission timeouts
def _mission_link(options: MissionOptions = MissionOptions()):
    """A GCS endpoint and a MissionService over a pipe; deliver(msg, now) sends msg, lets the service handle
    and answer it at time now [s], and returns what reaches the GCS."""
    a, b = pipe_pair()
    gcs, veh = MavEndpoint(a, 255, 190), MavEndpoint(b, 1, 1)
    svc = MissionService(veh.mav, GeoHome(), BoxGeofence(), options)

    def deliver(msg, now=0.0):
        gcs.send(msg)
        for m in veh.poll():
            svc.handle(m, now)
        for m in svc.poll(now):
            veh.send(m)
        return gcs.poll()
    return gcs, svc, deliver


def test_mission_upload_rerequests_then_cancels_and_keeps_old_mission():
    gcs, svc, deliver = _mission_link(MissionOptions(timeout_s=1.5, max_retries=2))

    out = deliver(gcs.mav.mission_count_encode(1, 1, 1, 0), 0.0)
    assert [(m.get_type(), m.seq) for m in out] == [("MISSION_REQUEST_INT", 0)]
    out = deliver(gcs.mav.mission_item_int_encode(1, 1, 0, MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                                  0, 0, 0, 0, 5000, 0, -1.0, 0), 0.1)
    assert out[0].get_type() == "MISSION_ACK" and out[0].type == MAV.MAV_MISSION_ACCEPTED
    old = list(svc.items)
    deliver(gcs.mav.mission_count_encode(1, 1, 2, 0), 1.0)  # a new upload that the GCS then abandons
    kinds = []
    for now in (1.5, 2.4, 2.6, 4.0, 4.2, 5.6, 5.8, 9.0):
        for m in svc.poll(now):
            kinds.append((now, m.get_type(), getattr(m, "type", None)))
    assert kinds == [(2.6, "MISSION_REQUEST_INT", None), (4.2, "MISSION_REQUEST_INT", None),
                     (5.8, "MISSION_ACK", MAV.MAV_MISSION_OPERATION_CANCELLED)]
    assert svc.items == old and not svc.uploading


# --------------------------------------------------------------------------------------- udp transport
def test_udp_transport_bounded_reads_oversize_and_replies():
    srv = UdpTransport(bind=("127.0.0.1", 0), max_datagrams=4, max_size=100)
    cli = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cli.settimeout(1.0)
    try:
        for i in range(10):
            cli.sendto(bytes([i]) * 10, srv.address)
        cli.sendto(b"x" * 101, srv.address)
        got = []
        deadline = time.monotonic() + 2.0
        sizes = []
        while len(got) < 10 and time.monotonic() < deadline:
            batch = srv.read()
            if batch:
                sizes.append(len(batch))
            got += batch
        assert got == [bytes([i]) * 10 for i in range(10)]
        assert max(sizes) <= 4
        while srv.oversized == 0 and time.monotonic() < deadline:
            srv.read()
        assert srv.oversized == 1
        assert srv.clients == []  # raw bytes teach nothing: a sender is a client once confirmed
        assert all(d.addr[1] == cli.getsockname()[1] for d in got)
        srv.confirm(got[0].addr)
        assert [c[1] for c in srv.clients] == [cli.getsockname()[1]]
        srv.write(b"hello")
        assert cli.recvfrom(100)[0] == b"hello"
    finally:
        cli.close()
        srv.close()


def test_only_senders_of_valid_mavlink_become_clients():
    """Garbage, and packets from a spoofed flood, never take a client slot; the ground station that sends a valid
    message does, and only it gets our replies."""
    srv = UdpTransport(bind=("127.0.0.1", 0), max_clients=2)
    ep = MavEndpoint(srv, 1, 1)
    gcs_tx = MavEndpoint(pipe_pair()[0], 255, 190)  # only to pack the packet
    heartbeat = gcs_tx.mav.heartbeat_encode(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(gcs_tx.mav)
    junk = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(4)]
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    gcs.settimeout(1.0)
    try:
        rng = np.random.default_rng(0)
        for k, j in enumerate(junk):
            j.sendto(rng.integers(0, 256, 40, dtype=np.uint8).tobytes(), srv.address)
            j.sendto(heartbeat[:-3], srv.address)  # truncated
        gcs.sendto(heartbeat, srv.address)
        got, deadline = [], time.monotonic() + 2.0
        while not got and time.monotonic() < deadline:
            got = ep.poll()
        while time.monotonic() < deadline and srv.datagrams_in < 9:
            ep.poll()
        assert [m.get_type() for m in got] == ["HEARTBEAT"] and ep.bad_packets >= 8
        assert srv.clients == [gcs.getsockname()]
        srv.write(b"reply")
        assert gcs.recvfrom(100)[0] == b"reply"
        for j in junk:
            j.settimeout(0.05)
            with pytest.raises(socket.timeout):
                j.recvfrom(100)
    finally:
        for j in junk + [gcs]:
            j.close()
        srv.close()


def test_udp_transport_fixed_peer_and_send_errors_counted():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(1.0)
    tx = UdpTransport(peer=rx.getsockname())
    try:
        tx.write(b"abc")
        assert rx.recvfrom(10)[0] == b"abc"
        tx.write(b"x" * 70000)  # larger than any UDP datagram: an error, counted
        assert tx.send_errors == 1
    finally:
        rx.close()
        tx.close()
    with pytest.raises(ValueError):
        UdpTransport()


# ------------------------------------------------------------------------------- server over a pipe
class _Raising(FakeVehicle):
    def land(self):
        raise RuntimeError("motor driver gone")


def _server_pair(vehicle=None, **opts):
    a, b = pipe_pair()
    gcs = MavEndpoint(a, 255, 190)
    vehicle = vehicle or FakeVehicle()
    return gcs, vehicle, GcsServer(vehicle, b, GcsOptions(**opts))


def test_message_interval_sets_the_stream_rate_on_the_server_clock():
    """ATTITUDE counted over 10 s of the server's own clock (stepped at 200 Hz): off, 2 Hz, then 40 Hz."""
    gcs, veh, srv = _server_pair()
    att = MAV.MAVLINK_MSG_ID_ATTITUDE
    clock = {"t": 0.0}

    def count_for(seconds: float) -> int:
        n = 0
        for _ in range(int(round(seconds * 200))):
            srv.step(clock["t"])
            clock["t"] += 0.005
            n += sum(m.get_type() == "ATTITUDE" for m in gcs.poll())
        return n

    def set_interval(us: float) -> None:
        gcs.send(gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 0, att, us, 0, 0, 0, 0, 0))
        count_for(0.005)

    assert count_for(10.0) == 100  # the default 10 Hz
    set_interval(-1)
    assert count_for(10.0) == 0
    set_interval(500_000)
    assert 19 <= count_for(10.0) <= 21  # the phase of the first one after the change: +-1
    set_interval(25_000)
    assert 399 <= count_for(10.0) <= 401
    set_interval(0)  # back to the default
    assert 99 <= count_for(10.0) <= 101


def test_server_command_int_takeoff_frames_and_failing_vehicle():
    gcs, veh, srv = _server_pair(_Raising())
    srv.step(0.0)
    gcs.poll()
    veh.armed = True
    alt_amsl = veh.home.alt_m + 1.3
    gcs.send(gcs.mav.command_int_encode(1, 1, MAV.MAV_FRAME_GLOBAL, MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0,
                                        0, 0, alt_amsl))
    gcs.send(gcs.mav.command_int_encode(1, 1, MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0,
                                        0, 0, -0.8))
    gcs.send(gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0))
    gcs.send(gcs.mav.command_long_encode(1, 2, 12345, 0, 0, 0, 0, 0, 0, 0, 0))  # another component's: no ACK
    srv.step(0.01)
    out = gcs.poll()
    acks = [m for m in out if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [(MAV.MAV_CMD_NAV_TAKEOFF, 0), (MAV.MAV_CMD_NAV_TAKEOFF, 0),
                                                     (MAV.MAV_CMD_NAV_LAND, MAV.MAV_RESULT_FAILED)]
    assert [c for c in veh.calls if c[0] == "takeoff"] == [("takeoff", pytest.approx(1.3, abs=1e-4)),
                                                          ("takeoff", pytest.approx(0.8))]
    texts = [m.text for m in out if m.get_type() == "STATUSTEXT"]
    assert any("motor driver gone" in t for t in texts)
    assert srv.handler_errors == 0


def test_server_long_statustext_is_chunked_and_backlog_bounded():
    gcs, veh, srv = _server_pair(max_messages_per_step=8)
    srv.step(0.0)
    gcs.poll()
    srv.status.push("x" * 120, MAV.MAV_SEVERITY_WARNING)
    srv.step(0.01)
    chunks = [m for m in gcs.poll() if m.get_type() == "STATUSTEXT"]
    assert [(c.chunk_seq, len(c.text)) for c in chunks] == [(0, 50), (1, 50), (2, 20)]
    assert len({c.id for c in chunks}) == 1 and chunks[0].id != 0
    for _ in range(100):
        gcs.send(gcs.mav.command_long_encode(1, 1, 12345, 0, 0, 0, 0, 0, 0, 0, 0))
    srv.step(0.02)
    assert srv.commands_handled == 8 and srv.dropped_messages == 100 - 32
    for k in range(4):
        srv.step(0.03 + k * 0.01)
    assert srv.commands_handled == 32


def test_legacy_mission_item_float_upload_and_download_and_count_restart():
    gcs, svc, deliver = _mission_link()

    deliver(gcs.mav.mission_count_encode(1, 1, 2, 0))
    out = deliver(gcs.mav.mission_count_encode(1, 1, 1, 0))  # the GCS retried its COUNT, now with 1 item
    assert [(m.get_type(), m.seq) for m in out] == [("MISSION_REQUEST_INT", 0)]
    out = deliver(gcs.mav.mission_item_encode(1, 1, 0, MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                              0, 0, 0, 0, 0.75, -0.25, -1.0, 0))
    assert out[-1].get_type() == "MISSION_ACK" and out[-1].type == MAV.MAV_MISSION_ACCEPTED
    assert (svc.items[0].x, svc.items[0].y) == (7500, -2500)
    out = deliver(gcs.mav.mission_request_encode(1, 1, 0, 0))
    assert out[0].get_type() == "MISSION_ITEM" and (out[0].x, out[0].y) == pytest.approx((0.75, -0.25))
    out = deliver(gcs.mav.mission_request_list_encode(1, 1, MAV.MAV_MISSION_TYPE_RALLY))
    assert out[0].get_type() == "MISSION_ACK" and out[0].type == MAV.MAV_MISSION_UNSUPPORTED


class _Fenced(FakeVehicle):
    inside: bool | None = True

    def telemetry(self):
        from dataclasses import replace
        from bridge.vehicle_api import VehicleHealth
        return replace(super().telemetry(), health=VehicleHealth(geofence=self.inside))


def test_sys_status_geofence_bit_present_only_with_a_fence_and_healthy_only_inside():
    bit = MAV.MAV_SYS_STATUS_GEOFENCE
    for inside, present, healthy in ((None, 0, 0), (True, bit, bit), (False, bit, 0)):
        veh = _Fenced()
        veh.inside = inside
        gcs, _, srv = _server_pair(veh)
        msgs = []
        for k in range(400):  # 2 s of the server's clock: SYS_STATUS streams at its default rate
            srv.step(0.005 * k)
            msgs += [m for m in gcs.poll() if m.get_type() == "SYS_STATUS"]
        assert msgs, "no SYS_STATUS"
        m = msgs[-1]
        assert (m.onboard_control_sensors_present & bit, m.onboard_control_sensors_enabled & bit,
                m.onboard_control_sensors_health & bit) == (present, present, healthy)
