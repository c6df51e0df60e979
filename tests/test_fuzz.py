"""Hostile MAVLink input, in process (fast): the fuzzer (bridge/fuzz.py) itself, then 20 000 datagrams at the GCS
server of a hovering onboard vehicle and at the simulated autopilot in a hover, unsigned (malformed only: nothing may
change) and signed (everything, well-formed unsigned, wrong-key and replayed packets included: nothing may change);
plus the bugs the fuzzing found, one test each, and the UDP transport's client list under a spoofed flood.
The real stack under 100 000 packets per port is tests/test_fuzz_stack.py (slow)."""
import json
import math
import os
import socket
import subprocess
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
import pytest

from bridge.attitude_link import send_attitude_target, send_external_pose
from bridge.codec import DROP_REASONS, MAV, MavEndpoint
from bridge.fuzz import (ACCEPTABLE, KINDS, MALFORMED, FuzzError, FuzzOptions, MavlinkFuzzer, pymavlink_accepts,
                         replay_from_tlog)
from bridge.gcs_server import GcsOptions, GcsServer, default_params
from bridge.modes import AUTO_LOITER
from bridge.pipe import pipe_pair
from bridge.signing import MessageSigner, SigningOptions, key_from_passphrase
from bridge.udp import UdpTransport
from control.params import GRAVITY, QuadrotorParams
from phonepilot.experiments import GROUND_Z
from phonepilot.onboard.vehicle import OnboardVehicle
from phonepilot.phone import StateEstimate
from sim.autopilot import Autopilot, AutopilotOptions
from sim.autopilot_telemetry import AutopilotTelemetry
from sim.imu import ImuOptions

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KEY = key_from_passphrase("phonepilot fuzz test vehicle")
LO, HI = np.array([-2.0, -1.5, -3.0]), np.array([2.0, 1.5, 0.0])
P = QuadrotorParams()
F_B = np.array([0.0, 0.0, -GRAVITY])
HOVER = P.mass * GRAVITY / P.thrust_max
N_FUZZ = 20_000


class Bounded:
    """A pipe end that drops datagrams longer than max_size, as bridge/udp.py UdpTransport does."""

    def __init__(self, end, max_size: int = 2048):
        self.end, self.max_size, self.oversized = end, max_size, 0

    def write(self, data: bytes) -> None:
        self.end.write(data)

    def read(self) -> list[bytes]:
        out = []
        for d in self.end.read():
            if len(d) > self.max_size:
                self.oversized += 1
            else:
                out.append(d)
        return out


def _parse(datagrams) -> list:
    """Messages in datagrams, by a stock pymavlink parser."""
    from pymavlink.dialects.v20 import common as mavlink2
    p = mavlink2.MAVLink(None, 0, 0)
    return [m for d in datagrams for m in p.parse_buffer(d) or []]


# ------------------------------------------------------------------------------------------------ the fuzzer
def test_fuzzer_is_reproducible_and_its_malformed_datagrams_are_malformed_to_pymavlink():
    for target in ("gcs", "autopilot"):
        a = list(MavlinkFuzzer(3, FuzzOptions(target=target)).packets(2000))
        b = list(MavlinkFuzzer(3, FuzzOptions(target=target)).packets(2000))
        c = list(MavlinkFuzzer(4, FuzzOptions(target=target)).packets(2000))
        assert a == b and a != c
        assert {k for k, _ in a} == set(MALFORMED)
        for kind, data in a:
            if kind == "garbage":  # well-formed, a valid CRC: pymavlink parses it (the receiver must refuse it)
                assert pymavlink_accepts(data)
            elif kind != "oversized":  # (garbage-valued packets inside: only the size bound keeps them out)
                assert not pymavlink_accepts(data), (kind, data.hex())
            if kind == "oversized":
                assert len(data) > 2048
            else:
                assert len(data) <= 2048
    with pytest.raises(FuzzError, match="target"):
        FuzzOptions(target="camera").validate()
    with pytest.raises(FuzzError, match="kinds"):
        FuzzOptions(kinds=("nope",)).validate()
    with pytest.raises(FuzzError, match="replay"):
        MavlinkFuzzer(0, FuzzOptions(kinds=("replay",)))


