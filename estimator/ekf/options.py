"""Options of the EKF VIO baseline (estimator/ekf/filter.py): IMU noise, camera noise, window, features, gates.

The IMU defaults equal estimator/smoother_options.py's (the phone of DESIGN.md), so that the two backends are
compared on the same noise model.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


class EkfError(ValueError):
    """An input or option the EKF refuses (out of order, duplicated, non-finite, malformed); its state is
    unchanged."""


@dataclass(frozen=True)
class InitialSigmas:
    """Standard deviations of the initial state. Rotation, position and velocity are per axis in the body frame,
    as ``NavEstimate.cov`` (GTSAM's NavState convention); :meth:`EkfVio.initialize` converts them."""

    rotation: float = 1e-3
    """[rad] (body frame)."""
    position: float = 1e-3
    """[m] (body frame)."""
    velocity: float = 1e-2
    """[m/s] (body frame)."""
    gravity: float = 1e-2
    """Per axis of the gravity vector g_w [m/s^2]. Its direction is the world's tilt, unobservable beyond this
    prior: 0.01 m/s^2 leaves the world level to 1 mrad."""
    accel_bias: float = 0.1
    """[m/s^2] (the phone IMU's turn-on bias is 0.05)."""
    accel_bias_along_gravity: float | None = None
    """The accelerometer bias' sigma along the initial gravity direction, R_wb^T e3 [m/s^2] (None:
    ``accel_bias``): a static start measures that component (the reading's magnitude over g), not the two
    across it (a tilt)."""
    gyro_bias: float = 1e-2
    """[rad/s] (turn-on bias 5e-3)."""
    extrinsic_rotation: float = 0.02
    """T_bc rotation per axis [rad], with ``estimate_extrinsic``."""
    extrinsic_translation: float = 0.02
    """T_bc translation per axis [m] (body frame), with ``estimate_extrinsic``."""
    intrinsics: float = 5e-3
    """Each entry of the inverse scale/misalignment matrices D_g, D_a [-], with ``estimate_imu_intrinsics``."""


@dataclass(frozen=True)
class EkfOptions:
    """Options of :class:`estimator.ekf.EkfVio` (defaults: the phone of DESIGN.md, 320 x 240 camera with
    fx = 228.5 px, the landmark camera's 0.5 px noise)."""

    gravity: float = 9.81
    """|g| [m/s^2] of the initial gravity estimate g_w = gravity e3 (world NED)."""
    gyro_noise_density: float = 1.7e-4
    """[rad/s/sqrt(Hz)] (as SmootherOptions)."""
    accel_noise_density: float = 2.9e-3
    """[m/s^2/sqrt(Hz)] (as SmootherOptions)."""
    gyro_bias_walk: float = 2e-5
    """[rad/s^2/sqrt(Hz)] (as SmootherOptions)."""
    accel_bias_walk: float = 3e-3
    """[m/s^3/sqrt(Hz)] (as SmootherOptions)."""
    gravity_walk: float = 0.0
    """Random walk of the gravity vector [m/s^2/sqrt(Hz)] (paper eq. 6, n_gamma). 0: gravity is constant and
    only its prior and the data move it (a walk would let the world's tilt drift, which nothing observes)."""
    pixel_sigma: float = 0.5 / 228.5
    """Feature noise per coordinate in normalised units (sigma_px / fx) [-]; with the camera intrinsics given
    to :class:`EkfVio` it is the pixel noise at the image centre, carried through the undistortion elsewhere."""
    max_clones: int = 20
    """Sliding window: camera-pose clones kept (the newest included) [-]. Measured (landmark camera, 0.9 m/s
    figure-8 from the pad, seeds 0-2): 11-12 clones left 11-20 mm z RMSE and NEES up to 15 after the take-off
    (short windows carry little scale), 20 clones 3-10 mm and NEES 2-5, 30 diverged (SLAM features start only
    from tracks of ``slam_min_obs`` frames and the window's tracks are used once a second)."""
    min_track_obs: int = 3
    """A track needs this many observations in the window for an MSCKF update [-]."""
    max_msckf_features: int = 40
    """Most features in one frame's MSCKF update (the longest tracks first) [-]; the rest are dropped."""
    max_slam: int = 25
    """Most persistent (SLAM) features in the state [-]."""
    slam_min_obs: int = 20
    """A track observed in this many clones (and still tracked) may become a SLAM feature [-]. At most
    ``max_clones``."""
    track_drift_sigma: float = 0.0
    """Random walk of a track's error per camera frame and coordinate, in normalised units (sigma_px / fx) [-]
    (0, with ``track_drift_per_motion`` 0: white pixel noise only, the landmark camera). KLT tracks drift off
    their point. The filter models the drift in both kinds of features: an MSCKF track's (or a new SLAM
    feature's) window of observations gets the random walk's covariance, counted back from its newest
    observation, and a SLAM feature's bearing (alpha, beta) walks by as much per frame. Without it a drifting
    track reads as camera motion, frame after frame."""
    track_drift_per_motion: float = 0.0
    """The drift's part that grows with the track's image motion: variance track_drift_per_motion^2 per unit of
    image path (normalised units) [sqrt of normalised units]. KLT drifts as its patch changes: on the rendered
    camera the drift's variance grows about in proportion to the path, (0.05 px)^2 per pixel, that is
    0.05 / sqrt(fx) = 3.3e-3 here, from 0.014 px per frame for still tracks to 0.14 px for fast ones."""
    slam_max_image_path: float = float("inf")
    """A track may become a SLAM feature only if its path through the image over its window is at most this
    long (normalised units) [-] (inf: any)."""
    slam_per_frame: int = 5
    """Most SLAM features initialised in one frame [-] (spreads the cost)."""
    iekf_iterations: int = 1
    """Most relinearisations of a frame's update (iterated EKF; 1: a plain EKF update) [-]. Measured: at the
    take-off (depth and translation both uncertain) the iterations did not converge in 10 steps and ended
    overconfident (vertical velocity 26 +- 12 mm/s off where one update gave 16 +- 29), so off by default."""
    iekf_tolerance: float = 0.1
    """The iterations stop when the correction changed by less than this fraction of each component's prior
    sigma [-]."""
    chi2_quantile: float = 0.99
    """Chi-square gate: a feature whose normalised innovation exceeds this quantile of chi2(dof) is rejected."""
    gate_pixel_sigma: float | None = None
    """The chi-square gate's pixel noise in normalised units [-] (None: ``pixel_sigma``): the gate takes the
    update's noise model (white and drift) scaled by (gate_pixel_sigma / pixel_sigma)^2. A pixel_sigma inflated
    beyond the tracks' real noise (to down-weight what the noise model leaves out) would otherwise let every
    bad track through."""
    slam_max_rejections: int = 3
    """A SLAM feature that fails the gate this many frames in a row is marginalised [-]."""
    min_depth: float = 0.15
    """Nearest accepted feature depth [m]."""
    max_depth: float = 20.0
    """Farthest accepted feature depth [m]."""
    min_parallax_deg: float = 0.0
    """An MSCKF feature needs this much rotation-compensated parallax in its window [deg] (0: none; the
    triangulation's depth prior then places parallax-free tracks). Measured: 1-2 deg leaves the pad, the
    take-off and the hover to the IMU alone (no update for 1.2 s, 60 mm drift) and the first updates then
    collapse inconsistently (NEES 20-140)."""
    slam_min_parallax_deg: float = 2.0
    """A new SLAM feature needs this much rotation-compensated parallax in its window [deg] (its inverse depth
    must be known well enough to linearise its coupling with the clones' translation). Measured: 0 (SLAM
    features from the pad) diverged at the take-off on two seeds of three; 1 deg was no better than 2."""
    triangulation_depth_prior: float = 3.0
    """Depth [m] of the weak inverse-depth prior of triangulation (where a track without parallax is put)."""
    triangulation_rho_sigma: float = 1.0
    """Sigma of that prior on the inverse depth [1/m] (1: depths from 0.75 m to infinity within one sigma)."""
    max_reprojection_sigmas: float = 5.0
    """A triangulated point must reproject within this many pixel sigmas in every observation."""
    depth_coupling_inflation: float = 1.0
    """An MSCKF feature's pixel noise is inflated to sqrt(sigma^2 + (k s_rho s_base)^2), s_rho its inverse-depth
    sigma [1/m], s_base the sigma of its clones' baseline [m]: the second-order depth x translation term the
    null-space projection neglects. Without it, tracks with little parallax (take-off) are read as if their
    depth were the prior's and bias the scale of the translation [-] (0: off)."""
    triangulation_iterations: int = 5
    """Gauss-Newton iterations of the triangulation [-]."""
    max_imu_extrapolation_s: float = 0.05
    """A frame may be this far ahead of the newest IMU sample (the last sample is held) [s]."""
    estimate_extrinsic: bool = False
    """Estimate T_bc (6 error states: body-frame rotation perturbation, body-frame translation). Off: fixed."""
    estimate_imu_intrinsics: bool = False
    """Estimate the IMU's inverse scale/misalignment matrices D_g = A_g^-1, D_a = A_a^-1 of eqs. 7-10 (18 error
    states, additive per entry) from identity. Off (default): the flight applies its calibration upstream and the
    matrices are held at identity."""
    prior: InitialSigmas = InitialSigmas()
    """Initial sigmas used by :meth:`EkfVio.initialize` when none are given."""

    @classmethod
    def for_images(cls, **changes) -> "EkfOptions":
        """The options for KLT tracks on camera images (estimator/frontend.py; measured on the rendered 320 x 240
        camera), ``changes`` applied on top: see :data:`IMAGE_TRACK_CHANGES`."""
        return replace(cls(), **{**IMAGE_TRACK_CHANGES, **changes})

    def __post_init__(self) -> None:
        pos = ("gyro_noise_density", "accel_noise_density", "gyro_bias_walk", "accel_bias_walk", "pixel_sigma",
               "min_depth", "max_depth", "max_reprojection_sigmas", "max_imu_extrapolation_s", "gravity",
               "triangulation_depth_prior", "triangulation_rho_sigma")
        for name in pos:
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise EkfError(f"EkfOptions.{name} must be a finite number > 0, got {v!r}")
        for name in ("gravity_walk", "track_drift_sigma", "track_drift_per_motion"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise EkfError(f"EkfOptions.{name} must be a finite number >= 0, got {v!r}")
        if self.max_clones < 2 or self.min_track_obs < 2 or self.min_track_obs > self.max_clones:
            raise EkfError(f"need max_clones >= 2 and 2 <= min_track_obs <= max_clones, got {self.max_clones}, "
                           f"{self.min_track_obs}")
        if not 2 <= self.slam_min_obs <= self.max_clones:
            raise EkfError(f"slam_min_obs must be in [2, max_clones], got {self.slam_min_obs}")
        if self.max_slam < 0 or self.max_msckf_features < 0 or self.slam_per_frame < 0:
            raise EkfError("max_slam, max_msckf_features and slam_per_frame must be >= 0")
        if self.gate_pixel_sigma is not None and not (np.isfinite(self.gate_pixel_sigma)
                                                      and self.gate_pixel_sigma > 0):
            raise EkfError(f"EkfOptions.gate_pixel_sigma must be None or a finite number > 0, got "
                           f"{self.gate_pixel_sigma!r}")
        if not 0.5 < self.chi2_quantile < 1.0:
            raise EkfError(f"chi2_quantile must be in (0.5, 1), got {self.chi2_quantile}")
        if self.min_depth >= self.max_depth:
            raise EkfError(f"min_depth {self.min_depth} must be below max_depth {self.max_depth}")


_IMAGE_PIXEL_SIGMA = 2.0 / 228.5
IMAGE_TRACK_CHANGES: dict = {
    "pixel_sigma": _IMAGE_PIXEL_SIGMA,
    "track_drift_sigma": 0.005 / 228.5,
    "track_drift_per_motion": 0.0125 / 228.5 ** 0.5,
    # the default prior's weight against an observation, kept: 1 / m * (2 px / 0.5 px) = 4 / m
    "triangulation_rho_sigma": EkfOptions.triangulation_rho_sigma * _IMAGE_PIXEL_SIGMA / EkfOptions.pixel_sigma,
}
"""What :meth:`EkfOptions.for_images` changes from the landmark camera's defaults, and why. Measured on recorded
rendered-camera figure-8 flights (320 x 240, fx 228.5 px; truth-controlled, phonepilot.vio_data.fly_rendered)
replayed through the EKF as phonepilot's EkfStateSource feeds it (ATE [mm] and position NEES from the take-off):

- ``triangulation_rho_sigma`` 4 / m: the inverse-depth prior's weight against an observation goes as
  (pixel_sigma / triangulation_rho_sigma)^2, so with 2 px tracks the landmark camera's 1 / m pulled 16 times as
  hard and put low-parallax tracks near the prior's 3 m. On the slow figure-8 that read as a scale error: seed 0
  at 0.5 m/s had its trajectory 3 % too large and tilted 3 deg in x-z (a linear fit of the error on the true
  position: diagonal +3.1 / +3.6 / +2.5 %). 4 / m gives the prior the same weight against a 2 px observation as
  1 / m against 0.5 px. Measured (December 2026): with the drift below, 0.5 m/s seed 0 ATE 66 -> 28.6 mm (NEES
  8.0 -> 1.9); against the old options (1 / m and the old drift), 0.9 m/s seed 0 29.4 -> 14.5 mm (NEES 2.3 ->
  1.1); 10 / m gives the same (28.7, 14.4 mm). Closed loop (``phonepilot compare --camera render``, seeds 0-2,
  18 flights): mean ATE 32.5 -> 23.2 mm, position NEES 4.6 -> 2.1; the 0.5 m/s figure-8 stays at 43 / 49 mm in
  x / y, its yaw drifting by up to 3.5 deg over the 100 s flight.
- ``track_drift_sigma`` 0.005 px per frame and ``track_drift_per_motion`` 0.0125 px per sqrt(px) of image path:
  the residual random walk of the front end's anchored tracks (estimator/track_anchor.py: 0.08 px median after
  160 frames, where frame-to-frame KLT drifted 0.43 px; the un-anchored tracks needed 0.02 px and 0.05 px per
  sqrt(px), four times these). Without a drift model the SLAM features, held for hundreds of frames, read a
  drift as motion (NEES 28 at 0.9 m/s before the anchors). With the prior above, no drift model at all gives
  about the same (0.5 / 0.9 m/s seed 0: 28.5 / 14.1 mm); the old, four times larger one alone gave 86 mm at
  0.5 m/s, the smaller one alone 66 mm, the prior alone 59 mm.
- ``pixel_sigma`` 2 px: the white part of the tracks' error, inflated for what the model leaves out (sub-pixel
  interpolation bias, the patch's perspective change). Measured before the anchored tracks: 1 px NEES 3.4-10 at
  about the same ATE; 1.5 px: 1.8-7.1.
"""
