"""The live view's cost in the VIO backend process: the child's CPU per keyframe with the live view on (an .rrd
file, the room's boxes) and off, on the same recorded figure-8 (landmark camera) replayed through the real
backend process in real time. Prints one JSON object: per estimator, the median over ``--repeats`` runs of the
child's CPU per keyframe [ms] (all its threads, rerun's included; from the stats' process_time, start-up
excluded) off and on, their difference, the live view's own wall time per keyframe [ms] (median, p99), map logs,
keyframes and the .rrd's size [kB per s of flight]; and the view alone in this process (synthetic keyframes at
30 Hz in real time with 300 map points): its CPU per keyframe [ms], rerun's threads included.

    /work/venv/bin/python benchmarks/bench_live_view.py [--duration 20] [--repeats 3] [--fast]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from control import so3  # noqa: E402
from estimator.types import NavEstimate  # noqa: E402
from phonepilot.onboard.backend import BackendConfig, VioBackend, replay_recording  # noqa: E402
from phonepilot.vio_data import fly  # noqa: E402
from sim.camera import CameraModel  # noqa: E402

TAKEOFF_S = 2.9


def _stats(b: VioBackend) -> dict:
    b.request_stats()
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        for m in b.poll():
            if m[0] == "stats":
                return m[1]
        time.sleep(0.005)
    raise RuntimeError("no stats from the backend")


def run(data: dict, estimator: str, rrd: str | None, realtime: bool) -> dict:
    log = data["log"]
    pad = NavEstimate(0.0, so3.quat_to_rot(log["q_wxyz"][0]), log["p_w"][0].copy(), np.zeros(3))
    b = VioBackend(BackendConfig(estimator, CameraModel(), False, pad, live_view=rrd,
                                 live_view_room="grasp_lab" if rrd else None), 4)
    try:
        s0 = _stats(b)
        replay_recording(b, data["imu"], data["frames"], TAKEOFF_S, realtime=realtime)
        s1 = _stats(b)
    finally:
        b.close()
    kf = s1["keyframes"] - s0["keyframes"]
    lv = s1.get("live_view") or {}
    return {"cpu_ms_per_keyframe": 1e3 * (s1["cpu_s"] - s0["cpu_s"]) / max(kf, 1), "keyframes": kf,
            "view_ms_median": lv.get("ms_median"), "view_ms_p99": lv.get("ms_p99"), "map_logs": lv.get("map_logs"),
            "rrd_kB": os.path.getsize(rrd) / 1e3 if rrd else None}


def view_alone(n: int = 300, hz: float = 30.0, points: int = 300) -> float:
    """CPU per keyframe [ms] (this process, all threads) of a LiveView fed synthetic keyframes at hz in real
    time, with ``points`` map points (a fifth observed) at its default throttle."""
    from phonepilot.onboard.live_view import LiveView
    rng = np.random.default_rng(0)
    ids = np.arange(points)

    def map_points():
        return ids, rng.normal(size=(points, 3)), rng.random(points) < 0.2
    with tempfile.TemporaryDirectory() as tmp:
        view = LiveView(str(Path(tmp) / "alone.rrd"), CameraModel())
        c0 = time.process_time()
        for i in range(n):
            view.log(NavEstimate(i / hz, np.eye(3), np.array([0.01 * i, 0.0, -1.0]), np.zeros(3)), map_points)
            time.sleep(1.0 / hz)
        view.close()
        return 1e3 * (time.process_time() - c0) / n


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=20.0, help="flight seconds replayed (default 20)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--fast", action="store_true", help="replay as fast as the backend goes (not in real time)")
    a = ap.parse_args()
    data = fly(False, a.duration)
    out = {"duration_s": a.duration, "realtime": not a.fast, "repeats": a.repeats,
           "view_alone_cpu_ms_per_keyframe": float(np.median([view_alone() for _ in range(a.repeats)])),
           "loadavg_1min_start": os.getloadavg()[0]}
    with tempfile.TemporaryDirectory() as tmp:
        for est in ("smoother", "ekf"):
            runs = {"off": [], "on": []}
            for k in range(a.repeats):
                runs["off"].append(run(data, est, None, not a.fast))
                runs["on"].append(run(data, est, str(Path(tmp) / f"{est}{k}.rrd"), not a.fast))

            def med(mode, key):
                v = [r[key] for r in runs[mode] if r[key] is not None]
                return float(np.median(v)) if v else None
            off, on = med("off", "cpu_ms_per_keyframe"), med("on", "cpu_ms_per_keyframe")
            out[est] = {"cpu_ms_per_keyframe_off": off, "cpu_ms_per_keyframe_on": on,
                        "extra_cpu_ms_per_keyframe": on - off, "view_ms_median": med("on", "view_ms_median"),
                        "view_ms_p99": med("on", "view_ms_p99"), "map_logs": med("on", "map_logs"),
                        "keyframes": med("on", "keyframes"),
                        "rrd_kB_per_flight_s": med("on", "rrd_kB") / (a.duration - TAKEOFF_S)}
    out["loadavg_1min_end"] = os.getloadavg()[0]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
