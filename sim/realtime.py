"""The real-time simulated vehicle: a quadrotor with a phone strapped on, on the wall clock, that an onboard app
flies over MAVLink and whose phone sensors it reads over the sensor link.

Inside: the room (grasp_lab or ces_stage) built in pybullet, the vehicle on its pad, the simulated autopilot
(sim/autopilot.py, its own IMU at 500 Hz), the phone IMU at 200 Hz (sim/phone_imu_sampler.py), the camera at
30 Hz (landmark observations, or rendered gray images from render worker processes), the true state at 200 Hz,
a crash check every 20 ms (sim/crash_check.py: a crash stops the run and is reported).

Clock: a deadline loop steps physics at ``physics_hz`` (1 kHz): it sleeps until the next step's deadline on
``clock``; when it is late it runs the missed steps back to back, at most ``max_catchup_s`` worth (20 ms); further
behind it resynchronises (the sim clock then lags the wall clock by the time lost) and counts an overrun. The
sim clock is ``step index / physics_hz``, slowed or sped by ``speed`` (1.0 = real time) relative to the wall.

MAVLink 2 over UDP (bridge/udp.py): the autopilot (system 1, component 1) binds mavlink_host:mavlink_port
(default 127.0.0.1:14580) and sends its telemetry (sim/autopilot_telemetry.py) to every address it has heard from
in the last 10 s, i.e. to whoever sends it setpoints. Optional: a .tlog of the link; MAVLink signing (``signer``,
a bridge.signing.MessageSigner): the autopilot signs what it sends and drops what arrives unsigned (HEARTBEAT
and RADIO_STATUS excepted), wrong-key or replayed; the counts are in the result's ``mavlink["signing"]``.

Sensors: a SensorServer (sim/sensor_link.py) on sensor_host:sensor_port (default 127.0.0.1:14590).

Truth: ``truth()`` is the latest TruthSample (safe to call from another thread); ``truth_history`` the last
``truth_history_s`` of them; ``truth_path`` writes them all as text (one line per sample: t p_x p_y p_z v_x v_y
v_z q_w q_x q_y q_z; sim clock [s], NED [m], [m/s], q_wxyz of R_wb; flushed once a second).
"""
from __future__ import annotations

import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from bridge.udp import UdpTransport
from control import so3
from control.params import QuadrotorParams
from sim.autopilot import Autopilot, AutopilotOptions
from sim.autopilot_telemetry import AutopilotTelemetry, TelemetryRates
from sim.camera import CameraModel
from sim.crash_check import CrashCheck
from sim.imu import ImuModel, ImuOptions
from sim.phone_imu_sampler import GRAVITY_W, PhoneImuSampler
from sim.sensor_link import DEFAULT_SENSOR_PORT, SensorServer
from sim.vehicle import FRAME_HALF_HEIGHT, Vehicle, close_physics_client, new_physics_client

DEFAULT_MAVLINK_PORT = 14580
CAMERA_KINDS = ("landmarks", "render", "none")
REALTIME_ROOMS = ("grasp_lab", "ces_stage")


class RealtimeError(ValueError):
    """Bad real-time sim options (names the option)."""


