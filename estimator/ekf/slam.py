"""SLAM (persistent) features of the EKF VIO: anchored inverse depth, their batched update Jacobians, delayed
initialisation from a window of observations, and the move to a new anchor when the old one leaves the window.

A feature f = (alpha, beta, rho) lives in the camera of its anchor clone a: p_f = p_a + R_a (p_bc + R_bc u),
u = [alpha, beta, 1] / rho (the paper's "feature vector along with the pose of the body frame at which it was
first observed"). With the clone errors of state.py its world perturbation is

  dp_f = -p_f^ dtheta_a + dp_a + R_a R_bc J_u df   (+ R_a dp_bc - R_a R_bc u^ dtheta_bc with the extrinsic),

J_u = du/df. A rigid motion of the world leaves f unchanged, so these features keep the filter's unobservable
directions exact. Inverse depth keeps a far or barely triangulated point near-Gaussian.
"""
from __future__ import annotations

import numpy as np

from control import so3
from estimator.ekf.state import FilterState
from estimator.ekf.update import camera_poses, nullspace_project, point_jacobians, whiten


def anchored_point(st: FilterState, anchor: int, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                            np.ndarray]:
    """World point of a feature f (3,) anchored at clone ``anchor`` and the Jacobian of its world perturbation:
    (p_f (3,), D_x (3, k) on the columns cols_x (k,) (the anchor clone, the extrinsic), D_f (3, 3))."""
    c = st.clones[anchor]
    al, be, rho = f
    u = np.array([al, be, 1.0]) / rho
    Ju = np.array([[1.0 / rho, 0.0, -al / rho ** 2], [0.0, 1.0 / rho, -be / rho ** 2], [0.0, 0.0, -1.0 / rho ** 2]])
    p_f = c.p_w + c.R_wb @ (st.p_bc + st.R_bc @ u)
    k = st.clone_index(anchor)
    blocks = [-so3.hat(p_f), np.eye(3)]
    cols = [np.arange(k, k + 6)]
    if st.ext is not None:
        blocks += [-c.R_wb @ st.R_bc @ so3.hat(u), c.R_wb]
        cols.append(np.arange(st.ext.start, st.ext.stop))
    return p_f, np.hstack(blocks), np.concatenate(cols), c.R_wb @ st.R_bc @ Ju


def slam_jacobians(st: FilterState, fids: list[int], cid: int, xy: np.ndarray, W: np.ndarray):
    """Whitened residuals and Jacobians of the observations xy (m, 2) (noise whitening W (m, 2, 2), camera.py) of
    SLAM features fids (m) from clone cid, all at once: (r (m, 2), H (m, 2, k), cols (m, k), depth (m,) [m] in that
    camera). Row j's columns are cols[j]: the observing clone, the anchor, the feature, the extrinsic; the
    observing clone and the anchor may coincide, their entries then add."""
    m = len(fids)
    feats = [st.slam[f] for f in fids]
    f = np.array([x.f for x in feats])
    R_a = np.array([st.clones[x.anchor].R_wb for x in feats])
    p_a = np.array([st.clones[x.anchor].p_w for x in feats])
    rho = f[:, 2]
    u = np.c_[f[:, 0], f[:, 1], np.ones(m)] / rho[:, None]
    Ju = np.zeros((m, 3, 3))
    Ju[:, 0, 0] = Ju[:, 1, 1] = 1.0 / rho
    Ju[:, 0, 2], Ju[:, 1, 2], Ju[:, 2, 2] = -f[:, 0] / rho ** 2, -f[:, 1] / rho ** 2, -1.0 / rho ** 2
    RaRbc = R_a @ st.R_bc
    p_f = p_a + R_a @ st.p_bc + np.einsum("mij,mj->mi", RaRbc, u)
    c = st.clones[cid]
    R_wc, p_wc = c.R_wb @ st.R_bc, c.p_w + c.R_wb @ st.p_bc
    pc = (p_f - p_wc) @ R_wc  # rows R_wc^T (p_f - p_wc)
    iz = 1.0 / pc[:, 2]
    Jpi = np.zeros((m, 2, 3))
    Jpi[:, 0, 0] = Jpi[:, 1, 1] = iz
    Jpi[:, 0, 2], Jpi[:, 1, 2] = -pc[:, 0] * iz * iz, -pc[:, 1] * iz * iz
    JC = Jpi @ R_wc.T  # (m, 2, 3)
    JChp = JC @ hat_batch(p_f)
    blocks = [JChp, -JC, -JChp, JC, JC @ RaRbc @ Ju]  # observing clone (theta, p), anchor (theta, p), feature
    kc = st.clone_index(cid)
    cols = [np.tile(np.arange(kc, kc + 6), (m, 1)),
            np.array([np.arange(st.clone_index(x.anchor), st.clone_index(x.anchor) + 6) for x in feats]),
            np.array([np.arange(st.slam_index(fi), st.slam_index(fi) + 3) for fi in fids])]
    if st.ext is not None:  # through the observing camera, and through the anchor's
        blocks += [Jpi @ hat_batch(pc), -Jpi @ st.R_bc.T, -JC @ RaRbc @ hat_batch(u), JC @ R_a]
        e = np.tile(np.arange(st.ext.start, st.ext.stop), (m, 1))
        cols += [e, e]
    H = W @ np.concatenate(blocks, axis=2)
    r = np.einsum("mij,mj->mi", W, xy - pc[:, :2] * iz[:, None])
    return r, H, np.concatenate(cols, axis=1), pc[:, 2]


