"""One seed per run, one independent generator per sensor (by name, so adding a sensor moves no other)."""
from __future__ import annotations

import zlib

import numpy as np


def sensor_rng(seed: int, name: str) -> np.random.Generator:
    """The generator of sensor ``name`` in the run with ``seed``: stable across versions and sensor sets."""
    return np.random.default_rng([int(seed), zlib.crc32(name.encode())])
