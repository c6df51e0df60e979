"""GcsServer over a real UDP socket, driven by pymavlink as a ground station (udpout to the server's port)."""
import os
import socket
import struct
import time

os.environ["MAVLINK20"] = "1"

import numpy as np
import pytest
from pymavlink import mavutil

from bridge.codec import MAV
from bridge.params import decode_wire, ParamType
from tests.gcs_fake_vehicle import FakeVehicle, ServerThread

mavutil.set_dialect("common")  # MAVLink 2 common, whatever imported mavutil first


class Gcs:
    """A pymavlink ground station on an ephemeral port, sending to the server."""

    def __init__(self, port: int):
        self.c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        self.c.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    @property
    def mav(self):
        return self.c.mav

    def wait(self, kind, timeout=3.0, cond=lambda m: True):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.c.recv_match(type=kind, blocking=True, timeout=max(0.01, deadline - time.monotonic()))
            if m is not None and cond(m):
                return m
        raise AssertionError(f"no {kind} within {timeout} s")

    def drain(self):
        while self.c.recv_match(blocking=False) is not None:
            pass

    def command(self, cmd, *params, confirmation=0):
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(1, 1, cmd, confirmation, *p)
        return self.wait("COMMAND_ACK", cond=lambda m: m.command == cmd).result

    def upload(self, items, mission_type=0):
        """items: (frame, command, x, y, z). Returns the MISSION_ACK type."""
        self.mav.mission_count_send(1, 1, len(items), mission_type)
        while True:
            m = self.wait(["MISSION_REQUEST_INT", "MISSION_ACK"])
            if m.get_type() == "MISSION_ACK":
                return m.type
            frame, cmd, x, y, z = items[m.seq]
            self.mav.mission_item_int_send(1, 1, m.seq, frame, cmd, int(m.seq == 0), 1, 0.0, 0.0, 0.0,
                                           float("nan"), x, y, z, mission_type)

    def download(self):
        self.mav.mission_request_list_send(1, 1, 0)
        n = self.wait("MISSION_COUNT").count
        out = []
        for seq in range(n):
            self.mav.mission_request_int_send(1, 1, seq, 0)
            m = self.wait("MISSION_ITEM_INT", cond=lambda m: m.seq == seq)
            out.append((m.frame, m.command, m.x, m.y, m.z))
        self.mav.mission_ack_send(1, 1, MAV.MAV_MISSION_ACCEPTED, 0)
        return out

    def close(self):
        self.c.close()


@pytest.fixture
def link():
    with ServerThread(FakeVehicle(time_scale=4.0)) as st:
        gcs = Gcs(st.port)
        gcs.wait("ATTITUDE")  # the server has learnt our address (streams at 10 Hz)
        yield st, gcs
        gcs.close()
        assert st.server.handler_errors == 0, st.server.last_error


LOCAL = MAV.MAV_FRAME_LOCAL_NED
WP = MAV.MAV_CMD_NAV_WAYPOINT


def test_heartbeat_identity_and_px4_mode_decoding(link):
    st, gcs = link
    hb = gcs.wait("HEARTBEAT")
    assert (hb.type, hb.autopilot) == (MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_PX4)
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert mavutil.mode_string_v10(hb) == "POSCTL" and not hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV.MAV_RESULT_ACCEPTED
    assert gcs.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), 1.2) == 0
    hb = gcs.wait("HEARTBEAT", cond=lambda m: mavutil.mode_string_v10(m) == "LOITER", timeout=5.0)
    assert hb.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
    pos = gcs.wait("LOCAL_POSITION_NED")
    assert pos.z == pytest.approx(-1.2, abs=1e-3)
    gpos = gcs.wait("GLOBAL_POSITION_INT")
    assert gpos.relative_alt == pytest.approx(1200, abs=2)
    assert gpos.alt == pytest.approx(st.vehicle.home.alt_m * 1000 + 1200, abs=2)
    assert gcs.wait("EXTENDED_SYS_STATE").landed_state == MAV.MAV_LANDED_STATE_IN_AIR
    # DO_SET_MODE: AUTO.MISSION without a mission is refused, POSCTL accepted and visible in the heartbeat
    assert gcs.command(MAV.MAV_CMD_DO_SET_MODE, 1, 4, 4) == MAV.MAV_RESULT_DENIED
    assert gcs.command(MAV.MAV_CMD_DO_SET_MODE, 1, 3, 0) == MAV.MAV_RESULT_ACCEPTED
    gcs.wait("HEARTBEAT", cond=lambda m: mavutil.mode_string_v10(m) == "POSCTL")
    assert gcs.command(MAV.MAV_CMD_DO_SET_MODE, 1, 1, 0) == MAV.MAV_RESULT_DENIED  # MANUAL: not ours


