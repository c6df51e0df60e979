"""Error-state layout of the EKF VIO and its covariance operations: clone augmentation, SLAM-feature
augmentation, marginalisation, the error injection (retraction) and the NavEstimate covariance.

Error coordinates (world-left, "invariant" in the sense of the right-invariant EKF on SE_2(3)):

- attitude R_wb = exp(dtheta) R_hat (dtheta in the world frame);
- position p_w = exp(dtheta) p_hat + dp and velocity v_w = exp(dtheta) v_hat + dv (to first order
  p = p_hat + dtheta x p_hat + dp), so that a rigid motion of the whole world is the same error vector at every
  estimate;
- gravity g_w = g_hat + dg, biases b = b_hat + db (additive);
- a clone (the body pose at a camera frame): R_i = exp(dtheta_i) R_hat_i, p_i = exp(dtheta_i) p_hat_i + dp_i;
- a SLAM feature: anchored inverse depth f = (alpha, beta, rho) in the camera of its anchor clone a
  (p_f = p_ca + R_ca [alpha, beta, 1] / rho; the paper's "feature along with the pose at which it was first
  observed"), additive; when the anchor leaves the window the feature moves to the newest clone;
- optional: the extrinsic T_bc (R_bc = R_hat_bc exp(dtheta_bc), p_bc = p_hat_bc + dp_bc, body frame) and the
  IMU's inverse scale/misalignment matrices D_g, D_a (additive per entry, row-major).

Why these coordinates: the four directions VIO cannot observe (global translation, rotation about gravity) are
then constant vectors (dtheta = phi for every attitude, dp = t, df = 0, dg = phi x g_hat) whatever the estimate, so
the IMU transition and the camera Jacobians evaluated at the current estimate keep them unobservable exactly
(an anchored feature does not move at all under them): no first-estimates Jacobians or observability
constraints are needed for a consistent filter (tests/test_ekf.py checks H N = 0 and Phi N = N). The filter's
output covariance converts to GTSAM's body-frame NavState convention (:func:`nav_to_body`).

Layout of the error vector: [core | clones and SLAM features in insertion order]; core = dtheta (0:3), dp
(3:6), dv (6:9), dbg (9:12), dba (12:15), dg (15:18), then dtheta_bc, dp_bc (6, with the extrinsic), then
vec(dD_g), vec(dD_a) (18, with the intrinsics). A clone is [dtheta_i, dp_i] (6), a SLAM feature df (3).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from control import so3

TH, P, V, BG, BA, G = (slice(3 * k, 3 * k + 3) for k in range(6))
N_BASE = 18
CLONE_DIM, SLAM_DIM = 6, 3


@dataclass
class SlamFeature:
    """A persistent feature: anchor clone id and f = (alpha, beta, rho) (3,) in the anchor's camera [-, -, 1/m]."""

    anchor: int
    f: np.ndarray


@dataclass
class Clone:
    """A body pose at a camera frame: t [s], R_wb (3, 3), p_w (3,) [m]."""

    t: float
    R_wb: np.ndarray
    p_w: np.ndarray


