"""The 200 Hz front: the smoother's latest state carried to *now* by IMU preintegration (GTSAM).

The backend's estimates arrive late (frame capture + processing latency) and at keyframe times; the controller
needs the state at every IMU sample. The front keeps the IMU samples of the last ``buffer_s`` seconds; a new
anchor (a backend estimate at time t_a <= now) re-integrates the samples after t_a, so the controller sees the
correction once, at the sample it arrives, and no repeated or lagging steps.

Sample convention: an IMU sample stamped t_k holds the mean specific force and rate over (t_{k-1}, t_k].
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import gtsam
import numpy as np

from estimator.preintegration import integrate
from estimator.types import ImuSample, NavEstimate


class FrontError(ValueError):
    """An input the front refuses (out of order, duplicated, non-finite); its state is unchanged."""


@dataclass(frozen=True)
class FrontOptions:
    gravity: float = 9.81
    """|g| [m/s^2]; the world is NED (gravity along +z)."""
    accel_noise_density: float = 2.9e-3
    """[m/s^2/sqrt(Hz)], for the preintegrated covariance."""
    gyro_noise_density: float = 1.7e-4
    """[rad/s/sqrt(Hz)]."""
    buffer_s: float = 1.0
    """IMU history kept for re-anchoring [s]; an anchor older than this is refused."""
    max_gap_s: float = 0.1
    """A gap between IMU samples longer than this is refused (the sample would be integrated blindly) [s]."""


class PreintegrationFront:
    """Feed :meth:`add_imu` with every IMU sample and :meth:`set_anchor` with each backend estimate."""

    def __init__(self, options: FrontOptions = FrontOptions()):
        self.options = options
        p = gtsam.PreintegrationParams.MakeSharedD(options.gravity)
        p.setAccelerometerCovariance(np.eye(3) * options.accel_noise_density ** 2)
        p.setGyroscopeCovariance(np.eye(3) * options.gyro_noise_density ** 2)
        p.setIntegrationCovariance(np.eye(3) * 1e-10)
        self._params = p
        self._samples: deque[ImuSample] = deque()
        self._anchor: NavEstimate | None = None
        self._anchor_nav = None
        self._bias = gtsam.imuBias.ConstantBias()
        self._pim = gtsam.PreintegratedImuMeasurements(p, self._bias)
        self._t_integrated = -math.inf  # the time the preintegration has reached
        self.t_last = -math.inf

    @property
    def anchored(self) -> bool:
        return self._anchor is not None

    def add_imu(self, s: ImuSample) -> NavEstimate | None:
        """Take one sample (strictly after the previous one); return the state at s.t, or None before the
        first anchor."""
        if not (math.isfinite(s.t) and np.all(np.isfinite(s.accel_b)) and np.all(np.isfinite(s.gyro_b))):
            raise FrontError(f"IMU sample at t = {s.t} has non-finite values")
        if s.t <= self.t_last:
            raise FrontError(f"IMU sample at t = {s.t} s is not after the previous one ({self.t_last} s)")
        if self.anchored and s.t - self.t_last > self.options.max_gap_s:
            raise FrontError(f"IMU gap of {s.t - self.t_last:.3f} s before t = {s.t} s "
                             f"(more than {self.options.max_gap_s} s)")
        self._samples.append(s)
        self.t_last = s.t
        while self._samples and self._samples[0].t < s.t - self.options.buffer_s:
            self._samples.popleft()
        if not self.anchored:
            return None
        self._integrate(s, self._t_integrated)
        return self.state()

    def set_anchor(self, est: NavEstimate) -> NavEstimate | None:
        """Re-anchor on a backend estimate at est.t (<= the latest sample, within the buffer). Returns the
        state now."""
        if not (math.isfinite(est.t) and np.all(np.isfinite(est.R_wb)) and np.all(np.isfinite(est.p_w))
                and np.all(np.isfinite(est.v_w)) and np.all(np.isfinite(est.b_a)) and np.all(np.isfinite(est.b_g))):
            raise FrontError(f"anchor at t = {est.t} has non-finite values")
        if self._samples and est.t < self._samples[0].t - 1e-9 and self.t_last - est.t > self.options.buffer_s:
            raise FrontError(f"anchor at t = {est.t} s is older than the IMU buffer ({self.options.buffer_s} s)")
        if est.t > self.t_last + 1e-9 and self._samples:
            raise FrontError(f"anchor at t = {est.t} s is ahead of the latest IMU sample ({self.t_last} s)")
        self._anchor = est
        self._anchor_nav = gtsam.NavState(gtsam.Rot3(est.R_wb), est.p_w, est.v_w)
        self._bias = gtsam.imuBias.ConstantBias(est.b_a, est.b_g)
        self._pim = gtsam.PreintegratedImuMeasurements(self._params, self._bias)
        self._t_integrated = est.t
        for s in self._samples:
            if s.t > est.t:
                self._integrate(s, self._t_integrated)
        return self.state()

    def _integrate(self, s: ImuSample, t_from: float) -> None:
        dt = s.t - t_from  # the whole interval, or its part after an anchor inside it
        if dt > 0.0:
            integrate(self._pim, s.accel_b, s.gyro_b, dt)
            self._t_integrated = s.t

    def state(self) -> NavEstimate | None:
        """The state at the time the preintegration has reached (the latest sample), or None unanchored."""
        if self._anchor is None:
            return None
        nav = self._pim.predict(self._anchor_nav, self._bias)
        a = self._anchor
        return NavEstimate(self._t_integrated, nav.attitude().matrix(), nav.position(), nav.velocity(), a.b_a, a.b_g)
