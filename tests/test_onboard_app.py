"""The onboard app (phonepilot/onboard/app.py) in this process against a stand-in sim (a SensorServer sending a
resting IMU, the simulated autopilot on real UDP) with stand-in VIO backends, driven by a ground station over
UDP: PP_ESTIMATOR reports the estimator, switches it on the ground (a new backend; arming refused until it is
up), refuses changes while armed or switching, reverts when the new backend fails; both links signed, forged
autopilot messages dropped and counted in the app's summary (from another address: never decoded; unsigned, a
faked autopilot HEARTBEAT does not let it arm); a wrong autopilot key means no arming."""
import os
import threading
import time

os.environ["MAVLINK20"] = "1"

import numpy as np
import pytest

from bridge.codec import MAV, MavEndpoint
from bridge.params import ParamType, decode_wire, encode_wire
from bridge.signing import MessageSigner, SigningOptions, key_from_passphrase
from bridge.udp import UdpTransport
from control.params import GRAVITY, QuadrotorParams
from phonepilot.experiments import GROUND_Z
from phonepilot.onboard.app import OnboardApp, OnboardOptions
from phonepilot.onboard.backend import BackendError
from sim.autopilot import Autopilot, AutopilotOptions
from sim.autopilot_telemetry import AutopilotTelemetry
from sim.camera import CameraModel
from sim.imu import ImuOptions
from sim.sensor_link import SensorServer

KEY = key_from_passphrase("phonepilot onboard app test")
WRONG = key_from_passphrase("not this vehicle's")
ARM = MAV.MAV_CMD_COMPONENT_ARM_DISARM


class StandInSim:
    """A resting phone IMU at 200 Hz on a sensor link and the simulated autopilot (signed with ``key``, None:
    unsigned) on UDP, stepped on the wall clock by a thread (10 ms ticks)."""

    def __init__(self, key):
        m = CameraModel()
        hello = {"version": 1, "speed": 1.0, "imu_rate_hz": 200.0, "room": "grasp_lab", "seed": 0, "camera": {
            "kind": "landmarks", "rate_hz": m.rate_hz, "latency_s": m.latency_s, "width": m.width,
            "height": m.height, "hfov_deg": m.hfov_deg, "k1": m.k1, "k2": m.k2, "p1": m.p1, "p2": m.p2,
            "p_bc": list(m.p_bc)}}
        self.t = 0.0
        self.sensors = SensorServer("127.0.0.1", 0, hello=hello, sim_time=lambda: self.t)
        self.udp = UdpTransport(bind=("127.0.0.1", 0))
        self.autopilot = Autopilot(QuadrotorParams(), self.udp, np.random.default_rng(0),
                                   AutopilotOptions(imu=ImuOptions.ideal(500.0)),
                                   signing=None if key is None else MessageSigner(key, SigningOptions(link_id=0)))
        self.telemetry = AutopilotTelemetry(self.autopilot)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        f_b, zero = np.array([0.0, 0.0, -GRAVITY]), np.zeros(3)
        next_tick = time.monotonic()
        while not self._stop.is_set():
            for _ in range(2):
                self.sensors.publish_imu(self.t, f_b, zero)
                for _ in range(5):
                    self.autopilot.step(self.t, f_b, zero)
                    self.telemetry.step(self.t)
                    self.t += 0.001
            self.sensors.pump()
            next_tick += 0.01
            time.sleep(max(0.0, next_tick - time.monotonic()))

    def close(self):
        self._stop.set()
        self._thread.join(5.0)
        self.sensors.close()
        self.udp.close()


class FakeBackend:
    """The VioBackend surface the app uses; no process, no estimates."""

    def __init__(self, estimator, initial):
        self.estimator, self.initial = estimator, initial
        self.closed = False
        self.error = ""
        self.frames_dropped = 0
        self._stats = False

    alive = property(lambda self: not self.closed)

    def send_imu(self, samples):
        pass

    def send_frame(self, record):
        return True

    def start(self, t):
        pass

    def set_failsafe(self, options):
        pass

    def request_stats(self):
        self._stats = True

    def poll(self):
        out = [("stats", {"frames": 0})] if self._stats else []
        self._stats = False
        return out

    def close(self):
        self.closed = True


