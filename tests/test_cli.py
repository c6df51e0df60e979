"""The CLI's bad input: a clear message, a non-zero exit, and no half-written run folder."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from phonepilot import cli


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "phonepilot", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


@pytest.mark.parametrize("args, words", [
    (["--experiment", "loop"], "invalid choice"),
    (["--speed", "0"], "speed must be in (0, 3]"),
    (["--speed", "-1"], "speed must be in (0, 3]"),
    (["--speed", "3.5"], "speed must be in (0, 3]"),
    (["--speed", "nan"], "speed must be in (0, 3]"),
    (["--speed", "fast"], "speed must be a number"),
    (["--camera", "lidar"], "invalid choice"),
])
def test_bad_options_exit_nonzero_with_a_message_and_write_nothing(tmp_path, args, words):
    out = tmp_path / "run"
    r = run_cli("fly", *args, "--out", str(out))
    assert r.returncode != 0
    assert words in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_unwritable_out_folder(tmp_path):
    # /proc refuses new folders even to root, where a chmod-ed folder would not
    r = run_cli("fly", "--estimator", "truth", "--camera", "landmarks", "--out", "/proc/phonepilot-test/run")
    assert r.returncode == 2 and "cannot write the output folder" in r.stderr and "Traceback" not in r.stderr


def test_out_folder_under_a_file_is_refused(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    r = run_cli("fly", "--estimator", "truth", "--camera", "landmarks", "--out", str(f / "run"))
    assert r.returncode == 2 and "cannot write the output folder" in r.stderr


def test_existing_out_folder_is_not_overwritten(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    r = run_cli("fly", "--estimator", "truth", "--camera", "landmarks", "--out", str(out))
    assert r.returncode == 2 and "already exists" in r.stderr
    assert (out / "keep.txt").read_text() == "mine"


@pytest.mark.parametrize("bad, words", [
    ({"physics_hz": 200}, "multiple of the autopilot"),
    ({"physics_hz": 1200}, "multiple of the autopilot"),
    ({"physics_hz": "1000"}, "physics_hz must be a positive integer"),
    ({"linear_drag": 5}, "linear_drag must be three"),
    ({"linear_drag": [0.1, -1, 0]}, "linear_drag must be three"),
    ({"motor_lag": "no"}, "motor_lag must be true or false"),
    ({"seed": True}, "seed must be a non-negative integer"),
    ({"speed": "2"}, "speed must be in"),
])
def test_bad_config_values_are_refused_before_flying(tmp_path, bad, words):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"experiment": "figure8", **bad}))
    r = run_cli("fly", "--config", str(cfg), "--out", str(tmp_path / "sub" / "run"))
    assert r.returncode == 2 and words in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.json"]  # not even the parent folder


def test_bad_config_file_is_named(tmp_path):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"experiment": "figure8", "sped": 1.0}))
    r = run_cli("fly", "--config", str(cfg), "--out", str(tmp_path / "run"))
    assert r.returncode == 2 and "unknown option(s) ['sped']" in r.stderr
    cfg.write_text("{not json")
    r = run_cli("fly", "--config", str(cfg), "--out", str(tmp_path / "run"))
    assert r.returncode == 2 and "not valid JSON" in r.stderr
    assert not (tmp_path / "run").exists()


def test_failure_while_writing_leaves_no_run_folder(tmp_path, monkeypatch):
    import phonepilot.fly as fly

    def boom(run_dir):
        raise OSError("disk full (simulated)")
    monkeypatch.setattr(fly, "write_report", boom)
    monkeypatch.setattr(fly, "run_flight", _tiny_flight)
    out = tmp_path / "run"
    code = cli.main(["fly", "--estimator", "truth", "--camera", "landmarks", "--out", str(out), "--quiet"])
    assert code == 2
    assert list(tmp_path.iterdir()) == []


def _tiny_flight(config, progress=None, recorder=None, record_graph=True):
    from phonepilot.experiments import build_mission
    from phonepilot.runner import LockstepFlight
    from sim.world import build_room
    mission = build_mission(config)
    f = LockstepFlight(mission, 0, room_builder=lambda c, s: build_room(c, "grasp_lab", s))
    try:
        return mission, f.run(duration=1.0), [], f.room, __import__("sim.camera").camera.CameraModel()
    finally:
        f.close()


def test_fly_then_report_end_to_end(tmp_path):
    """A whole figure-8 at 2.3 m/s through the CLI; the run folder is complete, report rebuilds it, and its
    config.json flies the same run again."""
    out = tmp_path / "run"
    r = run_cli("fly", "--speed", "2.3", "--estimator", "truth", "--camera", "landmarks", "--seed", "7", "--out", str(out),
                "--rerun", str(out / "flight.rrd"))
    assert r.returncode == 0, r.stderr
    for name in ("config.json", "metrics.json", "groundtruth.tum", "setpoint.tum", "flight.npz", "report.html",
                 "flight.rrd"):
        assert (out / name).is_file(), name
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "complete" and m["seed"] == 7 and m["speed"] == 2.3
    assert "estimation" not in m and "timing" not in m  # a truth run: nothing estimated
    assert not (out / "estimate_vio.tum").exists() and not (out / "estimate_control.tum").exists()
    assert "pos RMSE" in r.stdout
    assert (out / "flight.rrd").stat().st_size > 1000
    assert oct((out / "metrics.json").stat().st_mode & 0o777) != "0o600"
    (out / "report.html").unlink()
    r2 = run_cli("report", str(out))
    assert r2.returncode == 0 and (out / "report.html").stat().st_size > 10000
    # the written configuration reproduces the run, number for number
    r3 = run_cli("fly", "--config", str(out / "config.json"), "--out", str(tmp_path / "again"), "--quiet")
    assert r3.returncode == 0, r3.stderr
    m2 = json.loads((tmp_path / "again" / "metrics.json").read_text())
    assert m2["tracking"] == m["tracking"] and m2["seed"] == 7
    assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]


@pytest.mark.parametrize("rerun, words", [("run/config.json", "wants a .rrd"), ("run", "wants a .rrd"),
                                          ("run/../run/metrics.rrd/..", "wants a .rrd")])
def test_rerun_paths_that_would_clobber_the_run_are_refused_before_flying(tmp_path, rerun, words):
    r = run_cli("fly", "--estimator", "truth", "--camera", "landmarks", "--out", str(tmp_path / "run"), "--rerun", str(tmp_path / rerun))
    assert r.returncode == 2 and words in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_rerun_into_a_new_folder_beside_the_run(tmp_path, monkeypatch):
    import phonepilot.fly as fly
    monkeypatch.setattr(fly, "run_flight", _tiny_flight)
    out, rrd = tmp_path / "run", tmp_path / "recordings" / "new" / "flight.rrd"
    code = cli.main(["fly", "--estimator", "truth", "--camera", "landmarks", "--out", str(out), "--rerun", str(rrd), "--quiet"])
    assert code == 3  # the tiny flight is incomplete, but both outputs are written
    assert (out / "metrics.json").is_file() and rrd.stat().st_size > 100


def test_export_dataset_needs_the_rendered_camera(tmp_path):
    r = run_cli("fly", "--estimator", "truth", "--camera", "landmarks", "--out", str(tmp_path / "run"),
                "--export-dataset", str(tmp_path / "ds"))
    assert r.returncode == 2 and "needs the rendered camera" in r.stderr
    assert list(tmp_path.iterdir()) == []
