"""The autopilot's failsafe landing: a vertical-speed estimate from its own IMU, a descent-rate law, and
landed detection (then the autopilot disarms).

Vertical estimate (NED, z and speed + down): the accelerometer's specific force rotated by the autopilot's
attitude estimate, plus g, integrated at the loop rate, less an estimated vertical accelerometer bias. The bias
is learned while disarmed (motors off: at rest on the pad, the vertical acceleration is zero) and, in flight,
from the phone's pose (ATT_POS_MOCAP p_w z) by a third-order complementary filter when poses arrive. Without
poses in flight the speed leaks toward zero (``leak_time_s``: hovering is the normal case, so a residual bias
cannot build up an unbounded speed error); once the failsafe descent starts the leak stops (pure integration
from the speed at the link loss, for the few seconds of the descent).

Descent law: commanded vertical acceleration k (v_sp - v_hat), i.e. thrust m (g - k (v_sp - v_hat)) / cos(tilt),
clipped to [thrust_min_fraction, thrust_max_fraction] x weight. Landed: after at least ``min_descent_s`` of
descent, |v_hat| below ``landed_speed`` for ``landed_time_s`` (commanded down, not moving: on the floor).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control.params import GRAVITY


@dataclass(frozen=True)
class FailsafeLandOptions:
    """Failsafe landing (defaults in brackets)."""

    descent_speed: float = 0.3
    """Commanded descent speed [m/s] [0.3]."""
    speed_gain: float = 2.5
    """Vertical-speed loop gain [1/s] [2.5]."""
    thrust_min_fraction: float = 0.6
    """Lowest thrust of the descent, a fraction of the weight [0.6]."""
    thrust_max_fraction: float = 1.5
    """Highest thrust of the descent, a fraction of the weight [1.5]."""
    min_descent_s: float = 1.0
    """Landed detection waits this long after the descent started [s] [1.0]."""
    landed_speed: float = 0.1
    """|vertical speed estimate| below this counts as not moving [m/s] [0.1]."""
    landed_time_s: float = 0.5
    """Not moving this long while commanded down -> landed [s] [0.5]."""
    leak_time_s: float = 5.0
    """In flight without poses (and before the failsafe) the speed estimate decays to zero with this time
    constant [s] [5.0]."""
    bias_time_s: float = 2.0
    """Time constant of the bias learning at rest (disarmed) [s] [2.0]."""
    pose_bandwidth: float = 3.0
    """Bandwidth of the pose complementary filter [rad/s] [3.0] (triple pole)."""
    pose_timeout_s: float = 0.5
    """Without a pose for this long the estimate runs on the IMU alone [s] [0.5]."""


class VerticalEstimator:
    """z [m], vz [m/s] (NED) and the vertical accelerometer bias [m/s^2], at a fixed step dt [s]."""

    def __init__(self, options: FailsafeLandOptions, dt: float):
        self.options = options
        self.dt = dt
        self.z = 0.0
        self.vz = 0.0
        self.bias = 0.0
        self.t_pose = -np.inf  # when the last pose arrived, on the autopilot's clock [s]
        self._t_fuse = -np.inf

    def propagate(self, t: float, R_wb: np.ndarray, accel_b: np.ndarray, armed: bool, descending: bool) -> None:
        """One step from t [s]: R_wb (3, 3) the attitude estimate, accel_b (3,) the specific force [m/s^2]."""
        o, dt = self.options, self.dt
        a_z = R_wb[2, 0] * accel_b[0] + R_wb[2, 1] * accel_b[1] + R_wb[2, 2] * accel_b[2] + GRAVITY
        if not armed:  # motors off: at rest, what the accelerometer reads vertically is its bias
            self.bias += dt / o.bias_time_s * (a_z - self.bias)
            self.vz = 0.0
            return
        a = a_z - self.bias
        self.z += self.vz * dt + 0.5 * a * dt * dt
        self.vz += a * dt
        if not descending and t - self.t_pose > o.pose_timeout_s:
            self.vz -= dt / o.leak_time_s * self.vz

    def fuse_position(self, t: float, z_meas: float) -> None:
        """A measured z [m] (the phone's pose) at t [s] on the autopilot's clock."""
        if not np.isfinite(z_meas):
            return
        o = self.options
        if t - self.t_pose > o.pose_timeout_s:  # first pose after a gap: take it as it is
            self.z = z_meas
        else:
            h = min(max(t - self._t_fuse, self.dt), o.pose_timeout_s)
            w = o.pose_bandwidth
            e = z_meas - self.z
            self.z += 3.0 * w * h * e
            self.vz += 3.0 * w * w * h * e
            self.bias -= w ** 3 * h * e
        self.t_pose = self._t_fuse = t


class FailsafeLander:
    """The descent: ``thrust`` per step; ``landed`` once on the floor. ``start(t)`` when the failsafe begins."""

    def __init__(self, options: FailsafeLandOptions, mass: float):
        self.options = options
        self.mass = mass
        self.t_start: float | None = None
        self._t_still: float | None = None

    def start(self, t: float) -> None:
        self.t_start, self._t_still = t, None

    def stop(self) -> None:
        self.t_start, self._t_still = None, None

    def thrust(self, vz_hat: float, R_wb: np.ndarray) -> float:
        """Total thrust [N] for the speed estimate vz_hat [m/s] (NED) and attitude R_wb (3, 3)."""
        o = self.options
        a_cmd = o.speed_gain * (o.descent_speed - vz_hat)  # NED vertical acceleration wanted [m/s^2]
        weight = self.mass * GRAVITY
        thrust = self.mass * (GRAVITY - a_cmd) / max(float(R_wb[2, 2]), 0.7)
        return min(max(thrust, o.thrust_min_fraction * weight), o.thrust_max_fraction * weight)

    def landed(self, t: float, vz_hat: float) -> bool:
        """True once the vehicle has not moved vertically for landed_time_s after min_descent_s [s]."""
        o = self.options
        if self.t_start is None or t - self.t_start < o.min_descent_s or abs(vz_hat) >= o.landed_speed:
            self._t_still = None
            return False
        if self._t_still is None:
            self._t_still = t
        return t - self._t_still >= o.landed_time_s
