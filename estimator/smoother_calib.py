"""Online camera-IMU calibration for the smoother: the extrinsic T_bc and the camera time offset t_d as graph
variables (``SmootherOptions.estimate_extrinsic``, ``estimate_time_offset``; both off by default).

Keys: E = e0, the camera pose in the body T_bc (Pose3); D = d0, the time offset t_d [s] (a 1-vector), with
t_imu = t_camera + t_d: a frame stamped t (camera clock) was exposed at IMU time t + t_d; W(k) = w_k, the world
pose of keyframe k's camera at its true exposure: W(k) = X(k) dT_k(t_d) T_bc, with dT_k(t_d) =
Pose3(Exp(omega_b t_d), v_b t_d) the body's own motion over t_d (omega_b the bias-corrected gyro at the
keyframe, v_b the predicted body-frame velocity, both constants of the factor; the neglected acceleration term
is 0.5 |a| t_d^2 < 0.3 mm for 10 ms at 5 m/s^2).

How each goes into the graph, and why (gtsam 4.3 Python wrapper; measured on the 0.9 m/s landmark-camera
figure-8, benchmarks/bench_smoother.py):
- extrinsic only: gtsam_unstable's ProjectionFactorPPPCal3_S2 (pose, transform, landmark) takes E directly,
  C++ throughout, no Python in the update loop.
- time offset (with or without the extrinsic): no wrapped factor is parametrised by time, so projection factors
  see a camera pose W(k) per keyframe (GenericProjectionFactorCal3_S2, C++) and one Python gtsam.CustomFactor per
  keyframe ties W(k) to (X(k), t_d[, E]) (``TIE_SIGMA``). Rejected: (a) a CustomFactor per observation, the
  image-velocity form u + t_d du/dt (VINS-Mono): 38 us per linearisation against 1.5 us for the C++ factor, and
  iSAM2 relinearises about 115 variables per update here (several hundred factors), so > 10 ms per update in
  Python alone; (b) an "effective extrinsic" C(k) = dT_k T_bc with ProjectionFactorPPP(X(k), C(k), L): each
  landmark then hangs on 12 pose dimensions per keyframe instead of 6, slower than W(k) (covariance median 15 ms
  against 9 ms, update 10 against 8 ms).
  Cost (benchmarks/bench_smoother.py, CPU ms per keyframe update, median of 3 runs, median / p99): off 14.5 /
  40; extrinsic 15.5 / 27; time offset 18.4 / 98; both 20.5 / 83. Without the covariance: 6.8, 7.5, 9.3,
  9.0 ms median, so the time offset's extra cost is mostly the covariance: the newest X(i), V(i) now end at
  the bottom of a ~35-clique IMU chain below the W's, and the joint marginal walks the whole chain (the
  fixed-lag smoother's Python API does not let us constrain the elimination order).

E and D are re-stamped with the newest keyframe's time at every update, so the fixed lag never marginalises
them; W(k) is stamped with its keyframe and leaves with it. t_d keeps the smoother's relinearisation threshold:
the tie is linear in t_d up to (|omega| dt_d)^2 ~ 1e-5 rad for 10 ms, below TIE_SIGMA.

Observability (measured, see tests/test_smoother_calib.py): our missions never yaw and tilt by a few degrees
(0.9 m/s: body rates 0.04 rad/s RMS), so T_bc's translation is barely observable (its sigma stays near the
prior; even the batch optimum of the identical graph ends 10 mm off) and its rotation only to ~0.2 deg at
0.9 m/s, ~0.05 deg at 1.8 m/s (20 deg tilts); t_d is observed through the velocity (sigma 1.7 ms at 0.9 m/s,
0.2 ms at 1.8 m/s).
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

__all__ = ["E_KEY", "D_KEY", "W", "TIE_SIGMA", "CalibrationEstimate", "body_motion", "camera_in_body",
           "tie_error", "tie_factor"]

E_KEY = gtsam.symbol("e", 0)
"""Key of the extrinsic T_bc (Pose3)."""
D_KEY = gtsam.symbol("d", 0)
"""Key of the time offset t_d [s] (a vector of size 1)."""
W = lambda k: gtsam.symbol("w", k)  # noqa: E731  world camera pose of keyframe k at its exposure (Pose3)

TIE_SIGMA = 1e-4
"""Sigma of the tie W(k) = X(k) dT_k(t_d) T_bc per axis [rad, m]: 3x below what a keyframe's ~50 observations
resolve of the camera pose (2.2e-3 / sqrt(50) = 3e-4 rad), a mount rigid to 0.006 deg / 0.1 mm. 1e-5 (in the
C(k) variant, both options on) drove iSAM2's Cholesky into IndeterminateLinearSystemException twice in 25 s."""


