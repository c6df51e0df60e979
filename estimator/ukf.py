"""The paper's 200 Hz UKF (Sec. IV-B, eqs. 14-18): phone IMU prediction, delayed VIO pose update with replay.

State (eqs. 14-16): position p_w [m], velocity v_w [m/s] (world NED, gravity +g e3), attitude R_wb (q_wxyz at the
boundaries), accelerometer bias b_a [m/s^2] and, with ``UkfOptions.estimate_gyro_bias``, the gyro bias b_g [rad/s]
(off: b_g is held at the value :meth:`Ukf.initialize` was given, the paper's filter).

Error-state (manifold) UKF. The covariance P lives on the error
    dx = [dtheta (3, body), dp (3, world), dv (3, world), db_a (3), (db_g (3))],  R = R_hat exp(dtheta),
so n = 12 (15). Sigma points are the scaled symmetric set x_hat [+] (0, +-gamma L_i) with P = L L^T.

Prediction (every IMU sample, eq. 17): accel and gyro are inputs; each sigma point is integrated over the sample
interval (rotation exp(omega dt), velocity with the mid-interval attitude, position trapezoidal, as the simulator's
IMU defines the sample mean), then expressed as an error about the propagated sigma point 0. The rotation mean is
found by iterative averaging on SO(3) (recentre on the mean, take logs again, while the mean error exceeds 1e-8
rad; below that, subtracting it is exact to |mean| |error| / 2); it is typically 1e-11 rad, so one pass. Without a
gyro bias state the propagated rotation errors are exactly dR^T dtheta_i, whose weighted mean is zero. White noise
(accel, gyro) and the bias walks enter as additive discrete process noise Q(dt) on the error (the exact
discretisation of white-noise acceleration for dp, dv).

Update (eq. 18): the VIO pose is a linear measurement of the error, z = [log(R_hat^T R_m), p_m - p_hat] = H dx +
eta with H = [I6 0]: a Kalman update (the UKF's sigma-point update equals it exactly for a linear H), Joseph
form, then the error is injected (R_hat exp(dtheta)) and the covariance reset by I - hat(dtheta)/2.

Delay (the paper): a VIO pose stamped t arrives late. The filter keeps the IMU samples and its states of the last
``buffer_s``; a pose at t rolls the filter back to its state at t (integrating the part of the sample that spans t),
applies the update and replays the buffered samples up to now. ``replay=False`` applies the pose as if it were
measured now (the naive filter, for the comparison).

Sample convention: an IMU sample stamped t_k holds the mean specific force and rate over (t_{k-1}, t_k].
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.linalg.lapack import dpotrf as _potrf

from control import so3
from estimator.smoother_options import PriorSigmas
from estimator.types import ImuSample, NavEstimate

_T_EPS = 1e-9  # two times closer than this [s] are the same instant


class UkfError(ValueError):
    """An input the UKF refuses (non-finite, out of order, from the future, malformed); its state is unchanged."""


@dataclass(frozen=True)
class UkfOptions:
    """Options of :class:`Ukf` (defaults: the phone IMU of DESIGN.md, as estimator/front.py and smoother_options)."""

    gravity: float = 9.81
    """|g| [m/s^2]; the world is NED (gravity along +z)."""
    accel_noise_density: float = 2.9e-3
    """Accelerometer white noise [m/s^2/sqrt(Hz)] (process noise)."""
    gyro_noise_density: float = 1.7e-4
    """Gyroscope white noise [rad/s/sqrt(Hz)] (process noise; the gyro is an input, as in the paper)."""
    accel_bias_walk: float = 3e-3
    """Accelerometer bias random walk [m/s^3/sqrt(Hz)]."""
    gyro_bias_walk: float = 2e-5
    """Gyroscope bias random walk [rad/s^2/sqrt(Hz)] (used with ``estimate_gyro_bias``)."""
    estimate_gyro_bias: bool = True
    """Estimate b_g as well (n = 15). False is the paper's state (eq. 14): b_g stays at the value given to
    :meth:`Ukf.initialize`. Measured (tests/test_ukf.py's flight: 0.9 m/s figure-8, default phone IMU with its
    ~5e-3 rad/s turn-on gyro bias, 30 Hz truth poses with 1 cm / 0.5 deg noise 50 ms late, 3 noise seeds):
    True: 5.3-5.7 mm position RMSE at 200 Hz, 0.07-0.11 deg attitude, b_g found to 1e-4 rad/s. False with the
    spec-sheet gyro noise: 42-43 mm, 3.1 deg (the filter trusts the biased gyro; b_a soaks up the tilt); False with
    gyro_noise_density raised to 1e-2 (tuned to cover the bias): 6.4-6.7 mm, 0.28-0.30 deg. Cost: 110 against
    90 us per IMU sample (benchmarks/bench_ukf.py)."""
    alpha: float = 1.0
    """Sigma-point spread (scaled unscented transform). With alpha = 1, kappa = 0 every covariance weight is
    positive (W_c0 = beta), so the predicted covariance is PSD by construction; spread sqrt(n) sigma."""
    beta: float = 2.0
    """Prior-distribution weight (2: Gaussian)."""
    kappa: float = 0.0
    """Secondary scaling (n + lambda = alpha^2 (n + kappa) must stay > 0)."""
    buffer_s: float = 1.0
    """IMU samples and filter states kept for delayed poses [s]; an older pose is refused."""
    max_gap_s: float = 0.1
    """A gap between IMU samples longer than this is refused (it would be integrated blindly) [s]."""
    replay: bool = True
    """Roll back to a delayed pose's capture time and replay the IMU (the paper); False: apply it now (naive)."""
    use_pose_cov: bool = True
    """Take the pose noise from NavEstimate.cov when it is given; else (or when None) the sigmas below."""
    pose_rotation_sigma: float = 0.01
    """Pose rotation noise per axis (body) [rad], when no covariance is used."""
    pose_position_sigma: float = 0.01
    """Pose position noise per axis [m], when no covariance is used."""
    prior: PriorSigmas = PriorSigmas()
    """Initial sigmas used by :meth:`Ukf.initialize` when neither ``sigmas`` nor ``state.cov`` is given (with
    ``state.cov`` only the bias sigmas come from here)."""

    def __post_init__(self) -> None:
        for name in ("gravity", "accel_noise_density", "gyro_noise_density", "accel_bias_walk", "gyro_bias_walk",
                     "beta", "buffer_s", "max_gap_s", "pose_rotation_sigma", "pose_position_sigma"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise UkfError(f"UkfOptions.{name} must be a finite number >= 0, got {v!r}")
        if not math.isfinite(self.kappa):
            raise UkfError(f"UkfOptions.kappa must be finite, got {self.kappa!r}")
        if not (math.isfinite(self.alpha) and self.alpha > 0.0):
            raise UkfError(f"UkfOptions.alpha must be > 0, got {self.alpha!r}")
        if self.pose_rotation_sigma <= 0.0 or self.pose_position_sigma <= 0.0:
            raise UkfError("UkfOptions.pose_rotation_sigma and pose_position_sigma must be > 0")


class _State(NamedTuple):
    """One filter state at time t. Arrays are never modified in place (snapshots share them)."""

    t: float
    R: np.ndarray
    p: np.ndarray
    v: np.ndarray
    b_a: np.ndarray
    b_g: np.ndarray
    P: np.ndarray


# --- sigma points and batched SO(3) maps -------------------------------------------------------------------------

def sigma_weights(n: int, alpha: float, beta: float, kappa: float) -> tuple[float, np.ndarray, np.ndarray]:
    """Scaled unscented transform for dimension n: (gamma, W_m (2n+1,), W_c (2n+1,)); points mean +- gamma L_i."""
    lam = alpha * alpha * (n + kappa) - n
    if n + lam <= 0.0:
        raise UkfError(f"alpha {alpha}, kappa {kappa} give n + lambda = {n + lam} <= 0")
    wm = np.full(2 * n + 1, 0.5 / (n + lam))
    wm[0] = lam / (n + lam)
    wc = wm.copy()
    wc[0] += 1.0 - alpha * alpha + beta
    return math.sqrt(n + lam), wm, wc


def sigma_offsets(P: np.ndarray, gamma: float) -> np.ndarray:
    """Sigma-point offsets (2n+1, n): 0, +gamma L_i, -gamma L_i with P = L L^T (Cholesky). Raises UkfError if P is
    not positive definite."""
    L, info = _potrf(P, lower=1, clean=1)  # LAPACK directly: a quarter of np.linalg.cholesky's overhead
    if info != 0:
        raise UkfError("covariance is not positive definite")
    n = P.shape[0]
    D = np.empty((2 * n + 1, n))
    D[0] = 0.0
    D[1:n + 1] = gamma * L.T
    D[n + 1:] = -D[1:n + 1]
    return D


def unscented_transform(mean: np.ndarray, cov: np.ndarray, f, alpha: float = 1.0, beta: float = 2.0,
                        kappa: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Mean (m,) and covariance (m, m) of f(x), x ~ N(mean (n,), cov (n, n)), by the scaled unscented transform
    that the filter uses; f maps a batch of points (2n+1, n) to (2n+1, m)."""
    gamma, wm, wc = sigma_weights(len(mean), alpha, beta, kappa)
    Y = np.asarray(f(mean + sigma_offsets(cov, gamma)), float)
    mu = wm @ Y
    d = Y - mu
    return mu, d.T @ (wc[:, None] * d)


_HAT = np.zeros((3, 9))  # phi @ _HAT is hat(phi) flattened row-major
_HAT[2, 1], _HAT[1, 2], _HAT[2, 3], _HAT[0, 5], _HAT[1, 6], _HAT[0, 7] = -1.0, 1.0, 1.0, -1.0, -1.0, 1.0
_VEE = np.array([7, 2, 3])  # the entries (2, 1), (0, 2), (1, 0) of a flattened 3 x 3
_EYE3 = np.eye(3)
_SERIES_POW = np.arange(5.0)
_EXP_COEF = np.array([[1.0, -1 / 6, 1 / 120, -1 / 5040, 1 / 362880],  # sin(t)/t in t^2
                      [0.5, -1 / 24, 1 / 720, -1 / 40320, 1 / 3628800]]).T  # (1 - cos t)/t^2 in t^2
_LOG_COEF = 0.5 * np.array([1.0, 1 / 6, 3 / 40, 5 / 112, 35 / 1152])  # asin(s)/(2 s) in s^2


def exp_batch(phi: np.ndarray) -> np.ndarray:
    """Rodrigues for a batch: rotation vectors (m, 3) [rad] -> rotations (m, 3, 3)."""
    th2 = np.einsum("ij,ij->i", phi, phi)
    if th2.max() < 0.04:  # |phi| < 0.2 rad: series to t^8, relative error below 3e-15
        ab = (th2[:, None] ** _SERIES_POW) @ _EXP_COEF
        a, b = ab[:, 0], ab[:, 1]
    else:
        small = th2 < 1e-8
        th = np.sqrt(th2)
        safe = np.where(small, 1.0, th)
        a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / safe)
        b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / (safe * safe))
    K = (phi @ _HAT).reshape(-1, 3, 3)
    return _EYE3 + a[:, None, None] * K + b[:, None, None] * (K @ K)  # I + a K + b K^2


def log_batch(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`exp_batch`: rotations (m, 3, 3) -> rotation vectors (m, 3) [rad], angles in [0, pi]."""
    w = (R - R.transpose(0, 2, 1)).reshape(-1, 9)[:, _VEE]  # 2 sin(th) axis
    s2 = 0.25 * np.einsum("ij,ij->i", w, w)  # sin(th)^2
    c = 0.5 * (np.einsum("ijj->i", R) - 1.0)  # cos(th)
    if s2.max() < 0.01 and c.min() > 0.0:  # th < 0.1 rad: series to s^8, relative error below 1e-11
        return ((s2[:, None] ** _SERIES_POW) @ _LOG_COEF)[:, None] * w
    th = np.arctan2(np.sqrt(s2), c)
    small = s2 < 1e-12
    f = np.where(small, 0.5 + th * th / 12.0, th / (2.0 * np.sqrt(np.where(small, 1.0, s2))))
    out = f[:, None] * w
    if c.min() < -0.99:  # near pi the skew part vanishes: take those from the symmetric part
        for i in np.flatnonzero(c < -0.99):
            out[i] = so3.log(R[i])
    return out


# --- the filter ---------------------------------------------------------------------------------------------------

class Ukf:
    """Feed :meth:`add_imu` with every phone IMU sample and :meth:`add_pose` with each (delayed) VIO pose.
    Not thread-safe: call from one thread."""

    def __init__(self, options: UkfOptions = UkfOptions()):
        self.options = o = options
        self._n = n = 15 if o.estimate_gyro_bias else 12
        self._gamma, self._wm, self._wc = sigma_weights(n, o.alpha, o.beta, o.kappa)
        self._g = np.array([0.0, 0.0, o.gravity])
        # Q(dt) = dt Q1 + dt^2 Q2 + dt^3 Q3 on [dtheta, dp, dv, db_a, db_g]
        qa, qg = o.accel_noise_density ** 2, o.gyro_noise_density ** 2
        I3 = np.eye(3)
        self._Q1, self._Q2, self._Q3 = np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
        self._Q1[0:3, 0:3] = qg * I3
        self._Q1[6:9, 6:9] = qa * I3
        self._Q1[9:12, 9:12] = o.accel_bias_walk ** 2 * I3
        if o.estimate_gyro_bias:
            self._Q1[12:15, 12:15] = o.gyro_bias_walk ** 2 * I3
        self._Q2[3:6, 6:9] = self._Q2[6:9, 3:6] = 0.5 * qa * I3
        self._Q3[3:6, 3:6] = qa / 3.0 * I3
        self._q_dt, self._q = math.nan, self._Q1
        self._samples: list[ImuSample] = []  # buffered samples (also before initialisation)
        self._states: list[_State] = []  # the filter's states: at initialisation, then after each sample
        self._t_last = -math.inf  # stamp of the latest sample
        self._t_pose = -math.inf  # stamp of the latest applied pose

    # --- public ----------------------------------------------------------------------------------------------------

    @property
    def initialized(self) -> bool:
        return bool(self._states)

    @property
    def latest(self) -> NavEstimate | None:
        """The state at the latest filter time (the latest IMU sample, or the initialisation), or None."""
        return self._estimate(self._states[-1]) if self._states else None

    @property
    def covariance(self) -> np.ndarray | None:
        """The latest full error covariance (n, n) on [dtheta (body), dp_w, dv_w, db_a, (db_g)], or None."""
        return self._states[-1].P.copy() if self._states else None

    def initialize(self, state: NavEstimate, sigmas: PriorSigmas | None = None) -> NavEstimate:
        """Start (or restart) at ``state`` (time state.t; b_a, b_g from it). Covariance: ``sigmas`` if given, else
        state.cov (9, 9) [rotation body, position body, velocity body] with the bias sigmas of options.prior, else
        options.prior. Buffered IMU samples after state.t are replayed. Returns the state now."""
        t = float(state.t)
        R, p, v, b_a, b_g = _check_nav(state, "initial state")
        if sigmas is not None:
            P = self._prior_cov(sigmas)
        else:
            P = self._prior_cov(self.options.prior)
            if state.cov is not None:
                P[0:9, 0:9] = _cov_to_world(_check_cov(state.cov, 9, "initial state cov"), R)
        if not np.all(np.linalg.eigvalsh(P) > 0.0):
            raise UkfError("initial covariance is not positive definite (a zero sigma?)")
        later = [s for s in self._samples if s.t > t + _T_EPS]
        if later and self._samples[0].t > t + _T_EPS:
            raise UkfError(f"initial state at t = {t} s is older than the buffered IMU samples "
                           f"(first at {self._samples[0].t} s)")
        x = _State(t, so3.orthonormalize(R), p, v, b_a, b_g, P)
        states = [x]
        for s in later:
            x = self._predict(x, s, s.t - x.t)
            states.append(x)
        self._states = states
        self._samples = later
        self._t_pose = -math.inf
        return self._estimate(x)

    def add_imu(self, s: ImuSample) -> NavEstimate | None:
        """Take one sample (strictly after the previous one and the filter time); return the state at s.t with
        its covariance, or None before :meth:`initialize` (the sample is buffered)."""
        accel_b, gyro_b = _vec3(s.accel_b, "IMU accel_b"), _vec3(s.gyro_b, "IMU gyro_b")
        t = float(s.t)
        if not (math.isfinite(t) and math.isfinite(float(accel_b.sum() + gyro_b.sum()))):
            raise UkfError(f"IMU sample at t = {s.t} has non-finite values")
        if t <= self._t_last:
            raise UkfError(f"IMU sample at t = {t} s is not after the previous one ({self._t_last} s)")
        s = ImuSample(t, accel_b, gyro_b)
        if not self._states:
            self._samples.append(s)
            self._t_last = t
            self._trim(t)
            return None
        x = self._states[-1]
        if t <= x.t + _T_EPS:
            raise UkfError(f"IMU sample at t = {t} s is not after the filter time ({x.t} s)")
        if t - max(x.t, self._t_last) > self.options.max_gap_s:
            raise UkfError(f"IMU gap of {t - max(x.t, self._t_last):.3f} s before t = {t} s "
                           f"(more than {self.options.max_gap_s} s)")
        x = self._predict(x, s, t - x.t)
        self._samples.append(s)
        self._states.append(x)
        self._t_last = t
        self._trim(t)
        return self._estimate(x)

    def add_pose(self, est: NavEstimate) -> NavEstimate:
        """Update with a VIO pose (R_wb, p_w; noise from est.cov or the options) captured at est.t <= now. With
        ``replay`` the filter is rolled back to est.t, updated and replayed to now; else the pose is applied now.
        Returns the state now."""
        if not self._states:
            raise UkfError("pose before initialize()")
        t = float(est.t)
        R_m, p_m, _, _, _ = _check_nav(est, "pose")
        Rm = self._pose_noise(est, R_m)
        now = self._states[-1].t
        if t > now + _T_EPS:
            raise UkfError(f"pose at t = {t} s is from the future (filter time {now} s)")
        if t < self._states[0].t - _T_EPS:
            raise UkfError(f"pose at t = {t} s is older than the buffer (oldest state {self._states[0].t} s, "
                           f"buffer_s = {self.options.buffer_s} s)")
        if not self.options.replay:
            x = self._update(self._states[-1], R_m, p_m, Rm)
            self._states[-1] = x
            self._t_pose = max(self._t_pose, t)
            return self._estimate(x)
        if t < self._t_pose - _T_EPS:
            raise UkfError(f"pose at t = {t} s is older than the previous pose ({self._t_pose} s)")
        times = [x.t for x in self._states]
        i = bisect.bisect_right(times, t + _T_EPS) - 1  # the last state at or before t
        x = self._states[i]
        j = bisect.bisect_right([s.t for s in self._samples], x.t + _T_EPS)  # the first sample after it
        if t > x.t + _T_EPS:  # the pose falls inside sample j's interval: integrate up to t first
            x = self._predict(x, self._samples[j], t - x.t)
        x = self._update(x, R_m, p_m, Rm)
        keep = i if abs(x.t - self._states[i].t) <= _T_EPS else i + 1  # replace states[i], or insert at t
        replayed = [x]
        for s in self._samples[j:]:
            x = self._predict(x, s, s.t - x.t)
            replayed.append(x)
        self._states = self._states[:keep] + replayed
        self._t_pose = t
        return self._estimate(x)

    # --- internals -------------------------------------------------------------------------------------------------

    def _prior_cov(self, s: PriorSigmas) -> np.ndarray:
        sig = [s.rotation, s.position, s.velocity, s.accel_bias] + ([s.gyro_bias] if self._n == 15 else [])
        for name, v in zip(("rotation", "position", "velocity", "accel_bias", "gyro_bias"), sig):
            if not (math.isfinite(v) and v > 0.0):
                raise UkfError(f"prior sigma {name} must be a finite number > 0, got {v!r}")
        return np.diag(np.repeat(np.square(sig), 3))

    def _pose_noise(self, est: NavEstimate, R_m: np.ndarray) -> np.ndarray:
        """Measurement noise (6, 6) on [dtheta (body), dp (world)]."""
        o = self.options
        if est.cov is not None:
            C = _check_cov(est.cov, 9, "pose cov")[0:6, 0:6]
            if o.use_pose_cov:
                T = np.eye(6)
                T[3:6, 3:6] = R_m
                return T @ C @ T.T
        return np.diag(np.repeat([o.pose_rotation_sigma ** 2, o.pose_position_sigma ** 2], 3))

    def _predict(self, x: _State, s: ImuSample, dt: float) -> _State:
        """Integrate sample s (its mean accel, gyro) over dt [s] from state x: the unscented prediction."""
        n, g = self._n, self._g
        D = sigma_offsets(x.P, self._gamma)  # (m, n), m = 2n + 1
        m = 2 * n + 1
        w0 = s.gyro_b - x.b_g
        a = (s.accel_b - x.b_a) - D[:, 9:12]  # body specific force of each sigma point (m, 3)
        if n == 15:  # E_i = exp(dth_i) (R_i = R E_i) and each sigma point's half-interval rotation, in one call
            V = np.empty((2 * m, 3))
            V[:m] = D[:, 0:3]
            np.multiply(w0 - D[:, 12:15], 0.5 * dt, out=V[m:])
            X = exp_batch(V)
            E, Dh = X[:m], X[m:]
            f = (E @ (Dh @ a[:, :, None]))[:, :, 0]  # mid-interval specific force in R's frame (m, 3)
            dR = Dh @ Dh  # the whole interval's rotation
            dR0 = dR[0]
            eth = log_batch(dR0.T @ E @ dR)  # log(dR0^T E_i dR_i) (m, 3)
        else:
            E = exp_batch(D[:, 0:3])
            dR0 = so3.exp(w0 * dt)
            f = (E @ (a @ so3.exp(0.5 * dt * w0).T)[:, :, None])[:, :, 0]
            eth = D[:, 0:3] @ dR0  # rows of dR0^T dth_i: exact, and symmetric about zero
        v0 = x.v + D[:, 6:9]
        v1 = v0 + (f @ x.R.T + g) * dt
        p1 = x.p + D[:, 3:6] + (0.5 * dt) * (v0 + v1)
        R1 = x.R @ dR0
        mu_th = self._wm @ eth
        for _ in range(5):  # iterative rotation averaging about the propagated sigma point 0
            if mu_th @ mu_th < 1e-16:
                break  # below 1e-8 rad the deviations eth_i - mu are exact to |mu| |eth_i| / 2
            Rm = so3.exp(mu_th)
            R1 = R1 @ Rm
            eth = log_batch(Rm.T @ exp_batch(eth))
            mu_th = self._wm @ eth
        Y = np.empty((m, n))
        Y[:, 0:3] = eth
        Y[:, 3:6] = p1 - p1[0]
        Y[:, 6:9] = v1 - v1[0]
        Y[:, 9:] = D[:, 9:]
        mu = self._wm @ Y
        d = Y - mu
        P = d.T @ (self._wc[:, None] * d) + self._Q(dt)
        P = 0.5 * (P + P.T)
        if not math.isfinite(float(P.sum())):  # a NaN or inf anywhere makes the sum non-finite
            raise UkfError(f"prediction to t = {x.t + dt} s gave a non-finite covariance")
        if mu_th @ mu_th > 1e-26:  # below 1e-13 rad a step is nothing against the gyro noise (1e-5 rad per step)
            R1 = R1 @ so3.exp(mu_th)
        b_g = x.b_g + mu[12:15] if n == 15 else x.b_g
        return _State(x.t + dt, R1, p1[0] + mu[3:6], v1[0] + mu[6:9], x.b_a + mu[9:12], b_g, P)

    def _Q(self, dt: float) -> np.ndarray:
        """Discrete process noise (n, n) over dt [s] (cached for the last dt)."""
        if dt != self._q_dt:
            self._q_dt, self._q = dt, dt * self._Q1 + dt * dt * self._Q2 + dt ** 3 * self._Q3
        return self._q

    def _update(self, x: _State, R_m: np.ndarray, p_m: np.ndarray, Rm: np.ndarray) -> _State:
        """Kalman update with the linear pose measurement z = H dx + eta, H = [I6 0] (eq. 18)."""
        n = self._n
        y = np.concatenate((log_batch((x.R.T @ R_m)[None])[0], p_m - x.p))
        S = x.P[0:6, 0:6] + Rm
        try:
            Ls = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            raise UkfError("innovation covariance is not positive definite") from None
        PHt = x.P[:, 0:6]
        K = np.linalg.solve(Ls.T, np.linalg.solve(Ls, PHt.T)).T  # P H^T S^-1 (n, 6)
        dx = K @ y
        A = np.eye(n)
        A[:, 0:6] -= K
        P = A @ x.P @ A.T + K @ Rm @ K.T
        G = np.eye(n)
        G[0:3, 0:3] -= 0.5 * so3.hat(dx[0:3])  # the error about the moved rotation
        P = G @ P @ G.T
        P = 0.5 * (P + P.T)
        b_g = x.b_g + dx[12:15] if n == 15 else x.b_g
        return _State(x.t, so3.orthonormalize(x.R @ so3.exp(dx[0:3])), x.p + dx[3:6], x.v + dx[6:9],
                      x.b_a + dx[9:12], b_g, P)

    def _estimate(self, x: _State) -> NavEstimate:
        """NavEstimate with cov (9, 9) in GTSAM NavState order and frames: [rotation, position, velocity] body."""
        J = np.zeros((9, 9))
        J[0:3, 0:3] = _EYE3
        J[3:6, 3:6] = J[6:9, 6:9] = x.R.T
        cov = J @ x.P[0:9, 0:9] @ J.T
        return NavEstimate(x.t, x.R.copy(), x.p.copy(), x.v.copy(), x.b_a.copy(), x.b_g.copy(), 0.5 * (cov + cov.T))

    def _trim(self, now: float) -> None:
        """Drop what a pose within buffer_s of now can no longer need (keep the state at or before the edge)."""
        edge = now - self.options.buffer_s + _T_EPS
        st, sa = self._states, self._samples
        if st:
            while len(st) > 1 and st[1].t <= edge:
                st.pop(0)
            while sa and sa[0].t <= st[0].t + _T_EPS:
                sa.pop(0)
        else:
            while sa and sa[0].t < edge - 2 * _T_EPS:
                sa.pop(0)


# --- input checks ---------------------------------------------------------------------------------------------------

def _vec3(a, what: str) -> np.ndarray:
    v = np.asarray(a, dtype=float)
    if v.shape != (3,):
        raise UkfError(f"{what} must have shape (3,), got {v.shape}")
    return v


def _check_nav(e: NavEstimate, what: str):
    """Validated (R (3, 3), p, v, b_a, b_g) of a NavEstimate; raises UkfError naming the bad field."""
    if not math.isfinite(float(e.t)):
        raise UkfError(f"{what}: t = {e.t} is not finite")
    R = np.asarray(e.R_wb, dtype=float)
    if R.shape != (3, 3):
        raise UkfError(f"{what}: R_wb must have shape (3, 3), got {R.shape}")
    out = [R] + [_vec3(getattr(e, k), f"{what}: {k}") for k in ("p_w", "v_w", "b_a", "b_g")]
    for k, a in zip(("R_wb", "p_w", "v_w", "b_a", "b_g"), out):
        if not np.all(np.isfinite(a)):
            raise UkfError(f"{what} at t = {e.t}: {k} has non-finite values")
    if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-6 or np.linalg.det(R) < 0.0:
        raise UkfError(f"{what} at t = {e.t}: R_wb is not a rotation matrix")
    return tuple(out)


def _check_cov(C, n: int, what: str) -> np.ndarray:
    """A finite, symmetric, positive semi-definite (n, n) covariance, or UkfError."""
    C = np.asarray(C, dtype=float)
    if C.shape != (n, n):
        raise UkfError(f"{what} must have shape ({n}, {n}), got {C.shape}")
    if not np.all(np.isfinite(C)):
        raise UkfError(f"{what} has non-finite values")
    scale = max(1.0, float(np.max(np.abs(C))))
    if np.max(np.abs(C - C.T)) > 1e-9 * scale:
        raise UkfError(f"{what} is not symmetric")
    lo = float(np.min(np.linalg.eigvalsh(C)))
    if lo < -1e-12 * scale:
        raise UkfError(f"{what} is not positive semi-definite (smallest eigenvalue {lo:.3g})")
    return C


def _cov_to_world(C: np.ndarray, R: np.ndarray) -> np.ndarray:
    """A NavState covariance (9, 9) [rotation, position, velocity] (all body) -> [rotation body, p world, v world]."""
    J = np.eye(9)
    J[3:6, 3:6] = J[6:9, 6:9] = R
    return J @ C @ J.T
