"""Issue 6's link faults on the real stack (slow): `phonepilot sim` and `phonepilot onboard` as separate processes
with bridge.netem relays on both MAVLink links, a pymavlink ground station through the lossy, late GCS link.

Autopilot link (phone <-> autopilot): 20 % of the datagrams lost, 20 ms + up to 10 ms latency each way.
GCS link (ground station <-> phone): 30 % lost, 100 ms + up to 50 ms each way, then lost altogether for 5 s in
the hover. The policy on a ground-link loss is to fly on in the current mode (the phone is the flight computer):
the vehicle holds its hover within 5 cm through all of it, the autopilot never leaves offboard control, and after
the link returns the ground station sees the vehicle again and lands it."""
import socket
import time

import numpy as np
import pytest

from bridge.codec import MAV
from bridge.modes import AUTO_LOITER
from bridge.netem import LinkImpairment, UdpRelay
from tests.test_fuzz_stack import _Watch
from tests.test_onboard import Gcs, _free_port, _Proc, _SimListener, _truth

HOVER = np.array([0.0, 0.0, -1.0])
AUTOPILOT_LINK = LinkImpairment(loss=0.2, latency_s=0.02, jitter_s=0.01)
GCS_LINK = LinkImpairment(loss=0.3, latency_s=0.1, jitter_s=0.05)


def _command(gcs: Gcs, cmd, *params, tries: int = 12) -> int:
    """COMMAND_LONG until its ACK comes back (a lossy link loses either); the result."""
    for _ in range(tries):
        try:
            p = list(params) + [0.0] * (7 - len(params))
            gcs.c.mav.command_long_send(1, 1, cmd, 0, *p)
            return gcs.wait("COMMAND_ACK", 1.5, lambda m: m.command == cmd).result
        except AssertionError:
            continue
    raise AssertionError(f"no COMMAND_ACK for {cmd} in {tries} tries; texts {gcs.texts[-5:]}")


@pytest.mark.slow
def test_hover_through_lossy_late_links_and_a_ground_link_loss_then_land(tmp_path):
    mav_port, sensor_port, gcs_port = _free_port(), _free_port(socket.SOCK_STREAM), _free_port()
    truth = tmp_path / "truth.txt"
    sim = _Proc(["sim", "--camera", "landmarks", "--mavlink-port", str(mav_port), "--sensor-port", str(sensor_port),
                 "--truth", str(truth)], "phonepilot sim: MAVLink")
    ap_relay = UdpRelay(("127.0.0.1", 0), ("127.0.0.1", mav_port), AUTOPILOT_LINK, seed=1).start()
    onboard = listener = gcs_relay = None
    try:
        onboard = _Proc(["onboard", "--sensor-port", str(sensor_port), "--autopilot-port", str(ap_relay.address[1]),
                         "--gcs-port", str(gcs_port)], "phonepilot onboard: ground stations")
        gcs_relay = UdpRelay(("127.0.0.1", 0), ("127.0.0.1", gcs_port), GCS_LINK, seed=2).start()
        listener = _SimListener(mav_port)  # the test's own, unimpaired view of the autopilot
        gcs = Gcs(gcs_relay.address[1])
        gcs.wait("HEARTBEAT", 20.0, lambda m: m.get_srcSystem() == 1)
        deadline = time.monotonic() + 40.0
        while _command(gcs, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) != MAV.MAV_RESULT_ACCEPTED:
            assert time.monotonic() < deadline, gcs.texts
            time.sleep(0.5)
        assert _command(gcs, MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0) == MAV.MAV_RESULT_ACCEPTED
        try:
            gcs.mode(AUTO_LOITER, 25.0)
        except AssertionError:
            raise AssertionError("".join(sim.lines[-8:] + onboard.lines[-8:]) + str(gcs.texts)) from None
        time.sleep(3.0)  # settle
        watch = _Watch(gcs)  # reads the link and sends a HEARTBEAT every second, as a ground station does
        s_hover = listener.t_sim
        w0 = time.monotonic()
        time.sleep(4.0)  # hovering through both lossy links
        gcs_relay.cut(5.0)  # the ground link is lost
        t_cut = time.monotonic()
        time.sleep(7.0)
        # Heartbeats come at 1 Hz and 30 % are lost: wait for two after the cut (up to 12 s), not a fixed window.
        while sum(t > t_cut + 5.0 for t, _, _ in watch.heartbeats) < 2 and time.monotonic() < t_cut + 17.0:
            time.sleep(0.2)
        watch.close()
        s_end, w1 = listener.t_sim, time.monotonic()
        during = [(b, c) for t, b, c in watch.heartbeats if t_cut + 0.3 <= t <= t_cut + 4.8]
        after = [(b, c) for t, b, c in watch.heartbeats if t > t_cut + 5.0]
        assert not during and len(after) >= 2, (during, after)  # lost, then back
        assert all(c == AUTO_LOITER.custom_mode and b & MAV.MAV_MODE_FLAG_SAFETY_ARMED for b, c in after), after
        assert _command(gcs, MAV.MAV_CMD_NAV_LAND) == MAV.MAV_RESULT_ACCEPTED
        deadline = time.monotonic() + 40.0
        while True:
            m = gcs.wait("HEARTBEAT", 10.0, lambda m: m.get_srcSystem() == 1)
            if not m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED:
                break
            assert time.monotonic() < deadline, "not disarmed 40 s after the land command"
        time.sleep(1.5)  # the truth file is flushed once a second
        t_true, p_true = _truth(truth)
        ap_beats = [(b, c) for t, b, c in listener.heartbeats if w0 <= t <= w1]
    finally:
        if listener is not None:
            listener.close()
        counts = {"gcs": gcs_relay.stop() if gcs_relay is not None else None, "autopilot": ap_relay.stop()}
        codes = [onboard.stop() if onboard is not None else None, sim.stop()]
    print(counts)
    print("".join(sim.lines[-8:] + (onboard.lines[-8:] if onboard is not None else [])))
    assert codes == [0, 0], codes
    hover = (t_true >= s_hover) & (t_true <= s_end)
    err = np.linalg.norm(p_true[hover] - HOVER, axis=1)
    print(f"hover {s_end - s_hover:.1f} s (sim): true error max {err.max() * 1e3:.1f} mm, median "
          f"{np.median(err) * 1e3:.1f} mm; final height {-p_true[-1, 2]:.3f} m")
    assert s_end - s_hover > 10.0 and err.max() < 0.05
    assert len(ap_beats) >= 10 and all(b & MAV.MAV_MODE_FLAG_SAFETY_ARMED and c == 0 for b, c in ap_beats)
    assert abs(p_true[-1, 2] - p_true[0, 2]) < 0.05  # back on the ground
    for link in ("gcs", "autopilot"):
        c = counts[link]["counts"]
        assert c["up"]["lost"] > 0 and c["down"]["lost"] > 0, counts
    assert counts["gcs"]["counts"]["up"]["outage"] + counts["gcs"]["counts"]["down"]["outage"] > 0
