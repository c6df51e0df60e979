"""phonepilot's composition root: the CLI, the flight runners, the state sources.

numpy's BLAS runs single-threaded unless the user says otherwise: the estimators' matrices are small (the EKF's
covariance is about 200 x 200), and on a 2-core machine shared with the render processes OpenBLAS's threads made
the EKF's update 8x slower (measured: 72 ms against 9 ms median per frame). It must be set before numpy loads.
"""
import os as _os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_v, "1")