def test_endpoint_drops_each_malformed_kind_and_counts_it_by_reason():
    """Every malformed datagram yields no message and at least one count; good packets around bad ones survive;
    junk costs about a microsecond (the header says where a packet ends: no scanning)."""
    a, b = pipe_pair()
    rx = MavEndpoint(b, 1, 1)
    fz = MavlinkFuzzer(5, FuzzOptions(kinds=tuple(k for k in MALFORMED if k not in ("garbage", "oversized"))))
    for kind, data in fz.packets(3000):
        before = rx.bad_packets
        a.write(data)
        assert rx.poll() == [], kind
        assert rx.bad_packets > before, kind
    assert rx.bad_packets == sum(rx.drops.values()) and set(rx.drops) == set(DROP_REASONS)
    assert all(rx.drops[r] > 0 for r in DROP_REASONS), rx.drops
    tx = MavEndpoint(pipe_pair()[0], 255, 190)
    hb = tx.mav.heartbeat_encode(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(tx.mav)
    a.write(hb + hb)  # two packets in one datagram
    a.write(hb + b"\x00junk")  # a packet, then junk
    a.write(hb[:-1] + hb)  # a cut packet swallows the start of the next: both lost, nothing misparsed
    got = rx.poll()
    assert [m.get_type() for m in got] == ["HEARTBEAT"] * 3
    junk = [bytes(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8))] * 2000
    t0 = time.process_time()
    for d in junk:
        a.write(d)
    rx.poll()
    assert time.process_time() - t0 < 1.0  # generous: about 1 ms on a quiet machine


# ------------------------------------------------------------------------------------------------ GCS server
def _hovering_server(signing=None):
    """An OnboardVehicle in AUTO.LOITER at 1 m behind a GcsServer on a bounded pipe; step(datagrams) sends them
    and runs one 5 ms loop (a perfect follower of the plan)."""
    params = default_params()
    v = OnboardVehicle(params, LO, HI, [0.0, 0.0, GROUND_Z], 0.0)
    v.sensors_ok = v.estimator_ready = True
    gcs_end, srv_end = pipe_pair()
    srv = GcsServer(v, Bounded(srv_end), GcsOptions(), params=params, status=v.status, signing=signing)
    clock = {"t": 0.0}

    def step(datagrams=()):
        for d in datagrams:
            gcs_end.write(d)
        t = clock["t"]
        d = v.plan.sample(t)
        v.update(t, StateEstimate(t, d.p_w, d.v_w, np.eye(3)), np.zeros(3))
        srv.step(t)
        clock["t"] = t + 0.005
        return gcs_end.read()
    assert v.arm().ok and v.takeoff(1.0).ok
    while clock["t"] < 6.0:
        step()
    assert v.mode == AUTO_LOITER and v.armed
    return v, srv, step, clock


def _gcs_state(v, srv, t):
    return (v.armed, v.mode, v.landed, v.plan.kind, tuple(np.round(v.plan.sample(t).p_w, 9)),
            tuple(srv.params.get(n) for n in srv.params.names), len(srv.mission.items), srv.mission.generation,
            tuple(s.interval for s in srv._streams.values()))


def _fuzz_gcs(v, srv, step, clock, packets):
    """Send the packets 64 per loop; the state after every loop; the replies' message types."""
    s0 = _gcs_state(v, srv, clock["t"])
    changed = []
    replies = set()
    for i in range(0, len(packets), 64):
        for data in step(d for _, d in packets[i:i + 64]):
            replies.add(data[7] if data[0] == 0xFD else data[5])
        s = _gcs_state(v, srv, clock["t"])
        if s != s0:
            changed.append((i, s))
    return changed, replies


def test_gcs_server_in_a_hover_refuses_20000_malformed_datagrams_and_keeps_every_state():
    v, srv, step, clock = _hovering_server()
    packets = list(MavlinkFuzzer(11, FuzzOptions(target="gcs")).packets(N_FUZZ))
    changed, replies = _fuzz_gcs(v, srv, step, clock, packets)
    c = srv.counters()
    print(json.dumps(c))
    assert changed == []
    assert c["handler_errors"] == 0 and c["dropped_messages"] == 0
    assert c["commands_handled"] > 500 and c["commands_denied"] == c["commands_handled"]  # garbage commands: DENIED
    assert c["params_refused"] > 20 and c["oversized"] > 1000 and c["bad_packets"] > 0.7 * N_FUZZ
    assert MAV.MAVLINK_MSG_ID_COMMAND_ACK in replies and MAV.MAVLINK_MSG_ID_HEARTBEAT in replies
    assert v.mode == AUTO_LOITER and v.armed and v.busy_refusals == 0


