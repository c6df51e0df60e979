"""Campaigns: reproducible sampling inside the documented ranges, fault templates, the summary's failure
rules and statistics, and the runner's resume after a kill (a fast stand-in interpreter; real flights and the
Ray executor in the slow suite)."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from evaluation.campaign_summary import (FailureCriteria, distribution, flight_outcome, path_checks, summarize,
                                         write_campaign_report)
from phonepilot.campaign import (RandomizationRanges, campaign_flights, flight_rng, load_fault_templates,
                                 sample_faults, sample_flight)
from phonepilot.config import ConfigError, FlightConfig

ROOT = Path(__file__).resolve().parents[1]
RANGES = RandomizationRanges()


# ---- sampling -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("experiment", ["step", "figure8", "ces"])
def test_sampling_is_reproducible_and_inside_the_documented_ranges(experiment):
    seen = []
    for base in (0, 7, 12345):
        for k in range(400):
            a = sample_flight(flight_rng(base, k), experiment)
            assert a == sample_flight(flight_rng(base, k), experiment)  # a pure function of (base, k)
            dx, dy = a["pad_offset"]
            assert abs(dx) <= RANGES.pad_offset_m and abs(dy) <= RANGES.pad_offset_m
            assert abs(a["yaw0_deg"]) <= RANGES.yaw0_deg
            assert 0 <= a["texture_seed"] <= RANGES.texture_seed_max
            assert RANGES.noise_scale[0] <= a["noise_scale"] <= RANGES.noise_scale[1]
            assert RANGES.wind_mps[0] <= a["wind_mps"] <= RANGES.wind_mps[1]
            sr = RANGES.speed_range(experiment)
            if sr is None:
                assert "speed" not in a
            else:
                assert sr[0] <= a["speed"] <= sr[1]
            seen.append(a)
    # the draws cover their ranges (not stuck at a value): near both ends of each
    yaw = np.array([a["yaw0_deg"] for a in seen])
    noise = np.array([a["noise_scale"] for a in seen])
    assert yaw.min() < -0.9 * RANGES.yaw0_deg and yaw.max() > 0.9 * RANGES.yaw0_deg
    assert noise.min() < 0.6 and noise.max() > 1.4
    assert len({a["texture_seed"] for a in seen}) == len(seen)


def test_flights_depend_on_base_seed_and_k_only_and_carry_their_values():
    a = campaign_flights(4, "figure8", base_seed=10, randomize=True)
    b = campaign_flights(7, "figure8", base_seed=10, randomize=True)  # a grown campaign keeps its flights
    assert [f.job for f in a] == [f.job for f in b[:4]]
    assert [f.job.config.seed for f in b] == list(range(10, 17))
    assert len({f.job.name for f in b}) == 7
    for f in b:
        c = f.job.config
        assert c.speed == f.sampled["speed"] and list(c.pad_offset) == f.sampled["pad_offset"]
        assert c.noise_scale == f.sampled["noise_scale"] and c.texture_seed == f.sampled["texture_seed"]
        # the flight's own config file flies it again: the values survive JSON
        assert FlightConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c
    other = campaign_flights(4, "figure8", base_seed=11, randomize=True)
    assert other[0].job.config.speed != b[1].job.config.speed or other[0].sampled != b[1].sampled
    plain = campaign_flights(3, "ces", base_seed=5)
    assert [f.job.config for f in plain] == [FlightConfig(experiment="ces", camera="landmarks", seed=s)
                                             for s in (5, 6, 7)]


def test_bad_campaign_options_are_refused():
    for kw, words in (({"flights": 0}, "--flights"), ({"base_seed": -1}, "--seed"),
                      ({"camera": "lidar"}, "camera"), ({"experiment": "loop"}, "experiment")):
        args = {"flights": 2, "experiment": "ces", **kw}
        with pytest.raises(ConfigError, match=words):
            campaign_flights(**args)
    with pytest.raises(ConfigError, match="speed_ces_mps"):
        campaign_flights(2, "ces", ranges=replace(RANGES, speed_ces_mps=(1.0, 0.5)))


# ---- faults ---------------------------------------------------------------------------------------------


def test_fault_templates_draw_within_their_ranges(tmp_path):
    f = tmp_path / "faults.json"
    f.write_text(json.dumps([
        {"kind": "camera_blackout", "t_start": {"uniform": [12, 30]}, "duration": {"uniform": [0.2, 2.0]},
         "mode": {"choice": ["none", "black"]}},
        {"kind": "imu_spike", "t_start": 20.0, "samples": {"integers": [1, 5]}, "probability": 0.5}]))
    t = load_fault_templates(f)
    spikes = 0
    for k in range(200):
        faults = sample_faults(t, flight_rng(0, k))
        assert faults == sample_faults(t, flight_rng(0, k))
        blackout = faults[0]
        assert 12 <= blackout["t_start"] <= 30 and 0.2 <= blackout["duration"] <= 2.0
        assert blackout["mode"] in ("none", "black") and "probability" not in blackout
        if len(faults) == 2:
            spikes += 1
            assert faults[1]["samples"] in range(1, 6) and isinstance(faults[1]["samples"], int)
    assert 60 < spikes < 140  # probability 0.5
    flights = campaign_flights(20, "ces", fault_templates=t)
    assert all(f.job.config.faults == f.faults for f in flights)


def test_the_worst_preset_draws_one_valid_fault_per_flight():
    flights = campaign_flights(40, "ces", fault_templates=load_fault_templates("worst"))
    kinds = [f.faults[0]["kind"] for f in flights]
    assert all(len(f.faults) == 1 for f in flights)
    assert len(set(kinds)) >= 6  # spread over the kinds
    assert load_fault_templates("none") is None


@pytest.mark.parametrize("text, words", [
    ('{"kind": "camera_blackout"}', "list of fault templates"),
    ('[{"t_start": 1}]', "kind"),
    ('[{"kind": "imu_dropout", "duration": {"uniform": [2, 1]}}]', "lo <= hi"),
    ('[{"kind": "imu_dropout", "duration": {"gauss": [1, 2]}}]', "uniform"),
    ('[{"kind": "imu_dropout", "probability": 2}]', "probability"),
    ("[{", "not valid JSON"),
])
def test_bad_fault_files_are_named(tmp_path, text, words):
    f = tmp_path / "f.json"
    f.write_text(text)
    with pytest.raises(ConfigError, match=words):
        load_fault_templates(f)


def test_a_bad_fault_parameter_names_the_flight(tmp_path):
    f = tmp_path / "f.json"
    f.write_text('[{"kind": "camera_blackout", "t_start": 10, "duration": {"uniform": [1, 60]}}]')
    with pytest.raises(ConfigError, match=r"flight \d+ \(seed \d+\)"):
        campaign_flights(30, "ces", fault_templates=load_fault_templates(f))


# ---- summary --------------------------------------------------------------------------------------------

BOX = (np.array([-1.0, -1.5, -2.0]), np.array([1.0, 1.5, 0.0]))
LANDED = {"geofence_excursion_m": 0.0, "estimate_error_max_m": 0.02, "final_height_m": 0.007,
          "final_speed_mps": 0.2}


def _metrics(rmse, vio=None, **kw):
    m = {"completed": True, "crashed": False, "status": "complete", "failsafe": None,
         "tracking": {"position_rmse_m": {"norm": rmse}}}
    if vio is not None:
        m["estimation"] = {"vio": {"ate_m": vio}, "control": {"ate_m": vio * 1.1}}
    m.update(kw)
    return m


def _rec(name, metrics=None, checks=LANDED, status="done", faults=(), error=None):
    return {"name": name, "k": int(name[1:]), "seed": 100 + int(name[1:]), "job_status": status,
            "error": error, "metrics": metrics, "checks": checks, "faults": list(faults), "sampled": {},
            "rerun": f"phonepilot fly --config c/{name}.json"}


def test_path_checks_measure_the_excursion_the_estimate_error_and_the_landing():
    p = np.array([[0.0, 0.0, -0.04], [0.5, 1.7, -1.0], [0.2, 0.0, -2.3], [0.0, 0.0, -0.05]])
    v = np.zeros((4, 3))
    v[-1] = [0.0, 0.0, 0.3]
    est = p.copy()
    est[1, 0] += 0.4
    c = path_checks(p, v, est, *BOX, ground_z=-0.04)
    assert math.isclose(c["geofence_excursion_m"], 0.3)  # 2.3 m altitude in a 2 m box (y was 0.2 out)
    assert math.isclose(c["estimate_error_max_m"], 0.4)
    assert math.isclose(c["final_height_m"], 0.01) and math.isclose(c["final_speed_mps"], 0.3)
    inside = path_checks(p[[0, 3]], v[[0, 3]], None, *BOX, ground_z=-0.04)
    assert inside["geofence_excursion_m"] == 0.0 and inside["estimate_error_max_m"] == 0.0
    with pytest.raises(ValueError, match="p_w"):
        path_checks(p[:, :2], v, None, *BOX, ground_z=0.0)


def test_failure_rules():
    crit = FailureCriteria()
    assert flight_outcome(_rec("k0", _metrics(0.01)))["ok"]
    crash = flight_outcome(_rec("k1", _metrics(0.01, completed=False, crashed=True,
                                               status="crashed: hit a wall or obstacle at p_w = [1, 2, 3]")))
    assert not crash["ok"] and crash["reasons"] == ["crash: hit a wall or obstacle at p_w = [1, 2, 3]"]
    fence = flight_outcome(_rec("k2", _metrics(0.01), {**LANDED, "geofence_excursion_m": 0.2}))
    assert not fence["ok"] and fence["reasons"][0].startswith("geofence: 0.200 m")
    assert flight_outcome(_rec("k2", _metrics(0.01), {**LANDED, "geofence_excursion_m": 0.2}),
                          replace(crit, geofence_tolerance_m=0.25))["ok"]
    fs = _metrics(0.05, completed=False, status="failsafe: no keyframe", failsafe="no keyframe for 1.6 s")
    recovered = flight_outcome(_rec("k3", fs))
    assert recovered["ok"] and recovered["recovered"] and recovered["failsafe"] == "no keyframe for 1.6 s"
    airborne = flight_outcome(_rec("k4", fs, {**LANDED, "final_height_m": 1.0}))
    assert not airborne["ok"] and airborne["reasons"][0].startswith("divergence: failsafe")
    block = dict(fs, failsafe={"fired": True, "landing": True, "reason": "position uncertainty 0.4 m"})
    assert flight_outcome(_rec("k3", block))["failsafe"] == "position uncertainty 0.4 m"
    quiet = {"fired": False, "landing": False, "reason": None, "actions": [], "landed": True}
    assert flight_outcome(_rec("k3", _metrics(0.01, failsafe=quiet))) == {
        "ok": True, "reasons": [], "failsafe": None, "recovered": False}
    off = flight_outcome(_rec("k5", _metrics(0.01), {**LANDED, "estimate_error_max_m": 0.8}))
    assert not off["ok"] and off["reasons"] == ["divergence: estimate 0.80 m off the truth, no failsafe"]
    job = flight_outcome(_rec("k6", None, None, "failed", error="exit 1: Traceback\nboom"))
    assert job == {"ok": False, "reasons": ["job: exit 1: Traceback"], "failsafe": None, "recovered": False}
    incomplete = flight_outcome(_rec("k8", _metrics(0.01, completed=False, status="incomplete")))
    assert incomplete["reasons"] == ["incomplete: incomplete"]
    hovering = flight_outcome(_rec("k9", _metrics(0.01), {**LANDED, "final_height_m": 0.5}))
    assert hovering["reasons"][0].startswith("landing:")
    assert flight_outcome(_rec("k7", status="pending", checks=None))["ok"] is None


def test_summary_counts_failures_distributions_and_faults(tmp_path):
    recs = [_rec(f"k{i}", _metrics(i * 1e-3, vio=i * 1e-4), faults=["camera_blackout"] if i % 2 else [])
            for i in range(1, 11)]
    recs[2]["metrics"].update(crashed=True, completed=False, status="crashed: fell through the floor")
    recs[3]["checks"] = {**LANDED, "geofence_excursion_m": 0.1}  # a camera_blackout flight
    recs[4]["metrics"].update(completed=False, failsafe="estimated speed 9 m/s", status="failsafe: ...")
    recs.append(_rec("k11", None, None, "failed", error="exit 9: killed"))
    recs.append(_rec("k12", None, None, "pending"))
    s = summarize(recs, meta={"experiment": "ces"})
    assert s["experiment"] == "ces"
    assert (s["flights"], s["finished"], s["pending"], s["ok"], s["failures"]) == (12, 11, 1, 8, 3)
    assert s["failsafe_recovered"] == 1
    assert s["by_reason"] == {"crash": 1, "geofence": 1, "job": 1}
    assert [(f["name"], f["seed"]) for f in s["failed"]] == [("k3", 103), ("k4", 104), ("k11", 111)]
    assert s["failed"][0]["rerun"] == "phonepilot fly --config c/k3.json"
    tr = s["accuracy"]["tracking_rmse_m"]  # 1..10 mm (the failed job has none)
    assert tr["n"] == 10 and math.isclose(tr["median"], 5.5e-3) and math.isclose(tr["max"], 10e-3)
    assert math.isclose(tr["p90"], 9.1e-3) and math.isclose(tr["mean"], 5.5e-3)
    assert math.isclose(s["accuracy"]["vio_ate_m"]["median"], 5.5e-4)
    assert s["faults"]["camera_blackout"] == {"flights": 5, "failures": 1, "failsafe": 1}
    assert s["faults"]["none"] == {"flights": 6, "failures": 2, "failsafe": 0}
    assert distribution([None, float("nan")])["n"] == 0
    recs[0]["checks"] = {**LANDED, "estimate_error_max_m": float("inf")}
    paths = write_campaign_report(tmp_path, summarize(recs))
    back = json.loads(paths["summary"].read_text())  # strict JSON: the infinity became null
    assert back["flights_table"][0]["checks"]["estimate_error_max_m"] is None
    assert paths["plots"].read_bytes()[:4] == b"\x89PNG"
    assert "| k3 | 103 | crash: fell through the floor |" in paths["report"].read_text()
    assert not list(tmp_path.glob(".*.tmp"))


# ---- kill and restart -----------------------------------------------------------------------------------

FAKE = """#!{python}
import json, os, pathlib, sys, time
args = sys.argv[sys.argv.index("fly") + 1:]
cfg = json.loads(pathlib.Path(args[args.index("--config") + 1]).read_text())
out = pathlib.Path(args[args.index("--out") + 1])
(out.parent / "pids").mkdir(exist_ok=True)
(out.parent / "pids" / str(os.getpid())).write_text(str(cfg["seed"]))
time.sleep(0.2 if cfg["seed"] == 0 or os.environ.get("FAKE_FAST") else 120)
tmp = out.parent / f".{{out.name}}.partial-x"
tmp.mkdir()
(tmp / "config.json").write_text(json.dumps(cfg))
(tmp / "metrics.json").write_text(json.dumps({{"seed": cfg["seed"], "completed": True, "crashed": False,
    "status": "complete", "failsafe": None, "tracking": {{"position_rmse_m": {{"norm": 0.01}}}}}}))
