"""The real-time sim (sim/realtime.py): the deadline loop on a fake clock, a flight and the offboard-loss
failsafe over real UDP (pymavlink on the other end), type_mask setpoints, the arming command, the CLI."""
import os
import subprocess
import sys
import threading
import time
from functools import partial

os.environ["MAVLINK20"] = "1"

import numpy as np
import pytest
from pymavlink import mavutil

from bridge.attitude_link import (ATTITUDE_IGNORE, AttitudeSetpoint, decode, send_attitude_target,
                                  send_external_pose, send_rate_target)
from bridge.codec import MAV, MavEndpoint
from bridge.pipe import pipe_pair
from bridge.udp import UdpTransport
from control import so3
from control.params import GRAVITY, QuadrotorParams
from phonepilot.seeds import sensor_rng
from sim.autopilot import Autopilot, AutopilotOptions
from sim.autopilot_telemetry import AutopilotTelemetry
from sim.imu import ImuOptions
from sim.realtime import RealtimeError, RealtimeOptions, RealtimeSim
from sim.vehicle import FRAME_HALF_HEIGHT

mavutil.set_dialect("common")
P = QuadrotorParams()
E3 = np.array([0.0, 0.0, 1.0])


def hover_command(truth, p_d, yaw=0.0):
    """A test position controller on the truth: (q_wxyz, thrust_norm) to hold p_d (NED) [m]."""
    a_d = 2.5 * (p_d - truth.p_w) - 2.2 * truth.v_w
    a_d[:2] = np.clip(a_d[:2], -2.0, 2.0)
    F = P.mass * (GRAVITY * E3 - a_d)  # = T b3
    b3 = F / np.linalg.norm(F)
    b2 = np.cross(b3, [np.cos(yaw), np.sin(yaw), 0.0])
    b2 /= np.linalg.norm(b2)
    R_d = np.column_stack((np.cross(b2, b3), b2, b3))
    R = so3.quat_to_rot(truth.q_wxyz)
    thrust = float(F @ (R @ E3)) / P.thrust_max
    return so3.rot_to_quat(R_d), float(np.clip(thrust, 0.0, 0.9))


class FakeClock:
    """Time moves only when the sim sleeps (so the sim runs as fast as it can, deterministically paced), plus
    optional stalls: {step index: seconds} added once when the sim reaches that step. ``on_sleep(now)`` runs
    at each sleep (a test controller)."""

    def __init__(self, stalls=None):
        self.now = 100.0
        self.sim = None
        self.stalls = dict(stalls or {})
        self.on_sleep = None

    def clock(self):
        if self.sim is not None and self.sim.k in self.stalls:
            self.now += self.stalls.pop(self.sim.k)
        return self.now

    def sleep(self, s):
        self.now += s
        if self.on_sleep is not None:
            self.on_sleep(self.now)


def make_sim(fake=None, **over):
    opts = RealtimeOptions(mavlink_port=0, sensor_port=0, **{"camera": "none", **over})
    kw = {} if fake is None else {"clock": fake.clock, "sleep": fake.sleep}
    sim = RealtimeSim(opts, partial(sensor_rng, opts.seed), **kw)
    if fake is not None:
        fake.sim = sim
    return sim


def test_bad_options_are_rejected_by_name():
    for over, word in (({"room": "moon"}, "room"), ({"camera": "lidar"}, "camera"), ({"speed": 0.0}, "speed"),
                       ({"physics_hz": 1000, "phone_imu_hz": 300}, "phone_imu_hz")):
        with pytest.raises(RealtimeError, match=word):
            RealtimeOptions(**over).validate()


def test_deadline_loop_catches_up_small_delays_and_resyncs_after_big_ones():
    fake = FakeClock(stalls={300: 0.010, 600: 0.100})
    with make_sim(fake, speed=0.5) as sim:
        t0 = fake.now
        r = sim.run(1.0)
    assert r.sim_duration_s == pytest.approx(1.0) and r.stats.steps == 1000
    # at 0.5x a step is 2 ms of wall time: 10 ms late is 5 steps, caught up (at most 20 steps); 100 ms late is
    # about 50 steps: 20 run at once, the deadlines resync, one overrun, about 30 steps' worth given up
    assert r.stats.overruns == 1 and 27 <= r.stats.steps_lost <= 31
    assert fake.now - t0 == pytest.approx(0.002 * (999 + r.stats.steps_lost), abs=1e-6)  # step 999 at its deadline
    assert not r.crashed


