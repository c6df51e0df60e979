"""MAVLink 2 signing (bridge/signing.py): keys, signing, rejection of unsigned / forged / replayed messages, on
an in-memory pipe and on a GcsServer over real UDP with a pymavlink-signing ground station."""
import hashlib
import logging
import random
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from bridge.codec import MAV, MavEndpoint
from bridge.gcs_server import GcsOptions, GcsServer
from bridge.pipe import pipe_pair
from bridge.signing import (KEY_ENV, MessageSigner, SigningError, SigningKey, SigningOptions, key_from_env,
                            key_from_hex, key_from_passphrase, load_key_file, unix_to_ticks)
from tests.gcs_fake_vehicle import FakeVehicle, ServerThread

KEY = key_from_passphrase("phonepilot test passphrase")
WRONG = key_from_passphrase("not the key")
EXPERIMENT = MAV.MAV_CMD_USER_1


class _Null:
    def write(self, data):
        pass


def pymav(sysid=255, comp=190, key: SigningKey | None = None, link_id=1, ticks=None) -> mavlink2.MAVLink:
    """A pymavlink MAVLink object that signs with ``key`` (pymavlink's own signer), timestamp ``ticks``."""
    m = mavlink2.MAVLink(_Null(), sysid, comp)
    m.robust_parsing = True
    if key is not None:
        m.signing.secret_key = key.secret
        m.signing.sign_outgoing = True
        m.signing.link_id = link_id
        m.signing.timestamp = unix_to_ticks(time.time()) if ticks is None else ticks
    return m


def packet(mav: mavlink2.MAVLink, msg) -> bytes:
    data = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return data


def experiment(mav, speed: float):
    return mav.command_long_encode(1, 1, EXPERIMENT, 0, 1, speed, 0, 0, 0, 0, 0)


def signed_pair(clock=time.time):
    a, b = pipe_pair()
    va = MavEndpoint(a, 1, 1, signing=MessageSigner(KEY, SigningOptions(link_id=2), clock=clock))
    return a, b, va


# ------------------------------------------------------------------------------------------------ keys
def test_key_sources_and_mavproxy_passphrase(tmp_path, monkeypatch):
    assert KEY.secret == hashlib.sha256(b"phonepilot test passphrase").digest()  # MAVProxy's signing setup
    hexfile = tmp_path / "key.hex"
    hexfile.write_text(KEY.secret.hex().upper() + "\n")
    hexfile.chmod(0o600)
    rawfile = tmp_path / "key.bin"
    rawfile.write_bytes(KEY.secret)
    rawfile.chmod(0o600)
    assert load_key_file(hexfile) == KEY and load_key_file(rawfile) == KEY
    assert key_from_hex(" " + KEY.secret.hex() + "\n", "cli") == KEY
    monkeypatch.setenv(KEY_ENV, KEY.secret.hex())
    assert key_from_env() == KEY
    monkeypatch.setenv(KEY_ENV, "")
    assert key_from_env() is None
    assert key_from_env(environ={}) is None
    assert KEY != WRONG and KEY.fingerprint != WRONG.fingerprint


def test_bad_key_material_names_the_source_not_the_content(tmp_path):
    secretish = "c0ffee" * 10 + "abcz"  # 64 characters, not hex
    cases = []
    f = tmp_path / "nothex"
    f.write_text(secretish)
    f.chmod(0o600)
    cases.append((lambda: load_key_file(f), "not hexadecimal", str(f)))
    short = tmp_path / "short"
    short.write_text(KEY.secret.hex()[:40])
    short.chmod(0o600)
    cases.append((lambda: load_key_file(short), "64 hex digits", str(short)))
    zero = tmp_path / "zero"
    zero.write_bytes(bytes(32))
    zero.chmod(0o600)
    cases.append((lambda: load_key_file(zero), "all zero", str(zero)))
    shared = tmp_path / "shared"
    shared.write_text(KEY.secret.hex())
    shared.chmod(0o644)
    cases.append((lambda: load_key_file(shared), "group/others", str(shared)))
    cases.append((lambda: load_key_file(tmp_path / "missing"), "cannot read", "missing"))
    cases.append((lambda: key_from_env(environ={KEY_ENV: secretish}), "not hexadecimal", KEY_ENV))
    cases.append((lambda: key_from_env(environ={KEY_ENV: KEY.secret.hex() + "00"}), "64 hex digits", KEY_ENV))
    cases.append((lambda: key_from_passphrase(""), "empty", "passphrase"))
    cases.append((lambda: SigningKey(b"\x01" * 31), "32 bytes", "bytes"))
    for make, what, source in cases:
        with pytest.raises(SigningError) as e:
            make()
        msg = str(e.value)
        assert what in msg and source in msg, msg
        assert secretish not in msg and KEY.secret.hex() not in msg.lower() and e.value.__cause__ is None
    assert isinstance(SigningError("x"), ValueError)
    assert load_key_file(shared, allow_shared=True) == KEY
    with pytest.raises(SigningError, match="link_id"):
        MessageSigner(KEY, SigningOptions(link_id=256))


