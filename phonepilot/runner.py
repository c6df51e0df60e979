"""The lockstep flight: physics at 1 kHz, autopilot at 500 Hz, phone at 200 Hz, camera at 30 Hz, Vicon at 200 Hz.

Everything advances on one simulated clock, so a run is a pure function of its configuration and seed.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from bridge.pipe import pipe_pair
from control import so3
from control.params import GRAVITY, QuadrotorParams
from estimator.types import ImuSample as EstImuSample
from estimator.types import NavEstimate
from evaluation.trajectory import rots_to_quats
from control.planner import MissionOptions
from phonepilot.experiments import GROUND_Z
from phonepilot.failsafe import FailsafeOptions, hold_and_land
from phonepilot.phone import Phone, StateEstimate
from phonepilot.seeds import sensor_rng
from sim.autopilot import Autopilot, AutopilotOptions
from sim.crash_check import CrashCheck
from sim.faults import FaultSchedule
from sim.imu import ImuModel, ImuOptions
from sim.phone_imu_sampler import PhoneImuSampler
from sim.vehicle import FRAME_HALF_HEIGHT, Vehicle, close_physics_client, new_physics_client
from sim.vicon import Vicon, ViconOptions


@dataclass
class FlightLog:
    """Per control step (200 Hz) rows, filled by the runner; :meth:`as_arrays` derives the rest at the end
    (quaternions, tilt, the Vicon recording), vectorised, off the hot path."""

    rows: dict = field(default_factory=lambda: {k: [] for k in (
        "t", "p_w", "v_w", "R_wb", "omega_b", "p_d", "v_d", "a_d", "yaw_d", "R_d", "phase", "thrust",
        "motor_f", "imu_accel_b", "imu_gyro_b", "imu_b_a", "imu_b_g", "p_est", "v_est", "R_est")})

    def append(self, **kw) -> None:
        for k, v in kw.items():
            self.rows[k].append(v)

    def as_arrays(self, vicon: Vicon) -> dict[str, np.ndarray]:
        a = {k: np.asarray(v) for k, v in self.rows.items()}
        R_wb, R_d = a.pop("R_wb").reshape(-1, 3, 3), a.pop("R_d").reshape(-1, 3, 3)
        a["q_wxyz"] = rots_to_quats(R_wb)
        a["q_d"] = rots_to_quats(R_d)
        a["q_est"] = rots_to_quats(a.pop("R_est").reshape(-1, 3, 3))
        a["tilt_deg"] = np.degrees(np.arccos(np.clip(R_wb[:, 2, 2], -1.0, 1.0)))
        a["vicon_p"], a["vicon_q"] = vicon.measure_batch(a["p_w"].reshape(-1, 3), R_wb)
        return a


@dataclass
class FlightResult:
    log: dict[str, np.ndarray]
    phase_names: list[str]
    completed: bool
    crashed: bool
    crash_reason: str
    sim_duration_s: float
    wall_s: float
    stats: dict = field(default_factory=dict)
    failsafe: str = ""
    """Why the divergence failsafe took over (it held, then landed), or "" if it never did."""
    estimator: dict | None = None
    """The state source's ``records()`` (VIO keyframe estimates, timings, health), None for the truth."""
    failsafe_actions: list = field(default_factory=list)
    """Every failsafe action, oldest first: {"t_s", "action", "cause"} (phonepilot/failsafe.py's policy:
    hold_imu, resume, reinitialise, land; and "autopilot": the autopilot's own failsafe)."""
    faults: list = field(default_factory=list)
    """What each fault did (sim.faults.FaultSchedule.applied())."""
    fault_events: list = field(default_factory=list)
    """The faults' actions one by one, with sim times (FaultSchedule.events)."""


GRAVITY_W = np.array([0.0, 0.0, GRAVITY])
_LOST_IMU = EstImuSample(0.0, np.full(3, np.nan), np.full(3, np.nan))
PHASES = ["ground", "takeoff", "hover", "track", "land", "done"]