def _fly_with_fake_clock(sim, fake, until_s, takeoff_s, stop_commands_s, mocap: bool, p_d=(0.3, -0.2, -1.5)):
    """The test controller runs inside the fake sleep, every 5 ms of sim time: poses (ATT_POS_MOCAP from the
    truth at 50 Hz, if mocap) from the start, hover setpoints over real UDP from takeoff_s to stop_commands_s."""
    link = MavEndpoint(UdpTransport(peer=sim.mavlink_address), 1, 191)
    state = {"next": 0.0}
    t_start = fake.now

    def controller(now):
        t = now - t_start
        if t < state["next"] or t >= stop_commands_s:
            link.poll()
            return
        state["next"] = t + 0.005
        tr = sim.truth()
        if mocap and int(round(t * 200)) % 4 == 0:
            send_external_pose(link, t, tr.q_wxyz, tr.p_w)
        if t >= takeoff_s:
            q, thrust = hover_command(tr, np.array(p_d))
            send_attitude_target(link, t, q, [0.0, 0.0, 0.0], thrust)
        else:
            if int(round(t * 200)) % 200 == 0:  # the sim learns our address (a valid message) before we arm it
                link.send(link.mav.heartbeat_encode(MAV.MAV_TYPE_ONBOARD_CONTROLLER, MAV.MAV_AUTOPILOT_INVALID,
                                                    0, 0, 0))

    fake.on_sleep = controller
    msgs = []
    orig = link.poll

    def poll():
        msgs.extend(orig())
        return []
    link.poll = poll
    result = sim.run(until_s)
    poll()
    link.transport.close()
    return result, msgs


def _touchdown_speed(history, t_after):
    """Largest downward speed [m/s] in the last 15 cm above the floor after t_after."""
    vz = [s.v_w[2] for s in history if s.t > t_after and -FRAME_HALF_HEIGHT - 0.15 < s.p_w[2]]
    return max(vz) if vz else float("nan")


@pytest.mark.parametrize("mocap", [True, False])
def test_offboard_loss_lands_slowly_and_disarms(mocap):
    """Hover, then no more setpoints: the failsafe descends, touches down at <= 0.5 m/s and disarms (HEARTBEAT
    armed bit off, STATUSTEXTs) without a crash. With the phone's poses (ATT_POS_MOCAP, from the pad on, as the
    onboard app sends them): from 1.5 m. Without any: from 0.6 m (the autopilot's level is then its
    accelerometer's on the pad, ~1.5 deg off, and it drifts sideways ~0.3 m/s^2 in the descent)."""
    fake = FakeClock()
    pad_s, alt = (10.0, 1.5) if mocap else (3.0, 0.6)
    t_loss = pad_s + 6.0
    with make_sim(fake) as sim:
        r, msgs = _fly_with_fake_clock(sim, fake, until_s=t_loss + 9.0, takeoff_s=pad_s, stop_commands_s=t_loss,
                                       mocap=mocap, p_d=(0.0, 0.0, -alt))
        hist = list(sim.truth_history)
        armed_at_end = sim.autopilot.armed
    assert not r.crashed, r.crash_reason
    z_at = {int(round(s.t * 1000)): s.p_w[2] for s in hist}
    assert z_at[int(t_loss * 1000) - 100] < -alt + 0.15  # hovering before the link loss
    assert hist[-1].p_w[2] > -FRAME_HALF_HEIGHT - 0.01  # on the floor at the end
    v_td = _touchdown_speed(hist, t_loss)
    assert 0.05 < v_td <= 0.5, v_td
    assert not armed_at_end
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    assert hb[0].base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED == 0  # before take-off
    assert any(m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED and m.custom_mode == 1 for m in hb)  # failsafe
    assert hb[-1].base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED == 0 and hb[-1].system_status == MAV.MAV_STATE_STANDBY
    texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
    assert any("landing" in x for x in texts) and any("landed, disarmed" in x for x in texts)
    kinds = {m.get_type() for m in msgs}
    assert {"ATTITUDE", "HIGHRES_IMU", "SYS_STATUS"} <= kinds


