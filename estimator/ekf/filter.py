"""EKF visual-inertial odometry, the paper's baseline (Sec. IV-A): an error-state EKF over the IMU state (eq. 5:
position, attitude, velocity, gravity, biases) with a sliding window of camera-pose clones (MSCKF) and up to
``max_slam`` persistent features in the state (anchored inverse depth, slam.py).

Per camera frame (:meth:`EkfVio.add_frame`): propagate the IMU state to the frame time (propagation.py), clone
the body pose, then one stacked EKF update (update.py) of

- the SLAM features seen in the frame (one observation each, chi-square gated; a SLAM feature that is not seen
  any more, or fails the gate ``slam_max_rejections`` frames in a row, is marginalised);
- MSCKF features: tracks that ended, and tracks seen in the oldest clone when the window is full (their
  observations are used once, then dropped), triangulated, projected on the left null space of their feature
  Jacobian, gated, their noise inflated by the neglected depth x baseline term (``depth_coupling_inflation``);

then a second update with the tracks that become SLAM features (seen in ``slam_min_obs`` clones while there is
room): the part of their window's measurement that sees the feature defines it, the rest updates the clones.
Then the oldest clone leaves the window (its SLAM features move to the newest clone first). The estimate
returned is the IMU state at the frame time.

Observation noise: isotropic ``pixel_sigma`` in normalised units, or, with the camera intrinsics, the pixel
noise through the undistortion (camera.py). A numerical failure of a frame's update (a singular system, a
non-finite result) keeps the propagated state, drops the frame's tracks and is counted in ``health``.

Input rules (as the smoother's): IMU samples strictly after each other, frames strictly after each other and
after the initial state, finite values, unique track ids; a violation raises :class:`EkfError` and changes
nothing.
"""
from __future__ import annotations

import math
import time
from collections import deque

import numpy as np

from estimator.ekf import camera as cam_noise, propagation, slam, update as upd
from estimator.ekf.options import EkfError, EkfOptions, InitialSigmas
from estimator.ekf.state import BA, BG, G, N_BASE, FilterState, body_to_nav
from estimator.frontend import CameraIntrinsics
from estimator.types import FeatureFrame, ImuSample, NavEstimate


