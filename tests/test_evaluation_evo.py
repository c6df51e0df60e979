"""Cross-check: our ATE (SE(3), Sim(3), origin alignment) and RPE equal evo's on the same TUM files.

evo is a test dependency (the ``test`` extra); it is imported here only.
"""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core import sync as evo_sync
from evo.tools import file_interface

from control import so3
from evaluation.metrics import ate, rpe
from evaluation.trajectory import PoseTrajectory, associate_trajectories, read_tum, rots_to_quats, write_tum

TOL = 1e-9


def make_files(tmp_path: Path, seed: int) -> tuple[Path, Path]:
    """A 200 Hz ground truth and a jittered, drifting, noisy 30 Hz estimate in another frame."""
    rng = np.random.default_rng(seed)
    t_gt = 100.0 + np.arange(0.0, 12.0, 0.005)
    w = 2 * np.pi / 6.0
    p_gt = np.c_[1.5 * np.sin(w * t_gt), 0.8 * np.sin(2 * w * t_gt), -1.0 - 0.3 * np.sin(0.5 * w * t_gt)]
    R_gt = [so3.from_euler_zyx(0.2 * np.sin(w * s), 0.15 * np.cos(w * s), 0.5 * s) for s in t_gt]
    gt = PoseTrajectory(t_gt, p_gt, rots_to_quats(np.array(R_gt)))

    # Estimate: every ~1/30 s with time jitter well inside 5 ms, drifting and noisy, in a rotated frame.
    idx = np.arange(3, len(t_gt) - 3, 7)[:-2]
    t_est = t_gt[idx] + rng.uniform(-0.002, 0.002, len(idx))
    R_off = so3.exp(rng.normal(scale=0.5, size=3))
    t_off = rng.normal(scale=2.0, size=3)
    p_est, R_est = [], []
    for k, i in enumerate(idx):
        dR = so3.exp(rng.normal(scale=0.01, size=3) + np.array([0.0, 0.0, 1e-3 * k]))
        p_est.append(R_off @ (p_gt[i] + rng.normal(scale=0.02, size=3) + 1e-3 * k) + t_off)
        R_est.append(R_off @ R_gt[i] @ dR)
    est = PoseTrajectory(t_est, np.array(p_est), rots_to_quats(np.array(R_est)))
    return write_tum(tmp_path / "groundtruth.tum", gt), write_tum(tmp_path / "estimate.tum", est)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ate_and_rpe_match_evo(tmp_path: Path, seed: int) -> None:
    f_gt, f_est = make_files(tmp_path, seed)

    # evo
    e_ref, e_est = evo_sync.associate_trajectories(file_interface.read_tum_trajectory_file(str(f_gt)),
                                                   file_interface.read_tum_trajectory_file(str(f_est)),
                                                   max_diff=0.01)
    # ours
    ref, est = associate_trajectories(read_tum(f_gt), read_tum(f_est), max_dt=0.01)
    assert len(ref) == e_ref.num_poses == len(est) == e_est.num_poses > 300
    np.testing.assert_array_equal(ref.t, e_ref.timestamps)
    np.testing.assert_array_equal(est.t, e_est.timestamps)

    def evo_ape(align: str) -> float:
        r, e = copy.deepcopy(e_ref), copy.deepcopy(e_est)
        if align == "se3":
            e.align(r, correct_scale=False)
        elif align == "sim3":
            e.align(r, correct_scale=True)
        else:
            e.align_origin(r)
        m = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
        m.process_data((r, e))
        return m.get_all_statistics()

    for mode in ("se3", "sim3", "origin"):
        theirs = evo_ape(mode)
        ours = ate(ref, est, mode).stats  # type: ignore[arg-type]
        assert theirs["rmse"] > 1e-3  # a real, non-trivial error
        for key in ("rmse", "mean", "median", "std", "max", "min"):
            assert getattr(ours, key) == pytest.approx(theirs[key], abs=TOL), (mode, key)

    for delta, all_pairs in ((1, False), (5, False), (10, True)):
        for rel, ours_of in ((evo_metrics.PoseRelation.translation_part, lambda r: r.translation_stats),
                             (evo_metrics.PoseRelation.rotation_angle_deg, lambda r: r.rotation_stats_deg)):
            m = evo_metrics.RPE(rel, delta=delta, delta_unit=evo_metrics.Unit.frames, all_pairs=all_pairs)
            m.process_data((copy.deepcopy(e_ref), copy.deepcopy(e_est)))
            theirs = m.get_all_statistics()
            ours = ours_of(rpe(ref, est, delta=delta, all_pairs=all_pairs))
            assert ours.n == len(m.error)
            for key in ("rmse", "mean", "median", "std", "max", "min"):
                assert getattr(ours, key) == pytest.approx(theirs[key], abs=TOL), (delta, rel, key)