class LockstepFlight:
    """Builds the world, the vehicle, the autopilot and the phone; runs a mission to the end.

    room_builder(client, seed) -> room or None (an object with ``contains(p_w, margin)``).
    camera_factory(client, room, seed) -> a camera source (sim/camera_sources.py) or None.
    on_frame(frame, t_available): called with each camera frame when it is delivered, at t_available [s]
    (capture time + latency, on the control grid).
    """

    def __init__(self, mission, seed: int, params: QuadrotorParams = QuadrotorParams(),
                 position_gains=None, autopilot_options: AutopilotOptions = AutopilotOptions(),
                 room_builder: Callable | None = None, camera_factory: Callable | None = None,
                 physics_hz: int = 1000, control_hz: int = 200, motor_lag: bool = True,
                 p0_w=None, phone_imu: ImuOptions = ImuOptions(), vicon: ViconOptions = ViconOptions(),
                 on_frame: Callable | None = None, state_source_factory: Callable | None = None,
                 faults: FaultSchedule | None = None, failsafe_options: FailsafeOptions = FailsafeOptions()):
        """faults: what the sensors and the air do wrong (sim/faults.py), None: nothing; failsafe_options: the
        policy's thresholds the runner applies itself (the phone IMU's gap; the state source has its own)."""
        ap_ratio, ctrl_ratio = physics_hz / autopilot_options.rate_hz, physics_hz / control_hz
        if ap_ratio < 1 or ctrl_ratio < 1 or ap_ratio % 1 or ctrl_ratio % 1:
            raise ValueError(f"physics_hz ({physics_hz}) must be a whole multiple of the autopilot rate "
                             f"({autopilot_options.rate_hz}) and of control_hz ({control_hz})")
        self.ap_every, self.ctrl_every = int(ap_ratio), int(ctrl_ratio)
        if not motor_lag:  # ideal motors: the firmware has no lag to invert
            autopilot_options = replace(autopilot_options, motor_lag_compensation=False)
        self.physics_hz = physics_hz
        self.mission = mission
        self.params = params
        self.on_frame = on_frame
        self.failsafe = ""
        self.faults = faults if faults else None
        self.failsafe_options = failsafe_options
        self.actions: list[dict] = []  # the runner's own failsafe actions (IMU gap, the autopilot's)
        self.dt = 1.0 / physics_hz
        self.camera = None
        self.client = new_physics_client(self.dt)
        try:
            self.room = room_builder(self.client, seed) if room_builder else None
            d0 = mission.sample(0.0)
            p0 = np.array([d0.p_w[0], d0.p_w[1], -FRAME_HALF_HEIGHT]) if p0_w is None else np.asarray(
                p0_w, float)
            self.vehicle = Vehicle(self.client, params, p0, d0.yaw, self.dt, motor_lag)
            link_phone, link_ap = pipe_pair()
            self.autopilot = Autopilot(params, link_ap, sensor_rng(seed, "autopilot_imu"), autopilot_options,
                                       R0_wb=self.vehicle.state.R_wb)
            kwargs = {} if position_gains is None else {"gains": position_gains}
            self.phone = Phone(params, mission, link_phone, **kwargs)
            self.phone_imu = ImuModel(replace(phone_imu, rate_hz=float(control_hz)), sensor_rng(seed, "phone_imu"))
            self.vicon = Vicon(vicon, sensor_rng(seed, "vicon"))
            self.state_source = None
            self.camera = camera_factory(self.client, self.room, seed) if camera_factory else None
            s0 = self.vehicle.state
            self.state_source = state_source_factory(NavEstimate(0.0, s0.R_wb, s0.p_w, np.zeros(3))) \
                if state_source_factory else None
        except BaseException:
            self.close()
            raise

    def run(self, progress: Callable[[float, float], None] | None = None,
            duration: float | None = None) -> FlightResult:
        """Fly the mission (or its first ``duration`` seconds). progress(t, T) is called every second. Without a
        ``duration``, a failsafe's landing ends the run: 1 s past the phone's landing mission, or 1 s past the
        autopilot's disarm (at most EXTRA_S past the mission's end)."""
        T = self.mission.duration if duration is None else duration
        n_steps = int(math.ceil(T * self.physics_hz))
        self._n_end, self._n_max = n_steps, n_steps + (int(self.EXTRA_S * self.physics_hz) if duration is None else 0)
        self._free_end = duration is None  # a failsafe may end the run (see _fly_until)
        wall0 = time.perf_counter()
        try:
            log, crashed, reason, n_frames = self._loop(n_steps, T, progress)
        finally:
            self._close_camera()
        wall = time.perf_counter() - wall0
        completed = (not crashed) and not self.failsafe and n_steps * self.dt >= self.mission.duration - 1e-6
        ep = self.autopilot.endpoint
        actions = sorted(list(getattr(self.state_source, "failsafe_actions", [])) + self.actions,
                         key=lambda a: a["t_s"])
        f = self.faults
        return FlightResult(log.as_arrays(self.vicon), PHASES, completed, crashed, reason, self.vehicle.t, wall,
                            {"mavlink_bad_packets": ep.bad_packets, "mavlink_received": ep.received,
                             "camera_frames": n_frames}, self.failsafe,
                            self.state_source.records() if hasattr(self.state_source, "records") else None,
                            actions, f.applied() if f is not None else [], list(f.events) if f is not None else [])

    EXTRA_S = 30.0
    """Longest a failsafe landing may run past the mission's end [s]."""

    def _fly_until(self, t_end: float) -> None:
        """A failsafe took over: without a given duration the run ends at t_end [s] (at most EXTRA_S past the
        mission), sooner or later than the mission would have."""
        if self._free_end:
            self._n_end = min(int(math.ceil(t_end * self.physics_hz)), self._n_max)

    def _loop(self, n_steps: int, T: float, progress) -> tuple[FlightLog, bool, str, int]:
        log = FlightLog()
        veh, ap, phone, cam = self.vehicle, self.autopilot, self.phone, self.camera
        ctrl_every, ap_every, dt = self.ctrl_every, self.ap_every, self.dt
        check_every = max(1, round(0.02 / dt))
        next_frame, frame_idx, n_frames = 0.0, 0, 0
        state = veh.state
        # Each IMU sample integrates the acceleration over its own interval: keep v at its previous sample.
        v_ap = state.v_w
        phone_imu = PhoneImuSampler(self.phone_imu, ctrl_every * dt, state.v_w, state.R_wb)
        self._crash = CrashCheck(veh, self.room)
        faults = self.faults
        wind = faults is not None and faults.has_wind
        self._last_est = StateEstimate(0.0, state.p_w, np.zeros(3), state.R_wb, None)
        self._t_imu_ok, self._silent = 0.0, False  # the last phone IMU sample's time; the phone stopped sending
        self._ap_state = (False, False)  # the autopilot's (failsafe, armed) at the last control step
        for k in range(self._n_max):
            if k >= self._n_end:
                break
            t = k * dt
            if cam is not None:
                if t >= next_frame - 1e-9:
                    cam.capture(frame_idx, t, state.R_wb, state.p_w)
                    frame_idx += 1
                    next_frame = frame_idx / cam.rate_hz
                if k % ctrl_every == 0:  # frames reach the phone before its control step at t
                    frames = cam.deliver(t) if faults is None else faults.frames(t, cam.deliver(t))
                    for frame in frames:
                        n_frames += 1
                        if self.on_frame is not None:
                            self.on_frame(frame, t)
                        if self.state_source is not None and not self._silent:
                            self.state_source.on_frame(frame)
            if k % ctrl_every == 0:
                # the phone IMU's sample: mean acceleration and mean rate over its interval
                imu = phone_imu.sample(t, state)
                if faults is not None:
                    imu = faults.imu(imu)  # None: the sample is lost
                if self.state_source is None:
                    est = StateEstimate(t, state.p_w, state.v_w, state.R_wb, state.a_w)
                elif imu is None or self._silent:
                    est = self._imu_lost(t)
                else:
                    est = self.state_source.on_imu(EstImuSample(t, imu.accel_b, imu.gyro_b))
                    self._last_est, self._t_imu_ok = est, t
                    if not self.failsafe and getattr(self.state_source, "diverged", None):
                        self.failsafe = f"{self.state_source.diverged} at t = {t:.2f} s"
                        o = getattr(self.state_source, "failsafe_options", self.failsafe_options)
                        m = MissionOptions(ground_z=GROUND_Z)  # touchdown speed from the flare on, past the floor
                        m = replace(m, ground_z=m.ground_z + o.land_past_floor_m,
                                    flare_height=m.flare_height + o.land_past_floor_m)
                        phone.mission = hold_and_land(t, est.p_w, est.R_wb, m, o)
                        self._fly_until(phone.mission.duration + 1.0)
                if self._silent:  # the phone sends nothing: the autopilot's failsafe has the vehicle
                    d, cmd = phone.last_desired or phone.mission.sample(t), None
                    phase = "land" if ap.armed else "done"
                else:
                    d, cmd, phase = phone.step(est)
                if self._ap_state != (ap.failsafe, ap.armed):
                    self._autopilot_changed(t)
                self._log(log, t, state, imu, est, d, cmd, phase)
                if progress is not None and k % (ctrl_every * 200) == 0:
                    progress(t, T)
            if k % ap_every == 0:
                a_ap = (state.v_w - v_ap) / (ap_every * dt)
                v_ap = state.v_w
                f_b = state.R_wb.T @ (a_ap - GRAVITY_W)
                veh.command_motors(ap.step(t, f_b, state.omega_b))
            if wind:
                veh.set_wind(faults.wind_w(t))
            k1 = k + 1  # read the state back only if someone samples it at the next step
            state = veh.step(k1 % ap_every == 0 or k1 % ctrl_every == 0 or k1 % check_every == 0
                             or (cam is not None and k1 * dt >= next_frame - 1e-9))
            if k1 % check_every == 0:  # every 20 ms, on a freshly read state
                crashed, reason = self._crash_check(state)
                if crashed:
                    return log, True, reason, n_frames
        return log, False, "", n_frames

    def _imu_lost(self, t: float) -> StateEstimate:
        """No phone IMU sample at t [s]: coast on the last estimate (constant velocity, attitude held); after
        ``max_imu_gap_s`` without one the phone stops sending setpoints (and feeding its estimator) for good
        and the autopilot's failsafe lands."""
        e = self._last_est
        gap = t - self._t_imu_ok
        if self._silent:  # the estimate is not used any more: frozen where it was
            return StateEstimate(t, e.p_w, e.v_w, e.R_wb, None)
        if gap > self.failsafe_options.max_imu_gap_s:
            self._silent = True
            self._last_est = StateEstimate(t, e.p_w + e.v_w * (t - e.t), np.zeros(3), e.R_wb, None)
            cause = (f"no phone IMU sample for {gap:.2f} s: the phone stops sending setpoints, the autopilot's "
                     "failsafe lands")
            self.actions.append({"t_s": t, "action": "land", "cause": cause})
            self._fly_until(t + self.EXTRA_S)  # until the autopilot disarms (see _autopilot_changed)
            if not self.failsafe:
                self.failsafe = f"no phone IMU sample for {gap:.2f} s at t = {t:.2f} s (the autopilot lands)"
        return StateEstimate(t, e.p_w + e.v_w * (t - e.t), e.v_w, e.R_wb, None)

    def _autopilot_changed(self, t: float) -> None:
        """Log the autopilot's own failsafe starting, ending and landing (its status texts)."""
        ap = self.autopilot
        was_failsafe, was_armed = self._ap_state
        self._ap_state = (ap.failsafe, ap.armed)
        if ap.failsafe != was_failsafe or (was_failsafe and was_armed and not ap.armed):
            text = ap.events[-1] if ap.events else ("failsafe" if ap.failsafe else "failsafe over")
            self.actions.append({"t_s": t, "action": "autopilot", "cause": text})
        if was_failsafe and was_armed and not ap.armed and self._silent:  # landed: 1 s more, then stop
            self._fly_until(t + 1.0)

    def _log(self, log: FlightLog, t: float, state, imu, est: StateEstimate, d, cmd, phase: str) -> None:
        """One 200 Hz row: truth, the phone IMU sample as the phone got it (NaN: lost to a fault), the
        controller's estimate, the setpoint."""
        if imu is None:
            imu = _LOST_IMU
        R_d = cmd.R_c if cmd is not None else so3.from_euler_zyx(0.0, 0.0, d.yaw)
        log.append(t=t, p_w=state.p_w, v_w=state.v_w, R_wb=state.R_wb, omega_b=state.omega_b, p_d=d.p_w,
                   v_d=d.v_w, a_d=d.a_w, yaw_d=d.yaw, R_d=R_d, phase=PHASES.index(phase),
                   thrust=cmd.thrust if cmd is not None else 0.0, motor_f=self.vehicle.motors.f,
                   imu_accel_b=imu.accel_b, imu_gyro_b=imu.gyro_b, imu_b_a=self.phone_imu.b_a.copy(),
                   imu_b_g=self.phone_imu.b_g.copy(), p_est=est.p_w, v_est=est.v_w, R_est=est.R_wb)

    def _crash_check(self, s) -> tuple[bool, str]:
        """Called every 20 ms on a fresh state (sim/crash_check.py)."""
        return self._crash.check(s)

    def _close_camera(self) -> None:
        if self.camera is not None:
            self.camera.close()
            self.camera = None

    def close(self) -> None:
        """Release the camera (render process) and the physics client; idempotent."""
        self._close_camera()
        close_physics_client(self.client)
