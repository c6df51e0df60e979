"""Divergence failsafe: health checks on the VIO estimate, and the hold-then-land mission that replaces the
rest of the flight when they fail.

The checks read the smoother's health after every frame and the clock at every IMU sample: the estimator is
diverged when no keyframe has seen enough feature tracks for ``max_blind_s`` (a camera blackout of up to
1 s is ridden out on the IMU), when its position standard deviation exceeds ``max_position_sigma_m``, when it
reset too often, or when its state is not finite or faster than any flight. Then the phone holds where it
believes it is for ``hold_s`` and lands there, and the run reports the reason.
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
    """Fewest feature tracks for a keyframe to count as seeing [5]."""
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


class DivergenceMonitor:
    """Feed :meth:`on_keyframe` with each keyframe (t, feature tracks in its frame, resets, covariance) and :meth:`check` with the time
    and the 200 Hz estimate; ``reason`` is None while healthy, then the first failed check (it latches)."""

    def __init__(self, t_start: float, options: FailsafeOptions = FailsafeOptions()):
        self.options = options
        self.t_seen = float(t_start)  # last keyframe that saw enough landmarks
        self._resets: deque[float] = deque()
        self._n_resets = 0
        self.reason: str | None = None

    def on_keyframe(self, t: float, tracks_used: int, resets: int, cov: np.ndarray | None) -> None:
        o = self.options
        if tracks_used >= o.min_tracks:
            self.t_seen = t
        for _ in range(resets - self._n_resets):
            self._resets.append(t)
        self._n_resets = resets
        while self._resets and self._resets[0] < t - o.reset_window_s:
            self._resets.popleft()
        if self.reason is None and len(self._resets) >= o.max_resets:
            self.reason = f"estimator reset {len(self._resets)} times within {o.reset_window_s:g} s"
        if self.reason is None and cov is not None:
            sigma = math.sqrt(max(float(np.max(np.linalg.eigvalsh(cov[3:6, 3:6]))), 0.0))
            if sigma > o.max_position_sigma_m:
                self.reason = f"position uncertainty {sigma:.2f} m above {o.max_position_sigma_m:g} m"

    def check(self, t: float, p_w: np.ndarray, v_w: np.ndarray) -> str | None:
        o = self.options
        if self.reason is None:
            if not (np.all(np.isfinite(p_w)) and np.all(np.isfinite(v_w))):
                self.reason = "non-finite estimate"
            elif float(np.linalg.norm(v_w)) > o.max_speed_mps:
                self.reason = f"estimated speed {float(np.linalg.norm(v_w)):.1f} m/s above {o.max_speed_mps:g} m/s"
            elif t - self.t_seen > o.max_blind_s:
                self.reason = f"no keyframe with {o.min_tracks} or more feature tracks for {t - self.t_seen:.1f} s"
        return self.reason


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
