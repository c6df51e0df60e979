"""report.html from a synthetic run folder laid out as the flight runner writes it."""
from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np
import pytest

from control import so3
from evaluation.flight_metrics import estimation_metrics, step_metrics, tracking_metrics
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


def make_run(tmp_path: Path, estimator: str = "truth") -> Path:
    d = tmp_path / f"run_{estimator}"
    d.mkdir()
    est = estimator != "truth"
    f = synthetic_flight(with_estimate=est)
    np.savez(d / "flight.npz", **f)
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
    if est:
        ctl = PoseTrajectory(f["t"], f["p_est"], f["q_est"], f["v_est"])
        vio = ctl.select(slice(0, None, 7))
        write_tum(d / "estimate_control.tum", ctl)
        write_tum(d / "estimate_vio.tum", vio)
        metrics["estimation"] = {"vio": estimation_metrics(gt, vio), "control": estimation_metrics(gt, ctl)}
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
    assert f"{m['estimation']['control']['psi_rmse']:.4e}" in page
    assert len(images(page)) == 4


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
    assert "rise [s]" in s and "est vio" in s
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
