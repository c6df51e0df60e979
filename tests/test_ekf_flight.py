"""Issue 4: the paper's pipeline (EKF VIO + 200 Hz UKF) flies every experiment of the paper's suite closed loop
on its own estimate (landmark camera, default sensors), as a fair baseline: its position RMSE at or below the
paper's Tables I-II on each row, for the 30 Hz VIO and the 200 Hz state."""
from __future__ import annotations

import pytest

from evaluation import paper
from phonepilot.config import FlightConfig
from phonepilot.fly import compute_metrics, run_flight

SUITE = [("step", 0.9), ("figure8", 0.5), ("figure8", 0.9), ("figure8", 1.8), ("figure8", 2.3), ("ces", 0.9)]


@pytest.mark.parametrize("experiment,speed", SUITE)
def test_ekf_pipeline_flies_the_paper_suite_at_or_below_the_papers_errors(experiment, speed):
    config = FlightConfig(experiment=experiment, speed=speed, estimator="ekf", camera="landmarks", seed=0)
    mission, result, *_ = run_flight(config, record_graph=False)
    m = compute_metrics(config, mission, result)
    assert m["completed"], m["status"]
    est = m["estimation"]
    t0, t1 = mission.phase_window("track")
    assert est["vio"]["n_samples"] >= 0.95 * 30 * (t1 - t0)  # an estimate at every frame of the tracking phase
    assert est["vio"]["nees_position_mean"] is not None
    assert m["timing"]["n"]["front_update_us"] == m["timing"]["n"]["backend_keyframe_ms"]  # each pose fused
    table = paper.table_for(experiment, speed if experiment != "step" else None)
    if table is None:  # CES: no table in the paper; the estimate stays within 3 cm
        assert est["vio"]["ate_m"] <= 0.03
        return
    for a in "xyz":
        assert est["vio"]["position_rmse_m"][a] <= table.rows[a].rmse_vio_m, (a, est["vio"]["position_rmse_m"])
        assert est["control"]["position_rmse_m"][a] <= table.rows[a].rmse_ukf_m, (a, est["control"]["position_rmse_m"])
