"""Camera updates of the EKF VIO: the projection model (eq. 11) and its Jacobians, feature triangulation, the
MSCKF clone update with left-null-space projection, chi-square gating and the stacked EKF update (SLAM
features: estimator/ekf/slam.py).

Measurement of a world point p_f from clone i: z = pi(R_wc^T (p_f - p_wc)) + n, R_wc = R_i R_bc,
p_wc = p_i + R_i p_bc, pi([x, y, z]) = [x/z, y/z], n ~ N(0, pixel_sigma^2 I). With the error coordinates of
state.py (first order, q = R_i^T (p_f - p_i) the point in the body):
  dq = R_i^T (p_f^ dtheta_i - dp_i + dp_f),   dp_c = R_bc^T dq + p_c^ dtheta_bc - R_bc^T dp_bc,
where dp_f is the world perturbation of the point: free for an MSCKF feature (projected out), a function of
the anchor and the feature's own error for a SLAM feature (slam.py).

Every row handed to :class:`Stack` and :func:`ekf_update` is whitened (unit noise).
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import lu_factor, lu_solve
from scipy.stats import chi2

from control import so3
from estimator.ekf.options import EkfOptions
from estimator.ekf.state import FilterState


class Chi2Table:
    """Gate thresholds chi2.ppf(quantile, dof), cached per dof."""

    def __init__(self, quantile: float) -> None:
        self.q = quantile
        self._t: dict[int, float] = {}

    def __call__(self, dof: int) -> float:
        if dof not in self._t:
            self._t[dof] = float(chi2.ppf(self.q, dof))
        return self._t[dof]


def camera_poses(st: FilterState, cids) -> tuple[np.ndarray, np.ndarray]:
    """R_wc (n, 3, 3) and p_wc (n, 3) of the camera at clones cids."""
    R = np.array([st.clones[c].R_wb for c in cids])
    p = np.array([st.clones[c].p_w for c in cids])
    return R @ st.R_bc, p + R @ st.p_bc


def parallax_deg(R_wc: np.ndarray, xy: np.ndarray) -> float:
    """Largest angle between the world rays of observations xy (n, 2) from rotations R_wc (n, 3, 3) [deg]."""
    b = np.einsum("nij,nj->ni", R_wc, np.c_[xy, np.ones(len(xy))])
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    return float(np.degrees(np.arccos(np.clip(np.min(b @ b.T), -1.0, 1.0))))


def triangulate(R_wc: np.ndarray, p_wc: np.ndarray, xy: np.ndarray, o: EkfOptions,
                p_init: np.ndarray | None = None, W: np.ndarray | None = None) -> np.ndarray | None:
    """World point (3,) seen at xy (n, 2) from cameras (R_wc (n, 3, 3), p_wc (n, 3)): Gauss-Newton on the
    reprojection error in inverse depth (alpha, beta, rho) anchored at the first camera, with a weak prior on
    rho (``triangulation_depth_prior`` [m], sigma ``triangulation_rho_sigma`` [1/m]) so that low-parallax tracks
    (the ground, hover) still give a point: its depth is then the prior's, and the left-null-space projection
    removes it. None if the point ends behind or nearer than min_depth to a camera, or an observation reprojects
    off by more than max_reprojection_sigmas (whitened by W (n, 2, 2) if given). With p_init (a
    relinearisation of a point that passed these checks) Gauss-Newton starts there and the checks are skipped
    (only a point behind the first camera fails)."""
    A = np.swapaxes(R_wc, 1, 2) @ R_wc[0]  # R_ci^T R_c0 (n, 3, 3)
    b = np.einsum("nji,nj->ni", R_wc, p_wc[0] - p_wc)  # R_ci^T (p_c0 - p_ci) (n, 3)
    rho0 = 1.0 / o.triangulation_depth_prior
    w_prior = (o.pixel_sigma / o.triangulation_rho_sigma) ** 2
    x = np.array([xy[0, 0], xy[0, 1], rho0])
    if p_init is not None:
        q = R_wc[0].T @ (p_init - p_wc[0])
        if q[2] > 0:
            x = np.array([q[0] / q[2], q[1] / q[2], 1.0 / q[2]])
    n = len(xy)
    for _ in range(o.triangulation_iterations):
        h = A[:, :, 0] * x[0] + A[:, :, 1] * x[1] + A[:, :, 2] + b * x[2]
        if np.any(h[:, 2] <= 1e-6):
            return None
        iz = 1.0 / h[:, 2]
        u, v = h[:, 0] * iz, h[:, 1] * iz
        Jh = np.stack([A[:, :, 0], A[:, :, 1], b], axis=2)  # dh / dx (n, 3, 3)
        Jpi = np.zeros((n, 2, 3))
        Jpi[:, 0, 0] = Jpi[:, 1, 1] = iz
        Jpi[:, 0, 2], Jpi[:, 1, 2] = -u * iz, -v * iz
        J = Jpi @ Jh  # (n, 2, 3)
        r = xy - np.c_[u, v]
        H = np.einsum("nki,nkj->ij", J, J)
        g = np.einsum("nki,nk->i", J, r)
        H[2, 2] += w_prior
        g[2] += w_prior * (rho0 - x[2])
        x = x + np.linalg.solve(H, g)
    if x[2] <= 0:
        return None
    p = p_wc[0] + R_wc[0] @ np.array([x[0], x[1], 1.0]) / x[2]
    if p_init is not None:
        return p
    pc = np.einsum("nji,nj->ni", R_wc, p - p_wc)
    if np.any(pc[:, 2] < o.min_depth):
        return None
    r = xy - pc[:, :2] / pc[:, 2:3]
    r = np.einsum("nij,nj->ni", W, r) * o.pixel_sigma if W is not None else r
    if np.max(np.einsum("ni,ni->n", r, r)) > (o.max_reprojection_sigmas * o.pixel_sigma) ** 2:
        return None
    return p


def inverse_depth_sigma(R_wc: np.ndarray, p_wc: np.ndarray, p_f: np.ndarray, o: EkfOptions) -> float:
    """Posterior sigma [1/m] of the inverse depth of p_f (3,) in the first camera given the observations' noise
    and the triangulation's depth prior (Gauss-Newton Hessian at p_f; the cameras taken as exact)."""
    q = R_wc[0].T @ (p_f - p_wc[0])
    x = np.array([q[0] / q[2], q[1] / q[2], 1.0 / q[2]])
    A = np.swapaxes(R_wc, 1, 2) @ R_wc[0]
    b = np.einsum("nji,nj->ni", R_wc, p_wc[0] - p_wc)
    h = A[:, :, 0] * x[0] + A[:, :, 1] * x[1] + A[:, :, 2] + b * x[2]
    iz = 1.0 / h[:, 2]
    Jpi = np.zeros((len(h), 2, 3))
    Jpi[:, 0, 0] = Jpi[:, 1, 1] = iz
    Jpi[:, 0, 2], Jpi[:, 1, 2] = -h[:, 0] * iz * iz, -h[:, 1] * iz * iz
    J = Jpi @ np.stack([A[:, :, 0], A[:, :, 1], b], axis=2)
    H = np.einsum("nki,nkj->ij", J, J) / o.pixel_sigma ** 2
    H[2, 2] += 1.0 / o.triangulation_rho_sigma ** 2
    try:
        return float(np.sqrt(max(np.linalg.inv(H)[2, 2], 0.0)))
    except np.linalg.LinAlgError:
        return o.triangulation_rho_sigma