def test_param_list_read_set_round_trip(link):
    st, gcs = link
    gcs.mav.param_request_list_send(1, 1)
    got = {}
    while len(got) < len(st.server.params):
        m = gcs.wait("PARAM_VALUE")
        got[m.param_id] = m
    assert set(got) == set(st.server.params.names)
    assert all(m.param_count == len(st.server.params) for m in got.values())
    est = got["PP_ESTIMATOR"]
    assert est.param_type == MAV.MAV_PARAM_TYPE_INT32 and decode_wire(ParamType.INT32, est.param_value) == 0
    assert got["MIS_TAKEOFF_ALT"].param_value == pytest.approx(1.0)
    gcs.mav.param_request_read_send(1, 1, b"MPC_XY_CRUISE", -1)
    assert gcs.wait("PARAM_VALUE").param_value == pytest.approx(0.5)
    idx = st.server.params.index("COM_DISARM_LAND")
    gcs.mav.param_request_read_send(1, 1, b"", idx)
    m = gcs.wait("PARAM_VALUE")
    assert (m.param_id, m.param_index) == ("COM_DISARM_LAND", idx)
    gcs.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 1.5, MAV.MAV_PARAM_TYPE_REAL32)
    m = gcs.wait("PARAM_VALUE", cond=lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert m.param_value == pytest.approx(1.5) and st.server.params.get("MIS_TAKEOFF_ALT") == pytest.approx(1.5)
    wire = struct.unpack("<f", struct.pack("<i", 1))[0]
    gcs.mav.param_set_send(1, 1, b"PP_ESTIMATOR", wire, MAV.MAV_PARAM_TYPE_INT32)
    m = gcs.wait("PARAM_VALUE", cond=lambda m: m.param_id == "PP_ESTIMATOR")
    assert decode_wire(ParamType.INT32, m.param_value) == 1 and st.server.params.get("PP_ESTIMATOR") == 1
    # the take-off altitude parameter is what a NaN param7 take-off uses
    gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert gcs.command(MAV.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7) == MAV.MAV_RESULT_ACCEPTED
    assert st.vehicle.calls[-1] == ("takeoff", pytest.approx(1.5))


@pytest.mark.parametrize("value", [9.0, -1.0, float("nan"), float("inf")])
def test_param_set_refused_keeps_value_and_says_why(link, value):
    st, gcs = link
    gcs.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", value, MAV.MAV_PARAM_TYPE_REAL32)
    m = gcs.wait("PARAM_VALUE", cond=lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert m.param_value == pytest.approx(1.0)
    assert st.server.params.get("MIS_TAKEOFF_ALT") == 1.0
    text = gcs.wait("STATUSTEXT", cond=lambda m: "refused" in m.text).text
    assert "MIS_TAKEOFF_ALT" in text


def test_unknown_command_unsupported_and_every_command_acked(link):
    st, gcs = link
    assert gcs.command(12345) == MAV.MAV_RESULT_UNSUPPORTED
    assert gcs.command(MAV.MAV_CMD_DO_SET_SERVO, 1, 1500) == MAV.MAV_RESULT_UNSUPPORTED
    gcs.mav.command_int_send(1, 1, MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 12345, 0, 0, 0, 0, 0, 0, 0, 0, 0.0)
    assert gcs.wait("COMMAND_ACK", cond=lambda m: m.command == 12345).result == MAV.MAV_RESULT_UNSUPPORTED
    # the experiment command (MAV_CMD_USER_1): checked, then handed to the vehicle
    assert gcs.command(MAV.MAV_CMD_USER_1, 1, 1.8) == MAV.MAV_RESULT_ACCEPTED
    assert st.vehicle.calls[-1] == ("experiment", 1, pytest.approx(1.8))
    assert gcs.command(MAV.MAV_CMD_USER_1, 7, 1.0) == MAV.MAV_RESULT_DENIED
    assert gcs.command(MAV.MAV_CMD_USER_1, 0, -1.0) == MAV.MAV_RESULT_DENIED
    # a retransmission (confirmation 1) of the command just run gets the same ACK and does not run again
    n = len(st.vehicle.calls)
    gcs.mav.command_long_send(1, 1, MAV.MAV_CMD_USER_1, 1, 1, 1.8, 0, 0, 0, 0, 0)
    assert gcs.wait("COMMAND_ACK", cond=lambda m: m.command == MAV.MAV_CMD_USER_1).result == 0
    assert gcs.command(MAV.MAV_CMD_USER_1, 1, 1.8, confirmation=1) == MAV.MAV_RESULT_ACCEPTED
    assert len(st.vehicle.calls) == n + 1
    # AUTOPILOT_VERSION on request, with the capabilities MAVSDK looks at
    assert gcs.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    caps = gcs.wait("AUTOPILOT_VERSION").capabilities
    for bit in (MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2, MAV.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
                MAV.MAV_PROTOCOL_CAPABILITY_COMMAND_INT, MAV.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE):
        assert caps & bit
    assert gcs.command(MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == 0
    assert gcs.wait("AUTOPILOT_VERSION").uid == st.server.options.uid
    assert gcs.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_HOME_POSITION) == 0
    assert gcs.wait("HOME_POSITION").latitude == round(st.vehicle.home.lat_deg * 1e7)
    assert gcs.command(MAV.MAV_CMD_REQUEST_MESSAGE, MAV.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL) == \
        MAV.MAV_RESULT_DENIED


def test_mission_outside_geofence_refused_and_stored_mission_kept(link):
    st, gcs = link
    good = [(LOCAL, WP, 5_000, 0, -1.0), (LOCAL, WP, 5_000, 5_000, -1.0)]
    assert gcs.upload(good) == MAV.MAV_MISSION_ACCEPTED
    bad_x = [(LOCAL, WP, 0, 0, -1.0), (LOCAL, WP, 100_000, 0, -1.0)]  # x = 10 m: outside the room
    assert gcs.upload(bad_x) == MAV.MAV_MISSION_INVALID_PARAM5_X
    assert "x 10.00 m outside fence" in gcs.wait("STATUSTEXT", cond=lambda m: "mission refused" in m.text).text
    assert gcs.upload([(LOCAL, WP, 0, 30_000, -1.0)]) == MAV.MAV_MISSION_INVALID_PARAM6_Y
    assert gcs.upload([(LOCAL, WP, 0, 0, -9.0)]) == MAV.MAV_MISSION_INVALID_PARAM7
    assert gcs.upload([(MAV.MAV_FRAME_BODY_FRD, WP, 0, 0, -1.0)]) == MAV.MAV_MISSION_UNSUPPORTED_FRAME
    assert gcs.upload([(LOCAL, MAV.MAV_CMD_DO_SET_SERVO, 0, 0, -1.0)]) == MAV.MAV_MISSION_UNSUPPORTED
    assert gcs.upload(good, mission_type=MAV.MAV_MISSION_TYPE_FENCE) == MAV.MAV_MISSION_UNSUPPORTED
    assert gcs.download() == [(LOCAL, WP, 5_000, 0, -1.0), (LOCAL, WP, 5_000, 5_000, -1.0)]


def test_mission_upload_download_round_trip_and_flight(link):
    st, gcs = link
    home = st.vehicle.home
    lat, lon, _ = home.to_global([0.0, -0.5, 0.0])
    items = [(LOCAL, MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, -1.0), (LOCAL, WP, 5_000, 0, -1.0),
             (MAV.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, WP, round(lat * 1e7), round(lon * 1e7), 1.25),
             (LOCAL, MAV.MAV_CMD_NAV_LAND, 0, 0, 0.0)]
    assert gcs.upload(items) == MAV.MAV_MISSION_ACCEPTED
    assert gcs.download() == [tuple(i) for i in items]
    wps = st.server.mission.waypoints
    assert np.allclose(wps[2].p_w, [0.0, -0.5, -1.25], atol=0.012)
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert gcs.command(MAV.MAV_CMD_MISSION_START, 0, 0) == MAV.MAV_RESULT_ACCEPTED
    assert st.vehicle.calls[-1] == ("start_mission", [0, 1, 2, 3])
    reached = set()
    while len(reached) < 4:
        reached.add(gcs.wait("MISSION_ITEM_REACHED", timeout=10.0).seq)
    gcs.wait("HEARTBEAT", cond=lambda m: not m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED, timeout=10.0)
    assert gcs.wait("MISSION_CURRENT").mission_state == MAV.MISSION_STATE_COMPLETE
    # clearing: nothing to download, and AUTO.MISSION is refused
    gcs.mav.mission_clear_all_send(1, 1, 0)
    assert gcs.wait("MISSION_ACK").type == MAV.MAV_MISSION_ACCEPTED
    assert gcs.download() == []
    assert gcs.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert gcs.command(MAV.MAV_CMD_DO_SET_MODE, 1, 4, 4) == MAV.MAV_RESULT_DENIED


def test_set_message_interval_acked_over_udp_and_read_back(link):
    """The command protocol over UDP (the rates themselves: test_gcs_units, on the server's clock)."""
    st, gcs = link
    att = MAV.MAVLINK_MSG_ID_ATTITUDE
    assert gcs.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, att, 500_000) == MAV.MAV_RESULT_ACCEPTED  # 2 Hz
    gcs.mav.command_int_send(1, 1, 0, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, att, 25_000, 0, 0, 0, 0, 0)  # 40 Hz
    assert gcs.wait("COMMAND_ACK", cond=lambda m: m.command == MAV.MAV_CMD_SET_MESSAGE_INTERVAL).result == 0
    assert gcs.command(MAV.MAV_CMD_GET_MESSAGE_INTERVAL, att) == 0
    assert gcs.wait("MESSAGE_INTERVAL").interval_us == 25_000
    assert gcs.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_HEARTBEAT, -1) == MAV.MAV_RESULT_DENIED
    assert gcs.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL, 1e5) == \
        MAV.MAV_RESULT_DENIED
    assert gcs.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, att, float("nan")) == MAV.MAV_RESULT_DENIED