def test_realtime_flight_over_udp_with_pymavlink():
    """The sim on the wall clock in a thread; pymavlink sees the streams, flies it to a hover on the truth,
    ATTITUDE agrees with the truth, then goes silent: the failsafe lands and disarms."""
    sys.setswitchinterval(0.001)
    sim = make_sim(camera="landmarks")
    runner = threading.Thread(target=sim.run, daemon=True)
    runner.start()
    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sim.mavlink_address[1]}", source_system=1,
                                   source_component=191)
    try:
        c.mav.heartbeat_send(MAV.MAV_TYPE_ONBOARD_CONTROLLER, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        seen = set()
        deadline = time.monotonic() + 5.0
        while not {"HEARTBEAT", "ATTITUDE", "HIGHRES_IMU"} <= seen and time.monotonic() < deadline:
            m = c.recv_match(blocking=True, timeout=0.2)
            if m is not None:
                seen.add(m.get_type())
        assert {"HEARTBEAT", "ATTITUDE", "HIGHRES_IMU"} <= seen
        t0 = time.monotonic()
        attitudes, next_pose = [], 0.0
        while time.monotonic() - t0 < 5.0:  # ~100 Hz setpoints, 50 Hz poses
            tr = sim.truth()
            q, thrust = hover_command(tr, np.array([0.0, 0.0, -1.0]))
            c.mav.set_attitude_target_send(int(tr.t * 1000), 1, 1, 0, [float(x) for x in q], 0.0, 0.0, 0.0, thrust)
            if tr.t >= next_pose:
                c.mav.att_pos_mocap_send(int(tr.t * 1e6), [float(x) for x in tr.q_wxyz], *map(float, tr.p_w))
                next_pose = tr.t + 0.02
            while (m := c.recv_match(blocking=False)) is not None:
                if m.get_type() == "ATTITUDE":
                    attitudes.append((m.time_boot_ms, m.roll, m.pitch))
            time.sleep(0.01)
        truth_at = {int(round(s.t * 1000)): s for s in list(sim.truth_history)}
        att_err = []
        for ms, roll, pitch in attitudes:
            s = truth_at.get(ms)
            if s is not None and ms > 1000:
                r_t, p_t, _ = so3.euler_zyx(so3.quat_to_rot(s.q_wxyz))
                att_err.append(max(abs(r_t - roll), abs(p_t - pitch)))
        hovering = sim.truth()
        assert hovering.p_w[2] < -0.6, hovering.p_w  # lifted off toward the 1 m hover
        assert len(att_err) > 20 and np.degrees(np.median(att_err)) < 2.0
        t_loss = hovering.t
        deadline = time.monotonic() + 12.0  # silence: wait for the disarm
        disarmed = False
        while time.monotonic() < deadline and not disarmed:
            m = c.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            disarmed = m is not None and m.get_srcComponent() == 1 and sim.t > t_loss + 1.0 and \
                not m.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED
        assert disarmed and not sim.crashed, sim.crash_reason
        assert _touchdown_speed(list(sim.truth_history), t_loss) <= 0.5
    finally:
        sim.stop()
        runner.join(timeout=5.0)
        c.close()
        sim.close()
        sys.setswitchinterval(0.005)


def test_type_mask_attitude_ignored_is_a_body_rate_setpoint():
    a, b = pipe_pair()
    tx, rx = MavEndpoint(a, 1, 191), MavEndpoint(b, 1, 1)
    send_rate_target(tx, 1.0, [0.5, -0.2, 0.1], 0.4)
    tx.send(tx.mav.set_attitude_target_encode(1010, 1, 1, ATTITUDE_IGNORE, [0.0, 0.0, 0.0, 0.0], 0.3, 0, 0, 0.4))
    tx.send(tx.mav.set_attitude_target_encode(1020, 1, 1, 1 | 2 | 4, [1, 0, 0, 0], 0.3, 0.3, 0.3, 0.4))
    tx.send(tx.mav.set_attitude_target_encode(1030, 1, 1, 64, [1, 0, 0, 0], 0, 0, 0, 0.4))  # thrust ignored
    sp = [decode(m) for m in rx.poll()]
    assert isinstance(sp[0], AttitudeSetpoint) and not sp[0].use_attitude
    assert np.allclose(sp[0].omega_c, [0.5, -0.2, 0.1], atol=1e-6)
    assert not sp[1].use_attitude  # a zero quaternion is fine when the attitude is ignored
    assert sp[2].use_attitude and np.allclose(sp[2].omega_c, 0.0)  # rates ignored: zero
    assert sp[3] is None


def test_rate_setpoint_flies_the_rate_loop_alone():
    """A body-rate setpoint: roll moment toward the commanded rate whatever the attitude; none once there."""
    a, b = pipe_pair()
    ap = Autopilot(P, b, np.random.default_rng(0), AutopilotOptions(imu=ImuOptions.ideal(500.0),
                                                                    motor_lag_compensation=False))
    tx = MavEndpoint(a, 1, 191)
    f_b = np.array([0.0, 0.0, -GRAVITY])
    send_rate_target(tx, 0.002, [0.5, 0.0, 0.0], 0.5)
    f = ap.step(0.002, f_b, np.zeros(3))
    assert f[3] - f[1] > 0.05  # M1 = d (f4 - f2) > 0: rolling up to 0.5 rad/s
    for k in range(2, 40):  # already rolling at 0.5 rad/s: the rate loop has nothing to do
        send_rate_target(tx, 0.002 * k, [0.5, 0.0, 0.0], 0.5)
        f = ap.step(0.002 * k, f_b, np.array([0.5, 0.0, 0.0]))
    assert abs(f[3] - f[1]) < 0.02 and sum(f) == pytest.approx(0.5 * P.thrust_max, rel=0.05)


def test_arm_disarm_command_is_acknowledged():
    a, b = pipe_pair()
    ap = Autopilot(P, b, np.random.default_rng(0), AutopilotOptions(imu=ImuOptions.ideal(500.0)))
    tel = AutopilotTelemetry(ap)
    gcs = MavEndpoint(a, 1, 191)
    f_b = np.array([0.0, 0.0, -GRAVITY])

    def command(t, arm, force=0.0):
        gcs.send(gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, arm, force, 0, 0, 0, 0, 0))
        ap.step(t, f_b, np.zeros(3))
        tel.step(t)
        return [m.result for m in gcs.poll() if m.get_type() == "COMMAND_ACK"]

    assert command(0.0, 1.0) == [MAV.MAV_RESULT_DENIED] and not ap.armed  # no setpoints: no offboard arming
    send_attitude_target(gcs, 0.01, [1, 0, 0, 0], [0, 0, 0], 0.0)
    assert command(0.01, 1.0) == [MAV.MAV_RESULT_ACCEPTED] and ap.armed
    send_attitude_target(gcs, 0.02, [1, 0, 0, 0], [0, 0, 0], 0.5)
    assert command(0.02, 0.0) == [MAV.MAV_RESULT_DENIED] and ap.armed  # flying: not without force
    assert command(0.03, 0.0, 21196.0) == [MAV.MAV_RESULT_ACCEPTED] and not ap.armed
    gcs.send(gcs.mav.command_long_encode(1, 1, MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 1.0))
    ap.step(0.04, f_b, np.zeros(3))
    assert [m.result for m in gcs.poll() if m.get_type() == "COMMAND_ACK"] == [MAV.MAV_RESULT_UNSUPPORTED]