def _project(pc: np.ndarray, R_wc: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Residuals xy - pi(pc) (n, 2) and d pi / d p_f (n, 2, 3) for a world point (pc = R_wc^T (p_f - p_wc))."""
    iz = 1.0 / pc[:, 2]
    x, y = pc[:, 0] * iz, pc[:, 1] * iz
    Jpi = np.zeros((len(pc), 2, 3))
    Jpi[:, 0, 0] = Jpi[:, 1, 1] = iz
    Jpi[:, 0, 2], Jpi[:, 1, 2] = -x * iz, -y * iz
    return xy - np.c_[x, y], Jpi @ np.swapaxes(R_wc, 1, 2)


def point_jacobians(st: FilterState, cids: list[int], xy: np.ndarray, p_f: np.ndarray):
    """Residuals r (2n,) and Jacobians of the observations xy (n, 2) of world point p_f (3,) from clones cids:
    H_x (2n, k) on the columns ``cols`` (k,) (the clones' [dtheta, dp], the extrinsic if estimated) and H_f (2n, 3)
    with respect to the world perturbation of p_f. Returns (r, H_x, cols, H_f, depths (n,))."""
    n = len(cids)
    R_wc, p_wc = camera_poses(st, cids)
    pc = np.einsum("nji,nj->ni", R_wc, p_f - p_wc)
    r, JC = _project(pc, R_wc, xy)  # JC = J_pi R_wc^T (n, 2, 3)
    ph = so3.hat(p_f)
    ext = st.ext is not None
    k = 6 * n + (6 if ext else 0)
    H = np.zeros((2 * n, k))
    for i in range(n):
        H[2 * i:2 * i + 2, 6 * i:6 * i + 3] = JC[i] @ ph
        H[2 * i:2 * i + 2, 6 * i + 3:6 * i + 6] = -JC[i]
    cols = [np.arange(st.clone_index(c), st.clone_index(c) + 6) for c in cids]
    if ext:
        iz = 1.0 / pc[:, 2]
        Jpi = np.zeros((n, 2, 3))
        Jpi[:, 0, 0] = Jpi[:, 1, 1] = iz
        Jpi[:, 0, 2], Jpi[:, 1, 2] = -pc[:, 0] * iz * iz, -pc[:, 1] * iz * iz
        for i in range(n):
            H[2 * i:2 * i + 2, 6 * n:6 * n + 3] = Jpi[i] @ so3.hat(pc[i])
            H[2 * i:2 * i + 2, 6 * n + 3:6 * n + 6] = -Jpi[i] @ st.R_bc.T
        cols.append(np.arange(st.ext.start, st.ext.stop))
    return r.reshape(-1), H, np.concatenate(cols), JC.reshape(2 * n, 3), pc[:, 2]


def whiten(W: np.ndarray, r: np.ndarray, *H: np.ndarray) -> tuple[np.ndarray, ...]:
    """Apply per-observation whitening W (n, 2, 2), or a whole window's W (2n, 2n), to stacked residuals r (2n,)
    and Jacobians H (2n, k)."""
    if W.ndim == 2:
        return (W @ r,) + tuple(W @ h for h in H)
    n = len(W)
    out = [np.einsum("nij,nj->ni", W, r.reshape(n, 2)).ravel()]
    out += [np.einsum("nij,njk->nik", W, h.reshape(n, 2, -1)).reshape(2 * n, -1) for h in H]
    return tuple(out)


def nullspace_project(r: np.ndarray, H_x: np.ndarray, H_f: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                   np.ndarray, np.ndarray]:
    """Split the linearised feature measurement by the QR factorisation of H_f (2n, 3): returns (r1 (3,),
    H1 (3, k), R_f (3, 3)) the part that sees the feature and (r2, H2 (2n-3, k)) its left null space (the MSCKF
    measurement, free of the feature), with the noise still isotropic. Packed as (r2, H2, (r1, H1, R_f))."""
    Q, Rf = np.linalg.qr(H_f, mode="complete")
    Qt = Q.T
    rq, Hq = Qt @ r, Qt @ H_x
    return rq[3:], Hq[3:], (rq[:3], Hq[:3], Rf[:3])


def mahalanobis(st: FilterState, r: np.ndarray, H: np.ndarray, cols: np.ndarray, noise: float = 1.0) -> float:
    """r^T (H P H^T + noise I)^-1 r of whitened rows over the compact columns cols (repeats allowed); noise [-]
    scales the rows' unit noise (a gate tighter or looser than the update's noise model)."""
    S = H @ st.P[np.ix_(cols, cols)] @ H.T
    S[np.diag_indices_from(S)] += noise
    try:
        return float(r @ np.linalg.solve(S, r))
    except np.linalg.LinAlgError:
        return float("inf")


class Stack:
    """Rows of a stacked EKF update: blocks (r (m,), H (m, k), cols (k,)) over their own compact columns, or
    batches of small measurements with a column set each (r (n, q), H (n, q, k), cols (n, k)). A column may
    repeat within a block or a measurement: its entries add."""

    def __init__(self) -> None:
        self.blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def add(self, r: np.ndarray, H: np.ndarray, cols: np.ndarray) -> None:
        self.blocks.append((r[None], H[None], np.asarray(cols, int)[None]))

    def add_batch(self, r: np.ndarray, H: np.ndarray, cols: np.ndarray) -> None:
        if len(r):
            self.blocks.append((r, H, np.asarray(cols, int)))

    def __len__(self) -> int:
        return sum(b[0].size for b in self.blocks)

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(r (m,), H (m, k), cols (k,)) over the union of the blocks' columns."""
        cols, inv = np.unique(np.concatenate([b[2].ravel() for b in self.blocks]), return_inverse=True)
        H = np.zeros((len(self), len(cols)))
        r = np.concatenate([b[0].ravel() for b in self.blocks])
        i = k = 0
        for rb, Hb, cb in self.blocks:
            n, q = rb.shape
            rows = i + np.arange(n * q).reshape(n, q, 1)
            pos = inv[k:k + cb.size].reshape(n, 1, cb.shape[1])
            np.add.at(H, (rows, pos), Hb)
            i += n * q
            k += cb.size
        return r, H, cols


class Linearized:
    """A stacked measurement r = H dx[cols] + n, n ~ N(0, I) (whitened rows) against the current P, in the
    information form of the Kalman gain (no factorisation of a tall H, whose height is the number of rows): with
    J = H^T H, K r = P[:, c] (J P_cc + I)^-1 H^T r and P <- P - P[:, c] (J P_cc + I)^-1 J P[c, :] (the Kalman
    update, by the push-through identity H^T (H P H^T + I)^-1 = (H^T H P + I)^-1 H^T)."""

    def __init__(self, st: FilterState, H: np.ndarray, cols: np.ndarray) -> None:
        self.H, self.cols = H, cols
        self.J = H.T @ H
        self.Pc = st.P[cols]  # (k, dim)
        A = self.J @ self.Pc[:, cols]
        A[np.diag_indices_from(A)] += 1.0
        self.lu = lu_factor(A)

    def correction(self, r: np.ndarray) -> np.ndarray:
        """K r (dim,)."""
        return self.Pc.T @ lu_solve(self.lu, self.H.T @ r)

    def update_covariance(self, st: FilterState) -> None:
        st.P -= self.Pc.T @ lu_solve(self.lu, self.J @ self.Pc)
        st.symmetrize()


def ekf_update(st: FilterState, r: np.ndarray, H: np.ndarray, cols: np.ndarray) -> None:
    """One (non-iterated) EKF update with whitened rows r = H dx[cols] + n (see :class:`Linearized`)."""
    lin = Linearized(st, H, cols)
    dx = lin.correction(r)
    lin.update_covariance(st)
    st.inject(dx)
