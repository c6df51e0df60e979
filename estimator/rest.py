"""Ground initialisation from a recording: where the initial rest ends, and the attitude gravity gives at rest.

A recording that starts with the vehicle at rest (a phonepilot flight on its pad, motors off until take-off;
EuRoC's machine-hall sequences) gives the estimator its IMU biases and its roll and pitch. :func:`rest_end`
finds the end of that rest from the IMU alone:

1. the *reference* is the first ``reference_s`` of samples: their mean accel a_ref and gyro g_ref, and the
   per-sample spread (std) of each;
2. a trailing moving mean over ``window_s`` runs through the record; the rest ends at the first moving mean
   that leaves the reference by more than ``max(floor, sigmas * std / sqrt(n_window))`` (accel or gyro, vector
   norm of the difference, std the root-sum of the axes' variances);
3. the returned time is ``margin_windows`` windows before that sample (the motion may have begun below the
   threshold), or None when the rest is shorter than ``min_rest_s`` or the record never leaves it.

Thresholds scale with the reference's own noise, so vibration at rest (motors spinning) raises them; the floors
keep a noiseless record from triggering on rounding. At 5 sigmas a window of white Gaussian noise (|d|^2 /
sigma^2 about chi-square with 3 degrees of freedom over 3) crosses with a probability of about 1e-15. Measured
on a phonepilot figure-8 export (seed 0): take-off command at 3.00 s, the vehicle leaves the pad at about
3.05 s, the gyro's moving mean crosses at about 3.1 s, so the rest is found to end at 2.92 s.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control import so3


class RestError(ValueError):
    """IMU arrays that cannot be examined (shapes, non-finite values, too short)."""


@dataclass(frozen=True)
class RestOptions:
    """Options of :func:`rest_end` (defaults: a 200 Hz phone or MAV IMU)."""

    reference_s: float = 0.5
    """The first seconds of the record, taken to be at rest: they define the rest's mean and noise [s]."""
    window_s: float = 0.1
    """Length of the trailing moving mean compared with the reference [s]."""
    sigmas: float = 5.0
    """Threshold in standard deviations of the moving mean [-]."""
    accel_floor: float = 0.05
    """Smallest accel threshold on the norm of the mean's change [m/s^2]."""
    gyro_floor: float = 0.005
    """Smallest gyro threshold [rad/s]."""
    margin_windows: float = 2.0
    """The rest is taken to end this many windows before the first departing moving mean [-]."""
    min_rest_s: float = 1.0
    """A shorter rest is no rest (None) [s]."""


def _check(t: np.ndarray, accel_b: np.ndarray, gyro_b: np.ndarray) -> tuple[np.ndarray, ...]:
    t = np.asarray(t, float)
    a = np.asarray(accel_b, float)
    g = np.asarray(gyro_b, float)
    n = len(t)
    if t.ndim != 1 or a.shape != (n, 3) or g.shape != (n, 3):
        raise RestError(f"t (N,), accel_b (N, 3), gyro_b (N, 3) expected, got {t.shape}, {a.shape}, {g.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(a)) and np.all(np.isfinite(g))):
        raise RestError("IMU arrays contain non-finite values")
    if n > 1 and not np.all(np.diff(t) > 0):
        raise RestError("IMU times must strictly increase")
    return t, a, g


def _moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Trailing mean over n samples; row k is the mean of rows k-n+1..k (k >= n-1), (N-n+1, 3)."""
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), x]), axis=0)
    return (c[n:] - c[:-n]) / n


def rest_end(t: np.ndarray, accel_b: np.ndarray, gyro_b: np.ndarray, options: RestOptions = RestOptions()
             ) -> float | None:
    """The time [s] at which the record's initial rest ends (see the module docstring), or None if the record
    does not start with a rest of at least ``min_rest_s`` or never leaves it.

    t (N,) [s] strictly increasing; accel_b (N, 3) specific force [m/s^2]; gyro_b (N, 3) rate [rad/s].
    """
    t, a, g = _check(t, accel_b, gyro_b)
    o = options
    if len(t) < 3:
        return None
    dt = float(np.median(np.diff(t)))
    n_ref = int(np.searchsorted(t, t[0] + o.reference_s, side="right"))
    n_win = max(1, int(round(o.window_s / dt)))
    if n_ref < max(10, n_win) or len(t) < n_ref + n_win:
        return None
    a_ref, g_ref = a[:n_ref].mean(axis=0), g[:n_ref].mean(axis=0)
    sig_a = math.sqrt(float(np.sum(a[:n_ref].var(axis=0)))) / math.sqrt(n_win)
    sig_g = math.sqrt(float(np.sum(g[:n_ref].var(axis=0)))) / math.sqrt(n_win)
    thr_a, thr_g = max(o.accel_floor, o.sigmas * sig_a), max(o.gyro_floor, o.sigmas * sig_g)
    da = np.linalg.norm(_moving_mean(a, n_win) - a_ref, axis=1)
    dg = np.linalg.norm(_moving_mean(g, n_win) - g_ref, axis=1)
    out = np.flatnonzero((da > thr_a) | (dg > thr_g))
    if not len(out):
        return None  # never leaves the rest
    k = int(out[0]) + n_win - 1  # the sample that ends the first departing window
    t_end = float(t[k]) - o.margin_windows * o.window_s
    if t_end - t[0] < o.min_rest_s:
        return None
    return t_end


def gravity_attitude(accel_b: np.ndarray) -> np.ndarray:
    """R_wb (3, 3) with zero yaw whose world NED gravity explains the mean specific force at rest.

    accel_b (3,) or (N, 3) specific force in the body [m/s^2] (averaged if several): at rest it is
    f_b = R_wb^T (0, 0, -g), so the body's up is f_b / |f_b|. Roll and pitch follow (Z-Y-X Euler); the yaw,
    which gravity cannot tell, is set to zero (north is the body's heading at the start).
    """
    f = np.asarray(accel_b, float)
    if f.ndim == 2:
        f = f.mean(axis=0)
    if f.shape != (3,) or not np.all(np.isfinite(f)):
        raise RestError(f"accel_b must be finite (3,) or (N, 3), got {np.shape(accel_b)}")
    norm = float(np.linalg.norm(f))
    if norm < 1.0:
        raise RestError(f"mean specific force {norm:.3f} m/s^2 is too small to find gravity (free fall?)")
    u = -f / norm  # R_wb^T e3: the world's down in body coordinates (third row of R_wb)
    pitch = math.atan2(-u[0], math.hypot(u[1], u[2]))
    roll = math.atan2(u[1], u[2])
    return so3.from_euler_zyx(roll, pitch, 0.0)