# -------------------------------------------------------------------------------------------- on a pipe
def test_signed_round_trip_timestamps_and_pymavlink_verifies_us():
    t = [1.7e9]
    a, b, va = signed_pair(clock=lambda: t[0])
    vb = MavEndpoint(b, 255, 190, signing=MessageSigner(KEY, SigningOptions(link_id=5), clock=lambda: 1.7e9))
    checker = pymav(1, 1)
    checker.signing.secret_key = KEY.secret  # pymavlink's verifier on our packets
    stamps = []
    for k in range(5):
        data = va.send(va.mav.attitude_encode(k, 0, 0, 0, 0, 0, 0))
        stamps.append(int.from_bytes(data[-12:-6], "little"))
        assert data[-13] == 2 and [m.get_signed() for m in checker.parse_buffer(data)] == [True]
        if k == 2:
            t[0] -= 3600.0  # the wall clock steps back an hour: timestamps still increase
    assert stamps[0] == unix_to_ticks(1.7e9) and all(y > x for x, y in zip(stamps, stamps[1:]))
    msgs = vb.poll()
    assert [m.get_type() for m in msgs] == ["ATTITUDE"] * 5 and all(m.get_signed() for m in msgs)
    assert vb.signing.accepted_signed == 5 and vb.signing.rejected == 0
    assert vb.signing.timestamp >= stamps[-1]  # raised to the newest timestamp received (spec)


def test_unsigned_only_heartbeat_and_radio_status_bad_signature_never():
    a, b, va = signed_pair()
    plain, wrong = pymav(), pymav(key=WRONG)
    b.write(packet(plain, plain.heartbeat_encode(6, 8, 0, 0, 0)))
    b.write(packet(plain, plain.radio_status_encode(200, 180, 50, 10, 10, 0, 0)))
    b.write(packet(plain, experiment(plain, 1.0)))
    b.write(packet(wrong, wrong.heartbeat_encode(6, 8, 0, 0, 0)))
    assert [m.get_type() for m in va.poll()] == ["HEARTBEAT", "RADIO_STATUS"]
    s = va.signing
    assert (s.accepted_unsigned, s.unsigned, s.bad_signature, s.replayed) == (2, 1, 1, 0)


def test_signature_covers_the_packet_even_with_a_fixed_crc():
    a, b, va = signed_pair()
    gcs = pymav(key=KEY)
    data = bytearray(packet(gcs, experiment(gcs, 1.0)))
    data[14] ^= 0x01  # a payload bit, then a CRC that matches it: only the signature can tell
    plen = data[1]
    crc = mavlink2.x25crc(bytes(data[1:10 + plen]))
    crc.accumulate(bytes([mavlink2.MAVLink_command_long_message.crc_extra]))
    data[10 + plen:12 + plen] = crc.crc.to_bytes(2, "little")
    b.write(bytes(data))
    assert va.poll() == [] and va.signing.bad_signature == 1 and va.bad_packets == 0


def test_replays_and_stale_new_streams_rejected():
    t = [1.7e9]
    a, b, va = signed_pair(clock=lambda: t[0])
    now = unix_to_ticks(t[0])
    gcs = pymav(key=KEY, ticks=now)
    first = packet(gcs, experiment(gcs, 1.0))
    second = packet(gcs, experiment(gcs, 1.1))
    b.write(first)
    b.write(second)
    b.write(first)  # replay (older than the last accepted)
    b.write(second)  # replay (equal timestamp)
    assert len(va.poll()) == 2 and va.signing.replayed == 2
    # a new stream (another link id) must be at most 60 s behind our clock
    late = pymav(key=KEY, link_id=9, ticks=now - 61 * 100_000)
    recent = pymav(key=KEY, link_id=10, ticks=now - 59 * 100_000)
    b.write(packet(late, experiment(late, 1.2)))
    b.write(packet(recent, experiment(recent, 1.3)))
    assert [m.param2 for m in va.poll()] == [pytest.approx(1.3)] and va.signing.replayed == 3


def test_forged_future_timestamp_does_not_lock_out_the_real_stream():
    """One forged packet (wrong key) with the real GCS's link id, system, component and a far-future
    timestamp: pymavlink's verifier records the timestamp before checking the signature and then refuses
    the real GCS; ours does not."""
    now = unix_to_ticks(time.time())
    gcs, forger = pymav(key=KEY, ticks=now), pymav(key=WRONG, ticks=now + 10 ** 9)
    real1, forged = packet(gcs, experiment(gcs, 1.0)), packet(forger, experiment(forger, 2.0))
    real2 = packet(gcs, experiment(gcs, 1.1))
    a, b, va = signed_pair()
    theirs = pymav(1, 1)
    theirs.signing.secret_key = KEY.secret
    for data in (real1, forged, real2):
        b.write(data)
    assert [m.param2 for m in va.poll()] == [pytest.approx(1.0), pytest.approx(1.1)]
    assert va.signing.bad_signature == 1
    got = [m.get_type() for d in (real1, forged, real2) for m in theirs.parse_buffer(d)]
    assert got == ["COMMAND_LONG", "BAD_DATA", "BAD_DATA"]  # pymavlink 2.4.x: the real stream is locked out