class FilterState:
    """Mean and covariance of the EKF. The mean lives in plain attributes (R_wb, p_w, v_w, g_w, b_g, b_a,
    R_bc, p_bc, D_g, D_a, clones {id: Clone}, slam {id: SlamFeature}); P is the error covariance in the layout of
    the module docstring."""

    def __init__(self, t: float, R_wb: np.ndarray, p_w: np.ndarray, v_w: np.ndarray, g_w: np.ndarray,
                 b_g: np.ndarray, b_a: np.ndarray, T_bc: np.ndarray, P_core: np.ndarray,
                 extrinsic: bool = False, intrinsics: bool = False) -> None:
        self.t = float(t)
        self.R_wb, self.p_w, self.v_w = np.array(R_wb, float), np.array(p_w, float), np.array(v_w, float)
        self.g_w, self.b_g, self.b_a = np.array(g_w, float), np.array(b_g, float), np.array(b_a, float)
        self.R_bc, self.p_bc = np.array(T_bc[:3, :3], float), np.array(T_bc[:3, 3], float)
        self.D_g, self.D_a = np.eye(3), np.eye(3)
        n = N_BASE
        self.ext = slice(n, n + 6) if extrinsic else None
        n += 6 if extrinsic else 0
        self.dg, self.da = (slice(n, n + 9), slice(n + 9, n + 18)) if intrinsics else (None, None)
        n += 18 if intrinsics else 0
        self.n_core = n
        if P_core.shape != (n, n):
            raise ValueError(f"P_core must be ({n}, {n}), got {P_core.shape}")
        self.P = np.array(P_core, float)
        self.clones: dict[int, Clone] = {}
        self.slam: dict[int, SlamFeature] = {}
        self._order: list[tuple[str, int]] = []  # ("c", clone id) / ("f", feature id) after the core
        self._offset: dict[tuple[str, int], int] = {}

    # ------------------------------------------------------------------------------------------- layout
    @property
    def dim(self) -> int:
        return self.P.shape[0]

    def _reindex(self) -> None:
        k, self._offset = self.n_core, {}
        for key in self._order:
            self._offset[key] = k
            k += CLONE_DIM if key[0] == "c" else SLAM_DIM

    def clone_index(self, cid: int) -> int:
        """Offset of clone cid's [dtheta, dp] block."""
        return self._offset[("c", cid)]

    def slam_index(self, fid: int) -> int:
        """Offset of SLAM feature fid's df block."""
        return self._offset[("f", fid)]

    # ------------------------------------------------------------------------------------- augmentation
    def augment_clone(self, cid: int) -> None:
        """Append a clone of the current body pose (its error is the IMU's dtheta, dp: a row copy of P)."""
        n = self.dim
        Pn = np.empty((n + 6, n + 6))
        Pn[:n, :n] = self.P
        Pn[n:, :n] = self.P[0:6, :]
        Pn[:n, n:] = self.P[:, 0:6]
        Pn[n:, n:] = self.P[0:6, 0:6]
        self.P = Pn
        self.clones[cid] = Clone(self.t, self.R_wb.copy(), self.p_w.copy())
        self._order.append(("c", cid))
        self._offset[("c", cid)] = n

    def add_slam(self, fid: int, anchor: int, f: np.ndarray, P_fx: np.ndarray, P_ff: np.ndarray) -> None:
        """Append SLAM feature fid, f (3,) anchored at clone ``anchor``, with cross-covariance P_fx (3, dim) and
        covariance P_ff (3, 3)."""
        n = self.dim
        Pn = np.empty((n + 3, n + 3))
        Pn[:n, :n] = self.P
        Pn[n:, :n] = P_fx
        Pn[:n, n:] = P_fx.T
        Pn[n:, n:] = 0.5 * (P_ff + P_ff.T)
        self.P = Pn
        self.slam[fid] = SlamFeature(anchor, np.array(f, float))
        self._order.append(("f", fid))
        self._offset[("f", fid)] = n

    def marginalize(self, clones: list[int] = (), features: list[int] = ()) -> None:
        """Drop clones and SLAM features (their rows and columns of P)."""
        keys = [("c", c) for c in clones] + [("f", f) for f in features]
        if not keys:
            return
        keep = np.ones(self.dim, bool)
        for key in keys:
            k = self._offset[key]
            keep[k:k + (CLONE_DIM if key[0] == "c" else SLAM_DIM)] = False
            self._order.remove(key)
        for c in clones:
            del self.clones[c]
        for f in features:
            del self.slam[f]
        self.P = self.P[np.ix_(keep, keep)]
        self._reindex()

    # ---------------------------------------------------------------------------------------- update
    def inject(self, dx: np.ndarray) -> None:
        """Apply an error-state correction dx (dim,) to the mean (the retraction of the module docstring)."""
        E = so3.exp(dx[TH])
        self.R_wb = so3.orthonormalize(E @ self.R_wb)
        self.p_w = E @ self.p_w + dx[P]
        self.v_w = E @ self.v_w + dx[V]
        self.b_g = self.b_g + dx[BG]
        self.b_a = self.b_a + dx[BA]
        self.g_w = self.g_w + dx[G]
        if self.ext is not None:
            e = dx[self.ext]
            self.R_bc = so3.orthonormalize(self.R_bc @ so3.exp(e[:3]))
            self.p_bc = self.p_bc + e[3:]
        if self.dg is not None:
            self.D_g = self.D_g + dx[self.dg].reshape(3, 3)
            self.D_a = self.D_a + dx[self.da].reshape(3, 3)
        if self.clones:
            ks = np.array([self._offset[("c", c)] for c in self.clones])
            Es = exp_batch(dx[ks[:, None] + np.arange(3)])
            dps = dx[ks[:, None] + np.arange(3, 6)]
            for (c, E_i, dp) in zip(self.clones.values(), Es, dps):
                c.R_wb = E_i @ c.R_wb
                c.p_w = E_i @ c.p_w + dp
        for fid, feat in self.slam.items():
            k = self._offset[("f", fid)]
            feat.f = feat.f + dx[k:k + 3]

    def copy(self) -> "FilterState":
        """An independent copy (mean, covariance, layout); cheaper than copy.deepcopy."""
        c = copy.copy(self)
        c.P = self.P.copy()
        c.clones = {k: Clone(v.t, v.R_wb, v.p_w) for k, v in self.clones.items()}
        c.slam = {k: SlamFeature(v.anchor, v.f) for k, v in self.slam.items()}
        c._order, c._offset = list(self._order), dict(self._offset)
        return c

    def snapshot(self) -> dict:
        """A copy of the mean (for the iterated update: :meth:`restore`, :meth:`minus`)."""
        return {"R": self.R_wb, "p": self.p_w, "v": self.v_w, "bg": self.b_g, "ba": self.b_a, "g": self.g_w,
                "Rbc": self.R_bc, "pbc": self.p_bc, "Dg": self.D_g, "Da": self.D_a,
                "clones": {c: (k.R_wb, k.p_w) for c, k in self.clones.items()},
                "slam": {f: x.f for f, x in self.slam.items()}}

    def restore(self, snap: dict) -> None:
        """Set the mean back to a :meth:`snapshot` (same clones and features)."""
        self.R_wb, self.p_w, self.v_w = snap["R"], snap["p"], snap["v"]
        self.b_g, self.b_a, self.g_w = snap["bg"], snap["ba"], snap["g"]
        self.R_bc, self.p_bc, self.D_g, self.D_a = snap["Rbc"], snap["pbc"], snap["Dg"], snap["Da"]
        for c, (R, p) in snap["clones"].items():
            self.clones[c].R_wb, self.clones[c].p_w = R, p
        for f, x in snap["slam"].items():
            self.slam[f].f = x

    def minus(self, snap: dict) -> np.ndarray:
        """The error vector dx (dim,) with snapshot + dx = the current mean (inverse of :meth:`inject`)."""
        dx = np.zeros(self.dim)
        th = _log(self.R_wb @ snap["R"].T)
        E = so3.exp(th)
        dx[TH], dx[P], dx[V] = th, self.p_w - E @ snap["p"], self.v_w - E @ snap["v"]
        dx[BG], dx[BA], dx[G] = self.b_g - snap["bg"], self.b_a - snap["ba"], self.g_w - snap["g"]
        if self.ext is not None:
            dx[self.ext] = np.r_[_log(snap["Rbc"].T @ self.R_bc), self.p_bc - snap["pbc"]]
        if self.dg is not None:
            dx[self.dg], dx[self.da] = (self.D_g - snap["Dg"]).ravel(), (self.D_a - snap["Da"]).ravel()
        for c, (R, p) in snap["clones"].items():
            k = self._offset[("c", c)]
            th_c = _log(self.clones[c].R_wb @ R.T)
            dx[k:k + 3], dx[k + 3:k + 6] = th_c, self.clones[c].p_w - so3.exp(th_c) @ p
        for f, x in snap["slam"].items():
            k = self._offset[("f", f)]
            dx[k:k + 3] = self.slam[f].f - x
        return dx

    def transform_rows(self, rows: np.ndarray, T: np.ndarray, cols: np.ndarray) -> None:
        """Replace the error of ``rows`` by T @ dx[cols] (a linear change of coordinates, e.g. a re-anchored
        feature): P[rows, :] <- T P[cols, :] (T (len(rows), len(cols)); cols may include rows)."""
        A = T @ self.P[cols, :]
        B = A[:, cols] @ T.T
        self.P[rows, :] = A
        self.P[:, rows] = A.T
        self.P[np.ix_(rows, rows)] = 0.5 * (B + B.T)

    def symmetrize(self) -> None:
        self.P = 0.5 * (self.P + self.P.T)

    # ------------------------------------------------------------------------------- NavEstimate side
    def nav_covariance(self) -> np.ndarray:
        """(9, 9) covariance of [rotation, position, velocity] in GTSAM's NavState convention (body frame:
        R = R_hat exp(xi_R), p = p_hat + R_hat xi_p, v = v_hat + R_hat xi_v)."""
        T = nav_to_body(self.R_wb, self.p_w, self.v_w)
        C = T @ self.P[0:9, 0:9] @ T.T
        return 0.5 * (C + C.T)


