"""``phonepilot onboard``: the phone app as a process. It reads the phone's sensors from the sim (sim/sensor_link.py),
estimates (the VIO backend in its own process, phonepilot/onboard/backend.py), propagates (the preintegration
front, estimator/front.py, at every IMU sample), controls (the SE(3) position loop, phonepilot/phone.py Phone:
SET_ATTITUDE_TARGET at 200 Hz and ATT_POS_MOCAP at 50 Hz to the autopilot over UDP), plans (minimum-snap
missions, phonepilot/onboard/plans.py, on a thread of its own: phonepilot/onboard/planner_thread.py) and serves
ground stations (bridge/gcs_server.py on UDP, default 127.0.0.1:14550) as the vehicle of
phonepilot/onboard/vehicle.py.

Loop (main thread): wait up to 10 ms for sensor data; IMU samples go to the front and, batched, to the backend;
camera records to the backend (after the first take-off; at most ``max_frames_in_flight`` unprocessed); the
backend's estimates re-anchor the front; one control step per loop at the newest IMU sample (200 Hz: the IMU
paces the loop; samples that arrive together are integrated and count as missed control periods, except the
backlog queued while the app started, ``startup_backlog``); the GCS server steps every loop; the autopilot's
messages are drained (its STATUSTEXTs forwarded to the GCS).

Parameters served beyond bridge/gcs_server.py default_params (live, range checked): position gains PP_KX_XY,
PP_KX_Z [N/m], PP_KV_XY, PP_KV_Z [N s/m], PP_MAX_TILT [deg]; failsafe PP_FS_BLIND [s], PP_FS_SIGMA [m],
PP_FS_SPEED [m/s], PP_FS_HOLD [s]. MPC_XY_CRUISE is the missions' peak speed, MPC_LAND_SPEED the landing's.
PP_ESTIMATOR (0 smoother, 1 EKF) is the estimator running, from ``estimator`` at the start. Setting it disarmed on
the ground starts a VIO backend with the other estimator (in a thread: a backend takes seconds to start, the loop
keeps its rate), from the current position on the floor; the new one takes over once it is up (STATUSTEXT
"estimator ... running"), and arming is refused until then; a backend that fails to start leaves the old one, and
the parameter goes back (announced). Setting it while armed or in the air, or during a switch, is refused: the
old value is kept and reported (PARAM_VALUE and a STATUSTEXT, as for an out-of-range value).

Signing (bridge/signing.py): ``signer`` signs the GCS link, ``autopilot_signer`` the autopilot link (the phone
signs its setpoints and poses and checks the autopilot's replies: unsigned ones other than HEARTBEAT and
RADIO_STATUS, wrong-key and replayed ones are dropped and counted, in the summary's ``autopilot_link``). The
command line gives both links one key (the vehicle's) unless --autopilot-key-file names another for the
autopilot link.
"""
from __future__ import annotations

import json
import math
import signal
import socket
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from bridge.attitude_link import AUTOPILOT_COMPONENT, AUTOPILOT_SYSTEM
from bridge.gcs_server import GcsOptions, GcsServer, default_params
from bridge.params import ParamError, ParamSpec, ParamTable, ParamType
from bridge.udp import UdpTransport
from control import so3
from control.params import QuadrotorParams
from control.se3 import PositionController, PositionGains
from estimator.front import FrontError, PreintegrationFront
from estimator.types import ImuSample, NavEstimate
from phonepilot.experiments import GROUND_Z
from phonepilot.failsafe import FailsafeOptions
from phonepilot.onboard.backend import BackendConfig, BackendError, VioBackend
from phonepilot.onboard.planner_thread import ThreadPlanner
from phonepilot.onboard.vehicle import OnboardVehicle
from phonepilot.phone import Phone, StateEstimate
from sim.sensor_link import ClockRecord, FeatureRecord, ImageRecord, ImuRecord, SensorClient

from phonepilot.onboard.cli import DEFAULT_GCS_PORT


class OnboardError(ValueError):
    """Bad onboard options, or a sim that cannot be reached (says which)."""


