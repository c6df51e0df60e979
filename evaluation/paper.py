"""The paper's Tables I-III (Loianno et al., IROS 2015) as typed data, read from the package's
``paper_tables.json`` via importlib.resources.

Rows are the Cartesian components x, y, z (the paper's Vicon frame; compare magnitudes, not signs).
Position and velocity errors are in m and m/s; the orientation error is Psi = 0.5 tr(I - R_d^T R),
dimensionless (the paper labels it radians).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from typing import Any

AXES = ("x", "y", "z")


class PaperDataError(ValueError):
    """A requested table entry does not exist (e.g. a speed the paper did not fly)."""


@dataclass(frozen=True)
class PositionVelocityRow:
    """One row (one axis) of Table I or II."""

    rmse_vio_m: float
    rmse_ukf_m: float
    rmse_velocity_mps: float
    std_vio_m: float
    std_ukf_m: float
    std_velocity_mps: float


@dataclass(frozen=True)
class PositionVelocityTable:
    """Table I (step) or one speed block of Table II (figure-8): rows x, y, z."""

    title: str
    rows: dict[str, PositionVelocityRow]


@dataclass(frozen=True)
class OrientationRow:
    """One row (one maximum speed) of Table III: Psi RMSE and STD of the VIO and UKF estimates."""

    max_speed_mps: float
    rmse_vio: float
    rmse_ukf: float
    std_vio: float
    std_ukf: float


@lru_cache(maxsize=1)
def raw() -> dict[str, Any]:
    """The whole JSON document (cached; do not mutate)."""
    text = resources.files("evaluation").joinpath("paper_tables.json").read_text(encoding="utf-8")
    return json.loads(text)


def _pv_table(title: str, block: dict[str, list[float]]) -> PositionVelocityTable:
    return PositionVelocityTable(title, {a: PositionVelocityRow(*map(float, block[a])) for a in AXES})


def _speed_key(block: dict[str, Any], speed_mps: float) -> str:
    for k in block:
        if abs(float(k) - float(speed_mps)) < 1e-6:
            return k
    raise PaperDataError(f"the paper has no figure-8 run at {speed_mps} m/s; it flew {figure8_speeds()}")


def table_i() -> PositionVelocityTable:
    """Table I: step response, RMSE and STD of the VIO and UKF estimates against Vicon."""
    return _pv_table("Table I: step response", raw()["table_I_step_response"])


def figure8_speeds() -> list[float]:
    """The maximum speed norms [m/s] of the paper's figure-8 runs."""
    return sorted(float(k) for k in raw()["table_II_figure8_by_max_speed_mps"])


def table_ii(speed_mps: float) -> PositionVelocityTable:
    """Table II block for a maximum speed norm [m/s] (0.5, 0.9, 1.8 or 2.3)."""
    block = raw()["table_II_figure8_by_max_speed_mps"]
    return _pv_table(f"Table II: figure-8 at {speed_mps:g} m/s", block[_speed_key(block, speed_mps)])


def table_iii() -> list[OrientationRow]:
    """Table III: orientation error Psi, one row per maximum speed, increasing."""
    block = raw()["table_III_orientation_by_max_speed_mps"]
    return sorted((OrientationRow(float(k), *map(float, v)) for k, v in block.items()),
                  key=lambda r: r.max_speed_mps)


def table_iii_row(speed_mps: float) -> OrientationRow:
    """The Table III row for one maximum speed norm [m/s]."""
    block = raw()["table_III_orientation_by_max_speed_mps"]
    k = _speed_key(block, speed_mps)
    return OrientationRow(float(k), *map(float, block[k]))


def table_for(experiment: str, speed_mps: float | None) -> PositionVelocityTable | None:
    """The paper's position/velocity table matching a run, or None: Table I for ``step``, Table II at
    ``speed_mps`` for ``figure8`` (None if the paper did not fly that speed), None otherwise."""
    if experiment == "step":
        return table_i()
    if experiment == "figure8" and speed_mps is not None:
        try:
            return table_ii(float(speed_mps))
        except PaperDataError:
            return None
    return None


def facts() -> dict[str, Any]:
    """Other numbers from the paper (mass, rates, volumes, experiment timings)."""
    return raw()["facts"]