def test_signed_gcs_server_in_a_hover_refuses_everything_but_the_real_ground_station():
    """Signed: unsigned well-formed commands, wrong-key ones and replays of the ground station's own signed
    packets (captured before), mixed with every malformed kind: no state change; the real GCS still commands."""
    signer = MessageSigner(KEY, SigningOptions(link_id=0))
    v, srv, step, clock = _hovering_server(signer)
    gcs = MavEndpoint(pipe_pair()[0], 255, 190, signing=MessageSigner(KEY, SigningOptions(link_id=1)))
    captured = [gcs.send(gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)),
                gcs.send(gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0,
                                                     0)),
                gcs.send(gcs.mav.param_set_encode(1, 1, b"MPC_XY_CRUISE", 1.5, MAV.MAV_PARAM_TYPE_REAL32)),
                gcs.send(gcs.mav.heartbeat_encode(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0))]
    step(captured[3:])  # only the heartbeat goes through now: the rest are replays later
    packets = list(MavlinkFuzzer(12, FuzzOptions(target="gcs", kinds=KINDS), captured).packets(N_FUZZ))
    changed, _ = _fuzz_gcs(v, srv, step, clock, packets)
    c = srv.counters()
    print(json.dumps(c))
    assert changed == []
    assert c["commands_handled"] == 0 and c["handler_errors"] == 0
    sg = c["signing"]
    assert sg["unsigned"] > 1000 and sg["bad_signature"] > 1000 and sg["replayed"] > 1000
    assert sg["accepted_signed"] == 1  # the heartbeat before the fuzz
    # the real ground station is not locked out: a fresh signed DO_SET_MODE(POSCTL) acts
    step([gcs.send(gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0))])
    assert v.mode.name == "POSCTL" and srv.commands_handled == 1


# ------------------------------------------------------------------------------------------------ autopilot
def _hovering_autopilot(signed: bool):
    """The autopilot on a bounded pipe fed by a phone at 200 Hz (hover setpoints) and 50 Hz (poses); returns
    (autopilot, run(datagrams) -> None: 1 ms with them injected, captured phone packets)."""
    a, b = pipe_pair()
    ap = Autopilot(P, Bounded(b), np.random.default_rng(0), AutopilotOptions(imu=ImuOptions.ideal(500.0)),
                   signing=MessageSigner(KEY) if signed else None)
    tel = AutopilotTelemetry(ap)
    phone = MavEndpoint(a, 1, 191, signing=MessageSigner(KEY, SigningOptions(link_id=1)) if signed else None)
    st = {"t": 0.0, "k": 0, "motors": []}
    captured: list[bytes] = []

    def run(datagrams=()):
        t, k = st["t"], st["k"]
        if k % 5 == 0:
            data = send_attitude_target(phone, t, [1.0, 0, 0, 0], [0, 0, 0], HOVER)
            if len(captured) < 100:
                captured.append(data)
        if k % 20 == 0:
            captured.append(send_external_pose(phone, t, [1.0, 0, 0, 0], [0, 0, -1.0]))
        for d in datagrams:
            a.write(d)
        if k % 2 == 0:
            st["motors"].append(ap.step(t, F_B, np.zeros(3)))
            tel.step(t)
        a.read()
        st["t"], st["k"] = t + 0.001, k + 1
    while st["t"] < 1.0:
        run()
    assert ap.armed and not ap.failsafe
    return ap, run, captured, st