ESTIMATOR_VALUES = ("smoother", "ekf")
"""PP_ESTIMATOR's values: the estimator at each index."""
AUTOPILOT_SILENT_S = 2.0
"""Nothing accepted from the autopilot for this long: the link is down (no arming) [s]."""


@dataclass(frozen=True)
class OnboardOptions:
    """Options of the onboard app (defaults in brackets)."""

    sensor_host: str = "127.0.0.1"
    sensor_port: int = 14590
    """The sim's sensor link (TCP) [14590]."""
    autopilot_host: str = "127.0.0.1"
    autopilot_port: int = 14580
    """The sim's autopilot (MAVLink UDP) [14580]."""
    autopilot_peer_only: bool = True
    """Read the autopilot link only from the autopilot's address: datagrams from any other sender to the phone's
    (ephemeral) port are dropped and counted (``autopilot_foreign``), so that on an unsigned link nobody else can
    fake the autopilot's HEARTBEAT (arming needs a live autopilot) or its STATUSTEXT [True; False for an autopilot
    that answers from another address than the one it is sent to]."""
    gcs_host: str = "127.0.0.1"
    gcs_port: int = DEFAULT_GCS_PORT
    """UDP port ground stations connect to (0: any free port, see ``gcs_address``) [14550]."""
    gcs_peer: tuple[str, int] | None = None
    """Also send to this fixed ground station (one that listens, udpin) [None]."""
    estimator: str = "smoother"
    """smoother or ekf [smoother]."""
    room: str | None = None
    """The room (its flight box is the geofence) [None: the sim's HELLO says]."""
    pad_xy: tuple[float, float] = (0.0, 0.0)
    """Where the vehicle stands (NED x, y) [m] [(0, 0)]."""
    yaw0: float = 0.0
    """Its heading on the pad [rad] [0]."""
    imu_calibration: str = "sim"
    """sim (the simulator's calibration for the HELLO's seed), none, or an imu_calibration.json [sim]."""
    max_frames_in_flight: int = 4
    """Camera frames at the backend not yet processed beyond which new ones are dropped [4; rendered images: at
    most 2, so that the pipe's buffer (about 200 kB) never fills and blocks the loop]."""
    connect_timeout_s: float = 30.0
    """How long to wait for the sim's sensor link and HELLO [s] [30]."""
    tlog_path: str | None = None
    """Write a .tlog of the GCS link [None]."""
    rerun: str | None = None
    """Live view of the VIO backend (phonepilot/onboard/live_view.py): an .rrd path or a rerun viewer URL
    (rerun+http://HOST:PORT/proxy) [None: off]."""
    record_timing: bool = False
    """Keep every control period (benchmarks) [False: the last 100 000]."""


def _onboard_params(gains: PositionGains, fs: FailsafeOptions) -> list[ParamSpec]:
    R = ParamType.REAL32
    kx, kv = gains.k_x, gains.k_v
    return [
        ParamSpec("PP_KX_XY", R, kx[0], 0.2 * kx[0], 3.0 * kx[0], "position gain, horizontal", "N/m"),
        ParamSpec("PP_KX_Z", R, kx[2], 0.2 * kx[2], 3.0 * kx[2], "position gain, vertical", "N/m"),
        ParamSpec("PP_KV_XY", R, kv[0], 0.2 * kv[0], 3.0 * kv[0], "velocity gain, horizontal", "N s/m"),
        ParamSpec("PP_KV_Z", R, kv[2], 0.2 * kv[2], 3.0 * kv[2], "velocity gain, vertical", "N s/m"),
        ParamSpec("PP_MAX_TILT", R, round(math.degrees(gains.max_tilt), 3), 10.0, 45.0, "commanded tilt bound",
                  "deg"),
        ParamSpec("PP_FS_BLIND", R, fs.max_blind_s, 0.5, 5.0, "failsafe: longest time without a seeing keyframe",
                  "s"),
        ParamSpec("PP_FS_SIGMA", R, fs.max_position_sigma_m, 0.05, 1.0, "failsafe: largest position sigma", "m"),
        ParamSpec("PP_FS_SPEED", R, fs.max_speed_mps, 1.0, 15.0, "failsafe: largest believable speed", "m/s"),
        ParamSpec("PP_FS_HOLD", R, fs.hold_s, 0.0, 10.0, "failsafe: hover before landing", "s"),
    ]