tmp.rename(out)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _campaign(out: Path, python: str, fast: bool) -> subprocess.Popen:
    code = ("from phonepilot.campaign import run_campaign; "
            f"run_campaign(3, 'ces', {str(out)!r}, estimator='truth', workers=2, python={python!r}, quiet=True)")
    env = dict(os.environ, **({"FAKE_FAST": "1"} if fast else {}))
    return subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="children die with the runner on Linux")
def test_a_killed_campaign_leaves_no_flight_running_and_resumes_without_reflying(tmp_path):
    fake = tmp_path / "fake_python"
    fake.write_text(FAKE.format(python=sys.executable))
    fake.chmod(0o755)
    out = tmp_path / "c"
    first = out / "ces-0000-s0"
    proc = _campaign(out, str(fake), fast=False)
    deadline = time.monotonic() + 60
    summary = out / "campaign_summary.json"  # written as each flight ends
    while not (summary.exists() and len(list((out / "pids").glob("*"))) >= 3):  # flight 0 done, 1 and 2 flying
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    pids = [int(p.name) for p in (out / "pids").glob("*")]
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in pids):  # the children died with the runner
        assert time.monotonic() < deadline, "a flight went on after its campaign was killed"
        time.sleep(0.05)
    summary = json.loads(summary.read_text())  # complete, as of the last flight
    assert summary["state"] == "running" and summary["ok"] == 1 and summary["pending"] == 2
    inode, mtime = first.stat().st_ino, (first / "metrics.json").stat().st_mtime_ns
    for p in (out / "pids").glob("*"):
        p.unlink()
    proc = _campaign(out, str(fake), fast=True)
    assert proc.wait(timeout=120) == 0
    assert first.stat().st_ino == inode and (first / "metrics.json").stat().st_mtime_ns == mtime
    flown = sorted(int(p.read_text()) for p in (out / "pids").glob("*"))
    assert flown == [1, 2]  # the finished flight was not flown again
    s = json.loads((out / "campaign_summary.json").read_text())
    assert s["state"] == "complete" and (s["flights"], s["ok"], s["pending"]) == (3, 3, 0)
    assert s["flown_now"] == 2
    assert [r["job_status"] for r in s["flights_table"]] == ["skipped", "done", "done"]
    assert not list(out.glob(".*.partial-*"))


