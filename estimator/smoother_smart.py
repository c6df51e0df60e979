"""The smart-factor variant of the smoother (for comparison; :class:`estimator.smoother.Smoother` with explicit
landmarks is the default, see there why).

One SmartProjectionPoseFactorCal3_S2 per track (body_P_sensor = T_bc, the point eliminated inside the factor).
A smart factor cannot grow in place, so a track's factor is removed and rebuilt whenever it gains an observation
or loses its oldest keyframe to the window; it never reaches marginalisation (a key about to leave the window is
dropped from it first), which keeps clear of gtsam's smart-factor marginalisation troubles (#1976, #1638) at the
price of discarding the old keyframes' visual information instead of marginalising it.

EXPERIMENTAL, measured worse (benchmarks/bench_smoother.py --smart, December 2026): with ideal sensors it hit
an IndeterminateLinearSystemException at the hover -> figure-8 transition (one reset, 18 mm max error against
4 mm for explicit landmarks); with the default sensors it reset 9 times and diverged. It is about 4x cheaper per
update (3 ms median). Kept for the comparison issue 3 asks for; not tuned further.
"""
from __future__ import annotations

import gtsam

from estimator.smoother import X, Smoother, SmootherError, SmootherOptions
from estimator.smoother_landmarks import Track, parallax_deg


class SmartSmoother(Smoother):
    """Same API as :class:`Smoother`; vision through smart projection factors (no Huber kernel: smart factors
    take a Gaussian noise model; outliers are cut by the factor's dynamic outlier threshold)."""

    def __init__(self, options: SmootherOptions = SmootherOptions()):
        if options.estimate_extrinsic or options.estimate_time_offset:
            raise SmootherError("SmartSmoother cannot estimate the extrinsic or the time offset: smart factors "
                                "take a fixed body_P_sensor (use Smoother)")
        super().__init__(options)
        sp = gtsam.SmartProjectionParams()
        sp.setDegeneracyMode(gtsam.DegeneracyMode.ZERO_ON_DEGENERACY)
        sp.setLinearizationMode(gtsam.LinearizationMode.HESSIAN)
        sp.setLandmarkDistanceThreshold(options.max_depth)
        sp.setDynamicOutlierRejectionThreshold(options.max_reprojection_sigmas * options.pixel_sigma)
        self._smart_params = sp
        self._gauss = gtsam.noiseModel.Isotropic.Sigma(2, options.pixel_sigma)
        self._factor_of: dict[int, int] = {}  # track id -> factor index in the smoother
        self._pending: list[int] = []  # track ids of the factors added in the current update, in order
        self._remove: list[int] = []

    def _start(self, est, sig, i):
        super()._start(est, sig, i)
        self._factor_of, self._pending, self._remove = {}, [], []
        self._ended: dict[int, Track] = {}

    def _smart(self, obs) -> gtsam.SmartProjectionPoseFactorCal3_S2:
        f = gtsam.SmartProjectionPoseFactorCal3_S2(self._gauss, self._K, self._body_P_cam, self._smart_params)
        for k, m in obs:
            f.add(gtsam.Point2(m[0], m[1]), X(k))
        return f

    def _vision_factors(self, i, ids, xy, desc, g, vals, stamps) -> int:  # desc: no landmark map here
        tracks, used = {}, 0
        self._pending, self._remove = [], []
        for j, m in zip(ids.tolist(), xy):
            tr = self._tracks.get(j) or self._ended.pop(j, None) or Track()
            tr.obs = [(k, q) for k, q in tr.obs if k in self._kf_t]
            tr.obs.append((i, m))
            tracks[j] = tr
            if len(tr.obs) >= 2 and (tr.in_graph or (used < self.options.max_landmarks_per_frame
                                                       and self._parallax(tr) >= self.options.min_parallax_deg)):
                self._rebuild(j, tr, g)
                used += 1
        # ended tracks: rebuild (or drop) a factor once its oldest keyframe leaves the window
        ended = {j: tr for j, tr in self._tracks.items() if j not in tracks}
        ended.update(self._ended)
        self._ended = {}
        for j, tr in ended.items():
            n = len(tr.obs)
            tr.obs = [(k, q) for k, q in tr.obs if k in self._kf_t]
            if len(tr.obs) < 2:
                if j in self._factor_of:
                    self._remove.append(self._factor_of.pop(j))
                continue
            if len(tr.obs) < n:
                self._rebuild(j, tr, g)
            self._ended[j] = tr
        self._tracks = tracks
        return used

    def _parallax(self, tr: Track) -> float:
        """Parallax between the track's first and last observation in the window [deg] (current poses)."""
        (k0, m0), (k1, m1) = tr.obs[0], tr.obs[-1]
        c0, c1 = (self._kf_pose[k].compose(self._body_P_cam).rotation().matrix() for k in (k0, k1))
        return parallax_deg(c0, m0, c1, m1)

    def _rebuild(self, j: int, tr: Track, g) -> None:
        if j in self._factor_of:
            self._remove.append(self._factor_of.pop(j))
        g.add(self._smart(tr.obs))
        self._pending.append(j)
        tr.in_graph = True

    def _update(self, g, vals, stamps) -> None:
        n_other = g.size() - len(self._pending)  # the IMU factor comes first, smart factors after it
        self._smoother.update(g, vals, stamps, self._remove)
        idx = list(self._smoother.getISAM2Result().getNewFactorsIndices())
        for j, f in zip(self._pending, idx[n_other:]):
            self._factor_of[j] = int(f)
        self._pending, self._remove = [], []