class BackendSwitch:
    """A new VIO backend being started in a thread by ``make()`` (VioBackend's constructor waits seconds for its
    child). ``done`` once it is up (``backend``) or failed (``error``); ``cancel`` closes whatever it made."""

    def __init__(self, estimator: str, initial: NavEstimate, make):
        self.estimator, self.initial = estimator, initial
        self.backend: VioBackend | None = None
        self.error = ""
        self._lock = threading.Lock()
        self._cancelled = False
        self._thread = threading.Thread(target=self._run, args=(make,), name="phonepilot-vio-switch", daemon=True)
        self._thread.start()

    def _run(self, make) -> None:
        try:
            backend = make()
        except Exception as e:  # noqa: BLE001 - reported to the loop, which keeps the old backend
            self.error = f"{type(e).__name__}: {e}"[:150]
            return
        with self._lock:
            if not self._cancelled:
                self.backend = backend
                return
        backend.close()

    @property
    def done(self) -> bool:
        return not self._thread.is_alive()

    def cancel(self, timeout_s: float = 10.0) -> None:
        """Close the new backend (now, or when it comes up); wait up to timeout_s for the thread."""
        with self._lock:
            self._cancelled = True
            backend, self.backend = self.backend, None
        if backend is not None:
            backend.close()
        self._thread.join(timeout_s)


def _connect(host: str, port: int, timeout_s: float) -> SensorClient:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return SensorClient(host, port, connect_timeout_s=2.0)
        except OSError as e:
            if time.monotonic() > deadline:
                raise OnboardError(f"cannot reach the sim's sensor link tcp:{host}:{port} ({e})") from None
            time.sleep(0.2)


def _percentiles(v, scale: float = 1.0) -> dict:
    if not len(v):
        return {"p50": None, "p99": None, "max": None}
    a = np.asarray(v, float) * scale
    return {"p50": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(np.max(a))}