def exp_batch(phi: np.ndarray) -> np.ndarray:
    """Rodrigues for the rows of phi (m, 3) [rad] -> (m, 3, 3)."""
    t2 = np.einsum("ij,ij->i", phi, phi)
    small = t2 < 1e-12
    th = np.sqrt(np.where(small, 1.0, t2))
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(th)) / np.where(small, 1.0, t2))
    K = np.zeros((len(phi), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = phi[:, 2], -phi[:, 1], phi[:, 0]
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def _log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of R (3,), first order below 1e-6 rad (so3.log doubles angles under 1e-8 rad)."""
    if 3.0 - np.trace(R) < 1e-12:
        return so3.vee(R)
    return so3.log(R)


def nav_to_body(R_wb: np.ndarray, p_w: np.ndarray, v_w: np.ndarray) -> np.ndarray:
    """The (9, 9) map from our [dtheta, dp, dv] (world, invariant) to GTSAM's body-frame [xi_R, xi_p, xi_v]:
    xi_R = R^T dtheta, xi_p = R^T (dp - p^ dtheta), xi_v = R^T (dv - v^ dtheta)."""
    Rt = R_wb.T
    T = np.zeros((9, 9))
    T[0:3, 0:3] = Rt
    T[3:6, 0:3] = -Rt @ so3.hat(p_w)
    T[3:6, 3:6] = Rt
    T[6:9, 0:3] = -Rt @ so3.hat(v_w)
    T[6:9, 6:9] = Rt
    return T


def body_to_nav(R_wb: np.ndarray, p_w: np.ndarray, v_w: np.ndarray) -> np.ndarray:
    """Inverse of :func:`nav_to_body` (9, 9): dtheta = R xi_R, dp = R xi_p + p^ R xi_R, dv = R xi_v + v^ R xi_R."""
    T = np.zeros((9, 9))
    T[0:3, 0:3] = R_wb
    T[3:6, 0:3] = so3.hat(p_w) @ R_wb
    T[3:6, 3:6] = R_wb
    T[6:9, 0:3] = so3.hat(v_w) @ R_wb
    T[6:9, 6:9] = R_wb
    return T
