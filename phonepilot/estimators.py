"""State sources for the phone's controller: the simulator's truth, or the VIO pipeline (smoother + front).

A state source takes the phone IMU's samples (200 Hz) and the camera's frames (after their latency) and gives
the controller's StateEstimate at each control step.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import replace

import numpy as np

from control import so3
from control.params import GRAVITY
from estimator.front import PreintegrationFront
from estimator.frontend import CameraIntrinsics, Frontend, FrontendOptions
from estimator.imu_calibration import ImuCalibration
from estimator.rest import gravity_attitude
from estimator.smoother import Smoother, SmootherOptions
from estimator.types import FeatureFrame, ImuSample, NavEstimate
from phonepilot.failsafe import DivergenceMonitor, FailsafeOptions, ImuGate
from phonepilot.phone import StateEstimate
from phonepilot.vio_data import intrinsics_of


def static_attitude(accel_b: np.ndarray, yaw: float) -> np.ndarray:
    """R_wb (3, 3) at rest: roll and pitch from the mean specific force accel_b (3,) [m/s^2] (gravity alignment),
    yaw [rad] the pad's known heading (the world frame's definition)."""
    roll, pitch, _ = so3.euler_zyx(gravity_attitude(accel_b))
    return so3.from_euler_zyx(roll, pitch, yaw)


class VioStateSource:
    """A VIO pipeline as the controller's state source: the phone IMU at 200 Hz and the camera's frames (after
    their latency) in, the state for every control step out. Subclasses pair a 30 Hz backend with a 200 Hz
    filter (:class:`SmootherStateSource`: smoother + preintegration front; :class:`EkfStateSource`: the paper's
    EKF VIO + UKF); this class holds what they share, so both see the same inputs in the same way.

    Starts from the pad's known position and yaw (as a user places the vehicle): until ``start_time`` (the
    take-off) the vehicle sits on the pad with its motors off; the mean IMU readings there give roll and pitch
    (gravity alignment) and the gyro bias; of the accelerometer bias only its component along gravity is known
    (the magnitude's excess over g), across gravity it starts at zero (at rest it cannot be told from a tilt;
    the prior's tilt sigma ``tilt_sigma`` covers it), and the backend starts then with zero velocity
    (``initial.R_wb`` is used only for its yaw, and as a whole only if under 0.5 s of rest was seen). Takes the
    landmark camera's observations (pixels, converted to normalised coordinates with the camera model) or
    rendered images, which go through the OpenCV front end with the gyro's rotation between frames as its
    prior."""

    tilt_sigma = 0.05 / GRAVITY
    """Initial roll/pitch sigma [rad]: the phone IMU's accelerometer turn-on bias (0.05 m/s^2) over g."""

    def __init__(self, initial: NavEstimate, camera_model, T_bc: np.ndarray, start_time: float = 0.0,
                 images: bool = False, frontend_options: FrontendOptions | None = None,
                 failsafe: FailsafeOptions = FailsafeOptions(), imu_calibration: ImuCalibration | None = None):
        """camera_model: the simulator's CameraModel, or (a dataset's camera) an estimator CameraIntrinsics,
        whose rotation in the body is then T_bc's (4, 4). images: frames are rendered images (through the
        front end, with a gyro prior) rather than the landmark camera's tracks. frontend_options: the front
        end's (default FrontendOptions()). failsafe: thresholds of the divergence checks (``diverged``).
        imu_calibration: the IMU's measured scale/misalignment; every sample is corrected to inv(M) y on
        arrival (:meth:`on_imu`), before the static initialisation, the estimators and the front end's gyro
        prior see it (the biases estimated are then inv(M) b). None: readings used as they are."""
        self.imu_calibration = imu_calibration
        self.model = camera_model
        self.images = images
        if isinstance(camera_model, CameraIntrinsics):
            intrinsics, R_bc = camera_model, np.asarray(T_bc, float)[:3, :3]
            self._to_normalised = camera_model.undistort
        else:
            intrinsics, R_bc = intrinsics_of(camera_model), camera_model.R_bc
            self._to_normalised = camera_model.pixels_to_normalised
        self.intrinsics = intrinsics
        self.frontend = Frontend(intrinsics, frontend_options or FrontendOptions()) if images else None
        self._R_bc = np.asarray(R_bc, float)
        self._gyro_R = deque(maxlen=64)  # (t, R_b0b): the gyro-integrated attitude, for the front end's prior
        self._R_acc = np.eye(3)
        self._t_prev_imu = initial.t
        self._R_at_prev_frame = None
        self._initial = initial
        self.start_time = start_time
        self._static: list = []
        self.latest: NavEstimate | None = None
        self.failsafe_options = failsafe
        self.monitor: DivergenceMonitor | None = None  # from the backend's start
        self.imu_gate = ImuGate(failsafe)
        self.vio_estimates: list[NavEstimate] = []  # the backend's estimates (with covariance)
        self.timing: dict[str, list[float]] = {"frontend_ms": [], "backend_keyframe_ms": [],
                                               "backend_frame_ms": [], "front_us": []}
        self._t_imu = -np.inf  # the newest IMU sample's time [s]
        self._waiting: deque = deque()  # frames stamped ahead of the IMU, waiting for it (frame_wait_s)

    frame_wait_s = 0.0
    """A frame stamped more than this after the newest IMU sample [s] waits until the IMU reaches within this
    of its stamp (a wrong stamp or a camera-IMU time offset: the 200 Hz front takes no anchor ahead of it)."""

    @property
    def initial_estimate(self) -> NavEstimate:
        """The start state: the given one, then (once started) the static start's attitude and biases."""
        return self._initial

    def forget_static_samples(self, keep: int) -> None:
        """Once over 2 ``keep``, keep only the newest ``keep`` pad samples gathered before the take-off (a long wait
        on the pad would otherwise grow them without bound; the static start averages the newest)."""
        if len(self._static) > 2 * keep:
            del self._static[:-keep]

    # ------------------------------------------------------------------ what a pipeline provides
    @property
    def started(self) -> bool:
        """Whether the backend runs (after the take-off's static initialisation)."""
        raise NotImplementedError

    def _start(self, initial: NavEstimate, tilt_sigma: float | None, s: ImuSample) -> NavEstimate:
        """Start backend and 200 Hz filter at ``initial`` (stamped s.t, the first IMU sample s after the
        take-off; tilt_sigma [rad]: the roll/pitch prior's, None: the backend's default); return the first
        200 Hz state."""
        raise NotImplementedError

    def _propagate(self, s: ImuSample) -> NavEstimate:
        """Feed one IMU sample to backend and 200 Hz filter; return the 200 Hz state (appends front_us)."""
        raise NotImplementedError

    def _update(self, ff: FeatureFrame, gray: np.ndarray | None) -> None:
        """One frame's tracks into the backend, its estimate (if any) into the 200 Hz filter."""
        raise NotImplementedError

    def _last_frame_t(self) -> float:
        raise NotImplementedError

    def records(self) -> dict:
        """What the run keeps of the estimator: backend estimates, per-call timings (wall clock), health."""
        raise NotImplementedError

    # ------------------------------------------------------------------ shared
    def on_imu(self, s: ImuSample) -> StateEstimate:
        if self.imu_calibration is not None:  # the one place the calibration is applied
            s = ImuSample(s.t, *self.imu_calibration.apply(s.accel_b, s.gyro_b))
        e, floor_z = self.latest, self._initial.p_w[2]  # NED: the pad's height, z down
        airborne = e is None or e.p_w[2] < floor_z - self.failsafe_options.imu_gate_above_m
        a, g = self.imu_gate(s.t, s.accel_b, s.gyro_b, active=airborne)  # a spike: the last good sample instead
        if a is not s.accel_b:
            s = ImuSample(s.t, a, g)
        gap, self._t_imu = s.t - self._t_imu, s.t
        if self.started and self.latest is not None and gap > self.failsafe_options.restart_gap_s:
            return self._restart_after_gap(s, gap)
        if not self.started:
            i = self._initial
            if s.t < self.start_time:  # on the pad, motors off: static, the IMU reads its biases
                self._static.append((np.asarray(s.accel_b, float), np.asarray(s.gyro_b, float)))
                return StateEstimate(s.t, i.p_w, i.v_w, i.R_wb, None)
            R_wb, b_a, b_g, tilt = i.R_wb, i.b_a, i.b_g, None
            if len(self._static) >= 100:  # at least 0.5 s at rest: the estimator's own tilt and gyro bias
                acc = np.mean([a for a, _ in self._static[20:]], axis=0)  # skip the first 0.1 s
                b_g = np.mean([g for _, g in self._static[20:]], axis=0)
                R_wb = static_attitude(acc, so3.euler_zyx(i.R_wb)[2])
                # along gravity the bias is the magnitude's excess over g; across it a bias reads as a tilt
                # (the flight's attitude changes tell them apart), so it starts at zero there
                f_hat = acc / np.linalg.norm(acc)
                b_a = f_hat * (np.linalg.norm(acc) - GRAVITY)
                tilt = self.tilt_sigma
            self._initial = NavEstimate(s.t, R_wb, i.p_w, i.v_w, b_a, b_g)
            self.monitor = DivergenceMonitor(s.t, self.failsafe_options)
            self._t_prev_imu = s.t
            est = self._start(self._initial, tilt, s)
            return StateEstimate(est.t, est.p_w, est.v_w, est.R_wb, None)
        if self.images:  # the front end's rotation prior between frames
            self._R_acc = self._R_acc @ so3.exp(np.asarray(s.gyro_b) * (s.t - self._t_prev_imu))
            self._t_prev_imu = s.t
            self._gyro_R.append((s.t, self._R_acc))
        est = self._propagate(s)
        self.latest = est
        self.monitor.check(s.t, est.p_w, est.v_w)
        while self._waiting and self._waiting[0].t_capture <= s.t + self.frame_wait_s:
            self._use(self._waiting.popleft())
        return StateEstimate(est.t, est.p_w, est.v_w, est.R_wb, None)

    def _restart_after_gap(self, s: ImuSample, gap: float) -> StateEstimate:
        """The IMU was lost for gap [s]: re-initialise the 200 Hz filter at s.t from its last estimate carried at
        constant velocity, turned at the rate of s (the first sample after the gap, which the backend holds over
        it too; a turn would otherwise leave the attitude behind by rate x gap); the failsafe policy's
        re-initialise; the backend keeps its state and landmarks."""
        e = self.latest
        R_wb = so3.orthonormalize(e.R_wb @ so3.exp((np.asarray(s.gyro_b, float) - e.b_g) * gap))
        start = NavEstimate(s.t, R_wb, e.p_w + e.v_w * gap, e.v_w, e.b_a, e.b_g)
        why = (f"no IMU sample for {gap:.2f} s: the 200 Hz filter restarted from the last estimate carried at "
               "constant velocity and turn rate")
        est = self._restart(start, s)
        self.monitor.reinitialised(s.t, why)
        self.latest = est
        self.monitor.check(s.t, est.p_w, est.v_w)
        return StateEstimate(est.t, est.p_w, est.v_w, est.R_wb, None)

    def _restart(self, start: NavEstimate, s: ImuSample) -> NavEstimate:
        """After an IMU gap: the 200 Hz filter restarts at ``start`` (stamped s.t, s the first sample after
        the gap); the backend takes s and bridges the gap. Returns the state now."""
        raise NotImplementedError

    @property
    def failsafe_actions(self) -> list[dict]:
        """Every failsafe action of the health checks (IMU test, divergence monitor), oldest first."""
        acts = self.imu_gate.actions + (self.monitor.actions if self.monitor is not None else [])
        return sorted(acts, key=lambda a: a["t_s"])

    @property
    def diverged(self) -> str | None:
        """Why the estimate is not to be trusted any more (the first failed health check), or None."""
        return None if self.monitor is None else self.monitor.reason

    def _gyro_attitude_at(self, t: float) -> np.ndarray:
        best = self._gyro_R[0][1] if self._gyro_R else np.eye(3)
        for t_k, R_k in self._gyro_R:
            if t_k <= t + 1e-9:
                best = R_k
        return best

    def on_frame(self, frame) -> None:
        if not self.started or not np.isfinite(frame.t_capture) or frame.t_capture <= self._last_frame_t():
            return  # the frame of the initial state itself; or a repeated, late or wrongly stamped one
        if frame.t_capture > self._t_imu + self.frame_wait_s or self._waiting:  # wait, in stamp order
            if not self._waiting or frame.t_capture > self._waiting[-1].t_capture:
                self._waiting.append(frame)
            return
        self._use(frame)

    def _anchor_due(self) -> bool:
        """Whether the front end refines its tracks against their anchors on this frame (every frame here; a
        backend that uses only keyframes narrows it)."""
        return True

    def _use(self, frame) -> None:
        """One frame (stamped after the last one used, the IMU near its stamp) through the front end (an
        image) and into the backend."""
        if frame.t_capture <= self._last_frame_t():
            return
        gray = getattr(frame, "gray", None)
        if gray is not None:  # a rendered image: the front end tracks it
            if self.frontend is None:
                raise ValueError(f"{type(self).__name__} got an image frame; construct it with images=True")
            R_now = self._gyro_attitude_at(frame.t_capture)
            prior = None
            if self._R_at_prev_frame is not None:
                R_b0b1 = self._R_at_prev_frame.T @ R_now
                prior = self._R_bc.T @ R_b0b1.T @ self._R_bc
            self._R_at_prev_frame = R_now
            ff = self.frontend.process(frame.t_capture, gray, prior, anchor=self._anchor_due())
            self.timing["frontend_ms"].append(float(ff.stats.get("ms", float("nan"))))
        else:  # the landmark camera's tracks
            uv = np.asarray(frame.uv, float).reshape(-1, 2)
            xy = self._to_normalised(uv) if len(uv) else np.zeros((0, 2))  # a frame without tracks
            ff = FeatureFrame(frame.t_capture, np.asarray(frame.track_ids), uv, xy,
                              descriptors=getattr(frame, "descriptors", None))
        self._update(ff, gray)


SMOOTHER_IMAGE_CHANGES: dict = {"pixel_sigma": 2.0 / 228.5, "huber_k": 1.0, "gate_sigmas": 2.0,
                                "persistent_landmarks": 0}
"""What :func:`smoother_options_for_images` changes from SmootherOptions() for KLT tracks on rendered images, and
why. Measured on recorded rendered flights (truth-controlled figure-8s) replayed through this class as a rendered
flight feeds it (images, map search on).

- ``pixel_sigma`` 2 px. The front end's tracks are anchored (estimator/track_anchor.py): before, their error was
  a random walk plus the patch's view change (0.4 px median, 1 px p90 after 160 frames) that the smoother cannot
  model per track, and 3 px was needed (1 / 1.5 / 2 / 4 px gave a largest NEES of 27 / 16 / 11 / 3.9 over the
  slow flights). With anchored tracks, ATE [mm] / position NEES at 3 / 2 / 1.5 px: 0.5 m/s seed 0 15.8 / 2.6,
  16.6 / 3.7, 16.3 / 4.7; seed 2 11.9 / 2.0, 9.9 / 2.8, 9.5 / 3.3; 0.9 m/s seed 0 15.1 / 1.2, 12.5 / 1.4,
  11.3 / 1.8; 1.8 m/s seed 1 22.6 / 3.0, 20.0 / 5.4, 19.0 / 7.0 (unanchored at 3 px: 41.4 / 8.6, 49.3 / 7.3,
  18.7 / 1.8, 24.7 / 5.1). 2 px: most of the accuracy, NEES still near 3.
- ``gate_sigmas`` 2 (a 4 px gate): the gate is in sigmas; at 3 px and 6 sigmas (18 px) it let slipping tracks
  through, which at 1.8 / 2.3 m/s cost 24.5 / 27.4 mm ATE (gate 1 sigma: 15.4 / 18.0 mm).
- ``huber_k`` 1.0: 0.5-2 mm better ATE than 1.5 at 3 px, NEES the same.
- ``persistent_landmarks`` 0: ORB views of one rendered point differ too much to re-identify it, and the points
  kept in the smoother are then missing from the searched map: 0.9 m/s seed 0 ATE 14.1 mm without, 18.2 mm
  with 40 (and 4x the keyframe time); the map search bounds the drift on images."""


def smoother_options_for_images(**changes) -> SmootherOptions:
    """SmootherOptions for KLT tracks on rendered camera images (estimator/frontend.py, the 320 x 240 camera),
    ``changes`` applied on top: see :data:`SMOOTHER_IMAGE_CHANGES`."""
    return replace(SmootherOptions(), **{**SMOOTHER_IMAGE_CHANGES, **changes})


class SmootherStateSource(VioStateSource):
    """The GTSAM fixed-lag smoother at the keyframes, carried to every IMU sample by the preintegration front
    (see :class:`VioStateSource` for the start on the pad and the frames)."""

    def __init__(self, initial: NavEstimate, camera_model, options: SmootherOptions | None = None,
                 start_time: float = 0.0, images: bool = False, frontend_options: FrontendOptions | None = None,
                 failsafe: FailsafeOptions = FailsafeOptions(), imu_calibration: ImuCalibration | None = None):
        """options: the smoother's (its T_bc is the camera's rotation when camera_model is a
        CameraIntrinsics; default :func:`smoother_options_for_images` with images, else SmootherOptions():
        KLT tracks on rendered images drift, the landmark camera's points do not); the rest as
        :class:`VioStateSource`."""
        if options is None:
            options = smoother_options_for_images() if images else SmootherOptions()
        super().__init__(initial, camera_model, options.T_bc, start_time, images, frontend_options, failsafe,
                         imu_calibration)
        self.smoother = Smoother(options, camera=self.intrinsics if images else None)
        self.front = PreintegrationFront()
        self._keyframes = 0

    @property
    def started(self) -> bool:
        return self.smoother.initialized

    def _last_frame_t(self) -> float:
        return self.smoother.t_frame

    def _anchor_due(self) -> bool:
        return self.smoother.keyframe_due()

    def records(self) -> dict:
        """Also the smoother's whole graph (``Recording``, None unless options.record_graph)."""
        return {"vio": list(self.vio_estimates), "timing": {k: list(v) for k, v in self.timing.items()},
                "health": dict(self.smoother.health), "recording": self.smoother.recorded}

    def _start(self, initial: NavEstimate, tilt_sigma: float | None, s: ImuSample) -> NavEstimate:
        sigmas = None
        if tilt_sigma is not None:
            p = self.smoother.options.prior
            sigmas = replace(p, rotation=max(p.rotation, tilt_sigma))
        self.smoother.initialize(initial, sigmas)
        self.front.add_imu(s)
        return self.front.set_anchor(initial)

    def _restart(self, start: NavEstimate, s: ImuSample) -> NavEstimate:
        """The smoother bridges the gap (its next IMU factor holds this sample over it) and keeps its landmarks;
        the 200 Hz front, which cannot integrate a gap, restarts at ``start`` until the next keyframe."""
        self.smoother.add_imu(s)
        self.front = PreintegrationFront(self.front.options)
        self.front.add_imu(s)
        return self.front.set_anchor(start)

    def _propagate(self, s: ImuSample) -> NavEstimate:
        self.smoother.add_imu(s)
        if not self.front.anchored:
            self.front.add_imu(s)
            return self.front.set_anchor(self._initial)
        t0 = time.perf_counter()
        est = self.front.add_imu(s)
        self.timing["front_us"].append(1e6 * (time.perf_counter() - t0))
        return est

    def _update(self, ff: FeatureFrame, gray: np.ndarray | None) -> None:
        t0 = time.perf_counter()
        est = self.smoother.add_frame(ff, image=gray)
        self.timing["backend_frame_ms"].append(1e3 * (time.perf_counter() - t0))
        kf = self.smoother.health.get("keyframes", 0)
        if est is not None and kf != self._keyframes:  # a new keyframe estimate: re-anchor the front
            self._keyframes = kf
            self.timing["backend_keyframe_ms"].append(float(self.smoother.health["last_update_ms"]))
            self.vio_estimates.append(est)
            h = self.smoother.health
            # "seeing" counts the frame's tracks until the smoother first uses landmarks (on the pad and in the
            # vertical take-off nothing has the parallax to become one), then the landmarks it used
            self.monitor.on_keyframe(est.t, len(ff), h["resets"], est.cov, h.get("last_error", ""),
                                     landmarks_used=h["tracks_used"], landmarks_failed=h.get("tracks_failed"))
            self.front.set_anchor(est)


class EkfStateSource(VioStateSource):
    """The paper's pipeline (Sec. IV): the EKF VIO at every camera frame, its pose fused at 200 Hz by the UKF,
    which replays the IMU samples buffered since the pose's capture (the VIO latency). Same inputs, start on
    the pad and front end as :class:`SmootherStateSource`."""

    def __init__(self, initial: NavEstimate, camera_model, options=None, ukf_options=None,
                 start_time: float = 0.0, images: bool = False, frontend_options: FrontendOptions | None = None,
                 failsafe: FailsafeOptions = FailsafeOptions(), imu_calibration: ImuCalibration | None = None,
                 T_bc: np.ndarray | None = None):
        """options: EkfOptions (default EkfOptions.for_images() with images, else EkfOptions(): KLT tracks on
        rendered images drift, the landmark camera's points do not); ukf_options: UkfOptions (default
        UkfOptions()); T_bc (4, 4): the camera in the body (default the camera model's, else
        SmootherOptions().T_bc)."""
        from estimator.ekf import EkfOptions, EkfVio
        from estimator.ukf import Ukf, UkfOptions
        if T_bc is None:
            T_bc = getattr(camera_model, "T_bc", None)
            T_bc = np.asarray(SmootherOptions().T_bc if T_bc is None else T_bc, float)
        super().__init__(initial, camera_model, T_bc, start_time, images, frontend_options, failsafe,
                         imu_calibration)
        if options is None:
            options = EkfOptions.for_images() if images else EkfOptions()
        self.ekf = EkfVio(options, np.asarray(T_bc, float), camera=self.intrinsics)
        self.ukf = Ukf(ukf_options or UkfOptions())
        self.timing["front_update_us"] = []  # the UKF's pose updates with their replay

    @property
    def started(self) -> bool:
        return self.ekf.initialized

    def _last_frame_t(self) -> float:
        return self.ekf.t_frame

    def records(self) -> dict:
        return {"vio": list(self.vio_estimates), "timing": {k: list(v) for k, v in self.timing.items()},
                "health": dict(self.ekf.health), "recording": None}

    static_bias_inflation = 3.0
    """After a static start the EKF's initial gyro-bias sigma, and its accelerometer-bias sigma along gravity,
    are this many times what the pad's mean readings leave of them (floored, capped at the prior's) [-]."""
    static_gyro_bias_floor = 2e-4
    """Least gyro-bias sigma after a static start [rad/s] (10 s of the design's bias walk, 2e-5 rad/s^2/sqrt(Hz),
    times 3)."""
    uncalibrated_scale_error = 5e-3
    """Scale/misalignment error per entry of an IMU without a calibration (or one that does not state its
    residual) [-]: the design's 0.5 %."""

    def _static_bias_sigmas(self) -> tuple[float, float]:
        """(gyro bias [rad/s], accel bias along gravity [m/s^2]) sigmas the static start leaves: the standard
        error of the pad's mean gyro reading, and for the accelerometer the scale error along gravity (the
        calibration's residual per entry, else ``uncalibrated_scale_error``, times g) with its magnitude's
        standard error; each times ``static_bias_inflation``, capped at the prior's sigmas."""
        p = self.ekf.options.prior
        acc = np.array([a for a, _ in self._static[20:]])
        gyro = np.array([g for _, g in self._static[20:]])
        k, n = self.static_bias_inflation, len(gyro)
        sem_g = float(np.max(np.std(gyro, axis=0))) / np.sqrt(n)
        b_g = min(p.gyro_bias, max(k * sem_g, self.static_gyro_bias_floor))
        res = getattr(self.imu_calibration, "residual_std", None)
        scale = res if res is not None else self.uncalibrated_scale_error
        sem_a = float(np.std(np.linalg.norm(acc, axis=1))) / np.sqrt(n)
        b_a = min(p.accel_bias, k * float(np.hypot(scale * GRAVITY, sem_a)))
        return b_g, b_a

    def _start(self, initial: NavEstimate, tilt_sigma: float | None, s: ImuSample) -> NavEstimate:
        ekf_sigmas, ukf_sigmas = None, None
        if tilt_sigma is not None:
            e, u = self.ekf.options.prior, self.ukf.options.prior
            b_g, b_a = self._static_bias_sigmas()
            ekf_sigmas = replace(e, rotation=max(e.rotation, tilt_sigma), gyro_bias=b_g,
                                 accel_bias_along_gravity=b_a)
            ukf_sigmas = replace(u, rotation=max(u.rotation, tilt_sigma))
        self.ekf.initialize(initial, ekf_sigmas)
        self.ukf.initialize(initial, ukf_sigmas)
        return initial

    def _restart(self, start: NavEstimate, s: ImuSample) -> NavEstimate:
        """The EKF propagates over the gap; the UKF restarts at ``start`` until the next pose (frames captured
        in the gap are dropped: the UKF takes no pose from before its restart)."""
        self.ekf.add_imu(s)
        self.ukf.initialize(start)
        self._waiting = deque(f for f in self._waiting if f.t_capture > start.t)
        return start

    def _propagate(self, s: ImuSample) -> NavEstimate:
        self.ekf.add_imu(s)
        t0 = time.perf_counter()
        est = self.ukf.add_imu(s)
        self.timing["front_us"].append(1e6 * (time.perf_counter() - t0))
        return est

    def _update(self, ff: FeatureFrame, gray: np.ndarray | None) -> None:
        t0 = time.perf_counter()
        est = self.ekf.add_frame(ff)
        ms = 1e3 * (time.perf_counter() - t0)
        self.timing["backend_frame_ms"].append(ms)
        if est is None:
            return
        self.timing["backend_keyframe_ms"].append(ms)
        self.vio_estimates.append(est)
        h = self.ekf.health
        self.monitor.on_keyframe(est.t, len(ff), h.get("resets", 0), est.cov, h.get("last_error", ""))
        t0 = time.perf_counter()
        self.ukf.add_pose(est)  # stamped at the frame's capture: the UKF replays the samples since
        self.timing["front_update_us"].append(1e6 * (time.perf_counter() - t0))