# ---- real flights ---------------------------------------------------------------------------------------


def _cli(*args: str, timeout: float = 1500) -> subprocess.CompletedProcess:  # Ray start + 2 flights took > 600 s loaded
    return subprocess.run([sys.executable, "-m", "phonepilot", "campaign", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.slow
def test_real_campaign_killed_after_its_first_flight_resumes(tmp_path):
    out = tmp_path / "c"
    cmd = [sys.executable, "-m", "phonepilot", "campaign", "--flights", "3", "--experiment", "ces",
           "--estimator", "truth", "--workers", "2", "--randomize", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not list(out.glob("ces-*")):
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    time.sleep(1.0)
    finished = {d.name: (d.stat().st_ino, (d / "metrics.json").stat().st_mtime_ns) for d in out.glob("ces-*")}
    assert 1 <= len(finished) < 3
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert r.stderr.count(" skipped ") == len(finished)
    for name, (ino, mtime) in finished.items():
        d = out / name
        assert d.stat().st_ino == ino and (d / "metrics.json").stat().st_mtime_ns == mtime
    s = json.loads((out / "campaign_summary.json").read_text())
    assert (s["finished"], s["ok"], s["failures"]) == (3, 3, 0)
    assert s["flown_now"] == 3 - len(finished)


def _numbers(m: dict) -> dict:
    """metrics.json without the wall-clock measurements."""
    return {k: v for k, v in m.items() if k not in ("wall_s", "realtime_factor", "timing")}


@pytest.mark.slow
def test_ray_gives_the_local_results():
    pytest.importorskip("ray")
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        args = ["--flights", "2", "--experiment", "ces", "--randomize", "--workers", "2", "--quiet"]
        local, remote = Path(tmp) / "local", Path(tmp) / "ray"
        a = _cli(*args, "--out", str(local))
        assert a.returncode == 0, a.stderr
        b = _cli(*args, "--out", str(remote), "--ray", "auto")
        assert b.returncode == 0, b.stderr
        sa, sb = (json.loads((d / "campaign_summary.json").read_text()) for d in (local, remote))
        assert sb["executor"] == "ray:auto" and sa["executor"] == "local"
        for name in ("ces-0000-s0", "ces-0001-s1"):
            ma, mb = (json.loads((d / name / "metrics.json").read_text()) for d in (local, remote))
            assert _numbers(ma) == _numbers(mb)
            with np.load(local / name / "flight.npz") as za, np.load(remote / name / "flight.npz") as zb:
                assert np.array_equal(za["p_w"], zb["p_w"]) and np.array_equal(za["p_est"], zb["p_est"])
        assert sa["accuracy"] == sb["accuracy"]


def test_a_folder_of_another_campaign_is_refused_before_anything_is_written(tmp_path):
    from phonepilot.campaign import run_campaign
    from phonepilot.jobs import JobError
    [f] = campaign_flights(1, "ces", estimator="truth")
    d = tmp_path / f.job.name
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps(replace(f.job.config, noise_scale=2.0).to_dict()))
    with pytest.raises(JobError, match="not flown with this job's configuration"):
        run_campaign(1, "ces", tmp_path, estimator="truth", quiet=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f.job.name]
