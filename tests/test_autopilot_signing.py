"""MAVLink 2 signing on the autopilot link (phone <-> simulated autopilot) over real UDP sockets: a signed
SET_ATTITUDE_TARGET acts, unsigned / wrong-key / replayed ones are dropped and counted, an unsigned HEARTBEAT is
accepted; the autopilot's replies are signed and checked by the phone; the real-time sim's result and
`phonepilot sim --signing-key-file` report the counts; `phonepilot stack` hands key files, never keys, on."""
import argparse
import os
import subprocess
import sys
import time
from functools import partial

os.environ["MAVLINK20"] = "1"

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from bridge.attitude_link import send_attitude_target
from bridge.codec import MAV, MavEndpoint
from bridge.signing import KEY_ENV, MessageSigner, SigningOptions, key_from_passphrase
from bridge.udp import UdpTransport
from control.params import GRAVITY, QuadrotorParams
from phonepilot.seeds import sensor_rng
from sim.autopilot import Autopilot, AutopilotOptions
from sim.autopilot_telemetry import AutopilotTelemetry
from sim.imu import ImuOptions

KEY = key_from_passphrase("phonepilot autopilot link")
WRONG = key_from_passphrase("someone else's vehicle")
P = QuadrotorParams()
F_B = np.array([0.0, 0.0, -GRAVITY])
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
Q0 = [1.0, 0.0, 0.0, 0.0]


def _autopilot(signing):
    udp = UdpTransport(bind=("127.0.0.1", 0))
    ap = Autopilot(P, udp, np.random.default_rng(0), AutopilotOptions(imu=ImuOptions.ideal(500.0)), signing=signing)
    return ap, AutopilotTelemetry(ap), udp


def _phone(addr, key=None, link_id=1):
    signing = None if key is None else MessageSigner(key, SigningOptions(link_id=link_id))
    return MavEndpoint(UdpTransport(peer=addr), 1, 191, signing=signing)


class _Clock:
    """Steps an autopilot (and its telemetry) 2 ms at a time until ``cond()`` or 2 s of wall time."""

    def __init__(self, ap, tel):
        self.ap, self.tel, self.t = ap, tel, 0.0

    def until(self, cond) -> None:
        deadline = time.monotonic() + 2.0
        while True:
            self.t += 0.002
            self.ap.step(self.t, F_B, np.zeros(3))
            self.tel.step(self.t)
            if cond():
                return
            assert time.monotonic() < deadline, "timed out"
            time.sleep(0.001)