class App(OnboardApp):
    """The app with FakeBackends; a backend after the first one takes ``start_delay_s`` to come up, and fails
    with ``fail_next``."""

    def __init__(self, *a, **kw):
        self.backends: list[FakeBackend] = []
        self.start_delay_s = 0.5
        self.fail_next = False
        super().__init__(*a, **kw)

    def _make_backend(self, estimator, initial):
        if self.backends:
            time.sleep(self.start_delay_s)
        if self.fail_next:
            self.fail_next = False
            raise BackendError("the VIO backend did not start")
        self.backends.append(FakeBackend(estimator, initial))
        return self.backends[-1]


class Gcs:
    def __init__(self, port, key):
        self.ep = MavEndpoint(UdpTransport(peer=("127.0.0.1", port)), 255, 190,
                              signing=None if key is None else MessageSigner(key, SigningOptions(link_id=3)))
        self.texts: list[str] = []
        self._hb = 0.0
        self._inbox: list = []  # received, not yet looked at (a wait returns at its match)

    def wait(self, kind, cond=lambda m: True, timeout=5.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if time.monotonic() > self._hb:
                self.ep.send(self.ep.mav.heartbeat_encode(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, 0))
                self._hb = time.monotonic() + 0.5
            for m in self.ep.poll():
                if m.get_type() == "STATUSTEXT":
                    self.texts.append(m.text)
                self._inbox.append(m)
            while self._inbox:
                m = self._inbox.pop(0)
                if m.get_type() == kind and cond(m):
                    return m
            time.sleep(0.005)
        raise AssertionError(f"no {kind} within {timeout} s; texts {self.texts[-6:]}")

    def text(self, part, timeout=5.0):
        if not any(part in t for t in self.texts):
            self.wait("STATUSTEXT", lambda m: part in m.text, timeout)

    def estimator_value(self, cond=lambda v: True):
        m = self.wait("PARAM_VALUE", lambda m: m.param_id == "PP_ESTIMATOR"
                      and cond(decode_wire(ParamType.INT32, m.param_value)))
        return decode_wire(ParamType.INT32, m.param_value)

    def set_estimator(self, value):
        self.ep.send(self.ep.mav.param_set_encode(1, 1, b"PP_ESTIMATOR", encode_wire(ParamType.INT32, value),
                                                  MAV.MAV_PARAM_TYPE_INT32))

    def command(self, cmd, *p):
        p = list(p) + [0.0] * (7 - len(p))
        self.ep.send(self.ep.mav.command_long_encode(1, 1, cmd, 0, *p))
        return self.wait("COMMAND_ACK", lambda m: m.command == cmd).result

    def arm_when_ready(self, timeout=5.0):
        deadline = time.monotonic() + timeout
        while self.command(ARM, 1) != MAV.MAV_RESULT_ACCEPTED:
            assert time.monotonic() < deadline, self.texts[-6:]
            time.sleep(0.1)


def _start(sim_key, app_key):
    sim = StandInSim(sim_key)
    opts = OnboardOptions(sensor_port=sim.sensors.address[1], autopilot_port=sim.udp.address[1], gcs_port=0,
                          estimator="ekf", imu_calibration="none", connect_timeout_s=5.0)
    try:
        app = App(opts, MessageSigner(app_key), MessageSigner(app_key, SigningOptions(link_id=1)))
    except BaseException:
        sim.close()
        raise
    result = {}
    runner = threading.Thread(target=lambda: result.update(app.run()), daemon=True)
    runner.start()
    return sim, app, runner, result


def _stop(sim, app, runner, gcs):
    app.stop()
    runner.join(10.0)
    app.close()
    sim.close()
    gcs.ep.transport.close()


def test_pp_estimator_switches_on_the_ground_refuses_when_armed_and_reverts_a_failed_start():
    sim, app, runner, result = _start(KEY, KEY)
    gcs = Gcs(app.gcs_address[1], KEY)
    try:
        gcs.ep.send(gcs.ep.mav.param_request_read_encode(1, 1, b"PP_ESTIMATOR", -1))
        assert gcs.estimator_value() == 1  # --estimator ekf
        assert [b.estimator for b in app.backends] == ["ekf"]
        gcs.arm_when_ready()
        gcs.set_estimator(0)  # armed: refused, the old value reported
        assert gcs.estimator_value() == 1
        gcs.text("PP_ESTIMATOR: land and disarm")
        assert gcs.command(ARM, 0) == MAV.MAV_RESULT_ACCEPTED

        gcs.set_estimator(0)  # disarmed on the ground: the smoother starts
        assert gcs.estimator_value() == 0
        gcs.text("estimator: starting smoother")
        assert gcs.command(ARM, 1) == MAV.MAV_RESULT_DENIED  # not before the new backend is up
        gcs.set_estimator(1)  # nor a second switch
        assert gcs.estimator_value(lambda v: v == 0) == 0
        gcs.text("still starting")
        gcs.text("estimator smoother running")
        assert [b.estimator for b in app.backends] == ["ekf", "smoother"]
        assert app.backends[1].initial.p_w[2] == pytest.approx(GROUND_Z)  # from the floor
        deadline = time.monotonic() + 3.0
        while not app.backends[0].closed:  # the old one is closed (by a thread)
            assert time.monotonic() < deadline
            time.sleep(0.02)
        gcs.arm_when_ready()  # once the new backend has 1 s of IMU
        assert gcs.command(ARM, 0) == MAV.MAV_RESULT_ACCEPTED

        app.fail_next = True  # a backend that cannot start: the smoother stays, the value goes back
        gcs.set_estimator(1)
        assert gcs.estimator_value(lambda v: v == 1) == 1
        assert gcs.estimator_value(lambda v: v == 0) == 0
        gcs.text("estimator ekf failed to start, smoother kept")
        assert app.estimator == "smoother" and app.params.get("PP_ESTIMATOR") == 0 and len(app.backends) == 2

        to_phone = ("127.0.0.1", app.ap_transport.address[1])  # forged autopilot messages to the phone
        forger = MavEndpoint(UdpTransport(peer=to_phone), 1, 1)
        wrong = MavEndpoint(UdpTransport(peer=to_phone), 1, 1, signing=MessageSigner(WRONG))
        forger.send(forger.mav.statustext_encode(2, b"forged failsafe"))
        forger.send(forger.mav.statustext_encode(2, b"forged again"))
        wrong.send(wrong.mav.statustext_encode(2, b"forged with a key"))
        time.sleep(0.3)
        forger.transport.close()
        wrong.transport.close()
    finally:
        _stop(sim, app, runner, gcs)
    assert not any("forged" in t for t in app.status_log + gcs.texts)
    ap, gl = result["autopilot_link"], result["gcs_link"]
    assert result["autopilot_foreign"] == 3  # from another address than the autopilot's: never decoded
    assert (ap["unsigned"], ap["bad_signature"], ap["replayed"]) == (0, 0, 0) and ap["accepted_signed"] > 50
    assert ap["key"] == gl["key"] == KEY.fingerprint and gl["accepted_signed"] > 5
    assert result["estimator"] == "smoother" and result["estimator_switches"] == 1
    assert all(b.closed for b in app.backends)


@pytest.mark.parametrize("sim_key", [WRONG, None], ids=["another key", "unsigned"])
def test_autopilot_with_another_key_or_none_no_arming(sim_key):
    """The phone signs; the autopilot checks another key (it drops every setpoint, so it never takes the phone
    as a client and sends it nothing) or signs nothing (the phone drops all but its HEARTBEATs): arming is
    refused, saying why."""
    sim, app, runner, result = _start(sim_key, KEY)
    gcs = Gcs(app.gcs_address[1], KEY)
    try:
        time.sleep(1.5)  # the backend's 1 s of IMU
        assert gcs.command(ARM, 1) == MAV.MAV_RESULT_DENIED
        gcs.text("no messages from the autopilot")
        if sim_key is not None:
            assert sim.autopilot.endpoint.signing.bad_signature > 100 and sim.autopilot.endpoint.received == 0
    finally:
        _stop(sim, app, runner, gcs)
    ap = result["autopilot_link"]
    assert ap["accepted_signed"] == 0
    if sim_key is None:
        assert ap["unsigned"] > 50 and ap["accepted_unsigned"] >= 1  # telemetry dropped, heartbeats let through


@pytest.mark.parametrize("peer_only", [True, False])
def test_unsigned_link_a_faked_autopilot_heartbeat_from_elsewhere_does_not_allow_arming(peer_only):
    """Unsigned links, an autopilot that never answers, and somebody else sending the phone's autopilot port
    HEARTBEATs and a STATUSTEXT as system 1 component 1: with the default autopilot_peer_only they are dropped as
    foreign and arming is refused (no autopilot); without it they pass for the autopilot (the risk it closes)."""
    sim = StandInSim(None)
    silent = UdpTransport(bind=("127.0.0.1", 0))  # where the phone thinks the autopilot is
    opts = OnboardOptions(sensor_port=sim.sensors.address[1], autopilot_port=silent.address[1], gcs_port=0,
                          estimator="ekf", imu_calibration="none", connect_timeout_s=5.0,
                          autopilot_peer_only=peer_only)
    try:
        app = App(opts, None, None)
    except BaseException:
        sim.close()
        silent.close()
        raise
    result = {}
    runner = threading.Thread(target=lambda: result.update(app.run()), daemon=True)
    runner.start()
    gcs = Gcs(app.gcs_address[1], None)
    deadline = time.monotonic() + 3.0
    while app.ap_transport.address[1] == 0:  # the phone's port is ephemeral: it exists once the phone has sent
        assert time.monotonic() < deadline, "the phone sent nothing to the autopilot"
        time.sleep(0.02)
    forger = MavEndpoint(UdpTransport(peer=("127.0.0.1", app.ap_transport.address[1])), 1, 1)
    try:
        forger.send(forger.mav.statustext_encode(2, b"forged text"))
        deadline = time.monotonic() + 1.6  # the backend's 1 s of IMU
        while time.monotonic() < deadline:
            forger.send(forger.mav.heartbeat_encode(MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_PX4, 0, 0, 0))
            time.sleep(0.05)
        forger.send(forger.mav.heartbeat_encode(MAV.MAV_TYPE_QUADROTOR, MAV.MAV_AUTOPILOT_PX4, 0, 0, 0))
        arm = gcs.command(ARM, 1)
    finally:
        forger.transport.close()
        _stop(sim, app, runner, gcs)
        silent.close()
    if peer_only:
        assert arm == MAV.MAV_RESULT_DENIED and any("no messages from the autopilot" in t for t in gcs.texts)
        assert result["autopilot_foreign"] >= 30 and not any("forged" in t for t in app.status_log)
    else:
        assert arm == MAV.MAV_RESULT_ACCEPTED and "autopilot: forged text" in app.status_log
        assert result["autopilot_foreign"] == 0


def test_param_guard_refuses_before_the_value_changes_and_announce_reports_it():
    from bridge.params import ParamError, ParamService, ParamSpec, ParamTable
    from bridge.pipe import pipe_pair
    changes = []

    def guard(name, value):
        if value > 1:
            raise ParamError(f"{name}: not now")
    table = ParamTable([ParamSpec("PP_X", ParamType.INT32, 0, 0, 5)])
    table.on_change("PP_X", lambda n, v: changes.append(v), guard=guard)
    assert table.set("PP_X", 1) == 1 and changes == [1]
    with pytest.raises(ParamError, match="not now"):
        table.set("PP_X", 2)
    assert table.get("PP_X") == 1 and changes == [1]
    assert table.set("PP_X", 3, callbacks=False) == 3 and changes == [1]  # the vehicle's own change
    service = ParamService(table, MavEndpoint(pipe_pair()[0], 1, 1).mav)
    service.announce("PP_X")
    (m,) = service.pending()
    assert m.param_id == "PP_X" and decode_wire(ParamType.INT32, m.param_value) == 3
