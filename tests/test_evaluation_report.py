"""report.html from a synthetic run folder laid out as the flight runner writes it."""
from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np
import pytest

from control import so3
from evaluation.flight_metrics import (estimation_metrics, position_covariance_world, step_metrics, timing_metrics,
                                       tracking_metrics)
from evaluation.report import ReportError, format_summary_table, load_run, write_report
from evaluation.trajectory import PoseTrajectory, rots_to_quats, write_tum

PHASES = np.array(["takeoff", "hover", "track", "land"])


def synthetic_flight(seed: int = 0, with_estimate: bool = False) -> dict[str, np.ndarray]:
    """A 200 Hz step experiment: second-order tracking of 1 m steps along z (up), x, y at 3, 13, 23 s."""
    rng = np.random.default_rng(seed)
    dt = 0.005
    t = np.arange(0.0, 30.0, dt)
    p_d = np.tile([0.0, 0.0, -1.0], (len(t), 1))
    for t0, ax, size in ((3.0, 2, -1.0), (13.0, 0, 1.0), (23.0, 1, 1.0)):
        p_d[t >= t0, ax] += size
    p = p_d[0].copy()
    v = np.zeros(3)
    P, V, A = [], [], []
    wn, zeta = 4.0, 0.7
    for k in range(len(t)):
        a = wn**2 * (p_d[k] - p) - 2 * zeta * wn * v
        P.append(p.copy()); V.append(v.copy()); A.append(a)
        v = v + a * dt
        p = p + v * dt
    P, V, A = np.array(P), np.array(V), np.array(A)
    tilt = np.clip(A / 9.81, -0.5, 0.5)
    R = np.array([so3.from_euler_zyx(a[1], -a[0], 0.0) for a in tilt])
    phase = np.select([t < 2.0, t < 3.0, t < 28.0], [0, 1, 2], 3)
    f = {"t": t, "p_w": P, "v_w": V, "q_wxyz": rots_to_quats(R), "p_d": p_d, "v_d": np.zeros_like(P),
         "yaw_d": np.zeros(len(t)), "phase": phase.astype(np.int64), "phase_names": PHASES,
         "thrust": np.full(len(t), 0.75 * 9.81), "tilt_deg": np.degrees(np.arccos(np.clip(R[:, 2, 2], -1, 1)))}
    if with_estimate:
        f["p_est"] = P + rng.normal(scale=0.02, size=P.shape)
        f["v_est"] = V + rng.normal(scale=0.05, size=V.shape)
        f["q_est"] = f["q_wxyz"]
    return f


def vio_keyframes(f: dict[str, np.ndarray], every: int = 33, sigma: float = 0.01) -> dict[str, np.ndarray]:
    """Keyframe rows as fly.py writes them to flight.npz: every ``every``-th sample, position errors of
    ``sigma`` per axis with a covariance (body frame) that says so; the first keyframe has none."""
    rng = np.random.default_rng(5)
    k = np.arange(0, len(f["t"]), every)
    cov = np.tile(np.eye(9) * sigma**2, (len(k), 1, 1))
    cov[0] = np.nan
    return {"vio_t": f["t"][k], "vio_p_w": f["p_w"][k] + rng.normal(scale=sigma, size=(len(k), 3)),
            "vio_v_w": f["v_w"][k] + rng.normal(scale=0.01, size=(len(k), 3)), "vio_q_wxyz": f["q_wxyz"][k],
            "vio_cov": cov}


