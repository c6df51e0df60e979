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
from phonepilot.failsafe import hold_and_land
from phonepilot.phone import Phone, StateEstimate
from phonepilot.seeds import sensor_rng
from sim.autopilot import Autopilot, AutopilotOptions
from sim.crash_check import CrashCheck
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


GRAVITY_W = np.array([0.0, 0.0, GRAVITY])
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
                 on_frame: Callable | None = None, state_source_factory: Callable | None = None):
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
        """Fly the mission (or its first ``duration`` seconds). progress(t, T) is called every second."""
        T = self.mission.duration if duration is None else duration
        n_steps = int(math.ceil(T * self.physics_hz))
        wall0 = time.perf_counter()
        try:
            log, crashed, reason, n_frames = self._loop(n_steps, T, progress)
        finally:
            self._close_camera()
        wall = time.perf_counter() - wall0
        completed = (not crashed) and not self.failsafe and n_steps * self.dt >= self.mission.duration - 1e-6
        ep = self.autopilot.endpoint
        return FlightResult(log.as_arrays(self.vicon), PHASES, completed, crashed, reason, self.vehicle.t, wall,
                            {"mavlink_bad_packets": ep.bad_packets, "mavlink_received": ep.received,
                             "camera_frames": n_frames}, self.failsafe,
                            self.state_source.records() if hasattr(self.state_source, "records") else None)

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
        for k in range(n_steps):
            t = k * dt
            if cam is not None:
                if t >= next_frame - 1e-9:
                    cam.capture(frame_idx, t, state.R_wb, state.p_w)
                    frame_idx += 1
                    next_frame = frame_idx / cam.rate_hz
                if k % ctrl_every == 0:  # frames reach the phone before its control step at t
                    for frame in cam.deliver(t):
                        n_frames += 1
                        if self.on_frame is not None:
                            self.on_frame(frame, t)
                        if self.state_source is not None:
                            self.state_source.on_frame(frame)
            if k % ctrl_every == 0:
                # the phone IMU's sample: mean acceleration and mean rate over its interval
                imu = phone_imu.sample(t, state)
                if self.state_source is None:
                    est = StateEstimate(t, state.p_w, state.v_w, state.R_wb, state.a_w)
                else:
                    est = self.state_source.on_imu(EstImuSample(t, imu.accel_b, imu.gyro_b))
                    if not self.failsafe and getattr(self.state_source, "diverged", None):
                        self.failsafe = f"{self.state_source.diverged} at t = {t:.2f} s"
                        phone.mission = hold_and_land(t, est.p_w, est.R_wb, MissionOptions(ground_z=GROUND_Z))
                d, cmd, phase = phone.step(est)
                self._log(log, t, state, imu, est, d, cmd, phase)
                if progress is not None and k % (ctrl_every * 200) == 0:
                    progress(t, T)
            if k % ap_every == 0:
                a_ap = (state.v_w - v_ap) / (ap_every * dt)
                v_ap = state.v_w
                f_b = state.R_wb.T @ (a_ap - GRAVITY_W)
                veh.command_motors(ap.step(t, f_b, state.omega_b))
            k1 = k + 1  # read the state back only if someone samples it at the next step
            state = veh.step(k1 % ap_every == 0 or k1 % ctrl_every == 0 or k1 % check_every == 0
                             or (cam is not None and k1 * dt >= next_frame - 1e-9))
            if k1 % check_every == 0:  # every 20 ms, on a freshly read state
                crashed, reason = self._crash_check(state)
                if crashed:
                    return log, True, reason, n_frames
        return log, False, "", n_frames

    def _log(self, log: FlightLog, t: float, state, imu, est: StateEstimate, d, cmd, phase: str) -> None:
        """One 200 Hz row: truth, the phone IMU sample, the controller's estimate, the setpoint."""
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