def test_malformed_datagrams_counted_and_change_nothing(link):
    st, gcs = link
    srv = st.server
    arm = gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs.mav)
    bad_crc = bytearray(arm)
    bad_crc[-1] ^= 0xFF
    flipped = bytearray(arm)
    flipped[12] ^= 0x01  # a payload bit: the CRC no longer matches
    rng = np.random.default_rng(0)
    junk = [bytes(rng.integers(0, 256, int(n), dtype=np.uint8)) for n in rng.integers(1, 300, 30)]
    junk += [bytes([0xFD]) + bytes(rng.integers(0, 256, 40, dtype=np.uint8)) for _ in range(10)]  # fake v2 starts
    datagrams = [arm[:10], arm[:-3], bytes(bad_crc), bytes(flipped), b"", b"\xfe\x09", b"\xfd" * 280] + junk
    before_bad = srv.ep.bad_packets
    params_before = {n: srv.params.get(n) for n in srv.params.names}
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for d in datagrams:
            sock.sendto(d, ("127.0.0.1", st.port))
        sock.sendto(b"\x00" * 5000, ("127.0.0.1", st.port))  # oversized
        # semantically bad but well-formed messages
        gcs.mav.command_long_send(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, float("nan"), 0, 0, 0, 0, 0, 0)
        assert gcs.wait("COMMAND_ACK").result == MAV.MAV_RESULT_DENIED
        gcs.mav.param_set_send(1, 1, b"\xff\xfeNOPE", 1.0, MAV.MAV_PARAM_TYPE_REAL32)
        gcs.mav.mission_item_int_send(1, 1, 3, LOCAL, WP, 0, 1, 0, 0, 0, 0, 0, 0, -1.0, 0)  # no upload running
        gcs.mav.mission_request_int_send(1, 1, 99, 0)
        assert gcs.wait("MISSION_ACK").type == MAV.MAV_MISSION_INVALID_SEQUENCE
        # the server still works, and nothing changed
        assert gcs.command(12345) == MAV.MAV_RESULT_UNSUPPORTED
    finally:
        sock.close()
    deadline = time.monotonic() + 2.0
    while st.transport.oversized < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert st.transport.oversized == 1
    assert srv.ep.bad_packets - before_bad >= 5
    assert not st.vehicle.armed and not any(c[0] == "arm" for c in st.vehicle.calls)
    assert {n: srv.params.get(n) for n in srv.params.names} == params_before
    assert srv.mission.items == []
    assert srv.handler_errors == 0