def make_run(tmp_path: Path, estimator: str = "truth", old_schema: bool = False) -> Path:
    """A run folder; ``old_schema``: as the flights before the VIO block wrote them (estimate_vio.tum only, Psi
    as psi_rmse, no timing, no vio_* arrays)."""
    d = tmp_path / f"run_{estimator}{'_old' if old_schema else ''}"
    d.mkdir()
    est = estimator != "truth"
    f = synthetic_flight(with_estimate=est)
    vio_rows = vio_keyframes(f) if est and not old_schema else {}
    np.savez(d / "flight.npz", **f, **vio_rows)
    gt = PoseTrajectory(f["t"], f["p_w"], f["q_wxyz"], f["v_w"])
    write_tum(d / "groundtruth.tum", gt)
    yaw_q = np.c_[np.cos(f["yaw_d"] / 2), 0 * f["yaw_d"], 0 * f["yaw_d"], np.sin(f["yaw_d"] / 2)]
    write_tum(d / "setpoint.tum", PoseTrajectory(f["t"], f["p_d"], yaw_q))
    mask = f["phase"] == 2
    metrics = {"schema_version": 1, "experiment": "step", "speed": 1.0, "estimator": estimator,
               "camera": "landmarks", "seed": 0, "status": "complete", "completed": True, "crashed": False,
               "sim_duration_s": 30.0, "wall_s": 12.0, "realtime_factor": 2.5,
               "tracking": tracking_metrics(f["t"], f["p_w"], f["v_w"], f["q_wxyz"], f["p_d"], f["v_d"], mask),
               "step": step_metrics(f["t"], f["p_w"], [3.0, 13.0, 23.0], ["z", "x", "y"], [-1.0, 1.0, 1.0],
                                    p_d=f["p_d"])}
    if est and old_schema:
        ctl = PoseTrajectory(f["t"], f["p_est"], f["q_est"], f["v_est"])
        vio = ctl.select(slice(0, None, 7))
        write_tum(d / "estimate_control.tum", ctl)
        write_tum(d / "estimate_vio.tum", vio)
        old = {}
        for name, tr in (("vio", vio), ("control", ctl)):
            e = estimation_metrics(gt, tr)
            old[name] = {k: e[k] for k in ("n_samples", "position_rmse_m", "position_std_m", "velocity_rmse_mps",
                                           "velocity_std_mps")}
            old[name].update(psi_rmse=e["orientation_psi_rmse"], psi_std=e["orientation_psi_std"],
                             angle_rmse_deg=e["orientation_rms_deg"])
        metrics["estimation"] = old
    elif est:
        ctl = PoseTrajectory(f["t"], f["p_est"], f["q_est"], f["v_est"])
        vio = PoseTrajectory(vio_rows["vio_t"], vio_rows["vio_p_w"], vio_rows["vio_q_wxyz"], vio_rows["vio_v_w"])
        write_tum(d / "estimate_control.tum", ctl)
        write_tum(d / "estimate_vio.tum", vio)
        P_w = position_covariance_world(vio.R_wb, vio_rows["vio_cov"])
        metrics["estimation"] = {"vio": estimation_metrics(gt, vio, P_w), "control": estimation_metrics(gt, ctl),
                                 "batch_ate_m": 0.01234, "batch": {"fixed_lag_ate_m": 0.0155}}
        metrics["timing"] = timing_metrics({"frontend_ms": [4.0, 5.0], "backend_keyframe_ms": [12.0, 13.0],
                                            "backend_frame_ms": [3.0, 3.5], "front_us": [20.0, 30.0]})
    (d / "metrics.json").write_text(json.dumps(metrics))
    (d / "config.json").write_text(json.dumps({"experiment": "step", "speed": 1.0, "estimator": estimator,
                                               "camera": "landmarks", "seed": 0}))
    return d


