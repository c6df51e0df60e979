"""Test-wide set-up: single-threaded BLAS before anything imports numpy (see phonepilot/__init__.py)."""
import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")