def mahalanobis_2(st: FilterState, r: np.ndarray, H: np.ndarray, cols: np.ndarray, noise: float = 1.0) -> np.ndarray:
    """r_j^T (H_j P H_j^T + noise I)^-1 r_j (m,) of m two-row whitened measurements r (m, 2), H (m, 2, k), cols
    (m, k); noise [-] scales the rows' unit noise."""
    Pj = st.P[cols[:, :, None], cols[:, None, :]]  # (m, k, k)
    S = np.einsum("mik,mkl,mjl->mij", H, Pj, H)
    a, b, d = S[:, 0, 0] + noise, S[:, 0, 1], S[:, 1, 1] + noise
    return (d * r[:, 0] ** 2 - 2.0 * b * r[:, 0] * r[:, 1] + a * r[:, 1] ** 2) / (a * d - b * b)


def hat_batch(w: np.ndarray) -> np.ndarray:
    """Skew matrices (m, 3, 3) of the rows of w (m, 3)."""
    W = np.zeros((len(w), 3, 3))
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    W[:, 1, 0], W[:, 2, 0], W[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return W


def reanchor(st: FilterState, fid: int, new_anchor: int) -> None:
    """Move SLAM feature fid to the camera of clone new_anchor (before its anchor leaves the window): the new
    (alpha, beta, rho) and the linear change of its error coordinates."""
    feat = st.slam[fid]
    p_f, Dx, cols_x, Df = anchored_point(st, feat.anchor, feat.f)
    (R_wc,), (p_wc,) = camera_poses(st, [new_anchor])
    x, y, z = R_wc.T @ (p_f - p_wc)
    Jinv = np.array([[1.0 / z, 0.0, -x / z ** 2], [0.0, 1.0 / z, -y / z ** 2], [0.0, 0.0, -1.0 / z ** 2]])
    kb, kf = st.clone_index(new_anchor), st.slam_index(fid)
    JR = Jinv @ R_wc.T
    blocks = [JR @ so3.hat(p_f), -JR, JR @ Dx, JR @ Df]
    cols = [np.arange(kb, kb + 6), cols_x, np.arange(kf, kf + 3)]
    if st.ext is not None:
        blocks += [Jinv @ so3.hat(np.array([x, y, z])), -Jinv @ st.R_bc.T]
        cols.append(np.arange(st.ext.start, st.ext.stop))
    T, cols = _merge(np.hstack(blocks), np.concatenate(cols))
    st.transform_rows(np.arange(kf, kf + 3), T, cols)
    feat.anchor, feat.f = new_anchor, np.array([x / z, y / z, 1.0 / z])


def slam_initialize(st: FilterState, fid: int, cids: list[int], xy: np.ndarray, W: np.ndarray, p_f: np.ndarray,
                    rho0: float, rho_sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Delayed initialisation of SLAM feature fid, anchored at the newest clone, from its window of observations
    xy (n, 2) (whitening W (n, 2, 2)) at clones cids, linearised at the triangulated p_f (3,), with a weak prior
    rho ~ N(rho0, rho_sigma^2) [1/m]: the three (whitened) rows that see the feature define it and its
    correlations; the rest, returned as (r2, H2, cols), is an MSCKF measurement of the clones for the caller's
    update."""
    anchor = next(reversed(st.clones))
    (R_wc,), (p_wc,) = camera_poses(st, [anchor])
    x, y, z = R_wc.T @ (p_f - p_wc)
    f0 = np.array([x / z, y / z, 1.0 / z])
    p_f, Dx, cols_x, Df = anchored_point(st, anchor, f0)
    r, Hx, cols, Hp, _ = point_jacobians(st, cids, xy, p_f)
    r, Hx, Hf = whiten(W, r, np.hstack([Hx, Hp @ Dx]), Hp @ Df)
    cols = np.r_[cols, cols_x]
    Hx = np.vstack([Hx, np.zeros((1, Hx.shape[1]))])
    Hf = np.vstack([Hf, [0.0, 0.0, 1.0 / rho_sigma]])
    r = np.r_[r, (rho0 - f0[2]) / rho_sigma]
    r2, H2, (r1, H1, Rf) = nullspace_project(r, Hx, Hf)
    Rf_inv = np.linalg.inv(Rf)
    Pc = st.P[cols]  # (k, dim)
    P_fx = -Rf_inv @ H1 @ Pc
    C = H1 @ Pc[:, cols] @ H1.T
    C[np.diag_indices_from(C)] += 1.0
    st.add_slam(fid, anchor, f0 + Rf_inv @ r1, P_fx, Rf_inv @ C @ Rf_inv.T)
    return r2, H2, cols


def _merge(T: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T', cols') with unique columns, the entries of repeated ones summed."""
    u, inv = np.unique(cols, return_inverse=True)
    Tu = np.zeros((T.shape[0], len(u)))
    np.add.at(Tu.T, inv, T.T)
    return Tu, u
