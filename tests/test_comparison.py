"""The comparison's math (evaluation/comparison.py) and its report files."""
from __future__ import annotations

import json

import numpy as np
import pytest

from control import so3
from evaluation.comparison import above_paper, compare, rpe_translation_rmse, run_entry
from evaluation.comparison_report import write_comparison


def _traj(n=400, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.005
    p = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0)
    q = np.array([so3.rot_to_quat(so3.exp(np.array([0.1 * np.sin(k / 50), 0.05, 0.3 * k / n]))) for k in range(n)])
    return t, p, q


def test_rpe_is_zero_for_a_rigidly_moved_estimate_and_sees_scale():
    t, p, q = _traj()
    assert rpe_translation_rmse(t, p, q, p, q) == pytest.approx(0.0, abs=1e-12)
    assert rpe_translation_rmse(t, p, q, p + [0.3, -0.2, 1.0], q) == pytest.approx(0.0, abs=1e-9)
    # a 10 % scale error: each 1 s relative displacement is off by 10 % of its length (in the body frame)
    got = rpe_translation_rmse(t, p, q, 1.1 * p, q)
    d = 200
    disp = np.linalg.norm(p[d:] - p[:-d], axis=1)
    assert got == pytest.approx(0.1 * np.sqrt(np.mean(disp ** 2)), rel=1e-9)
    assert rpe_translation_rmse(t[:100], p[:100], q[:100], p[:100], q[:100]) is None  # shorter than 1 s


def _metrics(experiment, speed, seed, estimator, ate, completed=True, vio_axes=(0.01, 0.01, 0.01)):
    axes = dict(zip("xyz", vio_axes))
    return {"experiment": experiment, "speed": speed, "seed": seed, "estimator": estimator, "camera": "landmarks",
            "status": "complete" if completed else "crashed: test", "completed": completed,
            "sim_duration_s": 50.0,
            "estimation": {"vio": {"ate_m": ate, "position_rmse_m": axes, "nees_position_mean": 3.0},
                           "control": {"ate_m": ate, "position_rmse_m": axes}},
            "timing": {"total_s": {"frontend_ms": 5.0, "backend_frame_ms": 2.5, "front_us": 0.5}}}


def test_compare_means_ratio_rows_and_failures():
    m = [_metrics("figure8", 0.9, 0, "ekf", 0.030), _metrics("figure8", 0.9, 0, "smoother", 0.012),
         _metrics("figure8", 0.9, 1, "ekf", 0.020), _metrics("figure8", 0.9, 1, "smoother", 0.018),
         _metrics("step", None, 0, "ekf", 0.010), _metrics("step", None, 0, "smoother", 0.011),
         _metrics("step", None, 1, "ekf", 0.5, completed=False), _metrics("step", None, 1, "smoother", 0.009)]
    entries = [run_entry(x) for x in m]
    assert entries[0]["cpu_share"] == {"frontend_ms": 0.1, "backend_frame_ms": 0.05, "front_us": 0.01}
    res = compare(entries, ["ekf", "smoother"])
    rows = {r["label"]: r for r in res["rows"]}
    assert list(rows) == ["figure8 0.9 m/s", "step"]
    assert rows["figure8 0.9 m/s"]["ekf"]["ate_m"] == pytest.approx(0.025)
    assert rows["step"]["ekf"]["completed"] == 1 and rows["step"]["ekf"]["failures"] == [
        {"seed": 1, "status": "crashed: test"}]
    s = res["summary"]
    assert s["paired_flights"] == 3  # the crashed EKF flight pairs with nothing
    assert s["ate_ratio"] == pytest.approx((0.012 + 0.018 + 0.011) / (0.030 + 0.020 + 0.010))
    assert s["rows_candidate_not_better"] == ["step"]
    assert s["ekf"]["failures"] == ["step None seed 1: crashed: test"]
    # the paper's step row has x 1.71 cm (VIO) and 1.56 cm (UKF): 1 cm is below, 2 cm above
    assert not above_paper(rows["step"], "ekf")
    worse = compare([run_entry(_metrics("step", None, 0, "ekf", 0.02, vio_axes=(0.02, 0.01, 0.01))),
                     run_entry(_metrics("step", None, 0, "smoother", 0.01))], ["ekf", "smoother"])
    assert worse["summary"]["rows_baseline_above_paper"] == ["step"]


def test_closed_loop_criterion_pairs_each_vio_flight_with_the_truth_flight_of_its_seed():
    def m(exp, speed, seed, est, ate, tracking):
        d = _metrics(exp, speed, seed, est, ate)
        d["tracking"] = {"position_rmse_m": {"norm": tracking}}
        return run_entry(d)
    entries = [m("figure8", 1.8, 0, "truth", 0.0, 0.030), m("figure8", 1.8, 0, "smoother", 0.040, 0.059),
               m("figure8", 1.8, 1, "truth", 0.0, 0.030), m("figure8", 1.8, 1, "smoother", 0.040, 0.061),
               m("step", None, 0, "smoother", 0.010, 0.020)]  # no truth flight: not judged
    cl = compare(entries, ["truth", "smoother"])["summary"]["closed_loop"]["smoother"]
    assert cl["flights"] == 2 and cl["met"] == 1  # bound 1.2 x 50 mm = 60 mm: 59 meets it, 61 does not
    assert [r["ratio"] for r in cl["runs"]] == pytest.approx([0.059 / 0.050, 0.061 / 0.050])
    assert "closed_loop" not in compare(entries, ["smoother"])["summary"]


def test_report_files_are_written_whole(tmp_path):
    folders = []
    for est, ate in (("ekf", 0.03), ("smoother", 0.01)):
        d = tmp_path / f"figure8-0.9-{est}"
        d.mkdir()
        (d / "metrics.json").write_text(json.dumps(_metrics("figure8", 0.9, 0, est, ate)))
        folders.append(d)
    folders.append(tmp_path / "never-flown")  # a failed job has no folder: left out
    res = write_comparison(tmp_path, folders, ["ekf", "smoother"], {"suite": "quick", "seeds": [0]})
    back = json.loads((tmp_path / "comparison.json").read_text())
    assert back["summary"]["ate_ratio"] == pytest.approx(1 / 3) == res["summary"]["ate_ratio"]
    assert len(back["runs"]) == 2
    page = (tmp_path / "report.html").read_text()
    assert "Tables I-II: position RMSE" in page and page.rstrip().endswith("</html>")
