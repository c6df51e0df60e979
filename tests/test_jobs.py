"""The resumable flight runner: finished flights are not flown again, foreign folders are refused, a failing
child is recorded without stopping the others."""
from __future__ import annotations

import json
import stat
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from phonepilot.config import FlightConfig
from phonepilot.jobs import FlightJob, JobError, check_jobs, run_jobs

FAST = FlightConfig(experiment="step", estimator="truth", camera="landmarks", seed=3)


def test_job_names_are_unique_per_config():
    a = FlightJob.of(FAST)
    assert a.name == "step-truth-landmarks-s3"
    assert FlightJob.of(replace(FAST, seed=4)).name != a.name
    f8 = FlightJob.of(replace(FAST, experiment="figure8", speed=1.8))
    assert f8.name == "figure8-1.8-truth-landmarks-s3"
    with pytest.raises(JobError, match="same run folder"):
        check_jobs([a, a], Path("/nonexistent"))


def test_runner_flies_once_then_resumes_without_reflying(tmp_path):
    job = FlightJob.of(FAST)
    (tmp_path / f".{job.name}.partial-abc").mkdir()  # left by a killed flight
    seen = []
    [r] = run_jobs([job], tmp_path, workers=1, progress=lambda r, k, n: seen.append((r.status, k, n)))
    assert r.status == "done", r.error
    assert r.metrics["completed"] and r.metrics["seed"] == 3
    assert not list(tmp_path.glob(".*.partial-*"))
    assert seen == [("done", 1, 1)]
    folder = tmp_path / job.name
    mtime = (folder / "metrics.json").stat().st_mtime_ns
    [again] = run_jobs([job], tmp_path, workers=1)
    assert again.status == "skipped" and again.wall_s == 0.0
    assert (folder / "metrics.json").stat().st_mtime_ns == mtime
    assert again.metrics == json.loads((folder / "metrics.json").read_text())


def test_a_folder_flown_with_another_config_is_refused(tmp_path):
    job = FlightJob.of(FAST)
    d = tmp_path / job.name
    d.mkdir()
    (d / "config.json").write_text(json.dumps(replace(FAST, motor_lag=False).to_dict()))
    with pytest.raises(JobError, match="not flown with this job's configuration"):
        run_jobs([job], tmp_path)


def test_a_failing_child_is_recorded_and_the_others_go_on(tmp_path):
    # a stand-in interpreter: fails for seed 1, writes a minimal finished run folder otherwise
    fake = tmp_path / "fake_python"
    fake.write_text(f"""#!{sys.executable}
import json, sys, pathlib
args = sys.argv[sys.argv.index("fly") + 1:]
cfg = json.loads(pathlib.Path(args[args.index("--config") + 1]).read_text())
if cfg["seed"] == 1:
    print("boom: simulated crash", file=sys.stderr); sys.exit(7)
out = pathlib.Path(args[args.index("--out") + 1]); out.mkdir()
(out / "config.json").write_text(json.dumps(cfg))
(out / "metrics.json").write_text(json.dumps({{"seed": cfg["seed"], "status": "complete"}}))
""")
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    jobs = [FlightJob.of(replace(FAST, seed=s)) for s in (0, 1, 2)]
    root = tmp_path / "out"
    res = run_jobs(jobs, root, workers=2, python=str(fake))
    assert [r.status for r in res] == ["done", "failed", "done"]
    assert "exit 7" in res[1].error and "boom" in res[1].error
    assert not (root / jobs[1].name).exists()
    # a restart retries only the failed one
    res2 = run_jobs(jobs, root, workers=2, python=str(fake))
    assert [r.status for r in res2] == ["skipped", "failed", "skipped"]