def _fuzz_autopilot(ap, run, st, packets):
    """16 datagrams a millisecond; the moments the setpoint in force was not the phone's hover."""
    wrong = []
    for i in range(0, len(packets), 16):
        run([d for _, d in packets[i:i + 16]])
        sp = ap.setpoint
        if not (ap.armed and not ap.failsafe and sp.thrust_norm == pytest.approx(HOVER) and sp.use_attitude
                and np.allclose(sp.q_wxyz, [1, 0, 0, 0]) and np.allclose(sp.omega_c, 0) and st["t"] - sp.t < 0.01):
            wrong.append((i, sp))
    motors = np.array(st["motors"])
    assert np.all(np.isfinite(motors)) and np.all(motors >= 0) and np.all(motors <= P.motor_force_max)
    return wrong


def test_autopilot_in_a_hover_refuses_20000_malformed_datagrams_and_flies_the_phones_setpoints():
    ap, run, _, st = _hovering_autopilot(signed=False)
    packets = list(MavlinkFuzzer(21, FuzzOptions(target="autopilot")).packets(N_FUZZ))
    wrong = _fuzz_autopilot(ap, run, st, packets)
    ep = ap.endpoint
    print(ap.refused_setpoints, ap.refused_poses, ep.drops, ep.transport.oversized)
    assert wrong == [] and ap.message_errors == 0, ap.last_error
    assert ap.refused_setpoints > 500 and ap.refused_poses > 300 and ep.bad_packets > 0.7 * N_FUZZ


def test_signed_autopilot_in_a_hover_refuses_everything_but_the_phone():
    ap, run, captured, st = _hovering_autopilot(signed=True)
    packets = list(MavlinkFuzzer(22, FuzzOptions(target="autopilot", kinds=KINDS), captured).packets(N_FUZZ))
    assert {k for k, _ in packets} >= set(ACCEPTABLE)
    wrong = _fuzz_autopilot(ap, run, st, packets)
    s = ap.endpoint.signing
    assert wrong == [] and ap.message_errors == 0, ap.last_error
    assert s.unsigned > 1000 and s.bad_signature > 1000 and s.replayed > 1000
    assert ap.refused_setpoints == ap.refused_poses == 0  # nothing unsigned got as far as decoding


# ------------------------------------------------------------------------------------------------ the bugs found
def test_nan_force_code_in_a_disarm_is_denied_in_flight_not_raised():
    """Found by fuzzing: COMPONENT_ARM_DISARM(0, NaN) at the armed autopilot raised in round(NaN) and stopped the
    sim's loop."""
    ap, run, _, st = _hovering_autopilot(signed=False)
    plain = MavEndpoint(pipe_pair()[0], 255, 190)
    acks = []
    transport = ap.endpoint.transport
    send = transport.write
    transport.write = lambda d: (acks.append(d), send(d))  # the autopilot's replies
    for p2 in (float("nan"), float("inf"), 1e38):
        msg = plain.mav.command_long_encode(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.0, p2, 0, 0, 0, 0, 0)
        run([msg.pack(plain.mav)])
        run()
    assert ap.armed and ap.message_errors == 0
    results = [m.result for m in _parse(acks) if m.get_type() == "COMMAND_ACK"]
    assert results == [MAV.MAV_RESULT_DENIED] * 3


def test_huge_rates_and_far_poses_are_refused_and_a_far_future_pose_stamp_does_not_lock_poses_out():
    ap, run, _, st = _hovering_autopilot(signed=False)
    fake = MavEndpoint(pipe_pair()[0], 1, 191)
    t = st["t"]
    msg = fake.mav.set_attitude_target_encode(int(t * 1e3) + 1, 1, 1, 0, [1.0, 0, 0, 0], 1e9, 0.0, 0.0, HOVER)
    run([msg.pack(fake.mav)])
    run()
    assert ap.refused_setpoints == 1 and np.allclose(ap.setpoint.omega_c, 0)
    run([fake.mav.att_pos_mocap_encode(int(t * 1e6), [1.0, 0, 0, 0], 0.0, 1e5, -1.0).pack(fake.mav)])
    assert ap.refused_poses == 1
    # a well-formed pose stamped 10^6 s ahead: fused once, then the phone's own (older) poses are taken again
    run([fake.mav.att_pos_mocap_encode(10 ** 12, [1.0, 0, 0, 0], 0.0, 0.0, -1.0).pack(fake.mav)])
    while ap.estimator._t_meas_last > 1e5:
        run()
        assert st["t"] < t + 0.1
    assert ap.vertical.z == pytest.approx(-1.0, abs=1e-3)


