"""The paper's tables load from package data and match the paper's text."""
from __future__ import annotations

import pytest

from evaluation import paper


def test_table_i_values() -> None:
    t = paper.table_i()
    assert set(t.rows) == {"x", "y", "z"}
    assert t.rows["x"].rmse_vio_m == 0.0171 and t.rows["z"].std_velocity_mps == 0.0355


def test_table_ii_by_speed() -> None:
    assert paper.figure8_speeds() == [0.5, 0.9, 1.8, 2.3]
    assert paper.table_ii(2.3).rows["y"].rmse_velocity_mps == 0.1183
    assert paper.table_ii(0.9).rows["x"].rmse_ukf_m == 0.0333
    with pytest.raises(paper.PaperDataError, match="1.0 m/s"):
        paper.table_ii(1.0)


def test_table_iii_rows_sorted_and_ukf_better() -> None:
    rows = paper.table_iii()
    assert [r.max_speed_mps for r in rows] == [0.5, 0.9, 1.8, 2.3]
    assert all(r.rmse_ukf < r.rmse_vio for r in rows)
    assert paper.table_iii_row(2.3).rmse_vio == 1.2e-3


def test_table_for_experiment() -> None:
    step = paper.table_for("step", None)
    assert step is not None and step.rows["y"].rmse_vio_m == 0.0253
    assert paper.table_for("figure8", 1.8).rows["z"].rmse_vio_m == 0.0278
    assert paper.table_for("figure8", 1.0) is None
    assert paper.table_for("ces", 1.0) is None
    assert paper.facts()["vehicle_mass_kg"] == 0.75