class OnboardApp:
    """Build with options (connects to the sim, starts the backend, binds the GCS port); :meth:`run` blocks
    until :meth:`stop`; :meth:`close`. ``signer`` / ``autopilot_signer``: bridge.signing.MessageSigner for the
    GCS link / the autopilot link (None: unsigned; one signer per link)."""

    def __init__(self, options: OnboardOptions = OnboardOptions(), signer=None, autopilot_signer=None):
        self.options = o = options
        self._stop = False
        self._backends_made = 0  # live-view files: one per backend (an estimator switch starts a second one)
        self.backend = self.sensors = self.gcs_transport = self.ap_transport = self.tlog = None
        self._switch: BackendSwitch | None = None
        self._retired: list[threading.Thread] = []
        if signer is not None and signer is autopilot_signer:
            raise OnboardError("the GCS link and the autopilot link need a MessageSigner each (the same key is fine)")
        try:
            self._build(signer, autopilot_signer)
        except BaseException:
            self.close()
            raise

    def _build(self, signer, autopilot_signer) -> None:
        from sim.camera import CameraModel
        from sim.world import ROOMS, flight_box
        o = self.options
        if o.estimator not in ESTIMATOR_VALUES:
            raise OnboardError(f"estimator {o.estimator!r}: one of {', '.join(ESTIMATOR_VALUES)}")
        self.sensors = _connect(o.sensor_host, o.sensor_port, o.connect_timeout_s)
        deadline = time.monotonic() + o.connect_timeout_s
        self._early: list = []
        while self.sensors.hello is None:
            if time.monotonic() > deadline or self.sensors.closed:
                raise OnboardError("the sim's sensor link sent no HELLO")
            self._early += [r for r in self.sensors.poll(0.1) if isinstance(r, ImuRecord)]
        info = self.sensors.hello.info
        self.hello = info
        cam = info.get("camera")
        if not cam:
            raise OnboardError("the sim has no camera (run it with --camera landmarks or render)")
        model = CameraModel(width=int(cam["width"]), height=int(cam["height"]), hfov_deg=float(cam["hfov_deg"]),
                            k1=cam["k1"], k2=cam["k2"], p1=cam["p1"], p2=cam["p2"], p_bc=tuple(cam["p_bc"]),
                            rate_hz=float(cam["rate_hz"]), latency_s=float(cam["latency_s"]))
        room = o.room or info.get("room", "grasp_lab")
        if room not in ROOMS:
            raise OnboardError(f"room {room!r}: one of {', '.join(ROOMS)}")
        fence_lo, fence_hi = flight_box(room)
        self.room = room
        self.imu_rate_hz = float(info.get("imu_rate_hz", 200.0))
        if o.imu_calibration == "sim":
            from phonepilot.fly import sim_imu_calibration
            self.calibration = sim_imu_calibration(int(info.get("seed", 0)), int(round(self.imu_rate_hz)))
        elif o.imu_calibration in ("none", ""):
            self.calibration = None
        else:
            from estimator.imu_calibration import ImuCalibration
            self.calibration = ImuCalibration.load(o.imu_calibration)
        self.pad_p = np.array([o.pad_xy[0], o.pad_xy[1], GROUND_Z], float)
        R0 = so3.from_euler_zyx(0.0, 0.0, o.yaw0)
        self.initial = NavEstimate(0.0, R0, self.pad_p.copy(), np.zeros(3))
        fs = FailsafeOptions()
        self.failsafe_options = fs
        self.camera_model, self.images = model, cam["kind"] == "render"
        self.frames_in_flight = min(o.max_frames_in_flight, 2) if self.images else o.max_frames_in_flight
        self.estimator = o.estimator
        """The estimator running (PP_ESTIMATOR)."""
        self.backend_imu = 0  # IMU samples sent to the current backend
        previous = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)} \
            if _main_thread() else {}
        try:  # the child inherits an ignored SIGINT while it starts (Ctrl-C reaches the whole group)
            self.backend = self._make_backend(o.estimator, self.initial)
        finally:
            for s, h in previous.items():
                signal.signal(s, h)
        self.params_q = QuadrotorParams()
        self.gains = PositionGains()
        table: ParamTable = default_params()
        for spec_ in _onboard_params(self.gains, fs):
            table.add(spec_, self._on_param)
        table.set("PP_ESTIMATOR", ESTIMATOR_VALUES.index(o.estimator))
        table.on_change("PP_ESTIMATOR", self._on_estimator, guard=self._estimator_guard)
        self.params = table
        self.vehicle = OnboardVehicle(table, fence_lo, fence_hi, self.pad_p, o.yaw0,
                                      on_takeoff=self._on_takeoff, planner=ThreadPlanner())
        self.vehicle.autopilot_ok = False  # until the autopilot is heard
        self.wall_autopilot_rx = -math.inf
        self.ap_transport = UdpTransport(peer=(o.autopilot_host, o.autopilot_port), peer_only=o.autopilot_peer_only)
        self.phone = Phone(self.params_q, self.vehicle.plan, self.ap_transport, self.gains, signing=autopilot_signer)
        self.gcs_transport = UdpTransport(bind=(o.gcs_host, o.gcs_port), peer=o.gcs_peer)
        self.gcs = GcsServer(self.vehicle, self.gcs_transport, GcsOptions(), params=table,
                             status=self.vehicle.status, signing=signer)
        if o.tlog_path:
            from bridge.tlog import TlogWriter
            self.tlog = TlogWriter(o.tlog_path, mode="overwrite")
            self.gcs.ep.tap = self.tlog
        self.front = PreintegrationFront()
        self.latest_anchor: NavEstimate | None = None
        self.frames_forwarding = False
        self.n_imu = 0
        self.t_imu = -math.inf
        self.wall_last_imu = time.monotonic()
        self.stats = {"control_steps": 0, "missed_periods": 0, "startup_backlog": 0, "anchors": 0,
                      "anchors_refused": 0, "front_resets": 0, "frames_forwarded": 0, "sensor_errors": 0,
                      "autopilot_status": 0, "estimator_switches": 0}
        maxlen = None if o.record_timing else 100_000
        self.periods: deque[float] = deque(maxlen=maxlen)
        self.step_ms: deque[float] = deque(maxlen=maxlen)
        self.backend_stats: dict = {}
        self.status_log: list[str] = []

    # ------------------------------------------------------------------ public
    @property
    def gcs_address(self) -> tuple[str, int]:
        return self.gcs_transport.address

    def stop(self) -> None:
        self._stop = True

    def _on_param(self, name: str, value: float) -> None:
        p = self.params
        if name.startswith("PP_K") or name == "PP_MAX_TILT":
            self.gains = replace(self.gains, k_x=(p.get("PP_KX_XY"),) * 2 + (p.get("PP_KX_Z"),),
                                 k_v=(p.get("PP_KV_XY"),) * 2 + (p.get("PP_KV_Z"),),
                                 max_tilt=math.radians(p.get("PP_MAX_TILT")))
            self.phone.controller = PositionController(self.params_q, self.gains)
        elif name.startswith("PP_FS_"):
            self.failsafe_options = replace(self.failsafe_options, max_blind_s=p.get("PP_FS_BLIND"),
                                            max_position_sigma_m=p.get("PP_FS_SIGMA"),
                                            max_speed_mps=p.get("PP_FS_SPEED"), hold_s=p.get("PP_FS_HOLD"))
            self.vehicle.failsafe_options = self.failsafe_options
            self.backend.set_failsafe(self.failsafe_options)

    # ------------------------------------------------------------------ PP_ESTIMATOR
    def _make_backend(self, estimator: str, initial: NavEstimate) -> VioBackend:
        """A VIO backend running ``estimator`` from ``initial`` (blocks until its process is up)."""
        from phonepilot.onboard.live_view import numbered_target
        target = numbered_target(self.options.rerun, self._backends_made) if self.options.rerun else None
        self._backends_made += 1
        return VioBackend(BackendConfig(estimator, self.camera_model, self.images, initial, self.calibration,
                                        self.failsafe_options, live_view=target, live_view_room=self.room),
                          self.frames_in_flight)

    def _estimator_guard(self, name: str, value: float) -> None:
        if self._switch is not None:
            raise ParamError(f"{name}: the switch to {self._switch.estimator} is still starting")
        if not self.vehicle.idle:
            raise ParamError(f"{name}: land and disarm to change the estimator")

    def _on_estimator(self, name: str, value: float) -> None:
        estimator = ESTIMATOR_VALUES[int(value)]
        if estimator == self.estimator:
            return
        e = self.vehicle.est  # on the floor: start the new estimator where the old one left the vehicle
        yaw = float(so3.euler_zyx(e.R_wb)[2])
        initial = NavEstimate(0.0, so3.from_euler_zyx(0.0, 0.0, yaw),
                              np.array([e.p_w[0], e.p_w[1], GROUND_Z], float), np.zeros(3))
        self._switch = BackendSwitch(estimator, initial, lambda: self._make_backend(estimator, initial))
        self.vehicle.status.push(f"estimator: starting {estimator}")

    def _poll_switch(self) -> None:
        sw = self._switch
        if sw is None or not sw.done:
            return
        self._switch = None
        if sw.backend is None:
            self.params.set("PP_ESTIMATOR", ESTIMATOR_VALUES.index(self.estimator), callbacks=False)
            self.gcs.param_service.announce("PP_ESTIMATOR")
            self.vehicle.status.push(f"estimator {sw.estimator} failed to start, {self.estimator} kept: "
                                     f"{sw.error}"[:200], 3)
            return
        old, self.backend = self.backend, sw.backend
        retire = threading.Thread(target=old.close, name="phonepilot-vio-close", daemon=True)
        retire.start()
        self._retired.append(retire)
        self.backend.set_failsafe(self.failsafe_options)  # changes made while it started
        self.estimator = sw.estimator
        self.initial = sw.initial
        self.front = PreintegrationFront()
        self.latest_anchor = None
        self.frames_forwarding = False  # the next take-off starts the new backend
        self.backend_imu = 0
        self.backend_stats = {}
        self.stats["estimator_switches"] += 1
        self.vehicle.status.push(f"estimator {sw.estimator} running")

    def _on_takeoff(self, t_start: float) -> None:
        if not self.frames_forwarding:
            self.backend.start(t_start)
            self.frames_forwarding = True

    # ------------------------------------------------------------------ loop
    def run(self, duration_s: float | None = None) -> dict:
        """Run until stop() (or duration_s of wall time); returns :meth:`summary`."""
        wall0, cpu0 = time.monotonic(), time.process_time()
        end = None if duration_s is None else wall0 + duration_s
        last_step = None
        pending = self._early
        self._early = []
        while not self._stop and (end is None or time.monotonic() < end):
            recs = pending + self.sensors.poll(0.01)
            pending = []
            t0 = time.perf_counter()
            imu = self._dispatch(recs)
            self._backend_messages()
            if imu:
                self._control(imu)
                if last_step is not None:
                    self.periods.append(t0 - last_step)
                last_step = t0
            self._poll_switch()
            now = time.monotonic()
            self._health(now)
            self.gcs.step(now)
            self._autopilot_messages()
            if imu:
                self.step_ms.append(1e3 * (time.perf_counter() - t0))
        self.wall_s = time.monotonic() - wall0
        self.cpu_s = time.process_time() - cpu0
        return self.summary()

    def _dispatch(self, recs) -> list[ImuRecord]:
        """Records to the backend in their order (a frame after the IMU samples sent before it: its keyframe
        estimate is then never ahead of the backend's IMU); the IMU samples are returned for the front."""
        imu: list[ImuRecord] = []
        batch: list = []
        for r in recs:
            if isinstance(r, ImuRecord):
                imu.append(r)
                batch.append((r.t_capture, r.accel_b, r.gyro_b))
            elif isinstance(r, (FeatureRecord, ImageRecord)) and self.frames_forwarding:
                self.backend.send_imu(batch)
                self.backend_imu += len(batch)
                batch = []
                if self.backend.send_frame(r):
                    self.stats["frames_forwarded"] += 1
        self.backend.send_imu(batch)
        self.backend_imu += len(batch)
        self.stats["sensor_errors"] = self.sensors.errors
        return imu

    def _backend_messages(self) -> None:
        for msg in self.backend.poll():
            kind = msg[0]
            if kind == "anchor":
                self._anchor(msg[1])
            elif kind == "diverged":
                self.vehicle.failsafe(msg[1])
            elif kind == "stats":
                self.backend_stats = msg[1]
        if self.backend.error and not self.vehicle.failsafe_reason:
            self.vehicle.failsafe(f"VIO backend failed: {self.backend.error}"[:150])

    def _anchor(self, est: NavEstimate) -> None:
        try:
            self.front.set_anchor(est)
            self.latest_anchor = est
            self.stats["anchors"] += 1
        except FrontError:
            self.stats["anchors_refused"] += 1

    def _control(self, imu: list[ImuRecord]) -> None:
        first = self.t_imu == -math.inf
        for r in imu:
            a, g = (r.accel_b, r.gyro_b) if self.calibration is None else self.calibration.apply(r.accel_b, r.gyro_b)
            s = ImuSample(r.t_capture, a, g)
            if s.t <= self.t_imu:
                continue
            if self.t_imu > -math.inf:
                gap = round((s.t - self.t_imu) * self.imu_rate_hz) - 1
                self.stats["missed_periods"] += max(gap, 0)
            self.t_imu = s.t
            try:
                self.front.add_imu(s)
            except FrontError:  # a gap in the IMU: start over, wait for the next backend estimate
                self.front = PreintegrationFront()
                self.front.add_imu(s)
                self.stats["front_resets"] += 1
            self.n_imu += 1
        if first:  # what queued while the app started: not a period the loop missed
            self.stats["startup_backlog"] += len(imu) - 1
        else:
            self.stats["missed_periods"] += len(imu) - 1
        self.wall_last_imu = time.monotonic()
        t = self.t_imu
        nav = self.front.state() if self.front.anchored else None
        if nav is None:
            i = self.initial if self.latest_anchor is None else self.latest_anchor
            est = StateEstimate(t, i.p_w, i.v_w, i.R_wb, None)
            b_g = i.b_g
        else:
            est = StateEstimate(t, nav.p_w, nav.v_w, nav.R_wb, None)
            b_g = nav.b_g
        last = imu[-1]
        g = last.gyro_b if self.calibration is None else self.calibration.apply(last.accel_b, last.gyro_b)[1]
        self.phone.mission = self.vehicle.update(t, est, np.asarray(g) - b_g)
        self.phone.step(est)
        self.stats["control_steps"] += 1

    def _health(self, now: float) -> None:
        v = self.vehicle
        ok = (now - self.wall_last_imu) < 0.25 and not self.sensors.closed
        if v.sensors_ok and not ok:
            v.status.push("phone sensors lost", 2)
        v.sensors_ok = ok
        v.estimator_ready = (self.backend.alive and self._switch is None
                             and self.backend_imu >= int(self.imu_rate_hz))
        v.autopilot_ok = now - self.wall_autopilot_rx < AUTOPILOT_SILENT_S

    def _autopilot_messages(self) -> None:
        msgs = self.phone.endpoint.poll()  # signed link: only what the key signed, fresh (and HEARTBEATs)
        signed = self.phone.endpoint.signing is not None
        if any(m.get_srcSystem() == AUTOPILOT_SYSTEM and m.get_srcComponent() == AUTOPILOT_COMPONENT
               and (m.get_signed() or not signed) for m in msgs):
            self.wall_autopilot_rx = time.monotonic()  # the autopilot is there (on a signed link: signing)
        for m in msgs:
            if m.get_type() == "STATUSTEXT":
                text = f"autopilot: {m.text}"
                self.vehicle.status.push(text[:200], m.severity)
                self.status_log.append(text)
                self.stats["autopilot_status"] += 1

    # ------------------------------------------------------------------ reporting
    def summary(self) -> dict:
        """Loop health: control periods [ms] (p50, p99, max), |period - 1/imu rate| jitter, missed periods, CPU of
        this process [%], the backend's own numbers, link counters (``gcs_link``, ``autopilot_link``: the signing
        counts, bridge/signing.py MessageSigner.counts, or None when unsigned), ``autopilot_foreign``: datagrams to the
        autopilot link from another sender than the autopilot, dropped."""
        if self.backend is not None and self.backend.alive:
            self.backend.request_stats()
            deadline = time.monotonic() + 2.0
            got = {}
            while time.monotonic() < deadline and not got:
                for msg in self.backend.poll():
                    if msg[0] == "stats":
                        got = msg[1]
                time.sleep(0.01)
            self.backend_stats = got or self.backend_stats
        period = 1.0 / self.imu_rate_hz
        wall = getattr(self, "wall_s", float("nan"))
        b_cpu = self.backend_stats.get("cpu_s")
        return {"wall_s": wall, "cpu_percent": 100.0 * getattr(self, "cpu_s", float("nan")) / max(wall, 1e-9),
                "backend_cpu_percent": None if b_cpu is None else 100.0 * b_cpu / max(wall, 1e-9),
                "period_ms": _percentiles(self.periods, 1e3),
                "jitter_ms": _percentiles(np.abs(np.asarray(self.periods) - period) if self.periods else [], 1e3),
                "step_ms": _percentiles(self.step_ms), **self.stats,
                "frames_dropped": self.backend.frames_dropped if self.backend else 0,
                "backend": self.backend_stats, "estimator": self.estimator,
                "gcs_handler_errors": self.gcs.handler_errors, "gcs_bad_packets": self.gcs.ep.bad_packets,
                "gcs_counters": self.gcs.counters(), "busy_refusals": self.vehicle.busy_refusals,
                "autopilot_bad_packets": self.phone.endpoint.bad_packets,
                "autopilot_foreign": self.ap_transport.foreign,
                "gcs_link": _signing_counts(self.gcs.ep), "autopilot_link": _signing_counts(self.phone.endpoint),
                "failsafe": self.vehicle.failsafe_reason}

    def close(self) -> None:
        """Stop the backend (and one still starting), close sockets and the tlog (idempotent)."""
        if self._switch is not None:
            self._switch.cancel()
            self._switch = None
        for t in self._retired:
            t.join(10.0)
        self._retired = []
        vehicle = getattr(self, "vehicle", None)
        if vehicle is not None:
            vehicle.planner.close()
        for name in ("backend", "sensors", "gcs_transport", "ap_transport", "tlog"):
            obj = getattr(self, name, None)
            if obj is not None:
                setattr(self, name, None)
                try:
                    obj.close()
                except Exception:  # noqa: BLE001
                    pass

    def __enter__(self) -> "OnboardApp":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _signing_counts(ep) -> dict | None:
    return None if ep.signing is None else ep.signing.counts()