def images(page: str) -> list[bytes]:
    return [base64.b64decode(m) for m in re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", page)]


def test_report_truth_run_has_tables_images_and_paper_values(tmp_path: Path) -> None:
    d = make_run(tmp_path, "truth")
    out = write_report(d)
    assert out == d / "report.html"
    page = out.read_text()
    imgs = images(page)
    assert len(imgs) == 4 and all(i.startswith(b"\x89PNG\r\n\x1a\n") and len(i) > 5000 for i in imgs)
    assert page.count("<table>") >= 4
    m = json.loads((d / "metrics.json").read_text())
    assert f"{m['tracking']['position_rmse_m']['norm']:.4f}" in page
    assert "0.0171" in page and "0.0598" in page  # Table I, paper's values beside ours
    assert "1.7888e-04" in page  # Table III
    assert "n/a" in page  # no estimator: our estimate columns are n/a
    assert "takeoff" in page or len(imgs) == 4
    assert "src='http" not in page and "<script" not in page  # self-contained
    assert not list(d.glob(".*tmp"))


def test_report_with_estimates_shows_our_numbers(tmp_path: Path) -> None:
    d = make_run(tmp_path, "smoother")
    run = load_run(d)
    assert set(run.estimates) == {"vio", "control"}
    page = write_report(d).read_text()
    m = json.loads((d / "metrics.json").read_text())
    assert f"{m['estimation']['vio']['position_rmse_m']['x']:.4f}" in page
    assert f"{m['estimation']['control']['velocity_rmse_mps']['z']:.4f}" in page
    assert f"{m['estimation']['control']['orientation_psi_rmse']:.4e}" in page
    assert f"{m['estimation']['vio']['orientation_psi_rmse']:.4e}" in page
    assert f"{m['estimation']['vio']['nees_position_mean']:.2f}" in page and "0.0123" in page  # NEES, batch ATE
    assert f"{m['estimation']['vio']['ate_m']:.4f}" in page
    assert "12.50" in page and "Estimator timing" in page  # median per keyframe
    # tracking figures with the estimates, then the estimate errors (position with the VIO 3 sigma band, velocity)
    assert len(images(page)) == 6 and "Position estimate error" in page and "Velocity estimate error" in page
    assert m["estimation"]["vio"]["nees_samples"] == len(run.estimates["vio"]) - 1  # the first has no covariance
    assert run.estimates["vio"].v_w is not None  # read from flight.npz, with velocities


def test_report_reads_an_old_run_folder(tmp_path: Path) -> None:
    """Before the VIO block: Psi as psi_rmse, no timing, the VIO estimate only in estimate_vio.tum."""
    d = make_run(tmp_path, "smoother", old_schema=True)
    page = write_report(d).read_text()
    m = json.loads((d / "metrics.json").read_text())
    assert f"{m['estimation']['vio']['psi_rmse']:.4e}" in page
    assert f"{m['estimation']['control']['position_rmse_m']['y']:.4f}" in page
    assert "Estimator timing" not in page
    assert len(images(page)) == 6  # the VIO (from estimate_vio.tum, no velocities) and the 200 Hz state
    assert "psi RMSE" in format_summary_table(m)


def test_vio_rows_of_a_wrong_length_are_named(tmp_path: Path) -> None:
    d = make_run(tmp_path, "smoother")
    with np.load(d / "flight.npz") as z:
        f = {k: z[k] for k in z.files}
    f["vio_cov"] = f["vio_cov"][:-1]
    np.savez(d / "flight.npz", **f)
    with pytest.raises(ReportError, match="flight.npz: array 'vio_cov' has"):
        load_run(d)


def test_report_errors_name_the_file(tmp_path: Path) -> None:
    d = make_run(tmp_path)
    m = json.loads((d / "metrics.json").read_text())
    m["schema_version"] = 2
    (d / "metrics.json").write_text(json.dumps(m))
    with pytest.raises(ReportError, match="metrics.json.*schema_version"):
        write_report(d)
    (d / "metrics.json").write_text("{not json")
    with pytest.raises(ReportError, match="metrics.json: not valid JSON"):
        write_report(d)
    (d / "metrics.json").unlink()
    with pytest.raises(ReportError, match="metrics.json: missing"):
        write_report(d)


def test_report_without_flight_npz_still_renders(tmp_path: Path) -> None:
    d = make_run(tmp_path)
    (d / "flight.npz").unlink()
    page = write_report(d).read_text()
    assert "flight.npz is missing" in page and not images(page) and "<table>" in page


def test_format_summary_table(tmp_path: Path) -> None:
    d = make_run(tmp_path, "smoother")
    m = json.loads((d / "metrics.json").read_text())
    s = format_summary_table(m)
    assert "step" in s and "complete" in s and "realtime x2.50" in s
    assert f"{m['tracking']['position_rmse_m']['norm']:.4f}" in s
    assert "rise [s]" in s and "est vio" in s and "NEES" in s and "batch ATE" in s and "keyframe 12.5" in s
    lines = s.splitlines()
    assert len(lines) >= 8
    # Tolerates a minimal (e.g. crashed-early) metrics dict.
    s2 = format_summary_table({"schema_version": 1, "status": "crashed at t=1.2 s", "crashed": True})
    assert "crashed at t=1.2 s" in s2 and "n/a" in s2


def test_report_figure8_uses_table_ii_at_the_run_speed(tmp_path: Path) -> None:
    d = make_run(tmp_path)
    m = json.loads((d / "metrics.json").read_text())
    m.update(experiment="figure8", speed=2.3)
    del m["step"]
    (d / "metrics.json").write_text(json.dumps(m))
    (d / "flight.npz").unlink()  # tables only: keeps this test fast
    page = write_report(d).read_text()
    assert "Table II: figure-8 at 2.3 m/s" in page and "0.1183" in page and "0.0716" in page
    assert "Step response" not in page
    m["speed"] = 1.2  # a speed the paper did not fly
    (d / "metrics.json").write_text(json.dumps(m))
    assert "no matching table in the paper" in write_report(d).read_text()
