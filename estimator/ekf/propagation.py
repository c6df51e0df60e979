"""IMU propagation of the EKF VIO: the mean by eqs. (6)-(8), the error covariance by the discrete transition of
the linearised error dynamics (eq. 13) in the coordinates of estimator/ekf/state.py.

Inputs (eqs. 7-8): omega_b = D_g (y_g - b_g), a_w = R_wb D_a (y_a - b_a) + g_w, with D = A^-1 the inverse
scale/misalignment matrices (identity unless estimated). Sample convention (as the smoother's): a sample stamped
t_k holds the mean rate and mean specific force over (t_{k-1}, t_k]; the specific force is taken in the body frame
at mid-interval.

Error dynamics (delta_omega, delta_a the perturbations of the bias-corrected rate and specific force):
  dtheta' = R domega,  dp' = dv + p^ R domega,  dv' = g^ dtheta + dg + R da + v^ R domega,
  domega = -D_g (dbg + n_g) + M(y_g - b_g) vec(dD_g),  da = -D_a (dba + n_a) + M(y_a - b_a) vec(dD_a).
The transition depends on the estimate only through the bias and intrinsics columns, so the unobservable
directions (state.py) stay in its null space. Per IMU piece Phi = I + A dt + (A dt)^2 / 2 with A at mid-step,
Q = G Qc G^T dt (continuous densities, Kalman convention); over a frame interval they are chained and applied
to P once.
"""
from __future__ import annotations

import math

import numpy as np

from control import so3
from estimator.ekf.options import EkfOptions
from estimator.ekf.state import BA, BG, G, P, TH, V, FilterState


def segments(samples, t0: float, t1: float) -> tuple[list[tuple[float, np.ndarray, np.ndarray]], bool]:
    """The pieces of the IMU buffer covering (t0, t1]: [(dt [s], accel_b (3,), gyro_b (3,))] and whether the
    last sample was held past its end (the frame ahead of the IMU). samples: (t_prev, t, accel_b, gyro_b) in time
    order, each holding the means over (t_prev, t]."""
    out, reached, last = [], t0, None
    for t_prev, t, a, w in samples:
        lo, hi = max(t_prev, t0), min(t, t1)
        if hi > lo:
            out.append((hi - lo, a, w))
            reached = hi
        last = (a, w)
        if t >= t1:
            break
    held = reached < t1 - 1e-12 and last is not None
    if held:
        out.append((t1 - reached, last[0], last[1]))
    return out, held


def _kron_row(y: np.ndarray) -> np.ndarray:
    """M(y) (3, 9) with dD @ y == M(y) @ vec(dD) (row-major vec)."""
    M = np.zeros((3, 9))
    M[0, 0:3], M[1, 3:6], M[2, 6:9] = y, y, y
    return M


def propagate(st: FilterState, segs, o: EkfOptions) -> None:
    """Integrate the mean over the segments and propagate P (the core rows; clones and SLAM features are static)."""
    st.R_wb, st.p_w, st.v_w, Phi, Q = transition(st, segs, o)
    _apply(st, Phi, Q)


def transition(st: FilterState, segs, o: EkfOptions):
    """The mean at the end of the segments and the error transition of the core: (R_wb, p_w, v_w, Phi (n, n),
    Q (n, n)), n = st.n_core; st is not changed."""
    n = st.n_core
    I = np.eye(n)
    Phi = np.eye(n)
    Q = np.zeros((n, n))
    qc = np.r_[[o.gyro_noise_density ** 2] * 3, [o.accel_noise_density ** 2] * 3,
               [o.gyro_bias_walk ** 2] * 3, [o.accel_bias_walk ** 2] * 3]
    R, p, v, g = st.R_wb, st.p_w, st.v_w, st.g_w
    for dt, acc, gyr in segs:
        yg, ya = gyr - st.b_g, acc - st.b_a
        w, f = st.D_g @ yg, st.D_a @ ya
        # the mean
        R_mid = R @ so3.exp(0.5 * dt * w)
        acc_w = R_mid @ f + g
        p_new = p + v * dt + 0.5 * acc_w * dt * dt
        v_new = v + acc_w * dt
        # the error transition, its Jacobians at mid-step
        RDg, RDa = R_mid @ st.D_g, R_mid @ st.D_a
        ph, vh = so3.hat(0.5 * (p + p_new)), so3.hat(0.5 * (v + v_new))
        A = np.zeros((n, n))
        Gn = np.zeros((n, 12))
        A[TH, BG] = -RDg
        A[P, V] = np.eye(3)
        A[P, BG] = -ph @ RDg
        A[V, TH] = so3.hat(g)
        A[V, G] = np.eye(3)
        A[V, BA] = -RDa
        A[V, BG] = -vh @ RDg
        if st.dg is not None:
            RMg, RMa = R_mid @ _kron_row(yg), R_mid @ _kron_row(ya)
            A[TH, st.dg] = RMg
            A[P, st.dg] = ph @ RMg
            A[V, st.dg] = vh @ RMg
            A[V, st.da] = RMa
        Gn[TH, 0:3] = -RDg
        Gn[P, 0:3] = -ph @ RDg
        Gn[V, 0:3] = -vh @ RDg
        Gn[V, 3:6] = -RDa
        Gn[BG, 6:9] = np.eye(3)
        Gn[BA, 9:12] = np.eye(3)
        Ad = A * dt
        Phi_k = I + Ad + 0.5 * Ad @ Ad
        Qk = (Gn * qc) @ Gn.T * dt
        if o.gravity_walk > 0:
            Qk[G, G] += np.eye(3) * o.gravity_walk ** 2 * dt
        Phi = Phi_k @ Phi
        Q = Phi_k @ Q @ Phi_k.T + Qk
        p, v = p_new, v_new
        R = so3.orthonormalize(R @ so3.exp(dt * w))
    return R, p, v, Phi, Q


def _apply(st: FilterState, Phi: np.ndarray, Q: np.ndarray) -> None:
    """P <- M P M^T + Q with M the identity but for the core block Phi (clones and features are static)."""
    n = st.n_core
    P_ = st.P
    P_[:n, n:] = Phi @ P_[:n, n:]
    P_[n:, :n] = P_[:n, n:].T
    P_[:n, :n] = Phi @ P_[:n, :n] @ Phi.T + Q
    st.symmetrize()
    if not math.isfinite(float(P_[0, 0])):
        raise FloatingPointError("covariance propagation produced non-finite values")
