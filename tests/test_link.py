import numpy as np

from bridge.attitude_link import AttitudeSetpoint, decode, send_attitude_target, send_external_pose
from bridge.codec import MavEndpoint
from bridge.pipe import pipe_pair


def endpoints():
    a, b = pipe_pair()
    return a, b, MavEndpoint(a, 1, 191), MavEndpoint(b, 1, 1)


def test_attitude_target_round_trip():
    _, _, tx, rx = endpoints()
    q = np.array([0.9, 0.1, -0.3, 0.2])
    q /= np.linalg.norm(q)
    send_attitude_target(tx, 1.235, q, [0.1, -0.2, 0.3], 0.42)
    msgs = rx.poll()
    assert len(msgs) == 1
    sp = decode(msgs[0])
    assert isinstance(sp, AttitudeSetpoint)
    assert sp.t == 1.235 and np.allclose(sp.q_wxyz, q, atol=1e-6)
    assert np.allclose(sp.omega_c, [0.1, -0.2, 0.3], atol=1e-6) and np.isclose(sp.thrust_norm, 0.42)


def test_corrupt_and_truncated_datagrams_are_dropped_without_losing_the_next():
    a, _, tx, rx = endpoints()
    good = send_attitude_target(tx, 0.5, [1, 0, 0, 0], [0, 0, 0], 0.5)
    rx.poll()
    bad = bytearray(good)
    bad[14] ^= 0xFF  # payload bit flip -> CRC failure
    a.write(bytes(bad))
    a.write(good[:7])  # truncated
    a.write(b"\xfd\x30\x00\x00" + b"junk" * 5)  # bogus header claiming a long payload
    send_attitude_target(tx, 0.505, [1, 0, 0, 0], [0, 0, 0], 0.6)
    msgs = rx.poll()
    assert [m.get_type() for m in msgs] == ["SET_ATTITUDE_TARGET"]
    assert np.isclose(decode(msgs[0]).thrust_norm, 0.6)
    assert rx.bad_packets >= 3


def test_decode_rejects_nonsense_values():
    _, _, tx, rx = endpoints()
    for q, thrust in (([float("nan"), 0, 0, 0], 0.5), ([2.0, 0, 0, 0], 0.5)):
        msg = tx.mav.set_attitude_target_encode(0, 1, 1, 0, q, 0.0, 0.0, 0.0, thrust)
        tx.send(msg)
    send_external_pose(tx, 0.0, [1, 0, 0, 0], [float("inf"), 0, 0])
    assert all(decode(m) is None for m in rx.poll())


def test_setpoints_for_another_vehicle_are_ignored():
    _, _, tx, rx = endpoints()
    tx.send(tx.mav.set_attitude_target_encode(0, 7, 1, 0, [1, 0, 0, 0], 0.0, 0.0, 0.0, 0.5))
    tx.send(tx.mav.set_attitude_target_encode(0, 1, 1, 0, [1, 0, 0, 0], 0.0, 0.0, 0.0, 0.5))
    assert [decode(m) is None for m in rx.poll()] == [True, False]
