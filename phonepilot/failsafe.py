"""Health checks and failsafes: the documented policy that maps the estimator's health to an action, the
hold-then-land mission that replaces the rest of the flight when the policy lands, and the log of every action
with its cause.

Policy (thresholds in :class:`FailsafeOptions`, defaults in brackets). Each health signal, and the action it
drives; every action is logged with its time and cause (``actions``) and ends up in the run's metrics.json
``failsafe`` block:

- Keyframes that see ``min_tracks`` [5] feature tracks and use as many landmarks, a plausible covariance and
  speed, IMU samples without jumps: **keep flying**.
- An IMU sample that jumps from the last good one by more than ``imu_accel_jump_mps2`` [20 m/s^2] or
  ``imu_gyro_jump_radps`` [3 rad/s] (a spike; the innovation test on the IMU, :class:`ImuGate`): **keep
  flying** on the last good sample in its place ("reject_imu"), at most ``imu_max_held`` [10] in a row.
- A landmark observation far from its prediction: **keep flying** without it (the smoother's own innovation
  gate, counted in its health).
- No keyframe that sees ``min_tracks`` tracks (a blackout, lost frames, a feature-poor view), or only unused
  views (``rejected_view_tracks`` [20] tracks or more of which the estimator uses fewer than ``min_tracks``,
  once it has used landmarks: on the pad and in the vertical take-off nothing has the parallax), for
  ``hold_after_s`` [0.5 s]: **hold on the IMU** ("hold_imu"): the mission goes on, flown on the
  IMU-propagated estimate; "resume" when a keyframe sees and uses them again. An unused view is *rejected*
  when the estimator refused ``min_tracks`` or more of its tracks (gated, or failing triangulation: the state
  disagrees with what the camera sees); else its tracks wait for parallax (new tracks in a hover, after a quick
  turn lost the old ones).
- The smoother's update fails (GTSAM: an indeterminate system): **re-initialise**: it restarts from the IMU
  prediction of its last good state (its guarded reset). No phone IMU sample for over ``restart_gap_s``
  [0.1 s] (more than the 200 Hz front can integrate): **re-initialise** the 200 Hz filter when the samples
  return, from the last estimate carried at constant velocity (the controller coasted on it meanwhile; the
  backend bridges the gap and keeps its landmarks).
- ``max_resets`` [3] re-initialisations within ``reset_window_s`` [10 s]: **land**.
- No seeing keyframe for ``max_blind_s`` [1.5 s], rejected views for ``max_rejected_s`` [1.5 s] (the
  innovation test on the camera: the state disagrees with what it sees), or unused views for ``max_unused_s``
  [4 s]: **land**.
- Position sigma (the covariance's largest axis) above ``max_position_sigma_m`` [0.3 m], an estimate that is
  not finite or faster than ``max_speed_mps`` [8 m/s]: divergence, **land**.
- No phone IMU sample for ``max_imu_gap_s`` [0.5 s]: **land by the autopilot**: the phone stops sending
  setpoints (and feeding its estimator) for good, and the autopilot's own failsafe, after its 0.5 s setpoint
  timeout, levels the vehicle and descends on its own IMU until it detects the floor and disarms (logged as
  "autopilot" actions, from its status texts).

"Land" (the phone's): hover ``hold_s`` [1 s] where the phone believes it is, then land straight below, at
touchdown speed for the last 0.3 m and on for ``land_past_floor_m`` [0.3 m] past the estimated floor; the run's
status says ``failsafe: <cause>``. The phone's landing latches: the flight does not resume.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from control.planner import Mission, MissionBuilder, MissionOptions
from control.so3 import euler_zyx


@dataclass(frozen=True)
class FailsafeOptions:
    """Thresholds of the divergence checks (defaults in brackets)."""

    max_blind_s: float = 1.5
    """Longest time without a keyframe whose frame held at least ``min_tracks`` feature tracks [s] [1.5]."""
    min_tracks: int = 5
    """Fewest feature tracks for a keyframe to count as seeing, and fewest landmarks it must use [5]."""
    rejected_view_tracks: int = 20
    """A keyframe whose frame holds this many feature tracks but in which the estimator, once it has used
    landmarks, uses fewer than ``min_tracks`` of them is a rejected view [20]: the state disagrees with what the
    camera sees (frames stamped off, a diverging state). Fault-free keyframes that used fewer than 5 held at
    most 15 tracks (landmark camera, figure-8 at 0.5 and 0.9 m/s, other seeds and textures, noise x1.5); with
    frames stamped 50 ms off, 30-200."""
    max_rejected_s: float = 1.5
    """Longest run of rejected views before the estimate counts as diverged [s] [1.5]. Rejected: unused, with
    ``min_tracks`` or more tracks refused (frames stamped 50 ms off: 27-174 refused, landmark camera; a fault-free
    rendered hover whose tracks were all new after a quick turn: 0 refused, 3 used of 37-47)."""
    max_unused_s: float = 4.0
    """Longest run of unused views (not rejected: their tracks wait for parallax) before the estimate counts as
    lost [s] [4]."""
    max_position_sigma_m: float = 0.3
    """Largest position standard deviation (the covariance's largest axis) [m] [0.3]."""
    max_resets: int = 3
    """Most guarded-update resets within ``reset_window_s`` [3]."""
    reset_window_s: float = 10.0
    """[s] [10]."""
    max_speed_mps: float = 8.0
    """An estimated speed above this is a divergence [m/s] [8]."""
    hold_s: float = 1.0
    """Hover at the estimated position for this long before landing [s] [1.0]."""
    land_past_floor_m: float = 0.3
    """The failsafe's landing descends at touchdown speed this far past the estimated floor [m] [0.3], so that
    the vehicle touches down before the motors stop although the estimate, ridden on the IMU, is off (a 0.17 m
    vertical error dropped a vehicle from 17 cm onto the floor at 1.8 m/s without it)."""
    hold_after_s: float = 0.5
    """Without a seeing keyframe for this long the estimate is held on the IMU (logged) [s] [0.5]: three
    keyframe intervals (6 Hz)."""
    max_imu_gap_s: float = 0.5
    """Longest time without a phone IMU sample before the phone hands the landing to the autopilot [s] [0.5];
    until then the controller coasts on the last estimate, and a gap of over ``restart_gap_s`` restarts the
    estimator when the samples return."""
    restart_gap_s: float = 0.1
    """An IMU gap longer than this cannot be integrated (the 200 Hz front's limit): the estimator restarts from
    its last estimate carried at constant velocity [s] [0.1]."""
    imu_accel_jump_mps2: float = 20.0
    """An accelerometer sample this far from the last accepted one fails the IMU test [m/s^2] [20]: in flight
    consecutive 200 Hz samples differ by at most 1.4 m/s^2 (the step experiment's thrust jumps; 47 at a
    touchdown's impact)."""
    imu_gyro_jump_radps: float = 3.0
    """A gyro sample this far from the last accepted one fails the IMU test [rad/s] [3] (in flight: at most
    0.5 rad/s)."""
    imu_max_held: int = 10
    """Most samples in a row replaced by the last accepted one; the next is accepted as a new level [10]."""
    imu_gate_above_m: float = 0.1
    """The IMU test is off while the estimate is within this of the pad's height after the take-off [m] [0.1]:
    a touchdown's impact (35-60 m/s^2 for a sample) is a true reading."""


class DivergenceMonitor:
    """Feed :meth:`on_keyframe` with each keyframe (t, feature tracks in its frame, resets, covariance, the
    landmarks used) and :meth:`check` with the time and the 200 Hz estimate; ``reason`` is None while healthy,
    then the first failed check (it latches); ``actions`` logs what the policy did, with causes."""

    def __init__(self, t_start: float, options: FailsafeOptions = FailsafeOptions()):
        self.options = options
        self.t_seen = float(t_start)  # last keyframe that saw enough landmarks
        self._resets: deque[float] = deque()
        self._n_resets = 0
        self.reason: str | None = None
        self.holding = False
        """Whether the estimate is held on the IMU now (no seeing keyframe for ``hold_after_s``)."""
        self.actions: list[dict] = []
        """Every action taken, oldest first: {"t_s", "action" (hold_imu, resume, reinitialise, land), "cause"}."""
        self._t_now = -math.inf  # the last check's time
        self._used_once = False  # the backend has used min_tracks landmarks in a keyframe
        self.t_used = float(t_start)  # last keyframe that was not an unused view
        self.t_agreed = float(t_start)  # last keyframe that was not a rejected view

    def _act(self, t: float, action: str, cause: str) -> None:
        """Log an action at the time it is taken: t [s], or the last check's time if later (a keyframe's
        estimate is stamped at its frame's capture, before it is processed)."""
        self.actions.append({"t_s": max(float(t), self._t_now), "action": action, "cause": cause})

    def _fail(self, t: float, reason: str) -> None:
        self.reason = reason
        self._act(t, "land", reason)

    def reinitialised(self, t: float, cause: str) -> None:
        """The state source restarted its estimator itself at t [s] (one reset, logged with ``cause``)."""
        self._resets.append(t)
        self._n_resets += 1
        if self.reason is None:
            self._act(t, "reinitialise", cause)
        self._count_resets(t)

    def _count_resets(self, t: float) -> None:
        o = self.options
        while self._resets and self._resets[0] < t - o.reset_window_s:
            self._resets.popleft()
        if self.reason is None and len(self._resets) >= o.max_resets:
            self._fail(t, f"estimator reset {len(self._resets)} times within {o.reset_window_s:g} s")

    def on_keyframe(self, t: float, tracks_used: int, resets: int, cov: np.ndarray | None,
                    cause: str = "", landmarks_used: int | None = None, landmarks_failed: int | None = None) -> None:
        """tracks_used: the keyframe frame's feature tracks; landmarks_used: how many of them the backend used
        (got a factor; None: not known, then the frame's tracks stand for them); landmarks_failed: how many it
        refused (None: not known, then an unused view counts as rejected). cause: why the estimator last reset
        (its health's last_error), for the log."""
        o = self.options
        used = tracks_used if landmarks_used is None else landmarks_used
        if used >= o.min_tracks:
            self._used_once = True  # on the pad and in the vertical take-off nothing has the parallax to be used
        unused = self._used_once and used < o.min_tracks and tracks_used >= o.rejected_view_tracks
        if not unused:
            self.t_used = t
        if not (unused and (landmarks_failed is None or landmarks_failed >= o.min_tracks)):
            self.t_agreed = t  # not a rejected view
        if tracks_used >= o.min_tracks:
            self.t_seen = t
        if self.holding and self.reason is None and self._t_blind_since() == t:  # sees and uses them again
            self._act(t, "resume", f"a keyframe using {used} of {tracks_used} feature tracks")
            self.holding = False
        for _ in range(resets - self._n_resets):
            self._resets.append(t)
            if self.reason is None:
                self._act(t, "reinitialise", "the estimator's update failed, restarted from its last good state"
                          + (f" ({cause})" if cause else ""))
        self._n_resets = max(self._n_resets, resets)
        self._count_resets(t)
        if self.reason is None and cov is not None:
            sigma = math.sqrt(max(float(np.max(np.linalg.eigvalsh(cov[3:6, 3:6]))), 0.0))
            if sigma > o.max_position_sigma_m:
                self._fail(t, f"position uncertainty {sigma:.2f} m above {o.max_position_sigma_m:g} m")

    def _t_blind_since(self) -> float:
        """Since when the estimate rides on the IMU alone: the older of the last seeing and the last using
        keyframe [s]."""
        return min(self.t_seen, self.t_used)

    def check(self, t: float, p_w: np.ndarray, v_w: np.ndarray) -> str | None:
        o = self.options
        self._t_now = max(self._t_now, float(t))
        if self.reason is None:
            if not (np.all(np.isfinite(p_w)) and np.all(np.isfinite(v_w))):
                self._fail(t, "non-finite estimate")
            elif float(np.linalg.norm(v_w)) > o.max_speed_mps:
                self._fail(t, f"estimated speed {float(np.linalg.norm(v_w)):.1f} m/s above {o.max_speed_mps:g} m/s")
            elif t - self.t_seen > o.max_blind_s:
                self._fail(t, f"no keyframe with {o.min_tracks} or more feature tracks for {t - self.t_seen:.1f} s")
            elif t - self.t_agreed > o.max_rejected_s:
                self._fail(t, f"the estimator used fewer than {o.min_tracks} of the {o.rejected_view_tracks} or more "
                              f"feature tracks in its keyframes, refusing {o.min_tracks} or more, for "
                              f"{t - self.t_agreed:.1f} s")
            elif t - self.t_used > o.max_unused_s:
                self._fail(t, f"the estimator used fewer than {o.min_tracks} of the {o.rejected_view_tracks} or more "
                              f"feature tracks in its keyframes for {t - self.t_used:.1f} s (waiting for parallax)")
            elif not self.holding and t - self._t_blind_since() > o.hold_after_s:
                self.holding = True
                seeing = self.t_seen <= self.t_used
                limit = f"{o.max_blind_s:g} s" if seeing else (f"{o.max_rejected_s:g} s (refused views) or "
                                                                f"{o.max_unused_s:g} s")
                self._act(t, "hold_imu", f"no keyframe {'seeing' if seeing else 'using'} {o.min_tracks} or more "
                                         f"feature tracks for {t - self._t_blind_since():.2f} s: flying on the IMU "
                                         f"for at most {limit} without one")
        return self.reason


class ImuGate:
    """The IMU plausibility test: a sample whose accelerometer or gyro reading jumps from the last accepted
    sample by more than ``imu_accel_jump_mps2`` / ``imu_gyro_jump_radps`` (a spike) is replaced by that sample,
    at most ``imu_max_held`` in a row (then the reading is a new level and is accepted). Each run of replaced
    samples is logged once in ``actions`` ("reject_imu")."""

    def __init__(self, options: FailsafeOptions = FailsafeOptions()):
        self.options = options
        self._a: np.ndarray | None = None  # the last accepted sample
        self._g: np.ndarray | None = None
        self._held = 0
        self.rejected = 0
        self.actions: list[dict] = []

    def __call__(self, t: float, accel_b: np.ndarray, gyro_b: np.ndarray,
                 active: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The sample (accel_b (3,) [m/s^2], gyro_b (3,) [rad/s]) at t [s] as the estimator should use it.
        active False: taken as it is (near the floor, where a touchdown's impact is a true reading)."""
        o = self.options
        if active and self._a is not None and self._held < o.imu_max_held:
            da = float(np.linalg.norm(np.asarray(accel_b) - self._a))
            dg = float(np.linalg.norm(np.asarray(gyro_b) - self._g))
            if not (da <= o.imu_accel_jump_mps2 and dg <= o.imu_gyro_jump_radps):  # NaN fails too
                if self._held == 0:
                    self.actions.append({"t_s": float(t), "action": "reject_imu", "cause": (
                        f"IMU sample jumped {da:.1f} m/s^2, {dg:.2f} rad/s from the last good one (limits "
                        f"{o.imu_accel_jump_mps2:g}, {o.imu_gyro_jump_radps:g}): replaced by it")})
                self._held += 1
                self.rejected += 1
                return self._a, self._g
        self._held = 0
        self._a, self._g = np.asarray(accel_b, float), np.asarray(gyro_b, float)
        return accel_b, gyro_b


class ShiftedMission:
    """A mission that starts at t0 [s] of flight time (what the phone samples after a failsafe)."""

    def __init__(self, mission: Mission, t0: float):
        self.mission, self.t0 = mission, float(t0)
        self.duration = self.t0 + mission.duration

    def sample(self, t: float):
        return self.mission.sample(t - self.t0)

    def phase_at(self, t: float) -> str:
        return self.mission.phase_at(t - self.t0)


def hold_and_land(t: float, p_w: np.ndarray, R_wb: np.ndarray, mission_options: MissionOptions,
                  options: FailsafeOptions = FailsafeOptions()) -> ShiftedMission:
    """From flight time t [s]: hover at p_w (3,) [m] with the current yaw, then land straight below.
    Below the flare height it descends at touchdown speed at once; on the floor it only holds."""
    p = np.asarray(p_w, float)
    b = MissionBuilder(p, euler_zyx(R_wb)[2], mission_options).hover(options.hold_s)
    b.land_from_here()
    return ShiftedMission(b.build("failsafe"), t)