def test_garbage_command_values_are_denied_where_they_used_to_mean_default_or_act():
    """Found by fuzzing: NAV_TAKEOFF with an infinite altitude took MIS_TAKEOFF_ALT (as for NaN) and climbed; the
    experiment with an infinite speed flew at the default; MISSION_START -1 / 0.5 started at item 0; a 10^9 us
    interval silenced a stream."""
    v, srv, step, clock = _hovering_server()
    gcs = MavEndpoint(pipe_pair()[0], 255, 190)
    inf = float("inf")
    mission = [gcs.mav.mission_count_encode(1, 1, 1, 0),
               gcs.mav.mission_item_int_encode(1, 1, 0, MAV.MAV_FRAME_LOCAL_NED, 16, 1, 1, 0, 0, 0, float("nan"),
                                               5000, 0, -1.0, 0)]
    for m in mission:
        step([m.pack(gcs.mav)])
    assert len(srv.mission.items) == 1
    before = _gcs_state(v, srv, clock["t"])
    bad = [gcs.mav.command_int_encode(1, 1, MAV.MAV_FRAME_GLOBAL, MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0,
                                      inf),
           gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, -inf),
           gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_USER_1, 0, 1, inf, 0, 0, 0, 0, 0),
           gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_USER_1, 0, 1, 1e9, 0, 0, 0, 0, 0),
           gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_MISSION_START, 0, -1, 0, 0, 0, 0, 0, 0),
           gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_MISSION_START, 0, 0.5, 0, 0, 0, 0, 0, 0),
           gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_MISSION_START, 0, 0, -inf, 0, 0, 0, 0, 0),
           gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, 1e9, 0, 0, 0, 0, 0),
           gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 0, -0.5, 0, 0, 0, 0, 0),
           gcs.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", float("nan"), MAV.MAV_PARAM_TYPE_REAL32)]
    for m in bad:
        step([m.pack(gcs.mav)])
        step()
    assert _gcs_state(v, srv, clock["t"]) == before
    assert srv.commands_handled == srv.commands_denied == len(bad) - 1 and srv.param_service.refused == 1
    # what NaN means in MAVLink still works: NAV_TAKEOFF(NaN) in the air is a climb to MIS_TAKEOFF_ALT
    step([gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0,
                                      float("nan")).pack(gcs.mav)])
    assert srv.commands_denied == len(bad) - 1 and v.mode.name == "AUTO.TAKEOFF"


def test_a_flood_of_flight_plans_is_refused_busy_but_land_always_goes_through():
    """Planning runs on the loop thread (an experiment ~0.2 s): one new flight plan a second; LAND always."""
    v, srv, step, clock = _hovering_server()
    gcs = MavEndpoint(pipe_pair()[0], 255, 190)
    exp = gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_USER_1, 0, 0, 0, 0, 0, 0, 0, 0).pack(gcs.mav)
    climb = gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 1.2).pack(gcs.mav)
    step([exp, climb, exp, climb])
    assert v.mode.name == "AUTO.MISSION" and v.busy_refusals == 3 and srv.commands_denied == 3
    land = gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0).pack(gcs.mav)
    step([land])
    plan = v.plan
    step([land] * 20)
    assert v.mode.name == "AUTO.LAND" and v.plan is plan  # a LAND while landing keeps that landing


def test_one_key_for_both_links_a_ground_link_capture_replayed_at_the_autopilot_does_not_act():
    """Found by fuzzing with replays: under one vehicle key, a force-disarm the GCS signed (system 255) and an
    attacker captured on the ground link is new to the autopilot's signer, which took it: motors off in flight.
    The signed autopilot acts only on its own vehicle's system."""
    ap, run, _, st = _hovering_autopilot(signed=True)
    gcs = MavEndpoint(pipe_pair()[0], 255, 190, signing=MessageSigner(KEY, SigningOptions(link_id=1)))
    pkt = gcs.send(gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0))
    run([pkt])
    run()
    assert ap.armed and ap.foreign_system == 1 and ap.endpoint.signing.accepted_signed > 0