@dataclass(frozen=True)
class RealtimeOptions:
    """Options of the real-time sim (defaults in brackets)."""

    room: str = "grasp_lab"
    """grasp_lab or ces_stage [grasp_lab]."""
    camera: str = "landmarks"
    """landmarks (observations), render (gray images from render processes) or none [landmarks]."""
    seed: int = 0
    """Room and sensor seed [0]."""
    speed: float = 1.0
    """Sim seconds per wall second [1.0]."""
    physics_hz: int = 1000
    """Physics step rate [Hz] [1000]."""
    phone_imu_hz: int = 200
    """Phone IMU and truth rate [Hz] [200]."""
    max_catchup_s: float = 0.02
    """Late steps run back to back up to this much sim time; beyond it: resync, one overrun [s] [0.02]."""
    mavlink_host: str = "127.0.0.1"
    mavlink_port: int = DEFAULT_MAVLINK_PORT
    """UDP port the autopilot binds (0: any free port, see ``mavlink_address``) [14580]."""
    sensor_host: str = "127.0.0.1"
    sensor_port: int = DEFAULT_SENSOR_PORT
    """TCP port of the sensor link (0: any free port) [14590]."""
    pad_xy: tuple[float, float] = (0.0, 0.0)
    """Where the vehicle starts, on the floor (NED x, y) [m] [(0, 0): the room's centre]."""
    yaw0: float = 0.0
    """Initial heading [rad] [0: north]."""
    truth_path: str | None = None
    """Write the truth here (text, see the module docstring) [None]."""
    tlog_path: str | None = None
    """Write a .tlog of the MAVLink link here [None]."""
    truth_history_s: float = 30.0
    """How much truth ``truth_history`` keeps [s] [30]."""
    max_render_in_flight: int = 3
    """At most this many frames rendering at once; a capture beyond it is skipped and counted [3]."""
    render_processes: int = 1
    """Render worker processes (image bands; sim/render_process.py) [1: leaves a core to the loop on a
    2-core machine]."""
    stop_on_crash: bool = True
    """End the run when the crash check fires [True]."""
    phone_imu: ImuOptions = field(default_factory=ImuOptions)
    """The phone IMU (its rate is phone_imu_hz)."""
    telemetry: TelemetryRates = field(default_factory=TelemetryRates)
    camera_model: CameraModel = field(default_factory=CameraModel)

    def validate(self) -> "RealtimeOptions":
        if self.room not in REALTIME_ROOMS:
            raise RealtimeError(f"room {self.room!r}: one of {', '.join(REALTIME_ROOMS)}")
        if self.camera not in CAMERA_KINDS:
            raise RealtimeError(f"camera {self.camera!r}: one of {', '.join(CAMERA_KINDS)}")
        if not (math.isfinite(self.speed) and 0.01 <= self.speed <= 10.0):
            raise RealtimeError(f"speed {self.speed} must be in [0.01, 10]")
        if self.physics_hz < 100 or self.phone_imu_hz < 1 or self.physics_hz % self.phone_imu_hz:
            raise RealtimeError(f"physics_hz ({self.physics_hz}) must be >= 100 and a whole multiple of "
                                f"phone_imu_hz ({self.phone_imu_hz})")
        if not 0.0 <= self.max_catchup_s <= 1.0:
            raise RealtimeError(f"max_catchup_s {self.max_catchup_s} must be in [0, 1] s")
        for name in ("mavlink_port", "sensor_port"):
            if not 0 <= getattr(self, name) <= 65535:
                raise RealtimeError(f"{name} {getattr(self, name)} must be in [0, 65535]")
        if self.max_render_in_flight < 1 or self.render_processes < 1 or self.truth_history_s < 0:
            raise RealtimeError("max_render_in_flight and render_processes must be >= 1, truth_history_s >= 0")
        return self


@dataclass(frozen=True)
class TruthSample:
    """The true state at sim time t [s]: p_w (3,) [m], v_w (3,) [m/s], q_wxyz (4,) R_wb, omega_b (3,) [rad/s]."""

    t: float
    p_w: np.ndarray
    v_w: np.ndarray
    q_wxyz: np.ndarray
    omega_b: np.ndarray


@dataclass
class RealtimeStats:
    """Loop health. lateness [s]: how late each wake-up ran past its step's deadline (kept when
    record_lateness)."""

    steps: int = 0
    wakeups: int = 0
    overruns: int = 0
    steps_lost: int = 0
    """Steps' worth of wall time given up at overruns (the sim clock's lag behind the wall) [-]."""
    busy_s: float = 0.0
    """Wall time spent working (not sleeping) [s]."""
    wall_s: float = 0.0
    render_skipped: int = 0
    lateness: list[float] = field(default_factory=list)


