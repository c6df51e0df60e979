"""Options of the VIO smoother (estimator/smoother.py): noise models, window, keyframe policy, extrinsic."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

R_BC_DEFAULT = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
"""Camera optical -> FRD body (columns x_c = b2, y_c = b3, z_c = b1)."""


def _default_T_bc() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R_BC_DEFAULT
    T[:3, 3] = (0.05, 0.0, 0.0)
    return T


class SmootherError(ValueError):
    """An input the smoother refuses (out of order, non-finite, malformed); its state is unchanged."""


@dataclass(frozen=True)
class PriorSigmas:
    """Standard deviations of the initial (or reset) state prior."""

    rotation: float = 1e-3
    """Per axis [rad] (body frame)."""
    position: float = 1e-3
    """Per axis [m] (body frame, as GTSAM's Pose3)."""
    velocity: float = 1e-2
    """Per axis [m/s] (world)."""
    accel_bias: float = 0.1
    """Per axis [m/s^2] (the phone IMU's turn-on bias is 0.05)."""
    gyro_bias: float = 1e-2
    """Per axis [rad/s] (turn-on bias 5e-3)."""


@dataclass(frozen=True)
class SmootherOptions:
    """Options of :class:`Smoother` (defaults: the phone of DESIGN.md, 320 x 240 camera with fx = 228.5 px)."""

    window_s: float = 3.0
    """Fixed lag: keyframes older than this behind the newest are marginalised [s]. Measured on the 0.9 m/s
    figure-8 with default sensors: 1 s and 2 s diverged where the view holds under 15 tracks; 3 s held."""
    keyframe_every: int = 5
    """Every k-th camera frame is a keyframe (k = 5: 6 Hz at 30 Hz); the others return the IMU prediction from
    the last keyframe. Measured (0.9 m/s figure-8, 3 s window, covariance on): k = 1 diverged, k = 2 took
    41 ms median per update, k = 4 17 ms, k = 5 12.6 ms (p99 32 ms) at the same accuracy (6-9 mm RMSE)."""
    keyframe_flow: float = 0.0
    """Motion keyframe policy (0: off, every ``keyframe_every``-th frame is a keyframe). On: a frame becomes a
    keyframe once the median rotation-compensated displacement of the tracks it shares with the last keyframe
    (normalised units; the rotation from the preintegrated gyro) reaches this, or when ``keyframe_every`` frames
    have passed (the longest interval), but never sooner than ``keyframe_min_every`` frames [-]. Off by default,
    measured (open-loop landmark-camera replays of step, figure-8 0.5/0.9/1.8/2.3 m/s and ces, seeds 0-1, against
    the EKF VIO on the same recordings; mean ATE ratio to the EKF, default 1.10): 6 px (6 / 228.5) with
    ``window_keyframes`` 18 gives 0.91 (ATE 5.6/16.5/9.1/9.5/13.9/7.1 mm against 5.8/21.8/11.4/12.2/16.5/8.3,
    position NEES 1.2-10.7, mean 3.9; 0.16-0.31 CPU s per flight s against 0.13-0.16, keyframe p99 46-74 ms);
    4 px with ``keyframe_every`` 4, 24 keyframes and ``covariance_every_s`` 0.15 also 0.91; 3 px / at most 3
    frames 1.07. None reaches the 0.7 the issue asked for: the error is mostly a slowly varying offset
    (std 2-7 mm around means of up to 11 mm per axis) that more keyframes barely move."""
    keyframe_min_every: int = 1
    """Shortest keyframe interval of the motion policy [frames]."""
    window_keyframes: int = 0
    """Window by count (0: by time, ``window_s``): the smoother holds at most this many keyframes (keys are
    stamped with the keyframe index and the lag is this count), so the cost stays bounded when the motion
    policy raises the keyframe rate. Measured with the 4 px motion policy: 24 and 36 keyframes give the same
    accuracy (mean ATE ratio to the EKF 0.91, 0.89) but 36 doubles the keyframe p99 (60-75 -> 82-124 ms)."""
    gravity: float = 9.81
    """|g| [m/s^2]; world NED."""
    gyro_noise_density: float = 1.7e-4
    """[rad/s/sqrt(Hz)]."""
    accel_noise_density: float = 2.9e-3
    """[m/s^2/sqrt(Hz)]."""
    gyro_bias_walk: float = 2e-5
    """[rad/s^2/sqrt(Hz)] (>= 1e-6 keeps iSAM2's Cholesky well posed, dependency notes)."""
    accel_bias_walk: float = 3e-3
    """[m/s^3/sqrt(Hz)]."""
    integration_sigma: float = 1e-5
    """Preintegration integration noise [m/s^2/sqrt(Hz)-ish, GTSAM's integrationCovariance]."""
    pixel_sigma: float = 0.5 / 228.5
    """Feature noise per coordinate in normalised units (sigma_px / fx) [-]."""
    huber_k: float = 1.5
    """Huber threshold in standard deviations."""
    min_parallax_deg: float = 3.0
    """A track is triangulated once two of its observations differ by this much parallax [deg] (1 deg let
    poorly triangulated points in and diverged with 0.5 px noise, measured)."""
    max_reprojection_sigmas: float = 6.0
    """A triangulated point must reproject within this many pixel sigmas in every observation."""
    gate_sigmas: float = 6.0
    """Innovation gate: an observation of a landmark whose predicted reprojection misses it by more than this
    many pixel sigmas is dropped and its track ignored from then on (KLT tracks that slip off their point at
    the end of their life otherwise pull the landmark and the poses)."""
    ungated_after_imu_gap_s: float = 0.05
    """A keyframe whose preintegration held one IMU sample over more than this [s] (an IMU dropout bridged)
    is not gated: a 0.3 s dropout in a 22 deg/s turn predicts the attitude 0.8 deg off, beyond the landmark
    camera's 3 px gate, and the gate then refused every track for good (the failsafe landed)."""
    imu_gap_noise_inflation: float = 100.0
    """Over such a gap the preintegration's white noise densities are this many times the sensor's [-] (a held
    sample in a 22 deg/s turn is 0.1 rad/s and 0.5 m/s^2 off: taken as a measurement, it bent the IMU chain
    and the estimate left the tracks within 0.5 s)."""
    min_depth: float = 0.15
    """Nearest accepted landmark depth [m]."""
    max_depth: float = 20.0
    """Farthest accepted landmark depth [m]."""
    max_landmarks_per_frame: int = 50
    """New landmarks are triangulated only while the frame has fewer landmark observations than this (older
    tracks first): the lever on the update and covariance cost."""
    landmark_map: bool = False
    """Keep landmarks that leave the window in a map and re-identify returning points against it
    (estimator/smoother_map.py; needs descriptors in the frames, else it is idle). Off by default, measured:
    on the landmark camera it bounds the slow figure-8's drift (0.5 m/s: 19/14/17 -> 8/7/16 mm) but the map
    priors ignore their correlation with the poses and the covariance turns overconfident (10-seed position
    NEES 2.9 without, 15 with); with the rendered camera ORB re-identifies few returning points (views of one
    point differ by ~100 of 256 bits) and it gains little (0.9 m/s: 14/15/7 -> 10/14/5 mm, 0.5 m/s: none)."""
    persistent_landmarks: int = 40
    """Most landmarks kept as variables beyond the pose window (estimator/smoother_persistent.py): a landmark
    the window would drop that was seen in ``map_min_keyframes`` keyframes, with a position sigma under
    ``map_max_sigma`` and an appearance descriptor, stays in the smoother, and new tracks are re-identified
    against the free ones (``reid_*``), adding factors on the same key. 0: off. Measured (landmark camera,
    default sensors, open-loop recordings of the six paper experiments, seed 0, ATE mm 0 -> 40 -> 80): step
    6.7 / 6.6 / 6.3, figure-8 0.5 m/s 28.1 / 13.7 / 14.6, 0.9 m/s 12.2 / 6.6 / 6.7, 1.8 m/s 10.5 / 7.8 / 7.4,
    2.3 m/s 16.7 / 10.1 / 9.5, ces 6.6 / 6.2 / 6.3 (seed 1 with 40: 4.5, 6.3, 4.3, 5.5, 8.1, 8.0); keyframe
    CPU about the same as without at 40 (the covariance by re-elimination), more at 80."""
    reid_radius: float = 10.0 / 228.5
    """Re-identification search radius around a map point's predicted projection (normalised units) [-]."""
    reid_max_hamming: int = 64
    """Largest descriptor Hamming distance (of 256 bits) of a re-identification."""
    reid_ratio: float = 0.8
    """The best candidate's distance must be below this times the second best's."""
    map_min_keyframes: int = 3
    """A landmark enters the map only if it was observed in at least this many keyframes."""
    map_max_sigma: float = 0.05
    """... and its largest position standard deviation is below this [m]."""
    map_min_sigma: float = 0.003
    """Floor on a map point's position standard deviation per axis [m] (repeated returns cannot shrink it to
    nothing: the map ignores its correlations with the poses)."""
    map_prior_inflation: float = 4.0
    """A re-identified landmark's prior is the map point's covariance times this (the map drops the point's
    correlations with the poses it came from, so the prior would be overconfident as it stands)."""
    map_refresh: bool = False
    """When a re-identified landmark leaves the window again, move its map point to the new estimate (else the
    map point keeps the position it was first made with, which bounds the drift best)."""
    map_search: bool = True
    """With images and a camera (``Smoother(camera=...)``, ``add_frame(frame, image)``): keep well-observed
    landmarks that leave the window in the map with a reference patch, and search for them in every keyframe
    image at their predicted projection (estimator/map_search.py), independently of ``landmark_map``'s
    descriptors. Rendered views of one point differ too much for ORB (median 80 of 256 bits) but the warped
    patch finds them to ~0.2 px."""
    map_search_max: int = 40
    """Most map points searched per keyframe (those held by a search track first, then nearest the image
    centre) [-]."""
    map_max_points: int = 5000
    """Most map points; the one that left longest ago makes room."""
    max_imu_extrapolation_s: float = 0.05
    """A frame may be this far ahead of the newest IMU sample (the last sample is held) [s]."""
    T_bc: np.ndarray = field(default_factory=_default_T_bc)
    """Camera pose in the body (4, 4): optical frame looking along b1, 5 cm ahead. With ``estimate_extrinsic``
    the initial guess and the prior's mean."""
    estimate_extrinsic: bool = False
    """Estimate T_bc jointly (one Pose3 variable, never marginalised; estimator/smoother_calib.py), with a prior
    of ``extrinsic_prior_rotation`` / ``extrinsic_prior_translation`` at ``T_bc``. Off: T_bc is held fixed.
    Measured (landmark camera, default sensors): worth it when T_bc is off by more than the motion resolves. At
    1.8 m/s (20 deg tilts) a 1 deg / 10 mm error comes to 0.05 deg / 13 mm (norm of the per-axis position RMSE
    17 mm against 40 mm when the wrong T_bc is trusted; the translation stays off as it absorbs the IMU's
    unmodelled 0.5 % scale and misalignment) and with the true T_bc it costs little (17.0 against 16.7 mm). At 0.9 m/s (tilts of
    a few degrees, no yaw) T_bc is barely observed: from the truth it wanders 0.25 deg / 8 mm and the RMSE
    doubles (15/13/11 against 8/7/11 mm, position NEES 4.9 against 2.7)."""
    extrinsic_prior_rotation: float = 0.02
    """Prior sigma of T_bc's rotation per axis [rad] (about 1.1 deg: a CAD-drawn phone mount)."""
    extrinsic_prior_translation: float = 0.02
    """Prior sigma of T_bc's translation per axis [m] (camera frame)."""
    estimate_time_offset: bool = False
    """Estimate the camera time offset t_d [s] (t_imu = t_camera + t_d: a frame stamped t was exposed at IMU time
    t + t_d) with a prior N(0, ``time_offset_prior``^2). Off: t_d = 0. Measured (0.9 m/s, default sensors):
    frames stamped 8 ms early come back as 8.9 +- 1.6 ms (RMSE 14 against 20 mm); with no offset it costs no
    accuracy; the update costs about 4 ms more median and the covariance spikes (p99 98 against 40 ms)."""
    time_offset_prior: float = 0.005
    """Prior sigma of t_d [s]."""
    prior: PriorSigmas = PriorSigmas()
    """Sigmas of the initial prior (used by :meth:`Smoother.initialize` when none are given)."""
    reset_prior: PriorSigmas = PriorSigmas(rotation=5e-3, position=1e-2, velocity=5e-2, accel_bias=0.05,
                                           gyro_bias=5e-3)
    """Sigmas of the prior placed on the last good state when a guarded update resets the smoother."""
    relinearize_threshold: float = 0.01
    """iSAM2 relinearisation threshold. 0.05 and 0.1 cost the same per keyframe (the dense elimination, not the
    relinearisation, is the cost) and are no more accurate: mean ATE ratio to the EKF 1.27 / 1.26 against 1.17
    (benchmarks/bench_smoother_keyframes.py, six experiments, seeds 0-1)."""
    covariance: bool = True
    """Compute the 9x9 marginal covariance of each keyframe estimate."""
    covariance_every_s: float = 0.0
    """With ``covariance``: compute it only at keyframes at least this long after the last one that has it [s]
    (the others carry cov None); 0: at every keyframe. The marginal (jointMarginalCovariance of X, V) costs more
    than the iSAM2 update: 30 against 20 ms median per keyframe at 0.9 m/s, and the marginal of X alone costs
    the same (the fixed-lag smoother's ordering does not put the newest keys at the root), so spacing the
    covariances is what makes a higher keyframe rate affordable (0.15 s: 0.20-0.30 CPU s per flight s with a
    4 px motion policy)."""
    record_graph: bool = False
    """Keep every factor and initial value ever added (``Smoother.recorded``) and the newest estimate of every
    key, for the batch reference (estimator/batch.py) on the identical graph. Memory grows with the run."""
