"""Sliding-window visual-inertial smoother: GTSAM IncrementalFixedLagSmoother (iSAM2) over keyframes.

Graph per keyframe i: pose X(i) (body in the NED world), velocity V(i) (world), IMU bias B(i); a
CombinedImuFactor (preintegration with bias evolution) between consecutive keyframes; explicit landmarks L(id)
(one per persistent track id, world point) with Huber-robust GenericProjectionFactorCal3_S2 factors on
normalised undistorted coordinates (K = identity, body_P_sensor = T_bc).

Why explicit landmarks and not smart factors (both measured; estimator/smoother_smart.py has the numbers):
explicit landmarks held 6-9 mm RMSE where the smart-factor variant reset and diverged; a landmark is a key of its
own, so it stays in the smoother while it is observed, long after the keyframes that first saw it have been
marginalised (the bounded-drift requirement of issue 3); and fixed-lag marginalisation of explicit points avoids
the known smart-factor assertions (gtsam #1976, #1638). Well-observed landmarks outlive the window as
persistent landmarks (estimator/smoother_persistent.py), and returning tracks are re-identified against them.
A track becomes a landmark once two of its observations inside the window see it with at least
``min_parallax_deg`` of rotation-compensated parallax (DLT triangulation, reprojection check).

Calibration (off by default): ``estimate_extrinsic`` makes T_bc a variable (projection factors on X(i), E, L(j));
``estimate_time_offset`` adds the camera time offset t_d with a camera pose W(i) per keyframe tied to X(i);
estimator/smoother_calib.py says how, why, and what it costs. :meth:`Smoother.calibration` reads the estimates.

Sample convention: an IMU sample stamped t_k holds the mean specific force and rate over (t_{k-1}, t_k]; the
preintegration between keyframes takes the overlapping part of every sample's interval.
"""
from __future__ import annotations

import math
import time
from collections import deque

import gtsam
import gtsam_unstable
import numpy as np

from estimator.smoother_calib import D_KEY, E_KEY, W, CalibrationEstimate, camera_in_body, tie_factor
from estimator.smoother_landmarks import Track, parallax_deg, reprojection_error, reprojection_ok, triangulate
from estimator.frontend import CameraIntrinsics
from estimator.map_search import PatchSearchOptions
from estimator.preintegration import integrate
from estimator.smoother_map import LandmarkMap, point_information
from estimator.smoother_search import SEARCH_ID_BASE, MapSearcher, is_search_id
from estimator.smoother_options import PriorSigmas, SmootherError, SmootherOptions
from estimator.smoother_persistent import PersistentLandmarks
from estimator.types import FeatureFrame, ImuSample, NavEstimate

__all__ = ["Smoother", "SmootherOptions", "PriorSigmas", "SmootherError", "CalibrationEstimate"]

X = lambda i: gtsam.symbol("x", i)  # noqa: E731  pose key of keyframe i
V = lambda i: gtsam.symbol("v", i)  # noqa: E731  velocity key
B = lambda i: gtsam.symbol("b", i)  # noqa: E731  bias key
L = lambda j: gtsam.symbol("l", j)  # noqa: E731  landmark key of track id j
# with the calibration options: E_KEY (T_bc), D_KEY (t_d), W(i) (camera pose), estimator/smoother_calib.py
_ACCESSOR = {"x": "atPose3", "e": "atPose3", "w": "atPose3", "b": "atConstantBias", "v": "atVector",
             "d": "atVector", "l": "atPoint3"}


def value_of(vals: gtsam.Values, k: int):
    """The value of key k of the smoother's graph, by its symbol letter."""
    return getattr(vals, _ACCESSOR[chr(gtsam.Symbol(k).chr())])(k)


def marginal_covariance(isam: gtsam.ISAM2, keys: list[int]) -> np.ndarray:
    """The joint marginal covariance of ``keys`` (in that order, blocks in each key's tangent space) of the iSAM2
    problem: its factors linearised at its linearisation point and eliminated with the keys last. Raises
    RuntimeError (GTSAM's) when the system is indeterminate."""
    lin = isam.getFactorsUnsafe().linearize(isam.getLinearizationPoint())
    q = gtsam.Ordering()
    for k in keys:
        q.push_back(k)
    R, _ = lin.marginalMultifrontalBayesNet(q).matrix()
    return np.linalg.inv(R.T @ R)


class Recording:
    """Everything the smoother was given (``options.record_graph``): the factors and initial values of every
    update that succeeded, the time of each keyframe pose key, and the newest estimate of every key."""

    def __init__(self) -> None:
        self.graph = gtsam.NonlinearFactorGraph()
        self.initial = gtsam.Values()
        self.latest = gtsam.Values()
        self.keyframe_t: dict[int, float] = {}  # pose key -> time [s]
        self.same_point: dict[int, int] = {}  # re-identified landmark key -> the key of the map point's landmark
        # per update, in order: (its keyframe's t [s], its pose key, the graph's factor count after it)
        self.checkpoints: list[tuple[float, int, int]] = []

    def add(self, g: gtsam.NonlinearFactorGraph, vals: gtsam.Values, pose_t: dict[int, float],
            same_point: dict[int, int] | None = None) -> None:
        self.graph.push_back(g)
        self.same_point.update(same_point or {})
        for k in vals.keys():  # after a reset a track id may be triangulated again: it is the same point
            if not self.initial.exists(k):  # (and the calibration keys are the same after a reset)
                self.initial.insert(k, value_of(vals, k))
        self.keyframe_t.update(pose_t)
        for k, t in pose_t.items():
            self.checkpoints.append((float(t), k, int(self.graph.size())))