def test_key_never_in_reprs_or_logs(caplog):
    caplog.set_level(logging.DEBUG)
    a, b, va = signed_pair()
    server = GcsServer(FakeVehicle(), a, GcsOptions(), signing=MessageSigner(KEY))
    gcs, plain, wrong = pymav(key=KEY), pymav(), pymav(key=WRONG)
    old = packet(gcs, experiment(gcs, 1.0))
    for data in (old, old, packet(plain, experiment(plain, 1.0)), packet(wrong, experiment(wrong, 1.0))):
        b.write(data)
    server.step(0.0)
    va.poll()
    assert server.ep.signing.rejected == 3
    texts = [r.getMessage() for r in caplog.records] + [repr(r.args) for r in caplog.records]
    texts += [repr(o) for o in (KEY, va.signing, server.ep.signing, va, server, server.options, server.ep)]
    texts += [str(KEY), str(va.signing)]
    assert any("signing on" in t for t in texts) and any(KEY.fingerprint in t for t in texts)
    for forbidden in (KEY.secret.hex(), KEY.secret.hex().upper(), repr(KEY.secret), str(list(KEY.secret))):
        assert not any(forbidden in t for t in texts)


# ------------------------------------------------------------------------------------ GcsServer over UDP
class RawGcs:
    """A UDP socket talking to the server; what it receives is checked by pymavlink's verifier with KEY."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.dest = ("127.0.0.1", port)
        self.rx = pymav(1, 1)
        self.rx.signing.secret_key = KEY.secret
        self.got: list = []

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def pump(self) -> None:
        while True:
            try:
                data = self.sock.recv(4096)
            except BlockingIOError:
                return
            self.got += self.rx.parse_buffer(data) or []

    def acks(self) -> list:
        return [m for m in self.got if m.get_type() == "COMMAND_ACK" and m.command == EXPERIMENT]

    def wait(self, cond, timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            assert time.monotonic() < deadline, "timed out"
            time.sleep(0.005)
            self.pump()


def test_gcs_server_over_udp_accepts_signed_rejects_1000_bad_commands():
    st = ServerThread(FakeVehicle())
    signer = MessageSigner(KEY, SigningOptions(link_id=7))
    st.server = GcsServer(st.vehicle, st.transport, GcsOptions(), signing=signer)
    with st:
        g = RawGcs(st.port)
        plain = pymav()
        g.send(packet(plain, plain.heartbeat_encode(MAV.MAV_TYPE_GCS, 8, 0, 0, 0)))
        g.wait(lambda: signer.accepted_unsigned == 1 and any(m.get_type() == "ATTITUDE" for m in g.got))
        gcs = pymav(key=KEY, link_id=1)
        good = [packet(gcs, experiment(gcs, 0.5 + 0.01 * i)) for i in range(20)]
        for data in good:
            g.send(data)
        g.wait(lambda: len(g.acks()) == 20)
        assert all(a.result == MAV.MAV_RESULT_ACCEPTED for a in g.acks())
        assert [c[2] for c in st.vehicle.calls] == pytest.approx([0.5 + 0.01 * i for i in range(20)])
        calls, handled = list(st.vehicle.calls), st.server.commands_handled
        # 1000 bad ones: unsigned, wrong key (with a far-future timestamp on the real stream), replays
        forger = pymav(key=WRONG, link_id=1, ticks=gcs.signing.timestamp + 10 ** 9)
        kinds = ["unsigned"] * 334 + ["wrong"] * 333 + ["replay"] * 333
        random.Random(0).shuffle(kinds)
        bad = []
        for i, kind in enumerate(kinds):
            if kind == "unsigned":
                bad.append(packet(plain, experiment(plain, 1.0 + 0.001 * i)))
            elif kind == "wrong":
                bad.append(packet(forger, experiment(forger, 1.0 + 0.001 * i)))
            else:
                bad.append(good[i % len(good)])
        for k in range(0, len(bad), 50):  # batches the socket buffer holds
            for data in bad[k:k + 50]:
                g.send(data)
            g.wait(lambda: signer.rejected == min(k + 50, len(bad)))
        time.sleep(0.1)
        g.pump()
        assert (signer.unsigned, signer.bad_signature, signer.replayed) == (334, 333, 333)
        assert len(g.acks()) == 20 and st.vehicle.calls == calls and st.server.commands_handled == handled
        assert st.server.ep.bad_packets == 0 and st.server.handler_errors == 0
        # the real GCS is not locked out by the forged timestamps
        for i in range(5):
            g.send(packet(gcs, experiment(gcs, 2.0 + 0.1 * i)))
        g.wait(lambda: len(g.acks()) == 25)
        assert len(st.vehicle.calls) == len(calls) + 5 and signer.accepted_signed == 25
    # everything the server sent was signed and passes pymavlink's verifier
    assert g.got and all(m.get_type() != "BAD_DATA" and m.get_signed() for m in g.got)
    assert g.rx.signing.badsig_count == 0 and g.rx.signing.goodsig_count == len(g.got)
    g.sock.close()