@dataclass
class RealtimeResult:
    sim_duration_s: float
    wall_s: float
    crashed: bool
    crash_reason: str
    stats: RealtimeStats
    sensor: dict
    mavlink: dict


class _RenderCamera:
    """Rendered frames from a RenderWorker, collected by a thread (collect blocks) so the loop never waits."""

    kind = "render"

    def __init__(self, room: str, seed: int, model: CameraModel, noise_seed: int, max_in_flight: int,
                 processes: int = 1):
        from sim.render_process import RenderWorker
        self.model = model
        self.rate_hz, self.latency_s = model.rate_hz, model.latency_s
        self.worker = RenderWorker(room, seed, model, noise_seed, processes=processes)
        self.max_in_flight = max_in_flight
        self._todo: queue.SimpleQueue = queue.SimpleQueue()
        self._done: deque = deque()
        self.in_flight = 0
        self.error = ""
        self._thread = threading.Thread(target=self._collect, name="phonepilot-render-collect", daemon=True)
        self._thread.start()

    def capture(self, frame_index: int, t: float, R_wb: np.ndarray, p_wb: np.ndarray) -> bool:
        """Submit a render; False (skipped) when max_in_flight frames are still rendering."""
        if self.in_flight >= self.max_in_flight or self.error:
            return False
        R_wc, p_wc = self.model.camera_pose(R_wb, p_wb)
        self.in_flight += 1
        self.worker.submit(frame_index, t, R_wc, p_wc)
        self._todo.put(frame_index)
        return True

    def _collect(self) -> None:
        while True:
            idx = self._todo.get()
            if idx is None:
                return
            try:
                self._done.append(self.worker.collect(idx, timeout=10.0))
            except Exception as e:  # noqa: BLE001 - a dead worker: stop rendering, report it
                self.error = f"render worker failed: {e}"
                self._done.append(None)

    def deliver(self, t: float) -> list:
        """Frames rendered and due (t_capture + latency <= t), in order."""
        out = []
        while self._done and (self._done[0] is None or self._done[0].t_capture + self.latency_s <= t + 1e-9):
            frame = self._done.popleft()
            self.in_flight -= 1
            if frame is not None:
                out.append(frame)
        return out

    def close(self) -> None:
        self._todo.put(None)
        self.worker.close()
        self._thread.join(timeout=5.0)


class _LandmarkCamera:
    """LandmarkSource with frame indices (its observations carry capture times only)."""

    kind = "landmarks"

    def __init__(self, room, model: CameraModel, seed: int):
        from sim.camera_sources import LandmarkSource
        self.source = LandmarkSource(room, model, seed)
        self.rate_hz, self.latency_s = model.rate_hz, model.latency_s
        self._indices: deque[int] = deque()

    def capture(self, frame_index: int, t: float, R_wb: np.ndarray, p_wb: np.ndarray) -> bool:
        self.source.capture(frame_index, t, R_wb, p_wb)
        self._indices.append(frame_index)
        return True

    def deliver(self, t: float) -> list:
        return [(self._indices.popleft(), obs) for obs in self.source.deliver(t)]

    def close(self) -> None:
        self.source.close()