class Smoother:
    """Feed :meth:`add_imu` with every IMU sample and :meth:`add_frame` with every camera frame (after
    :meth:`initialize`). Estimates are NavEstimate at the frame times: keyframes carry the smoother's state
    and its 9x9 covariance (with ``covariance_every_s`` only some do), the frames between keyframes the IMU
    prediction from the last keyframe (cov None). Keyframes: every ``keyframe_every``-th frame, or with
    ``keyframe_flow`` when the rotation-compensated image motion since the last keyframe asks for one
    (:meth:`image_flow`); the window is ``window_s`` seconds or ``window_keyframes`` keyframes.

    ``health`` (read it after each frame): tracks_used (landmark observations in the last keyframe),
    tracks_failed (the last keyframe's tracks refused: gated now or before, or failing the triangulation's
    reprojection test; the others unused wait for parallax),
    landmarks_alive (landmarks in the smoother observed within the window), resets (guarded-update restarts),
    last_update_ms (wall time of the last keyframe update, covariance included), keyframes, imu_extrapolated
    (frames that ran ahead of the IMU, last sample held), covariance_failures, gated (observations the innovation
    gate dropped), last_error (the GTSAM message of the last reset); with ``estimate_extrinsic`` or
    ``estimate_time_offset`` also calibration (:meth:`calibration` as plain lists: T_bc, T_bc_sigma, t_d_s,
    t_d_sigma_s).
    """

    def __init__(self, options: SmootherOptions = SmootherOptions(), camera: CameraIntrinsics | None = None):
        """camera: the intrinsics of the images given to :meth:`add_frame` (``image=``), for the active search of
        map points (``options.map_search``); None: no search."""
        o = options
        T_bc = np.asarray(o.T_bc, float)
        if T_bc.shape != (4, 4) or not np.all(np.isfinite(T_bc)):
            raise SmootherError(f"T_bc must be a finite 4x4 matrix, got shape {T_bc.shape}")
        if o.keyframe_every < 1 or o.window_s <= 0:
            raise SmootherError(f"keyframe_every must be >= 1 and window_s > 0, got {o.keyframe_every}, {o.window_s}")
        if not o.covariance_every_s >= 0:
            raise SmootherError(f"covariance_every_s must be >= 0, got {o.covariance_every_s}")
        if o.keyframe_flow < 0 or o.keyframe_min_every < 1 or o.window_keyframes < 0 or 0 < o.window_keyframes < 3:
            raise SmootherError("keyframe_flow must be >= 0, keyframe_min_every >= 1 and window_keyframes 0 or >= 3, "
                                f"got {o.keyframe_flow}, {o.keyframe_min_every}, {o.window_keyframes}")
        # the smoother's clock: keys are stamped with time [s], or with the keyframe index (window by count)
        self._lag = float(o.window_keyframes) - 0.5 if o.window_keyframes else o.window_s
        self._kf_obs: dict[int, np.ndarray] = {}  # track id -> xy (2,) in the last keyframe (motion policy)
        self._t_cov = -math.inf  # time of the last keyframe with a covariance [s]
        self._since_kf = 0  # frames since the last keyframe
        self.options = o
        self._body_P_cam = gtsam.Pose3(T_bc)
        self._calib = o.estimate_extrinsic or o.estimate_time_offset
        if o.estimate_extrinsic and not (o.extrinsic_prior_rotation > 0 and o.extrinsic_prior_translation > 0):
            raise SmootherError("extrinsic_prior_rotation and extrinsic_prior_translation must be > 0, got "
                                f"{o.extrinsic_prior_rotation}, {o.extrinsic_prior_translation}")
        if o.estimate_time_offset and not o.time_offset_prior > 0:
            raise SmootherError(f"time_offset_prior must be > 0, got {o.time_offset_prior}")
        self._E_hat = self._body_P_cam  # current T_bc estimate (fixed unless estimate_extrinsic)
        self._td_hat = 0.0  # current t_d estimate [s] (0 unless estimate_time_offset)
        self._calib_sigma: tuple[np.ndarray | None, float | None] = (None, None)
        self._kf_motion: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # keyframe -> (omega_b, v_b) of its tie
        self._K = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0)
        self._pim_params = self._preintegration_params(1.0)
        self._pim_params_gap = self._preintegration_params(o.imu_gap_noise_inflation)
        self._pix_noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(o.huber_k),
                                                         gtsam.noiseModel.Isotropic.Sigma(2, o.pixel_sigma))
        self._imu: deque[ImuSample] = deque()
        self.t_imu = -math.inf
        self._smoother: gtsam.IncrementalFixedLagSmoother | None = None
        self._tracks: dict[int, Track] = {}
        self._lm_t: dict[int, float] = {}
        self._lm_p: dict[int, np.ndarray] = {}  # newest estimates of the landmarks in the smoother
        self._lm_meta: dict[int, dict] = {}  # landmark -> descriptor, map id, information, keyframes seen
        self._reid_now: dict[int, int] = {}
        self._searched_persistent: set[int] = set()  # persistent landmarks the map search found in this keyframe
        self.map = LandmarkMap(o.reid_radius, o.reid_max_hamming, o.reid_ratio, o.map_max_points)
        if o.persistent_landmarks < 0:
            raise SmootherError(f"persistent_landmarks must be >= 0, got {o.persistent_landmarks}")
        self._persist = PersistentLandmarks(o.persistent_landmarks, o.reid_radius, o.reid_max_hamming, o.reid_ratio)
        self._searcher = MapSearcher(camera, PatchSearchOptions(), o.map_search_max) \
            if camera is not None and o.map_search else None
        self._frame_uv: np.ndarray | None = None  # the keyframe's pixels and image, for map references
        self._frame_image: np.ndarray | None = None
        self._kf_t: dict[int, float] = {}  # keyframe index -> its stamp (self._stamp), inside the window
        self._kf_pose: dict[int, gtsam.Pose3] = {}  # current estimates of the window's body poses
        self._i = -1  # newest keyframe index
        self._last: NavEstimate | None = None  # newest keyframe estimate (the last good state)
        self._n_frames = 0
        self._pim_hold_s = 0.0  # longest IMU sample hold of the last preintegration (the keyframe's) [s]
        self.t_frame = -math.inf
        self.recorded: Recording | None = Recording() if o.record_graph else None
        self.health = {"tracks_used": 0, "tracks_failed": 0, "landmarks_alive": 0, "resets": 0, "last_update_ms": 0.0,
                       "keyframes": 0, "imu_extrapolated": 0, "covariance_failures": 0, "gated": 0,
                       "map_points": 0, "reidentified": 0, "reidentified_total": 0,
                       "map_searched": 0, "map_found": 0, "persistent": 0, "ungated_keyframes": 0,
                       "last_error": ""}
        if self._calib:
            self.health["calibration"] = self.calibration().as_health()

    # ------------------------------------------------------------------------------------------------ input
    @property
    def initialized(self) -> bool:
        return self._smoother is not None

    def add_imu(self, s: ImuSample) -> None:
        """Buffer one IMU sample (t strictly after the previous one, finite values)."""
        a, g = np.asarray(s.accel_b, float), np.asarray(s.gyro_b, float)
        if a.shape != (3,) or g.shape != (3,):
            raise SmootherError(f"IMU sample at t = {s.t}: accel_b and gyro_b must have shape (3,)")
        if not (math.isfinite(s.t) and np.all(np.isfinite(a)) and np.all(np.isfinite(g))):
            raise SmootherError(f"IMU sample at t = {s.t} has non-finite values")
        if s.t <= self.t_imu:
            raise SmootherError(f"IMU sample at t = {s.t} s is not after the previous one ({self.t_imu} s)")
        self._imu.append(ImuSample(float(s.t), a, g))
        self.t_imu = float(s.t)
        t_keep = (self._last.t if self._last is not None else self.t_imu) - 1.0
        while len(self._imu) > 2 and self._imu[1].t < t_keep:
            self._imu.popleft()

    def initialize(self, est: NavEstimate, cov_sigmas: PriorSigmas | None = None) -> None:
        """Start (or restart) from the state est (e.g. the pad's known pose, zero velocity, zero bias) with a
        prior of the given sigmas (default ``options.prior``). Keyframe 0 is at est.t."""
        for name in ("R_wb", "p_w", "v_w", "b_a", "b_g"):
            if not np.all(np.isfinite(getattr(est, name))):
                raise SmootherError(f"initial state: {name} is not finite")
        if not math.isfinite(est.t):
            raise SmootherError("initial state: t is not finite")
        self._start(est, cov_sigmas or self.options.prior, 0)

    def _start(self, est: NavEstimate, sig: PriorSigmas, i: int) -> None:
        o = self.options
        self._smoother = gtsam.IncrementalFixedLagSmoother(self._lag, self._isam_params())
        s0 = self._stamp(est.t, i)
        pose = gtsam.Pose3(gtsam.Rot3(np.asarray(est.R_wb, float)), np.asarray(est.p_w, float))
        bias = gtsam.imuBias.ConstantBias(np.asarray(est.b_a, float), np.asarray(est.b_g, float))
        g = gtsam.NonlinearFactorGraph()
        g.add(gtsam.PriorFactorPose3(X(i), pose, gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[[sig.rotation] * 3, [sig.position] * 3])))
        g.add(gtsam.PriorFactorVector(V(i), np.asarray(est.v_w, float), gtsam.noiseModel.Isotropic.Sigma(3, sig.velocity)))
        g.add(gtsam.PriorFactorConstantBias(B(i), bias, gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[[sig.accel_bias] * 3, [sig.gyro_bias] * 3])))
        vals = gtsam.Values()
        vals.insert(X(i), pose)
        vals.insert(V(i), np.asarray(est.v_w, float))
        vals.insert(B(i), bias)
        stamps = {X(i): s0, V(i): s0, B(i): s0}
        if o.estimate_extrinsic:  # at the current estimate (the guess, or the last good one on a reset)
            g.add(gtsam.PriorFactorPose3(E_KEY, self._E_hat, gtsam.noiseModel.Diagonal.Sigmas(
                np.r_[[o.extrinsic_prior_rotation] * 3, [o.extrinsic_prior_translation] * 3])))
            vals.insert(E_KEY, self._E_hat)
            stamps[E_KEY] = s0
        if o.estimate_time_offset:
            g.add(gtsam.PriorFactorVector(D_KEY, np.array([self._td_hat]),
                                          gtsam.noiseModel.Isotropic.Sigma(1, o.time_offset_prior)))
            vals.insert(D_KEY, np.array([self._td_hat]))
            stamps[D_KEY] = s0
        self._smoother.update(g, vals, stamps)
        if self.recorded is not None:
            self.recorded.add(g, vals, {X(i): est.t})
        self._tracks = {}
        self._lm_t = {}  # landmark (track id) -> its newest stamp in the smoother (time [s] or keyframe index)
        self._lm_p = {}
        self._lm_meta = {}
        self._persist.clear()
        self.map.bound.clear()
        self._kf_t = {i: s0}
        self._kf_obs = {}
        self._since_kf = 0
        self._kf_pose = {i: pose}
        self._kf_motion = {}
        self._i = i
        self._last = NavEstimate(float(est.t), pose.rotation().matrix(), pose.translation(),
                                 np.asarray(est.v_w, float).copy(), bias.accelerometer(), bias.gyroscope())
        self.t_frame = max(self.t_frame, float(est.t)) if i else float(est.t)

    def _isam_params(self) -> gtsam.ISAM2Params:
        ip = gtsam.ISAM2Params()
        ip.setRelinearizeThreshold(self.options.relinearize_threshold)
        ip.relinearizeSkip = 1
        return ip

    # ------------------------------------------------------------------------------------------- frames
    def add_frame(self, frame: FeatureFrame, image: np.ndarray | None = None) -> NavEstimate | None:
        """Take one camera frame (t after the previous frame and the initial state; finite xy); return the
        estimate at frame.t, or None before :meth:`initialize`. image: the frame's grey image (H, W) uint8, for
        the active map search (with ``camera`` given at construction); its tracks' pixels are frame.uv."""
        ids = np.asarray(frame.track_ids)
        xy = np.asarray(frame.xy, float)
        if image is not None and self._searcher is not None:
            c = self._searcher.cam
            if not isinstance(image, np.ndarray) or image.shape != (c.height, c.width) or image.dtype != np.uint8:
                raise SmootherError(f"frame at t = {frame.t}: image must be uint8 ({c.height}, {c.width}), got "
                                    f"{getattr(image, 'dtype', type(image))} {getattr(image, 'shape', '')}")
        if len(ids) and ids.max() >= SEARCH_ID_BASE:
            raise SmootherError(f"frame at t = {frame.t}: track ids must be below {SEARCH_ID_BASE} (the map search's)")
        if not math.isfinite(frame.t):
            raise SmootherError(f"frame t = {frame.t} is not finite")
        if xy.shape != (len(ids), 2) or not np.all(np.isfinite(xy)):
            raise SmootherError(f"frame at t = {frame.t}: xy must be finite with shape ({len(ids)}, 2)")
        if len(np.unique(ids)) != len(ids):
            raise SmootherError(f"frame at t = {frame.t}: duplicated track ids")
        if not self.initialized:
            return None
        if frame.t <= self.t_frame:
            raise SmootherError(f"frame at t = {frame.t} s is not after the previous one ({self.t_frame} s)")
        if frame.t > self.t_imu + self.options.max_imu_extrapolation_s:
            raise SmootherError(f"frame at t = {frame.t} s is ahead of the IMU ({self.t_imu} s)")
        self.t_frame = float(frame.t)
        self._n_frames += 1
        pim = self._preintegrate(self._last.t, frame.t)
        self._since_kf += 1
        if not self._is_keyframe(ids, xy, pim):
            return self._predict(pim, frame.t)
        self._since_kf = 0
        if self.options.keyframe_flow > 0:
            self._kf_obs = dict(zip(ids.tolist(), xy))
        desc = frame.descriptors if self.options.landmark_map or self.options.persistent_landmarks else None
        self._frame_uv = np.asarray(frame.uv, float) if image is not None else None
        self._frame_image = image if self._searcher is not None else None
        try:
            return self._keyframe(frame.t, ids, xy, pim, desc)
        finally:
            self._frame_uv = self._frame_image = None

    def keyframe_due(self) -> bool:
        """Whether the next frame will be a keyframe: exact under the fixed policy; True under the motion policy
        (it decides from the frame's own tracks) and before :meth:`initialize`. A front end that refines its
        tracks only for the frames the smoother uses asks this (estimator/frontend.py, ``anchor``)."""
        if self.options.keyframe_flow > 0 or not self.initialized:
            return True
        return self._fixed_keyframe(self._n_frames + 1)

    def _fixed_keyframe(self, n_frames: int) -> bool:
        """The fixed policy: whether the n_frames-th frame since :meth:`initialize` (1-based) is a keyframe."""
        return (n_frames - 1) % self.options.keyframe_every == 0

    def _stamp(self, t: float, i: int) -> float:
        """The smoother's timestamp of keyframe i at time t [s]: t, or i with the window by count."""
        return float(i) if self.options.window_keyframes else float(t)

    def _is_keyframe(self, ids: np.ndarray, xy: np.ndarray, pim) -> bool:
        """Whether this frame (self._since_kf frames after the last keyframe) is a keyframe: every
        ``keyframe_every``-th frame, or with ``keyframe_flow`` once the image moved enough (:meth:`image_flow`)."""
        o, n = self.options, self._since_kf
        if o.keyframe_flow <= 0:
            return self._fixed_keyframe(self._n_frames)
        if n >= o.keyframe_every:
            return True
        if n < o.keyframe_min_every:
            return False
        return self.image_flow(ids, xy, pim.deltaRij().matrix()) >= o.keyframe_flow

    def image_flow(self, ids: np.ndarray, xy: np.ndarray, R_b0b1: np.ndarray) -> float:
        """Median displacement (normalised units) of the tracks shared with the last keyframe after removing the
        rotation R_b0b1 (3, 3) of the body from the last keyframe to now; inf with fewer than 5 shared tracks
        (the view changed: a keyframe is due)."""
        R_bc = self._E_hat.rotation().matrix()
        R_c0c1 = R_bc.T @ R_b0b1 @ R_bc
        rows = [(r, self._kf_obs[j]) for r, j in enumerate(ids.tolist()) if j in self._kf_obs]
        if len(rows) < 5:
            return math.inf
        m1 = np.c_[xy[[r for r, _ in rows]], np.ones(len(rows))] @ R_c0c1.T  # rays of now in the keyframe camera
        m0 = np.array([q for _, q in rows])
        ok = m1[:, 2] > 1e-6
        if not np.any(ok):
            return math.inf
        d = np.linalg.norm(m1[ok, :2] / m1[ok, 2:] - m0[ok], axis=1)
        return float(np.median(d))

    def _preintegration_params(self, inflation: float) -> gtsam.PreintegrationCombinedParams:
        """GTSAM's preintegration parameters of the options, the white noise densities times ``inflation``."""
        o = self.options
        p = gtsam.PreintegrationCombinedParams.MakeSharedD(o.gravity)
        p.setAccelerometerCovariance(np.eye(3) * (inflation * o.accel_noise_density) ** 2)
        p.setGyroscopeCovariance(np.eye(3) * (inflation * o.gyro_noise_density) ** 2)
        p.setIntegrationCovariance(np.eye(3) * o.integration_sigma ** 2)
        p.setBiasAccCovariance(np.eye(3) * o.accel_bias_walk ** 2)
        p.setBiasOmegaCovariance(np.eye(3) * o.gyro_bias_walk ** 2)
        return p

    def _preintegrate(self, t0: float, t1: float) -> gtsam.PreintegratedCombinedMeasurements:
        """Preintegrate the IMU over (t0, t1] from the last estimate's bias (each sample covers the time since
        the one before it; the last one is held past the newest). Over an IMU gap (a sample held for more than
        ``ungated_after_imu_gap_s``) the noise densities are inflated by ``imu_gap_noise_inflation``: the held
        sample is a guess, not a measurement."""
        o = self.options
        steps, t_prev, reached, last = [], -math.inf, t0, None
        for s in self._imu:
            a, b = max(t_prev, t0), min(s.t, t1)
            if b > a and s.t > t0:
                steps.append((s, b - a))
                reached = b
            t_prev, last = s.t, s
            if s.t >= t1:
                break
        if reached < t1 - 1e-12 and last is not None:
            steps.append((last, t1 - reached))
            self.health["imu_extrapolated"] += 1
        self._pim_hold_s = max((dt for _, dt in steps), default=0.0)
        params = self._pim_params_gap if self._pim_hold_s > o.ungated_after_imu_gap_s else self._pim_params
        pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias(self._last.b_a,
                                                                                          self._last.b_g))
        for s, dt in steps:
            integrate(pim, s.accel_b, s.gyro_b, dt)
        return pim

    def _predict(self, pim, t: float) -> NavEstimate:
        e = self._last
        bias = gtsam.imuBias.ConstantBias(e.b_a, e.b_g)
        nav = pim.predict(gtsam.NavState(gtsam.Rot3(e.R_wb), e.p_w, e.v_w), bias)
        return NavEstimate(float(t), nav.attitude().matrix(), nav.position(), nav.velocity(), e.b_a, e.b_g)

    def _keyframe(self, t: float, ids: np.ndarray, xy: np.ndarray, pim, desc: np.ndarray | None) -> NavEstimate:
        o = self.options
        t0 = time.perf_counter()
        i0, i = self._i, self._i + 1
        pred = self._predict(pim, t)
        pose_pred = gtsam.Pose3(gtsam.Rot3(pred.R_wb), pred.p_w)
        g = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        g.add(gtsam.CombinedImuFactor(X(i0), V(i0), X(i), V(i), B(i0), B(i), pim))
        vals.insert(X(i), pose_pred)
        vals.insert(V(i), pred.v_w)
        vals.insert(B(i), gtsam.imuBias.ConstantBias(pred.b_a, pred.b_g))
        s = self._stamp(t, i)
        stamps = {X(i): s, V(i): s, B(i): s}
        # keyframes leaving the window: drop their track observations
        t_old = s - self._lag + 0.01  # a margin: never attach a factor to a key the smoother drops now
        for k in [k for k, tk in self._kf_t.items() if tk < t_old]:
            del self._kf_t[k]
            self._kf_pose.pop(k, None)
            self._kf_motion.pop(k, None)
        self._kf_t[i] = s
        self._kf_pose[i] = pose_pred
        if self._calib:
            self._calibration_factors(i, t, s, pred, g, vals, stamps)
        ids = self._persist.translate(ids)  # tracks that re-identified a persistent landmark carry its id
        self._searched_persistent = set()
        if self._frame_image is not None:
            ids, xy, desc = self._search_map(i, ids, xy, desc)
        used = self._vision_factors(i, ids, xy, desc, g, vals, stamps)
        if self._persist.capacity:
            self._hold_persistent(s, stamps)
        try:
            self._update(g, vals, stamps)
            est = self._read(i, t)
            if self.recorded is not None:
                self.recorded.add(g, vals, {X(i): t}, {L(j): L(mid) for j, mid in self._reid_now.items()})
        except (RuntimeError, ValueError) as e:  # IndeterminateLinearSystemException and friends
            return self._reset(pred, i, f"{type(e).__name__}: {e}", t0)
        self._i = i
        self._last = est
        h = self.health
        h["tracks_used"] = used
        for j in [j for j, tl in self._lm_t.items() if tl < s - self._lag]:  # marginalised by this update
            self._retire(j, t)
        h["map_points"] = len(self.map)
        h["persistent"] = len(self._persist)
        self._lm_t = {j: tl for j, tl in self._lm_t.items() if tl >= s - self._lag}
        self._lm_p = {j: p for j, p in self._lm_p.items() if j in self._lm_t}
        h["landmarks_alive"] = len(self._lm_t)  # in the smoother, observed now or within the window
        h["keyframes"] += 1
        h["last_update_ms"] = 1e3 * (time.perf_counter() - t0)
        return est

    def _vision_factors(self, i: int, ids, xy, desc, g, vals, stamps) -> int:
        """Add the frame's observations: factors for landmarks in the graph, re-identification of new tracks
        against the map, triangulation of ready tracks. Returns the number of tracks that got a factor."""
        o = self.options
        tracks = {}
        used = failed = 0
        cams = {}  # keyframe -> (R_wc, p_wc)

        def cam(k):
            if k not in cams:
                c = self._kf_pose[k].compose(self._T_bc_of(k))
                cams[k] = (c.rotation().matrix(), c.translation())
            return cams[k]

        gate = o.gate_sigmas * o.pixel_sigma
        if self._pim_hold_s > o.ungated_after_imu_gap_s:
            # bridged an IMU gap (one sample held over it): the predicted pose may be off by more than the gate,
            # and gating would refuse every track for good; the robust loss takes the outliers instead
            gate = math.inf
            self.health["ungated_keyframes"] += 1
        # a re-identified map point may sit as far from its prediction as the drift it corrects (the search
        # radius): its appearance, not the gate, vouches for it
        gate_map = max(gate, o.reid_radius)
        returned = {}  # row -> the new track's own Track, for rows re-identified with a persistent landmark
        if self._persist.capacity:
            ids, returned = self._reidentify_persistent(ids, xy, desc, cam(i))
        reid = self._reidentify(ids, xy, desc, cam(i))
        for row, j in enumerate(ids.tolist()):  # map points found by the search
            if is_search_id(j) and j not in self._tracks:
                if j in self._lm_t:  # its landmark is still in the window: a continued track
                    self._tracks[j] = Track(in_graph=True)
                else:
                    reid[row] = j - SEARCH_ID_BASE
        self._reid_now = {}  # track id -> map id, re-identified in this keyframe
        self.health["reidentified"] = len(reid)
        self.health["reidentified_total"] += len(reid)
        for row, (j, m) in enumerate(zip(ids.tolist(), xy)):
            if row in returned:  # a persistent landmark seen again: the new track's observations join it
                tracks[j] = Track(in_graph=True)
                for k, q in [(k, q) for k, q in returned[row].obs if k in self._kf_t] + [(i, m)]:
                    if reprojection_error(self._lm_p[j], *cam(k), q) <= gate_map:
                        g.add(self._proj(q, k, j))
                        self._observed(j, k, cam)
                stamps[L(j)] = self._lm_t[j] = self._kf_t[i]
                self._persist.seen(j, self._kf_t[i], self._lm_p[j])
                used += 1
                continue
            # a search observation stands alone (no track to slip): an earlier gated one does not reject it
            tr = Track(in_graph=True) if j in self._searched_persistent else \
                self._tracks.get(j) or Track(in_graph=j in self._persist)
            tracks[j] = tr
            if desc is not None and tr.descriptor is None:
                tr.descriptor = desc[row]
            if tr.rejected:
                failed += 1
                continue
            gate_j = gate_map if is_search_id(j) or j in self._searched_persistent else gate
            if tr.in_graph and j in self._lm_p and reprojection_error(self._lm_p[j], *cam(i), m) > gate_j:
                tr.rejected = True
                self.health["gated"] += 1
                failed += 1
                continue
            tr.obs = [(k, q) for k, q in tr.obs if k in self._kf_t]
            tr.obs.append((i, m))
            if tr.in_graph:
                g.add(self._proj(m, i, j))
                self._observed(j, i, cam)
                stamps[L(j)] = self._lm_t[j] = self._kf_t[i]
                if j in self._persist:
                    self._persist.seen(j, self._kf_t[i], self._lm_p[j])
                used += 1
                continue
            if row in reid:
                mp = self.map.points[reid[row]]
                self.map.bound[reid[row]] = j
                self._reid_now[j] = reid[row]
                vals.insert(L(j), mp.p_w)
                self._lm_p[j] = mp.p_w
                self._lm_meta[j] = {"desc": tr.descriptor, "mid": reid[row], "info": np.zeros((3, 3)), "n": 0}
                g.add(gtsam.PriorFactorPoint3(L(j), mp.p_w, gtsam.noiseModel.Gaussian.Covariance(
                    o.map_prior_inflation * mp.cov_w)))
                for k, q in tr.obs:
                    if reprojection_error(mp.p_w, *cam(k), q) <= gate_map:
                        g.add(self._proj(q, k, j))
                        self._observed(j, k, cam)
                stamps[L(j)] = self._lm_t[j] = self._kf_t[i]
                tr.in_graph = True
                used += 1
                continue
            if len(tr.obs) < 2 or used >= o.max_landmarks_per_frame:
                continue
            k0, m0 = tr.obs[0]
            if parallax_deg(cam(k0)[0], m0, cam(i)[0], m) < o.min_parallax_deg:
                continue
            Rs = [cam(k)[0] for k, _ in tr.obs]
            ps = [cam(k)[1] for k, _ in tr.obs]
            ms = [q for _, q in tr.obs]
            p_w = triangulate(Rs, ps, ms)
            if not reprojection_ok(p_w, Rs, ps, ms, o.max_reprojection_sigmas * o.pixel_sigma, o.min_depth,
                                   o.max_depth):
                tr.obs = tr.obs[1:]  # drop the oldest; it may be the bad one
                failed += 1
                continue
            vals.insert(L(j), p_w)
            self._lm_p[j] = p_w
            self._lm_meta[j] = {"desc": tr.descriptor, "mid": None, "info": np.zeros((3, 3)), "n": 0,
                                "ref": self._reference(row, p_w, cam(i))}
            for k, q in tr.obs:
                g.add(self._proj(q, k, j))
                self._observed(j, k, cam)
            stamps[L(j)] = self._lm_t[j] = self._kf_t[i]
            tr.in_graph = True
            used += 1
        # tracks that ended: their landmarks stay until marginalised by the lag
        self._tracks = tracks
        self.health["tracks_failed"] = failed
        return used

    def _observed(self, j: int, k: int, cam) -> None:
        """Book one observation of landmark j from keyframe k (for its map covariance)."""
        meta = self._lm_meta[j]
        meta["info"] += point_information(self._lm_p[j], *cam(k), self.options.pixel_sigma)
        meta["n"] += 1

    def _new_track_rows(self, ids: np.ndarray) -> list[int]:
        """Rows of the frame whose track is new to the smoother (no landmark, not rejected): the candidates for
        re-identification."""
        return [r for r, j in enumerate(ids.tolist()) if not is_search_id(j) and j not in self._lm_t
                and not ((tr := self._tracks.get(j)) is not None and (tr.in_graph or tr.rejected))]

    def _observation_cov(self, meta: dict) -> np.ndarray | None:
        """A landmark's position covariance (3, 3) [m^2] from its observations alone, or None if it cannot be
        kept: seen in fewer than ``map_min_keyframes`` keyframes, or with nothing to find it again by (neither
        descriptor nor reference patch)."""
        if meta["n"] < self.options.map_min_keyframes or (meta["desc"] is None and meta.get("ref") is None):
            return None
        return np.linalg.inv(meta["info"] + 1e-9 * np.eye(3))

    def _reidentify_persistent(self, ids: np.ndarray, xy: np.ndarray, desc, cam_i) -> tuple[np.ndarray, dict]:
        """The frame's ids (aliased tracks already as their landmark's id) with the new tracks re-identified
        with a free persistent landmark by appearance as its id; and {row: the new track's Track} for these."""
        if desc is None or not len(self._persist):
            return ids, {}
        rows = self._new_track_rows(ids)
        if not rows:
            return ids, {}
        o = self.options
        tids = [int(ids[r]) for r in rows]
        found = self._persist.match(cam_i[0], cam_i[1], tids, xy[rows], desc[rows], set(ids.tolist()),
                                    o.min_depth, o.max_depth)
        if not found:
            return ids, {}
        ids = ids.copy()
        returned = {}
        for r, tid in zip(rows, tids):
            if tid in found:
                ids[r] = found[tid]
                returned[r] = self._tracks.get(tid) or Track()
        self.health["reidentified_total"] += len(found)
        return ids, returned

    def _hold_persistent(self, s: float, stamps: dict) -> None:
        """Before an update: landmarks the window would now drop that are well observed and have an appearance
        descriptor become persistent (up to the capacity; the one seen longest ago makes room), and every
        persistent landmark is re-stamped to s so that the fixed lag keeps it."""
        o = self.options
        for j in [j for j, tl in self._lm_t.items() if tl < s - self._lag and j not in self._persist]:
            meta = self._lm_meta.get(j)
            cov = None if meta is None or meta["mid"] is not None else self._observation_cov(meta)
            if cov is None or np.sqrt(np.max(np.linalg.eigvalsh(cov))) > o.map_max_sigma:
                continue
            self._persist.admit(j, self._lm_p[j], meta["desc"], self._lm_t[j], meta.get("ref"))
        for j in self._persist.last_seen:
            stamps[L(j)] = self._lm_t[j] = s

    def _reidentify(self, ids, xy, desc, cam_i) -> dict[int, int]:
        """Rows of the frame whose (new) track is re-identified with a free map point -> map id."""
        if desc is None or not len(self.map) or not self.options.landmark_map:
            return {}
        rows = self._new_track_rows(ids)
        if not rows:
            return {}
        o = self.options
        found = self.map.match(cam_i[0], cam_i[1], xy[rows], desc[rows], o.min_depth, o.max_depth)
        return {rows[r]: mid for r, mid in found}

    def _search_map(self, i: int, ids: np.ndarray, xy: np.ndarray, desc: np.ndarray | None):
        """The frame's rows plus the map points the active search found in keyframe i's image (from the
        predicted pose)."""
        o = self.options
        c = self._kf_pose[i].compose(self._T_bc_of(i))
        R_wc, p_wc = c.rotation().matrix(), c.translation()
        s_ids, s_uv, s_xy = self._searcher.observe(self._frame_image, self.map, R_wc, p_wc, o.min_depth, o.max_depth)
        if len(self._persist):  # persistent landmarks no track sees now: found, they are observed on their own key
            busy = self._persist.hold_busy(ids.tolist())
            try:
                p_ids, p_uv, p_xy = self._searcher.observe(self._frame_image, self._persist.points, R_wc, p_wc,
                                                           o.min_depth, o.max_depth)
            finally:
                self._persist.release_busy(busy)
            p_ids = p_ids - SEARCH_ID_BASE
            self._searched_persistent = set(p_ids.tolist())
            s_ids, s_uv = np.concatenate([s_ids, p_ids]), np.concatenate([s_uv, p_uv])
            s_xy = np.concatenate([s_xy, p_xy])
        self.health["map_searched"], self.health["map_found"] = self._searcher.searched, self._searcher.found
        if not len(s_ids):
            return ids, xy, desc
        self._frame_uv = np.concatenate([self._frame_uv, s_uv])
        if desc is not None:
            desc = np.concatenate([desc, np.zeros((len(s_ids), desc.shape[1]), desc.dtype)])
        return np.concatenate([ids, s_ids]), np.concatenate([xy, s_xy]), desc

    def _reference(self, row: int, p_w: np.ndarray, cam_i) -> object | None:
        """The map search's reference patch of a new landmark (p_w (3,)) observed in row ``row`` of this
        keyframe, or None without an image."""
        if self._frame_image is None or self._frame_uv is None:
            return None
        return self._searcher.reference(self._frame_image, self._frame_uv[row], p_w, *cam_i)

    def _retire(self, j: int, t: float) -> None:
        """Landmark j leaves the window: keep it in the map (or refresh its map point) if well observed."""
        o = self.options
        self._persist.drop(j)
        meta = self._lm_meta.pop(j, None)
        p_w = self._lm_p.get(j)
        if meta is None or p_w is None:
            return
        if not o.landmark_map:  # descriptors kept for persistence only: the prior map takes search points
            meta = dict(meta, desc=None)
        mid = meta["mid"]
        if mid is not None:  # a re-identified point: its estimate already fused the map prior
            if mid not in self.map.points:
                self.map.release(mid)
                return
            # the map ignores its correlation with the poses, so a return must not shrink the point's covariance
            # (repeated returns would count the same information again and again): it keeps its first one, and
            # unless options.map_refresh its first position too (the map, not the drifting window, is the anchor)
            cov = self.map.points[mid].cov_w
            if not o.map_refresh:
                self.map.release(mid)
                return
        else:
            cov = self._observation_cov(meta)
            if cov is None:
                return
            e = self._last
            if e is not None and e.cov is not None:  # where the window's poses were, relative to the world
                cov = cov + e.R_wb @ e.cov[3:6, 3:6] @ e.R_wb.T
            cov = cov + o.map_min_sigma ** 2 * np.eye(3)
        if mid is None and np.sqrt(np.max(np.linalg.eigvalsh(cov))) > o.map_max_sigma:
            return
        self.map.keep(j if mid is None else mid, p_w, cov, meta["desc"], t, meta.get("ref"))

    def _proj(self, m: np.ndarray, k: int, j: int) -> gtsam.NoiseModelFactor:
        """Projection factor of observation m (2,) of landmark j from keyframe k: on (X(k), L(j)) with the fixed
        T_bc; on (X(k), E, L(j)) with the extrinsic estimated; on (W(k), L(j)) with the time offset."""
        if self.options.estimate_time_offset:
            return gtsam.GenericProjectionFactorCal3_S2(m, self._pix_noise, W(k), L(j), self._K)
        if self.options.estimate_extrinsic:
            return gtsam_unstable.ProjectionFactorPPPCal3_S2(m, self._pix_noise, X(k), E_KEY, L(j), self._K)
        return gtsam.GenericProjectionFactorCal3_S2(m, self._pix_noise, X(k), L(j), self._K, self._body_P_cam)

    # ------------------------------------------------------------------------------------------ the map
    def map_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The points the smoother knows, for display: (ids (N,) int64, p_w (N, 3) [m] world, observed (N,) bool).

        The window's landmarks at their newest estimates (observed: it got a factor in the newest keyframe) and
        the persistent map's points not in use by one of them (never observed). A re-identified landmark carries
        its map point's id, so a point keeps its id across returns. Read-only: copies, no state changes."""
        now = self._kf_t.get(self._i)
        ids, pts, seen = [], [], []
        for j, p in self._lm_p.items():
            mid = self._lm_meta.get(j, {}).get("mid")
            ids.append(j if mid is None else mid)
            pts.append(p)
            # (a persistent landmark is re-stamped at every keyframe: observed only if it was seen now)
            seen.append(self._lm_t.get(j) == now and self._persist.last_seen.get(j, now) == now)
        live = set(ids)
        for mid, mp in self.map.points.items():
            if mid not in live:  # a map point bound to a window landmark is shown at the landmark's estimate
                ids.append(mid)
                pts.append(mp.p_w)
                seen.append(False)
        return (np.array(ids, np.int64), np.array(pts, float).reshape(-1, 3), np.array(seen, bool))

    # ------------------------------------------------------------------------------------- calibration
    def calibration(self) -> CalibrationEstimate:
        """The current T_bc and t_d estimates with their marginal sigmas (as of the last keyframe update; sigmas
        None for what is held fixed or with ``covariance`` off). With both options off: the fixed T_bc, t_d 0."""
        s_E, s_d = self._calib_sigma
        return CalibrationEstimate(self._E_hat.matrix(), s_E, self._td_hat, s_d)

    def _T_bc_of(self, k: int) -> gtsam.Pose3:
        """The camera in the body of keyframe k at its current estimates (with the time offset on, the camera at
        its true exposure: dT_k(t_d) T_bc, smoother_calib.camera_in_body)."""
        if self.options.estimate_time_offset and k in self._kf_motion:
            return camera_in_body(self._E_hat, *self._kf_motion[k], self._td_hat)
        return self._E_hat

    def _gyro_at(self, t: float) -> np.ndarray:
        """The gyro sample whose interval holds t (the newest one if t is past it) [rad/s]."""
        g = self._imu[-1].gyro_b
        for s in reversed(self._imu):
            if s.t < t:
                break
            g = s.gyro_b
        return g

    def _calibration_factors(self, i: int, t: float, s: float, pred: NavEstimate, g, vals, stamps) -> None:
        """Re-stamp E and D at t (the lag never marginalises them); with the time offset, keyframe i's camera
        pose W(i) and its tie to (X(i), t_d[, E]) from the bias-corrected gyro and the predicted body velocity."""
        o = self.options
        if o.estimate_extrinsic:
            stamps[E_KEY] = s
        if not o.estimate_time_offset:
            return
        stamps[D_KEY] = s
        w, v_b = self._gyro_at(t) - pred.b_g, pred.R_wb.T @ pred.v_w
        self._kf_motion[i] = (w, v_b)
        vals.insert(W(i), self._kf_pose[i].compose(camera_in_body(self._E_hat, w, v_b, self._td_hat)))
        g.add(tie_factor(W(i), X(i), D_KEY, E_KEY if o.estimate_extrinsic else None, self._body_P_cam, w, v_b))
        stamps[W(i)] = s

    def _read_calibration(self, est: gtsam.Values) -> None:
        o = self.options
        if o.estimate_extrinsic:
            self._E_hat = est.atPose3(E_KEY)
        if o.estimate_time_offset:
            self._td_hat = float(est.atVector(D_KEY)[0])
        self.health["calibration"] = self.calibration().as_health()

    def _read(self, i: int, t: float) -> NavEstimate:
        s = self._smoother
        est = s.calculateEstimate()
        if self.recorded is not None:
            self.recorded.latest.insert_or_assign(est)
        for k in self._kf_t:
            if est.exists(X(k)):
                self._kf_pose[k] = est.atPose3(X(k))
        for j in self._lm_t:
            if est.exists(L(j)):
                self._lm_p[j] = est.atPoint3(L(j))
        self._persist.refresh(self._lm_p)
        pose, v, b = est.atPose3(X(i)), est.atVector(V(i)), est.atConstantBias(B(i))
        self._calib_sigma = (None, None)
        o = self.options
        cov = None
        if o.covariance and t >= self._t_cov + o.covariance_every_s - 1e-9:
            cov = self._covariance(i, pose)  # (sets the calibration sigmas)
            self._t_cov = float(t) if cov is not None else self._t_cov
        if self._calib:
            self._read_calibration(est)
        return NavEstimate(float(t), pose.rotation().matrix(), pose.translation(), np.asarray(v, float),
                           b.accelerometer(), b.gyroscope(), cov)

    def _update(self, g, vals, stamps) -> None:
        """One smoother update (a seam for tests that inject GTSAM failures)."""
        self._smoother.update(g, vals, stamps)

    def _covariance(self, i: int, pose: gtsam.Pose3) -> np.ndarray | None:
        """Joint marginal (9, 9) of [rotation, position (body frame, as Pose3), velocity (rotated into the body
        frame, as GTSAM's NavState)] of keyframe i; None (and counted) if GTSAM cannot compute it.

        Why not ``ISAM2.jointMarginalCovariance``: the fixed lag's ordering leaves the newest keys deep in the
        Bayes tree, and the shortcuts to the root cost more than eliminating the window again with the query
        keys last (the same linear system, so the same numbers to 1e-10; measured on the landmark camera with
        40 persistent landmarks: 7 against 14 ms median, 14 against 84 ms p99; tests/test_smoother.py). Ordering
        the newest keys last in iSAM2 itself (a fixed lag of our own on ISAM2 with a third constraint group) puts
        them in the root clique but gains nothing: the problem is dense (the marginal factor of a leaving keyframe
        spans every landmark it saw, 60-100 keys), the root clique holds most of the window, and GTSAM's
        marginal re-eliminates the root conditional (7 ms, measured December 2026)."""
        o = self.options
        calib = [k for k, on in ((E_KEY, o.estimate_extrinsic), (D_KEY, o.estimate_time_offset)) if on]
        keys = [X(i), V(i)] + calib
        try:
            M = marginal_covariance(self._smoother.getISAM2(), keys)
        except RuntimeError:
            self.health["covariance_failures"] += 1
            return None
        dims = np.cumsum([0, 6, 3] + [6 if k == E_KEY else 1 for k in calib])
        if calib:
            s = {k: np.sqrt(np.diag(M[dims[n + 2]:dims[n + 3], dims[n + 2]:dims[n + 3]])) for n, k in enumerate(calib)}
            self._calib_sigma = (s.get(E_KEY), float(s[D_KEY][0]) if D_KEY in s else None)
        T = np.eye(9)
        T[6:, 6:] = pose.rotation().matrix().T
        return T @ M[:9, :9] @ T.T

    def _reset(self, pred: NavEstimate, i: int, why: str, t0: float) -> NavEstimate:
        """GTSAM failed: restart the smoother at keyframe i from the IMU prediction of the last good state."""
        self.health["resets"] += 1
        self.health["last_error"] = why
        self._start(pred, self.options.reset_prior, i)
        self.health["landmarks_alive"] = 0
        self.health["tracks_used"] = 0
        self.health["last_update_ms"] = 1e3 * (time.perf_counter() - t0)
        return self._last