def test_signed_setpoint_acts_unsigned_wrong_key_and_replayed_ones_do_not():
    signer = MessageSigner(KEY, SigningOptions(link_id=0))
    ap, tel, udp = _autopilot(signer)
    clock = _Clock(ap, tel)
    phone, plain, wrong = _phone(udp.address, KEY), _phone(udp.address), _phone(udp.address, WRONG)
    seen = lambda: signer.accepted_signed + signer.accepted_unsigned + signer.rejected  # noqa: E731
    try:
        first = send_attitude_target(phone, 1.0, Q0, [0, 0, 0], 0.6)
        clock.until(lambda: seen() == 1)
        assert ap.armed and ap.setpoint.thrust_norm == pytest.approx(0.6)
        send_attitude_target(phone, 2.5, Q0, [0, 0, 0], 0.3)
        clock.until(lambda: seen() == 2)
        assert ap.setpoint.thrust_norm == pytest.approx(0.3) and signer.accepted_signed == 2

        send_attitude_target(plain, 3.0, Q0, [0, 0, 0], 0.9)  # the phone's ids, no signature
        send_attitude_target(wrong, 3.0, Q0, [0, 0, 0], 0.9)  # signed with another key
        plain.transport.sock.sendto(first, udp.address)  # the first setpoint again, from anyone
        clock.until(lambda: seen() == 5)
        assert (signer.unsigned, signer.bad_signature, signer.replayed) == (1, 1, 1)
        assert ap.setpoint.thrust_norm == pytest.approx(0.3) and ap.setpoint.t == pytest.approx(2.5)

        plain.send(plain.mav.heartbeat_encode(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        clock.until(lambda: signer.accepted_unsigned == 1)
        assert signer.rejected == 3 and signer.counts()["key"] == KEY.fingerprint
        # the unsigned heartbeat made its sender a client: it gets telemetry, signed with the key
        checker = mavlink2.MAVLink(None, 255, 190)
        checker.signing.secret_key = KEY.secret
        got = []
        clock.until(lambda: got.extend(
            m for d in plain.transport.read() for m in checker.parse_buffer(d) or []) or len(got) >= 3)
        assert all(m.get_signed() and m.get_type() != "BAD_DATA" for m in got)
        # the phone: every reply from the autopilot signed and accepted
        replies = phone.poll()
        assert replies and phone.signing.accepted_signed == len(replies) and phone.signing.rejected == 0
        assert {"HEARTBEAT", "ATTITUDE"} <= {m.get_type() for m in replies}
    finally:
        for ep in (phone, plain, wrong):
            ep.transport.close()
        udp.close()


def test_the_same_replay_is_taken_by_an_unsigned_autopilot():
    """The control case: without a key the autopilot takes the replayed setpoint (stamped > 1 s older than the
    newest, its rule for a restarted sender), which the signed autopilot above refused."""
    ap, tel, udp = _autopilot(None)
    clock = _Clock(ap, tel)
    phone = _phone(udp.address)
    try:
        first = send_attitude_target(phone, 1.0, Q0, [0, 0, 0], 0.6)
        send_attitude_target(phone, 2.5, Q0, [0, 0, 0], 0.3)
        clock.until(lambda: ap.endpoint.received == 2)
        phone.transport.sock.sendto(first, udp.address)
        clock.until(lambda: ap.endpoint.received == 3)
        assert ap.setpoint.thrust_norm == pytest.approx(0.6)
    finally:
        phone.transport.close()
        udp.close()


def test_the_phone_drops_forged_autopilot_messages():
    """Whoever knows the phone's port: unsigned STATUSTEXT / ATTITUDE and wrong-key ones never reach the app."""
    ap, tel, udp = _autopilot(MessageSigner(KEY))
    clock = _Clock(ap, tel)
    phone = _phone(udp.address, KEY)
    try:
        send_attitude_target(phone, 0.01, Q0, [0, 0, 0], 0.0)
        got = []
        clock.until(lambda: got.extend(phone.poll()) or any(m.get_type() == "ATTITUDE" for m in got))
        to_phone = ("127.0.0.1", phone.transport.address[1])
        forger = MavEndpoint(UdpTransport(peer=to_phone), 1, 1)
        wrong = MavEndpoint(UdpTransport(peer=to_phone), 1, 1, signing=MessageSigner(WRONG))
        forger.send(forger.mav.statustext_encode(2, b"failsafe: forged"))
        forger.send(forger.mav.attitude_encode(0, 1.0, 0, 0, 0, 0, 0))
        wrong.send(wrong.mav.statustext_encode(2, b"failsafe: forged too"))
        forger.send(forger.mav.heartbeat_encode(MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_GENERIC, 0, 0, 0))
        deadline = time.monotonic() + 2.0
        while (phone.signing.rejected < 3 or phone.signing.accepted_unsigned < 1) and time.monotonic() < deadline:
            got.extend(phone.poll())
            time.sleep(0.005)
        s = phone.signing
        assert (s.unsigned, s.bad_signature, s.accepted_unsigned) == (2, 1, 1)  # the heartbeat is allowed
        assert not [m for m in got if m.get_type() == "STATUSTEXT"]
        assert all(m.roll != pytest.approx(1.0) for m in got if m.get_type() == "ATTITUDE")
        forger.transport.close()
        wrong.transport.close()
    finally:
        phone.transport.close()
        udp.close()


def test_realtime_sim_result_has_the_signing_counts():
    from sim.realtime import RealtimeOptions, RealtimeSim
    opts = RealtimeOptions(mavlink_port=0, sensor_port=0, camera="none")
    with RealtimeSim(opts, partial(sensor_rng, 0), signer=MessageSigner(KEY)) as sim:
        plain, phone = _phone(sim.mavlink_address), _phone(sim.mavlink_address, KEY)
        send_attitude_target(plain, 0.01, Q0, [0, 0, 0], 0.5)
        send_attitude_target(phone, 0.01, Q0, [0, 0, 0], 0.0)
        time.sleep(0.05)
        r = sim.run(0.05)
        plain.transport.close()
        phone.transport.close()
    c = r.mavlink["signing"]
    assert (c["unsigned"], c["accepted_signed"], c["key"]) == (1, 1, KEY.fingerprint)
    assert r.mavlink["received"] == 1


def _key_file(tmp_path, key, name="vehicle.key"):
    f = tmp_path / name
    f.write_text(key.secret.hex() + "\n")
    f.chmod(0o600)
    return f


def test_sim_cli_counts_rejections_in_its_summary_and_never_prints_the_key(tmp_path):
    keyfile = _key_file(tmp_path, KEY)
    env = {k: v for k, v in os.environ.items() if k != KEY_ENV}
    proc = subprocess.Popen([sys.executable, "-m", "phonepilot", "sim", "--duration", "2", "--camera", "none",
                             "--mavlink-port", "0", "--sensor-port", "0", "--signing-key-file", str(keyfile)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        first = ""
        while "phonepilot sim: MAVLink" not in first:
            first = proc.stdout.readline()
            assert first, "the sim exited before it was ready"
        assert f"signed (key {KEY.fingerprint})" in first, first
        port = int(first.split("MAVLink udp:127.0.0.1:")[1].split()[0])
        plain, wrong = _phone(("127.0.0.1", port)), _phone(("127.0.0.1", port), WRONG)
        for k in range(5):
            send_attitude_target(plain, 0.01 * k, Q0, [0, 0, 0], 0.5)
        for k in range(3):
            send_attitude_target(wrong, 0.01 * k, Q0, [0, 0, 0], 0.5)
        out = first + proc.communicate(timeout=60)[0]
        plain.transport.close()
        wrong.transport.close()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert "MAVLink received 0, rejected 8 (unsigned 5, bad signature 3, replayed 0)" in out, out
    assert KEY.secret.hex() not in out.lower()


def test_stack_passes_key_files_not_keys(tmp_path, monkeypatch):
    from phonepilot.stack import _key_args
    from bridge.signing import SigningError
    vehicle, autopilot = _key_file(tmp_path, KEY), _key_file(tmp_path, WRONG, "autopilot.key")
    monkeypatch.delenv(KEY_ENV, raising=False)

    def args(**kw):
        return argparse.Namespace(**{"signing_key_file": None, "autopilot_key_file": None, **kw})
    sim, onboard, text = _key_args(args(signing_key_file=str(vehicle)))
    assert sim == ["--signing-key-file", str(vehicle)] and onboard == ["--signing-key-file", str(vehicle)]
    assert text.count(KEY.fingerprint) == 2  # one key, both links
    sim, onboard, text = _key_args(args(signing_key_file=str(vehicle), autopilot_key_file=str(autopilot)))
    assert sim == ["--signing-key-file", str(autopilot)]
    assert onboard == ["--signing-key-file", str(vehicle), "--autopilot-key-file", str(autopilot)]
    assert KEY.fingerprint in text and WRONG.fingerprint in text
    monkeypatch.setenv(KEY_ENV, KEY.secret.hex())  # from the environment: the children inherit it
    sim, onboard, text = _key_args(args())
    assert sim == onboard == [] and KEY.fingerprint in text and KEY_ENV in text
    for argv in (sim, onboard, [text]):
        assert not any(KEY.secret.hex() in x or WRONG.secret.hex() in x for x in argv)
    monkeypatch.delenv(KEY_ENV)
    assert _key_args(args())[2] == "GCS link unsigned; autopilot link unsigned"
    vehicle.chmod(0o644)
    with pytest.raises(SigningError, match="group/others"):  # refused before any child starts
        _key_args(args(signing_key_file=str(vehicle)))


def test_onboard_cli_signers_one_vehicle_key_or_a_separate_autopilot_key(tmp_path, monkeypatch):
    from phonepilot.onboard.app import _signers
    vehicle, autopilot = _key_file(tmp_path, KEY), _key_file(tmp_path, WRONG, "autopilot.key")
    monkeypatch.delenv(KEY_ENV, raising=False)
    gcs, ap = _signers(argparse.Namespace(signing_key_file=str(vehicle), autopilot_key_file=None))
    assert gcs is not ap and gcs.key_fingerprint == ap.key_fingerprint == KEY.fingerprint
    assert (gcs.options.link_id, ap.options.link_id) == (0, 1)  # one link id per link of the vehicle
    gcs, ap = _signers(argparse.Namespace(signing_key_file=str(vehicle), autopilot_key_file=str(autopilot)))
    assert (gcs.key_fingerprint, ap.key_fingerprint) == (KEY.fingerprint, WRONG.fingerprint)
    assert _signers(argparse.Namespace(signing_key_file=None, autopilot_key_file=None)) == (None, None)
    monkeypatch.setenv(KEY_ENV, KEY.secret.hex())
    gcs, ap = _signers(argparse.Namespace(signing_key_file=None, autopilot_key_file=None))
    assert gcs.key_fingerprint == ap.key_fingerprint == KEY.fingerprint
