"""The paper's EKF visual-inertial odometry (Sec. IV-A) as a baseline backend: MSCKF clones plus SLAM features.

Modules: options (EkfOptions, InitialSigmas, EkfError), state (error-state layout and covariance operations),
propagation (IMU, eqs. 6-10), update (camera model eq. 11, triangulation, MSCKF, gating, stacked update), slam
(anchored inverse-depth features), camera (pixel noise through the undistortion), filter (EkfVio).
"""
from estimator.ekf.filter import EkfVio
from estimator.ekf.options import EkfError, EkfOptions, InitialSigmas

__all__ = ["EkfVio", "EkfOptions", "EkfError", "InitialSigmas"]