# ------------------------------------------------------------------------------------------------ UDP
def test_unsigned_heartbeat_floods_from_many_ports_never_evict_the_signing_ground_station():
    srv = UdpTransport(bind=("127.0.0.1", 0), max_clients=4)
    ep = MavEndpoint(srv, 1, 1, signing=MessageSigner(KEY))
    gcs = MavEndpoint(UdpTransport(peer=srv.address), 255, 190, signing=MessageSigner(KEY, SigningOptions(link_id=1)))
    spoof = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(12)]
    fz = MavlinkFuzzer(0, FuzzOptions(kinds=("wellformed",)))
    hb = fz.mav.heartbeat_encode(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(fz.mav)
    try:
        gcs.send(gcs.mav.heartbeat_encode(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        deadline = time.monotonic() + 3.0
        while not srv.clients and time.monotonic() < deadline:
            ep.poll()
        me = srv.clients[0]
        for _ in range(5):
            for s in spoof:
                s.sendto(hb, srv.address)
        while ep.signing.accepted_unsigned < 60 and time.monotonic() < deadline:
            ep.poll()
        assert me in srv.clients and len(srv.clients) == 4  # three untrusted (unsigned heartbeats) and the GCS
    finally:
        for s in spoof:
            s.close()
        gcs.transport.close()
        srv.close()


def test_peer_only_client_transport_drops_datagrams_from_anyone_else():
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server.bind(("127.0.0.1", 0))
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cli = UdpTransport(peer=("localhost", server.getsockname()[1]), peer_only=True)
    try:
        cli.write(b"hello")
        _, addr = server.recvfrom(100)
        other.sendto(b"forged", addr)
        server.sendto(b"reply", addr)
        got, deadline = [], time.monotonic() + 2.0
        while not got and time.monotonic() < deadline:
            got = cli.read()
        assert got == [b"reply"] and cli.foreign <= 1
        while cli.foreign < 1 and time.monotonic() < deadline:
            cli.read()
        assert cli.foreign == 1
        with pytest.raises(ValueError, match="peer_only"):
            UdpTransport(bind=("127.0.0.1", 0), peer=("127.0.0.1", 1), peer_only=True)
    finally:
        for s in (server, other):
            s.close()
        cli.close()


def test_fuzz_command_line_floods_a_port_and_reports_json(tmp_path):
    """`python -m bridge.fuzz`: every datagram arrives (a local socket with a big buffer), the JSON summary
    counts them by kind; the replay kind reads the signed packets of a .tlog."""
    from bridge.tlog import TlogWriter
    tlog = tmp_path / "link.tlog"
    w = TlogWriter(tlog)
    gcs = MavEndpoint(pipe_pair()[0], 255, 190, signing=MessageSigner(KEY), tap=w)
    for i in range(5):
        gcs.send(gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0))
    w.close()
    assert len(replay_from_tlog(tlog)) == 5 and len(replay_from_tlog(tlog, source=(1, 1))) == 0
    import threading
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5.0)
    got = []

    def receive():  # the first datagram may wait for the fuzzer's start; then 1 s of silence ends it
        try:
            while True:
                got.append(len(rx.recvfrom(65536)[0]))
                rx.settimeout(1.0)
        except (socket.timeout, OSError):
            pass
    reader = threading.Thread(target=receive)
    reader.start()
    try:
        out = subprocess.run([sys.executable, "-m", "bridge.fuzz", "--port", str(rx.getsockname()[1]), "--count",
                              "300", "--seed", "9", "--kinds", "all", "--replay-tlog", str(tlog), "--rate", "2000"],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
        reader.join(30.0)
        assert out.returncode == 0, out.stderr
        summary = json.loads(out.stdout)
        assert summary["sent"] == len(got) == 300 and sum(summary["by_kind"].values()) == 300
        assert summary["bytes"] == sum(got)
        assert set(summary["by_kind"]) == set(KINDS) and summary["target"] == "gcs"
        bad = subprocess.run([sys.executable, "-m", "bridge.fuzz", "--port", "1", "--kinds", "zzz"], cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and "zzz" in bad.stderr
    finally:
        rx.close()
    assert math.isfinite(summary["rate_per_s"])