class EkfVio:
    """The EKF VIO. Feed :meth:`add_imu` with every IMU sample and :meth:`add_frame` with every camera frame
    (after :meth:`initialize`); each frame returns the NavEstimate at its time with the (9, 9) covariance.

    ``health``: n_tracks (tracks being collected), n_slam, n_clones, n_msckf_updates (MSCKF features in the last
    frame's update), n_msckf_total, n_slam_updates (SLAM observations in the last update), slam_initialized
    (total), rejected (features the chi-square gate refused, total), rejected_slam (of them SLAM observations),
    triangulation_failures (total), last_update_ms (wall time of the last add_frame), frames, keyframes
    (= frames: every frame updates), imu_extrapolated (frames ahead of the IMU), iterations (relinearisations
    of the last update), update_failures (frames whose camera update failed numerically: the propagated state is
    kept and the frame's tracks dropped), last_error.
    """

    def __init__(self, options: EkfOptions = EkfOptions(), T_bc: np.ndarray | None = None,
                 camera: CameraIntrinsics | None = None) -> None:
        """T_bc (4, 4): the camera (optical) pose in the body; default the smoother's (SmootherOptions().T_bc).
        camera: the intrinsics behind frame.xy; with them each observation's noise is the pixel noise through the
        undistortion (estimator/ekf/camera.py), without them isotropic ``pixel_sigma``."""
        if T_bc is None:
            from estimator.smoother_options import SmootherOptions
            T_bc = SmootherOptions().T_bc
        T_bc = np.asarray(T_bc, float)
        if T_bc.shape != (4, 4) or not np.all(np.isfinite(T_bc)):
            raise EkfError(f"T_bc must be a finite (4, 4) matrix, got shape {T_bc.shape}")
        if not np.allclose(T_bc[:3, :3] @ T_bc[:3, :3].T, np.eye(3), atol=1e-6):
            raise EkfError("T_bc's rotation block is not orthonormal")
        self.options = options
        self.T_bc = T_bc
        self.camera = camera
        self.state: FilterState | None = None
        self._imu: deque[tuple[float, float, np.ndarray, np.ndarray]] = deque()  # (t_prev, t, accel, gyro)
        self.t_imu = -math.inf
        self.t_frame = -math.inf
        self._tracks: dict[int, list[tuple[int, np.ndarray, np.ndarray]]] = {}  # id -> [(clone, xy, W (2, 2))]
        self._slam_miss: dict[int, int] = {}  # SLAM feature -> consecutive gate failures
        self._slam_xy: dict[int, np.ndarray] = {}  # SLAM feature -> its last observation (xy)
        self._cid = 0
        self._chi2 = upd.Chi2Table(options.chi2_quantile)
        g = options.gate_pixel_sigma
        self._gate_noise = 1.0 if g is None else (g / options.pixel_sigma) ** 2  # the gate's noise, whitened
        self.health = {"n_tracks": 0, "n_slam": 0, "n_clones": 0, "n_msckf_updates": 0, "n_msckf_total": 0,
                       "n_slam_updates": 0, "slam_initialized": 0, "rejected": 0, "triangulation_failures": 0,
                       "last_update_ms": 0.0, "frames": 0, "imu_extrapolated": 0, "iterations": 0,
                       "update_failures": 0, "last_error": "", "rejected_slam": 0, "keyframes": 0}

    # ---------------------------------------------------------------------------------------------- input
    @property
    def initialized(self) -> bool:
        return self.state is not None

    def add_imu(self, s: ImuSample) -> None:
        """Buffer one IMU sample (t strictly after the previous one, finite values)."""
        a, g = np.asarray(s.accel_b, float), np.asarray(s.gyro_b, float)
        if a.shape != (3,) or g.shape != (3,):
            raise EkfError(f"IMU sample at t = {s.t}: accel_b and gyro_b must have shape (3,)")
        if not (math.isfinite(s.t) and np.all(np.isfinite(a)) and np.all(np.isfinite(g))):
            raise EkfError(f"IMU sample at t = {s.t} has non-finite values")
        if s.t <= self.t_imu:
            raise EkfError(f"IMU sample at t = {s.t} s is not after the previous one ({self.t_imu} s)")
        self._imu.append((self.t_imu, float(s.t), a.copy(), g.copy()))
        self.t_imu = float(s.t)
        t_keep = self.state.t if self.state is not None else self.t_imu - 1.0
        while len(self._imu) > 1 and self._imu[0][1] <= t_keep:
            self._imu.popleft()

    def initialize(self, state: NavEstimate, sigmas: InitialSigmas | None = None) -> None:
        """Start (or restart) from ``state`` with gravity ``options.gravity`` e3. The initial covariance: the
        sigmas (default ``options.prior``), or for rotation, position and velocity ``state.cov`` (9, 9) when it is
        given (NavEstimate convention, body frame)."""
        for name in ("R_wb", "p_w", "v_w", "b_a", "b_g"):
            if not np.all(np.isfinite(getattr(state, name))):
                raise EkfError(f"initial state: {name} is not finite")
        if not math.isfinite(state.t):
            raise EkfError("initial state: t is not finite")
        R = np.asarray(state.R_wb, float)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
            raise EkfError("initial state: R_wb is not a rotation matrix")
        o, s = self.options, sigmas or self.options.prior
        if state.cov is not None:
            C = np.asarray(state.cov, float)
            if C.shape != (9, 9) or not np.all(np.isfinite(C)) or np.min(np.linalg.eigvalsh(0.5 * (C + C.T))) <= 0:
                raise EkfError("initial state: cov must be a finite positive definite (9, 9) matrix")
        else:
            C = np.diag(np.r_[[s.rotation] * 3, [s.position] * 3, [s.velocity] * 3]) ** 2
        ext, intr = o.estimate_extrinsic, o.estimate_imu_intrinsics
        n = N_BASE + (6 if ext else 0) + (18 if intr else 0)
        P0 = np.zeros((n, n))
        T = body_to_nav(R, np.asarray(state.p_w, float), np.asarray(state.v_w, float))
        P0[0:9, 0:9] = T @ C @ T.T
        P0[BG, BG] = np.eye(3) * s.gyro_bias ** 2
        P0[BA, BA] = np.eye(3) * s.accel_bias ** 2
        if s.accel_bias_along_gravity is not None:  # a static start measured the bias along gravity
            u = R.T[:, 2]  # gravity's direction (world e3, NED down) in the body
            P0[BA, BA] += (s.accel_bias_along_gravity ** 2 - s.accel_bias ** 2) * np.outer(u, u)
        P0[G, G] = np.eye(3) * s.gravity ** 2
        k = N_BASE
        if ext:
            P0[k:k + 3, k:k + 3] = np.eye(3) * s.extrinsic_rotation ** 2
            P0[k + 3:k + 6, k + 3:k + 6] = np.eye(3) * s.extrinsic_translation ** 2
            k += 6
        if intr:
            P0[k:k + 18, k:k + 18] = np.eye(18) * s.intrinsics ** 2
        self.state = FilterState(state.t, R, state.p_w, state.v_w, np.array([0.0, 0.0, o.gravity]), state.b_g,
                                 state.b_a, self.T_bc, P0, ext, intr)
        self._tracks, self._slam_miss, self._slam_xy = {}, {}, {}
        self.t_frame = float(state.t)
        while len(self._imu) > 1 and self._imu[0][1] <= self.state.t:
            self._imu.popleft()

    # --------------------------------------------------------------------------------------------- frames
    def add_frame(self, frame: FeatureFrame) -> NavEstimate | None:
        """Take one camera frame (frame.xy: normalised undistorted coordinates, frame.track_ids); return the
        estimate at frame.t with its covariance, or None before :meth:`initialize`."""
        ids = np.asarray(frame.track_ids)
        xy = np.asarray(frame.xy, float)
        if not math.isfinite(frame.t):
            raise EkfError(f"frame t = {frame.t} is not finite")
        if ids.ndim != 1 or xy.shape != (len(ids), 2) or not np.all(np.isfinite(xy)):
            raise EkfError(f"frame at t = {frame.t}: xy must be finite with shape ({len(ids)}, 2)")
        if len(np.unique(ids)) != len(ids):
            raise EkfError(f"frame at t = {frame.t}: duplicated track ids")
        if not self.initialized:
            return None
        if frame.t <= self.t_frame:
            raise EkfError(f"frame at t = {frame.t} s is not after the previous one ({self.t_frame} s)")
        if frame.t > self.t_imu + self.options.max_imu_extrapolation_s:
            raise EkfError(f"frame at t = {frame.t} s is ahead of the IMU ({self.t_imu} s)")
        t0 = time.perf_counter()
        st, o = self.state, self.options
        segs, held = propagation.segments(self._imu, st.t, frame.t)
        propagation.propagate(st, segs, o)
        st.t = self.t_frame = float(frame.t)
        self.health["imu_extrapolated"] += int(held)
        while len(self._imu) > 1 and self._imu[0][1] <= st.t:
            self._imu.popleft()
        cid = self._cid
        self._cid += 1
        st.augment_clone(cid)
        backup = (st.copy(), {j: list(obs) for j, obs in self._tracks.items()}, dict(self._slam_miss),
                  dict(self._slam_xy))
        try:
            self._camera_update(cid, ids.tolist(), xy, cam_noise.whitening(self.camera, xy, o.pixel_sigma))
            if not (np.all(np.isfinite(st.P[:9, :9])) and np.all(np.isfinite(st.p_w))):
                raise FloatingPointError("non-finite covariance")
        except (np.linalg.LinAlgError, FloatingPointError) as e:  # keep the propagated state, skip the frame
            self.state, self._tracks, self._slam_miss, self._slam_xy = backup
            st = self.state
            self.health["update_failures"] += 1
            self.health["last_error"] = f"{type(e).__name__}: {e}"
        if len(st.clones) > o.max_clones:
            old = next(iter(st.clones))
            for f in [f for f, feat in st.slam.items() if feat.anchor == old]:
                slam.reanchor(st, f, cid)
            st.marginalize(clones=[old])
            for obs in self._tracks.values():
                if obs and obs[0][0] == old:
                    del obs[0]
        h = self.health
        h["n_tracks"], h["n_slam"], h["n_clones"] = len(self._tracks), len(st.slam), len(st.clones)
        h["frames"] += 1
        h["keyframes"] = h["frames"]  # every frame updates (the smoother-shaped replay counts these)
        h["last_update_ms"] = 1e3 * (time.perf_counter() - t0)
        return self.estimate()

    def estimate(self) -> NavEstimate | None:
        """The current IMU state with its (9, 9) covariance (NavEstimate convention), None before initialize."""
        st = self.state
        if st is None:
            return None
        return NavEstimate(st.t, st.R_wb.copy(), st.p_w.copy(), st.v_w.copy(), st.b_a.copy(), st.b_g.copy(),
                           st.nav_covariance())

    def map_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The SLAM features in the state, for display: (ids (N,) int64 track ids, p_w (N, 3) [m] world, observed
        (N,) bool). A SLAM feature that is not seen in a frame leaves the state, so every one left was seen in the
        newest frame (all observed; after a failed update, in the frame before). Read-only: no state changes."""
        st = self.state
        if st is None or not st.slam:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, bool)
        ids = np.fromiter(st.slam, np.int64, len(st.slam))
        f = np.array([x.f for x in st.slam.values()])
        R_a = np.array([st.clones[x.anchor].R_wb for x in st.slam.values()])
        p_a = np.array([st.clones[x.anchor].p_w for x in st.slam.values()])
        u = np.c_[f[:, :2], np.ones(len(f))] / f[:, 2:3]  # anchor camera point (slam.anchored_point)
        p_w = p_a + np.einsum("mij,mj->mi", R_a, st.p_bc + u @ st.R_bc.T)
        return ids, p_w, np.ones(len(ids), bool)

    # ------------------------------------------------------------------------------------------ the update
    def _camera_update(self, cid: int, ids: list[int], xy: np.ndarray, W: np.ndarray) -> None:
        st, o = self.state, self.options
        seen = set(ids)
        lost_slam = [f for f in st.slam if f not in seen]  # SLAM features that are not seen any more leave
        st.marginalize(features=lost_slam)
        for f in lost_slam:
            self._slam_miss.pop(f, None)
        # SLAM observations, gated at the prior (those that fail too often leave after the update)
        for f in [f for f in self._slam_xy if f not in st.slam]:
            del self._slam_xy[f]
        drop, rows_slam = [], []
        for row, j in enumerate(ids):
            if j in st.slam and (o.track_drift_sigma > 0 or o.track_drift_per_motion > 0):
                # the track's drift since its last frame: the SLAM feature's bearing walks
                step = float(np.linalg.norm(xy[row] - self._slam_xy.get(j, xy[row])))
                var = o.track_drift_sigma ** 2 + o.track_drift_per_motion ** 2 * step
                k = st.slam_index(j)
                st.P[k, k] += var
                st.P[k + 1, k + 1] += var
            if j in st.slam:
                self._slam_xy[j] = xy[row].copy()
            if j not in st.slam:
                self._tracks.setdefault(j, []).append((cid, xy[row], W[row]))
            elif st.slam[j].f[2] <= 1.0 / o.max_depth ** 2:  # at or beyond infinity: rho went non-positive
                drop.append(j)
            else:
                rows_slam.append(row)
        slam_obs = None
        if rows_slam:
            fids = [ids[k] for k in rows_slam]
            r, H, cols, depth = slam.slam_jacobians(st, fids, cid, xy[rows_slam], W[rows_slam])
            in_range = (depth >= o.min_depth) & (depth <= o.max_depth)
            ok = in_range & (slam.mahalanobis_2(st, r, H, cols, self._gate_noise) <= self._chi2(2))
            for k, j in enumerate(fids):
                if not in_range[k]:
                    drop.append(j)
                elif not ok[k]:
                    self.health["rejected"] += 1
                    self.health["rejected_slam"] += 1
                    self._slam_miss[j] = self._slam_miss.get(j, 0) + 1
                    if self._slam_miss[j] >= o.slam_max_rejections:
                        drop.append(j)
                else:
                    self._slam_miss[j] = 0
            if np.any(ok):
                slam_obs = ([f for f, k in zip(fids, ok) if k], xy[rows_slam][ok], W[rows_slam][ok],
                            (r[ok], H[ok], cols[ok]))
        # MSCKF features: tracks that ended, and tracks in the oldest clone of a full window
        msckf = [(j, self._tracks.pop(j)) for j in [j for j in self._tracks if j not in seen]]
        msckf = [(j, obs) for j, obs in msckf if len(obs) >= o.min_track_obs]
        slam_new = []
        if len(st.clones) > o.max_clones:
            old = next(iter(st.clones))
            room = min(o.max_slam - len(st.slam), o.slam_per_frame)
            at_old = [(j, obs) for j, obs in self._tracks.items() if obs and obs[0][0] == old
                      and len(obs) >= o.min_track_obs]
            for j, obs in sorted(at_old, key=lambda jo: -len(jo[1])):
                if room > 0 and len(obs) >= o.slam_min_obs and _image_path(obs) <= o.slam_max_image_path:
                    slam_new.append((j, obs))
                    room -= 1
                else:
                    msckf.append((j, obs))
        msckf.sort(key=lambda jo: -len(jo[1]))
        used = []
        for j, obs in msckf[:o.max_msckf_features]:
            rows = self._msckf_rows(obs)
            if rows is not None:
                used.append((obs, rows))
            if j in self._tracks:
                self._tracks[j] = []  # its observations are used; it keeps collecting from the next frame
        self._iterated_update(cid, slam_obs, used)
        stack = upd.Stack()
        for j, obs in slam_new:
            if not self._slam_init(j, obs, stack):
                self._tracks[j] = []
        if len(stack):
            upd.ekf_update(st, *stack.build())
        if drop:
            st.marginalize(features=drop)
            for f in drop:
                self._slam_miss.pop(f, None)
        self.health["n_msckf_updates"] = len(used)
        self.health["n_msckf_total"] += len(used)
        self.health["n_slam_updates"] = 0 if slam_obs is None else len(slam_obs[0])

    def _iterated_update(self, cid: int, slam_obs, msckf_obs) -> None:
        """The frame's SLAM observations and MSCKF tracks (obs, their rows at the prior) in one iterated EKF
        update: relinearised (tracks re-triangulated) at each iterate until the correction changes by less
        than ``iekf_tolerance`` of its prior sigma in every component, at most ``iekf_iterations`` times."""
        st, o = self.state, self.options
        if slam_obs is None and not msckf_obs:
            return
        snap = st.snapshot()
        sig0 = np.sqrt(np.diag(st.P))
        dx_prev = None
        for it in range(max(1, o.iekf_iterations)):
            stack = upd.Stack()
            if slam_obs is not None:
                fids, m, Wm, rows = slam_obs
                r, H, cols = rows if it == 0 else slam.slam_jacobians(st, fids, cid, m, Wm)[:3]
                stack.add_batch(r, H, cols)
            for k, (obs, rows) in enumerate(msckf_obs):
                if it:
                    rows = self._msckf_rows(obs, rows[3])
                    msckf_obs[k] = (obs, rows)
                stack.add(*rows[:3])
            r, H, cols = stack.build()
            if it:
                r = r + H @ st.minus(snap)[cols]
            lin = upd.Linearized(st, H, cols)
            dx = lin.correction(r)
            st.restore(snap)
            st.inject(dx)
            done = dx_prev is not None and np.max(np.abs(dx - dx_prev) / sig0) < o.iekf_tolerance
            dx_prev = dx
            if done:
                break
        self.health["iterations"] = it + 1
        lin.update_covariance(st)

    def _triangulated(self, obs, min_parallax_deg: float = 0.0, p_init: np.ndarray | None = None):
        """(cids, xy (n, 2), W (n, 2, 2), p_f or None) of a track's observations [(clone, xy, W)]."""
        st, o = self.state, self.options
        cids = [c for c, _, _ in obs]
        xy = np.array([m for _, m, _ in obs])
        W = np.array([w for _, _, w in obs])
        R_wc, p_wc = upd.camera_poses(st, cids)
        if p_init is None and min_parallax_deg > 0 and upd.parallax_deg(R_wc, xy) < min_parallax_deg:
            return cids, xy, W, None
        p_f = upd.triangulate(R_wc, p_wc, xy, o, p_init, W)
        if p_f is None:
            self.health["triangulation_failures"] += 1
        return cids, xy, W, p_f

    def _msckf_rows(self, obs, p_init: np.ndarray | None = None):
        """Whitened MSCKF rows (r, H, cols, p_f) of one track: triangulated, its point projected out, gated;
        None if it fails. With p_init (a relinearisation): triangulated from there, no checks, no gate (the
        feature set of an iterated update stays the one chosen at the prior), the point p_init if it fails."""
        o, st = self.options, self.state
        cids, xy, W, p_f = self._triangulated(obs, o.min_parallax_deg, p_init)
        if p_f is None:
            if p_init is None:
                return None
            p_f = p_init
        r, Hx, cols, Hf, _ = upd.point_jacobians(st, cids, xy, p_f)
        W_white = W
        if o.depth_coupling_inflation > 0:  # the neglected depth x baseline term, as extra noise
            R_wc, p_wc = upd.camera_poses(st, cids)
            i0, i1 = st.clone_index(cids[0]) + 3, st.clone_index(cids[-1]) + 3
            C = st.P[i0:i0 + 3, i0:i0 + 3] + st.P[i1:i1 + 3, i1:i1 + 3] - 2.0 * st.P[i0:i0 + 3, i1:i1 + 3]
            s_base = math.sqrt(max(float(np.max(np.linalg.eigvalsh(0.5 * (C + C.T)))), 0.0))
            s_rho = upd.inverse_depth_sigma(R_wc, p_wc, p_f, o)
            W_white = cam_noise.inflate(W, o.depth_coupling_inflation * s_rho * s_base)
        Wt = self._track_whitening(W_white, W, cids, xy)
        r2, H2, _ = upd.nullspace_project(*upd.whiten(Wt, r, Hx, Hf))
        if p_init is None and upd.mahalanobis(st, r2, H2, cols, self._gate_noise) > self._chi2(len(r2)):
            self.health["rejected"] += 1
            return None
        return r2, H2, cols, p_f

    def _track_whitening(self, W_white: np.ndarray, W: np.ndarray, cids: list[int], xy: np.ndarray) -> np.ndarray:
        """Whitening of a track's window (observations xy (n, 2) at clones cids): W_white (n, 2, 2) per
        observation without a drift model, else the (2n, 2n) whitening of the white noise plus the drift's
        random walk, counted back from the newest observation (the point is the one the track holds now: a new
        SLAM feature's bearing walks on from there), in units of the pixel noise W (n, 2, 2)."""
        o = self.options
        if o.track_drift_sigma <= 0 and o.track_drift_per_motion <= 0:
            return W_white
        walk = cam_noise.drift_variance(xy, np.asarray(cids), o.track_drift_sigma, o.track_drift_per_motion)
        return cam_noise.drift_whitening(W_white, W, walk / o.pixel_sigma ** 2)

    def _slam_init(self, j: int, obs, stack: upd.Stack) -> bool:
        """Make track j a SLAM feature from its window of observations (if it triangulates and passes the gate)."""
        o, st = self.options, self.state
        cids, xy, W, p_f = self._triangulated(obs, o.slam_min_parallax_deg)
        if p_f is None:
            return False
        r, Hx, cols, Hf, depth = upd.point_jacobians(st, cids, xy, p_f)
        if np.max(depth) > o.max_depth:
            return False
        W = self._track_whitening(W, W, cids, xy)
        r2, H2, _ = upd.nullspace_project(*upd.whiten(W, r, Hx, Hf))
        if upd.mahalanobis(st, r2, H2, cols, self._gate_noise) > self._chi2(len(r2)):
            self.health["rejected"] += 1
            return False
        r2, H2, cols2 = slam.slam_initialize(st, j, cids, xy, W, p_f, 1.0 / o.triangulation_depth_prior,
                                             o.triangulation_rho_sigma)
        stack.add(r2, H2, cols2)
        self._slam_miss[j] = 0
        self._slam_xy[j] = xy[-1].copy()
        self._tracks.pop(j, None)
        self.health["slam_initialized"] += 1
        return True


def _image_path(obs) -> float:
    """Length of a track's path through the image over its observations [(clone, xy, W)] (normalised units)."""
    xy = np.array([m for _, m, _ in obs])
    return float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1)))