def test_crash_stops_the_run_and_reports_it():
    fake = FakeClock()
    with make_sim(fake) as sim:
        sim.vehicle.reset([0.0, 0.0, -1.0], so3.exp(np.array([2.5, 0.0, 0.0])))  # upside down, 1 m up
        sim._state = sim.vehicle.state
        r = sim.run(5.0)
    assert r.crashed and "t = " in r.crash_reason and r.sim_duration_s < 2.0


def test_cli_runs_for_a_duration_and_writes_the_truth(tmp_path):
    from phonepilot import sim_cli
    from sim import realtime, sensor_link
    assert sim_cli.REALTIME_ROOMS == realtime.REALTIME_ROOMS and sim_cli.CAMERA_KINDS == realtime.CAMERA_KINDS
    assert (sim_cli.DEFAULT_MAVLINK_PORT, sim_cli.DEFAULT_SENSOR_PORT) == (realtime.DEFAULT_MAVLINK_PORT,
                                                                         sensor_link.DEFAULT_SENSOR_PORT)
    truth, tlog = tmp_path / "truth.txt", tmp_path / "sim.tlog"
    out = subprocess.run([sys.executable, "-m", "phonepilot", "sim", "--duration", "1", "--camera", "none",
                          "--mavlink-port", "0", "--sensor-port", "0", "--truth", str(truth), "--tlog", str(tlog)],
                         capture_output=True, text=True, timeout=60, cwd=os.path.dirname(os.path.dirname(__file__)))
    assert out.returncode == 0, out.stderr
    assert "MAVLink udp:127.0.0.1:" in out.stdout and "sensors tcp:127.0.0.1:" in out.stdout
    rows = np.loadtxt(truth)
    assert rows.shape == (200, 11) and np.allclose(np.diff(rows[:, 0]), 0.005)  # 200 Hz, t = 0 .. 0.995 s
    assert np.allclose(rows[:, 3], -FRAME_HALF_HEIGHT, atol=0.01)  # on the pad, not armed
    assert tlog.stat().st_size > 0