@dataclass(frozen=True)
class CalibrationEstimate:
    """The smoother's current camera-IMU calibration. T_bc (4, 4): camera in the body; T_bc_sigma (6,) or None:
    marginal sigmas [rotation (3) rad, translation (3) m] in the camera frame (GTSAM's Pose3 tangent); t_d [s]
    (t_imu = t_camera + t_d) and t_d_sigma [s] or None. Sigmas are None for quantities held fixed (or when the
    smoother's covariance option is off)."""

    T_bc: np.ndarray
    T_bc_sigma: np.ndarray | None
    t_d: float
    t_d_sigma: float | None

    def as_health(self) -> dict:
        """The estimate as plain lists and floats (the health report goes into metrics.json)."""
        return {"T_bc": np.asarray(self.T_bc, float).tolist(),
                "T_bc_sigma": None if self.T_bc_sigma is None else np.asarray(self.T_bc_sigma, float).tolist(),
                "t_d_s": float(self.t_d), "t_d_sigma_s": None if self.t_d_sigma is None else float(self.t_d_sigma)}


def body_motion(omega_b: np.ndarray, v_b: np.ndarray, t_d: float) -> gtsam.Pose3:
    """dT(t_d) = Pose3(Exp(omega_b t_d), v_b t_d): the body at t + t_d seen from the body at t, for body rate
    omega_b (3,) [rad/s] and body-frame velocity v_b (3,) [m/s] held over t_d [s]."""
    return gtsam.Pose3(gtsam.Rot3.Expmap(np.asarray(omega_b, float) * t_d), np.asarray(v_b, float) * t_d)


def camera_in_body(T_bc: gtsam.Pose3, omega_b: np.ndarray, v_b: np.ndarray, t_d: float) -> gtsam.Pose3:
    """The effective extrinsic dT(t_d) * T_bc: the camera at its true exposure in the body at the stamp."""
    return body_motion(omega_b, v_b, t_d).compose(T_bc)


def tie_error(W_k: gtsam.Pose3, X_k: gtsam.Pose3, t_d: float, T_bc: gtsam.Pose3, omega_b: np.ndarray,
              v_b: np.ndarray, jacobians: bool = False):
    """Residual (6,) Log(W_k^-1 X_k dT(t_d) T_bc) [rad, m] of the camera pose W_k against the body pose X_k and,
    if asked, its Jacobians (H_W (6, 6), H_X (6, 6), H_td (6, 1), H_E (6, 6)) in GTSAM's right-perturbation
    tangents. Returns r or (r, (H_W, H_X, H_td, H_E))."""
    if not jacobians:
        return gtsam.Pose3.Logmap(W_k.between(X_k.compose(camera_in_body(T_bc, omega_b, v_b, t_d))))
    w, u = np.asarray(omega_b, float), np.asarray(v_b, float)
    dT = body_motion(w, u, t_d)
    H_dT, H_E = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
    A = dT.compose(T_bc, H_dT, H_E)
    H_X, H_A = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
    B = X_k.compose(A, H_X, H_A)
    H_W, H_B = np.zeros((6, 6), order="F"), np.zeros((6, 6), order="F")
    M = W_k.between(B, H_W, H_B)
    H_log = np.zeros((6, 6), order="F")
    r = gtsam.Pose3.Logmap(M, H_log)
    # d dT / d t_d in dT's tangent: dT(t)^-1 dT(t + e) = Pose3(Exp(w e), R(t)^T u e)
    eta = np.r_[w, dT.rotation().matrix().T @ u]
    HB = H_log @ H_B
    HA = HB @ H_A
    return r, (H_log @ H_W, HB @ H_X, (HA @ H_dT @ eta)[:, None], HA @ H_E)


def tie_factor(key_w: int, key_x: int, key_d: int, key_e: int | None, T_bc_fixed: gtsam.Pose3,
               omega_b: np.ndarray, v_b: np.ndarray, sigma: float = TIE_SIGMA) -> gtsam.CustomFactor:
    """CustomFactor on (W(k), X(k), D[, E]) with residual :func:`tie_error`; key_e None: T_bc is held at
    T_bc_fixed."""
    w, u = np.array(omega_b, float), np.array(v_b, float)
    keys = [key_w, key_x, key_d] + ([key_e] if key_e is not None else [])

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        W_k, X_k = values.atPose3(key_w), values.atPose3(key_x)
        t_d = float(values.atVector(key_d)[0])
        E = values.atPose3(key_e) if key_e is not None else T_bc_fixed
        if H is None:
            return tie_error(W_k, X_k, t_d, E, w, u)
        r, (H_W, H_X, H_td, H_E) = tie_error(W_k, X_k, t_d, E, w, u, jacobians=True)
        H[0], H[1], H[2] = H_W, H_X, H_td
        if key_e is not None:
            H[3] = H_E
        return r

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(6, sigma), keys, error)