class RealtimeSim:
    """Build with options (validated) and ``rng_for(name) -> np.random.Generator`` (one generator per sensor,
    e.g. functools.partial(phonepilot.seeds.sensor_rng, seed)); then :meth:`run` (blocks) and :meth:`close`.

    clock() [s] (monotonic) and sleep(s) are the seams for tests; record_lateness keeps every wake-up's
    lateness in ``stats.lateness`` (benchmarks).
    """

    def __init__(self, options: RealtimeOptions, rng_for: Callable[[str], np.random.Generator], *,
                 params: QuadrotorParams = QuadrotorParams(), autopilot_options: AutopilotOptions = AutopilotOptions(),
                 clock: Callable[[], float] = time.perf_counter, sleep: Callable[[float], None] = time.sleep,
                 signer=None, record_lateness: bool = False):
        self.options = o = options.validate()
        ratio = o.physics_hz / autopilot_options.rate_hz
        if ratio < 1 or ratio % 1:
            raise RealtimeError(f"physics_hz ({o.physics_hz}) must be a whole multiple of the autopilot rate "
                                f"({autopilot_options.rate_hz})")
        self.params = params
        self.clock, self.sleep = clock, sleep
        self.record_lateness = record_lateness
        self.dt = 1.0 / o.physics_hz
        self.ap_every = int(ratio)
        self.imu_every = o.physics_hz // o.phone_imu_hz
        self.check_every = max(1, round(0.02 / self.dt))
        self.stats = RealtimeStats()
        self.crashed, self.crash_reason = False, ""
        self._stop = threading.Event()
        self._truth: TruthSample | None = None
        self.truth_history: deque[TruthSample] = deque(maxlen=max(1, int(o.truth_history_s * o.phone_imu_hz)))
        self.camera = self.udp = self.sensors = self.tlog = self._truth_file = None
        self.client = new_physics_client(self.dt)
        try:
            self._build(rng_for, autopilot_options, signer)
        except BaseException:
            self.close()
            raise

    def _build(self, rng_for, autopilot_options: AutopilotOptions, signer) -> None:
        from sim.world import build_room
        o = self.options
        self.room = build_room(self.client, o.room, o.seed)
        p0 = np.array([o.pad_xy[0], o.pad_xy[1], -FRAME_HALF_HEIGHT], float)
        if not self.room.contains(np.array([p0[0], p0[1], -1.0]), 0.3):  # 0.3 m clear of walls and props
            raise RealtimeError(f"pad_xy {o.pad_xy} is not on the room's free floor")
        self.vehicle = Vehicle(self.client, self.params, p0, o.yaw0, self.dt, True)
        self.udp = UdpTransport(bind=(o.mavlink_host, o.mavlink_port))
        self.autopilot = Autopilot(self.params, self.udp, rng_for("autopilot_imu"), autopilot_options,
                                   R0_wb=self.vehicle.state.R_wb, signing=signer)
        if o.tlog_path:
            from bridge.tlog import TlogWriter
            self.tlog = TlogWriter(o.tlog_path, mode="overwrite")
            self.autopilot.endpoint.tap = self.tlog
        self.telemetry = AutopilotTelemetry(self.autopilot, o.telemetry)
        imu = ImuModel(replace(o.phone_imu, rate_hz=float(o.phone_imu_hz)), rng_for("phone_imu"))
        self.phone_imu = imu
        s0 = self.vehicle.state
        self._imu_sampler = PhoneImuSampler(imu, self.imu_every * self.dt, s0.v_w, s0.R_wb)
        self.crash = CrashCheck(self.vehicle, self.room)
        model = o.camera_model
        cam_seed = int(rng_for("camera").integers(2**31))
        if o.camera == "landmarks":
            self.camera = _LandmarkCamera(self.room, model, cam_seed)
        elif o.camera == "render":
            self.camera = _RenderCamera(o.room, o.seed, model, cam_seed, o.max_render_in_flight,
                                        o.render_processes)
        hello = {"version": 1, "speed": o.speed, "imu_rate_hz": float(o.phone_imu_hz), "room": o.room,
                 "seed": o.seed, "camera": None if self.camera is None else {
                     "kind": o.camera, "rate_hz": model.rate_hz, "latency_s": model.latency_s,
                     "width": model.width, "height": model.height, "hfov_deg": model.hfov_deg, "k1": model.k1,
                     "k2": model.k2, "p1": model.p1, "p2": model.p2, "p_bc": list(model.p_bc)}}
        self.sensors = SensorServer(o.sensor_host, o.sensor_port, hello=hello, sim_time=lambda: self.t)
        if o.truth_path:
            self._truth_file = open(Path(o.truth_path), "w", buffering=1 << 16)
            self._truth_file.write("# t p_x p_y p_z v_x v_y v_z q_w q_x q_y q_z (sim clock [s], NED [m], [m/s], "
                                   "q_wxyz of R_wb)\n")
        self.k = 0
        self._state = s0
        self._v_ap = s0.v_w
        self._next_frame_k = 0
        self._frame_index = 0
        self._captures: list[tuple[int, float, np.ndarray, np.ndarray]] = []
        self._imu_sent = False
        self._record_truth(0.0, s0)

    # --- public --------------------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """The sim clock [s]."""
        return self.k * self.dt

    @property
    def mavlink_address(self) -> tuple[str, int]:
        return self.udp.address

    @property
    def sensor_address(self) -> tuple[str, int]:
        return self.sensors.address

    def truth(self) -> TruthSample:
        """The latest true state (200 Hz)."""
        return self._truth

    def stop(self) -> None:
        """Ask :meth:`run` to return (from any thread or a signal handler)."""
        self._stop.set()

    def run(self, duration_s: float | None = None) -> RealtimeResult:
        """Run until stop(), a crash (stop_on_crash) or ``duration_s`` of sim time more [s]."""
        o, st, dt = self.options, self.stats, self.dt
        k_end = None if duration_s is None else self.k + int(round(duration_s / dt))
        max_catchup = max(1, int(round(o.max_catchup_s / dt)))
        step_wall = dt / o.speed
        clock = self.clock
        wall0 = clock()
        t_ref, k_ref = wall0, self.k  # step k is due at t_ref + (k - k_ref) * step_wall
        next_clock_k, clock_every = self.k, int(round(1.0 / dt))
        busy_since = wall0
        while not self._stop.is_set() and (k_end is None or self.k < k_end):
            deadline = t_ref + (self.k - k_ref) * step_wall
            now = clock()
            if now < deadline:
                st.busy_s += now - busy_since
                self.sleep(deadline - now)
                now = clock()
                busy_since = now
            st.wakeups += 1
            if self.record_lateness:
                st.lateness.append(now - deadline)
            due = int((now - t_ref) / step_wall + 1e-6) - (self.k - k_ref) + 1  # steps due by now
            n = min(max(due, 1), max_catchup)
            if due > max_catchup:  # too far behind: give the rest up, resync the deadlines
                st.overruns += 1
                st.steps_lost += due - max_catchup - 1  # the next due step runs at once, late
            if k_end is not None:
                n = min(n, k_end - self.k)
            for _ in range(n):
                if self._step():
                    break
            if due > max_catchup:
                t_ref, k_ref = clock(), self.k
            if self.crashed and o.stop_on_crash:
                break
            if self.k >= next_clock_k:
                self.sensors.publish_clock(self.t)
                next_clock_k += clock_every
                self.telemetry.load = st.busy_s / max(clock() - wall0, 1e-9)
                if self._truth_file is not None:
                    self._truth_file.flush()
            self.sensors.pump()
            if self._captures and self._imu_sent:
                self._run_captures()
            self._imu_sent = False
        end = clock()
        st.busy_s += end - busy_since
        st.wall_s += end - wall0
        if self._truth_file is not None:
            self._truth_file.flush()
        signing = self.autopilot.endpoint.signing
        return RealtimeResult(self.t, end - wall0, self.crashed, self.crash_reason, st, self.sensors.stats(),
                              {"received": self.autopilot.endpoint.received,
                               "bad_packets": self.autopilot.endpoint.bad_packets,
                               "drops": dict(self.autopilot.endpoint.drops), "oversized": self.udp.oversized,
                               "refused_setpoints": self.autopilot.refused_setpoints,
                               "refused_poses": self.autopilot.refused_poses,
                               "foreign_system": self.autopilot.foreign_system,
                               "message_errors": self.autopilot.message_errors, "sent": self.telemetry.sent,
                               "clients": [f"{h}:{p}" for h, p in self.udp.clients],
                               "signing": None if signing is None else signing.counts()})

    # --- one physics step ------------------------------------------------------------------------------------
    def _step(self) -> bool:
        """Physics step k (sim time t = k dt) with every sensor and loop due at t. True if it crashed."""
        k, dt, state = self.k, self.dt, self._state
        t = k * dt
        cam = self.camera
        if cam is not None and k >= self._next_frame_k:
            # the pose now; the camera's work (ms) once the next IMU sample is on the wire (_run_captures)
            self._captures.append((self._frame_index, t, state.R_wb.copy(), state.p_w.copy()))
            self._frame_index += 1
            self._next_frame_k = int(math.ceil(self._frame_index / (cam.rate_hz * dt) - 1e-6))
        if k % self.imu_every == 0:
            if cam is not None:
                self._deliver_frames(t)
            imu = self._imu_sampler.sample(t, state)
            self.sensors.publish_imu(t, imu.accel_b, imu.gyro_b)
            self.sensors.pump()  # on the wire now, not after the autopilot's step
            self._imu_sent = True
            if k:
                self._record_truth(t, state)
        if k % self.ap_every == 0:
            a_ap = (state.v_w - self._v_ap) / (self.ap_every * dt)
            self._v_ap = state.v_w
            f_b = state.R_wb.T @ (a_ap - GRAVITY_W)
            self.vehicle.command_motors(self.autopilot.step(t, f_b, state.omega_b))
            self.telemetry.step(t)
        k1 = k + 1
        read = (k1 % self.ap_every == 0 or k1 % self.imu_every == 0 or k1 % self.check_every == 0
                or (cam is not None and k1 >= self._next_frame_k))
        self._state = self.vehicle.step(read)
        self.k = k1
        self.stats.steps += 1
        if k1 % self.check_every == 0 and not self.crashed:
            crashed, reason = self.crash.check(self._state)
            if crashed:
                self.crashed, self.crash_reason = True, f"{reason} at t = {k1 * dt:.2f} s"
                self.telemetry.status_text(f"crash: {reason}"[:50], 0)
                return self.options.stop_on_crash
        return False

    def _run_captures(self) -> None:
        """The frames due since the last IMU sample: a landmark projection or a render submission costs
        milliseconds, so it runs just after an IMU sample is sent (the physics steps it delays catch up before the
        next sample is due, 5 ms later)."""
        for frame_index, t, R_wb, p_wb in self._captures:
            if not self.camera.capture(frame_index, t, R_wb, p_wb):
                self.stats.render_skipped += 1
        self._captures.clear()

    def _deliver_frames(self, t: float) -> None:
        for item in self.camera.deliver(t):
            if self.camera.kind == "landmarks":
                idx, obs = item
                self.sensors.publish_features(obs.t_capture, idx, obs.track_ids, obs.uv, obs.descriptors)
            else:
                self.sensors.publish_image(item.t_capture, item.frame_index, item.gray)

    def _record_truth(self, t: float, s) -> None:
        q = so3.rot_to_quat(s.R_wb)
        sample = TruthSample(t, s.p_w.copy(), s.v_w.copy(), q, s.omega_b.copy())
        self._truth = sample
        self.truth_history.append(sample)
        if self._truth_file is not None:
            p, v = s.p_w, s.v_w
            self._truth_file.write(f"{t:.4f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {v[0]:.6f} {v[1]:.6f} {v[2]:.6f} "
                                   f"{q[0]:.8f} {q[1]:.8f} {q[2]:.8f} {q[3]:.8f}\n")

    # --- teardown ----------------------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop render workers, close sockets, flush and close the logs, release pybullet (idempotent)."""
        for name in ("camera", "sensors", "udp", "tlog", "_truth_file"):
            obj = getattr(self, name, None)
            if obj is not None:
                setattr(self, name, None)
                try:
                    obj.close()
                except Exception:  # noqa: BLE001 - keep closing the rest
                    pass
        if self.client is not None:
            close_physics_client(self.client)
            self.client = None

    def __enter__(self) -> "RealtimeSim":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