def _main_thread() -> bool:
    import threading
    return threading.current_thread() is threading.main_thread()


# ---------------------------------------------------------------------- CLI (parser: phonepilot/onboard/cli.py)
GCS_LINK_ID, AUTOPILOT_LINK_ID = 0, 1
"""Our signing link ids (unique per link of system 1)."""


def _signers(a):
    """(GCS link signer, autopilot link signer) from --signing-key-file / $PHONEPILOT_MAVLINK_KEY (the vehicle's
    key, both links) and --autopilot-key-file (the autopilot link's own key); None where unsigned."""
    from bridge.signing import MessageSigner, SigningOptions, key_from_file_or_env, load_key_file
    key = key_from_file_or_env(a.signing_key_file)
    ap_key = load_key_file(a.autopilot_key_file) if getattr(a, "autopilot_key_file", None) else key
    gcs = None if key is None else MessageSigner(key, SigningOptions(link_id=GCS_LINK_ID))
    ap = None if ap_key is None else MessageSigner(ap_key, SigningOptions(link_id=AUTOPILOT_LINK_ID))
    return gcs, ap


def _signed_text(name: str, signer) -> str:
    return f", {name} signed (key {signer.key_fingerprint})" if signer is not None else f", {name} unsigned"


def main_onboard(a) -> int:
    peer = None
    if a.gcs_peer:
        host, _, port = a.gcs_peer.rpartition(":")
        try:
            peer = (host or "127.0.0.1", int(port))
        except ValueError:
            raise OnboardError(f"--gcs-peer {a.gcs_peer!r}: HOST:PORT") from None
    options = OnboardOptions(sensor_port=a.sensor_port, autopilot_port=a.autopilot_port, gcs_host=a.gcs_host,
                             gcs_port=a.gcs_port, gcs_peer=peer, estimator=a.estimator, room=a.room,
                             imu_calibration=a.imu_calibration, tlog_path=a.tlog, rerun=a.rerun)
    signer, ap_signer = _signers(a)
    if a.rerun:
        from phonepilot.onboard.live_view import check_target
        check_target(a.rerun)  # LiveViewError (a ValueError): "phonepilot: error: ..."
    try:
        app = OnboardApp(options, signer, ap_signer)
    except socket.error as e:
        raise OnboardError(f"cannot bind the GCS port {a.gcs_host}:{a.gcs_port}: {e}") from None
    except BackendError as e:
        raise OnboardError(str(e)) from None
    previous = {s: signal.signal(s, lambda *_: app.stop()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        h, p = app.gcs_address
        print(f"phonepilot onboard: ground stations udp:{h}:{p} (system 1), room {app.room}, estimator "
              f"{a.estimator}{_signed_text('GCS link', signer)}{_signed_text('autopilot link', ap_signer)}; "
              f"Ctrl-C stops", flush=True)
        summary = app.run(a.duration)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        app.close()
    if a.stats:
        Path(a.stats).write_text(json.dumps(summary, indent=1, default=str))
    if not a.quiet:
        pm, jm = summary["period_ms"], summary["jitter_ms"]
        print(f"phonepilot onboard: {summary['control_steps']} control steps, period p50 {pm['p50'] or 0:.2f} ms "
              f"p99 {pm['p99'] or 0:.2f} ms, jitter p99 {jm['p99'] or 0:.2f} ms, missed {summary['missed_periods']}, "
              f"CPU {summary['cpu_percent']:.0f} % (VIO {summary['backend_cpu_percent'] or 0:.0f} %)"
              + ("" if ap_signer is None else f"; autopilot link {ap_signer.rejection_text()}")
              + ("" if signer is None else f"; GCS link {signer.rejection_text()}")
              + (f"; FAILSAFE: {summary['failsafe']}" if summary["failsafe"] else ""), flush=True)
    return 0
