"""Front-end speed per 320 x 240 frame on a rendered ~100-frame sequence (rendering is done first, not timed).

Prints JSON: per mode (5-point without a rotation prior, gyro-aided 2-point with the true rotation as the prior) the
median and p99 of wall-clock and process-CPU milliseconds per frame (median over 3 runs), the mean track count, and
the true-geometry epipolar error of the accepted tracks, for grasp_lab and ces_stage. The tracks are refined
against their anchors on every 5th frame, as the smoother's keyframes ask in a flight.
Run: cd /work/main && /work/venv/bin/python benchmarks/bench_frontend.py [--frames 100]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from control.so3 import from_euler_zyx  # noqa: E402
from estimator.frontend import Frontend, FrontendOptions, epipolar_distance  # noqa: E402
from phonepilot.vio_data import intrinsics_of, render_sequence  # noqa: E402
from sim.camera import CameraModel  # noqa: E402

MODEL = CameraModel()
DT = 1.0 / 30.0
ANCHOR_EVERY = 5
"""Frames between anchor refinements: the smoother's keyframes (keyframe_every 5) ask for them, as in a flight."""


def camera_pose(t: float) -> tuple[np.ndarray, np.ndarray]:
    """A smooth flight-like motion [s] -> (R_wc, p_wc): a slow circle with yaw and roll oscillations."""
    R_wb = from_euler_zyx(0.08 * np.sin(2.0 * t), 0.05 * np.cos(1.3 * t), 0.5 * np.sin(0.9 * t))
    p_wb = np.array([0.5 * np.sin(0.6 * t), 0.6 * np.sin(1.2 * t), -1.0 - 0.3 * np.sin(0.5 * t)])
    return MODEL.camera_pose(R_wb, p_wb)


def render(room: str, n: int) -> list[np.ndarray]:
    return render_sequence(room, [camera_pose(k * DT) for k in range(n)], MODEL, seed=0)


def run(images: list[np.ndarray], gyro: bool, options: FrontendOptions = FrontendOptions()) -> dict:
    m = MODEL
    fe = Frontend(intrinsics_of(m), options)
    wall, cpu, counts, errs = [], [], [], []
    prev = None
    for k, img in enumerate(images):
        R_wc, p_wc = camera_pose(k * DT)
        R_rel = None
        if k:
            R0, p0 = camera_pose((k - 1) * DT)
            R_rel = R_wc.T @ R0
        t0, c0 = time.perf_counter(), time.process_time()
        f = fe.process(k * DT, img, R_rel if gyro else None, anchor=k % ANCHOR_EVERY == 0)
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
        counts.append(len(f))
        if prev is not None:
            _, i0, i1 = np.intersect1d(prev.track_ids, f.track_ids, return_indices=True)
            errs.append(epipolar_distance(prev.xy[i0], f.xy[i1], R_rel, R_wc.T @ (p0 - p_wc)))
        prev = f
    e = np.concatenate(errs) if errs else np.zeros(0)
    return dict(wall=wall, cpu=cpu, tracks_mean=float(np.mean(counts)), tracks_min=int(np.min(counts[1:])),
                epipolar_median=float(np.median(e)) if len(e) else None,
                epipolar_max=float(e.max()) if len(e) else None, n_track_pairs=int(len(e)))


def summary(runs: list[dict]) -> dict:
    out = {}
    for key in ("wall", "cpu"):
        out[f"{key}_ms_median"] = float(np.median([np.median(r[key]) for r in runs]))
        out[f"{key}_ms_p99"] = float(np.median([np.percentile(r[key], 99) for r in runs]))
    last = runs[-1]
    out.update({k: last[k] for k in ("tracks_mean", "tracks_min", "epipolar_median", "epipolar_max",
                                      "n_track_pairs")})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--config", nargs=2, action="append", default=[], metavar=("NAME", "KWARGS"),
                    help="a FrontendOptions variant run interleaved with the default, e.g. --config noanchor "
                         "'anchor=False'; its entries gain cpu_ratio (its CPU median / the default's)")
    args = ap.parse_args()
    configs = [("", FrontendOptions())] + [(name, replace(FrontendOptions(), **eval(f"dict({kw})")))  # noqa: S307
                                           for name, kw in args.config]
    result = {"frames": args.frames, "image": [MODEL.width, MODEL.height], "target_median_ms": 6.0}
    for room in ("grasp_lab", "ces_stage"):
        images = render(room, args.frames)
        for gyro in (False, True):
            runs: dict[str, list] = {name: [] for name, _ in configs}
            for _ in range(args.repeats):  # interleaved, so that the machine's load hits every variant alike
                for name, options in configs:
                    runs[name].append(run(images, gyro, options))
            key = f"{room}/{'gyro-2pt' if gyro else '5pt'}"
            result[key] = summary(runs[""])
            for name, _ in configs[1:]:
                result[f"{key}/{name}"] = summary(runs[name])
                result[f"{key}/{name}"]["cpu_ratio"] = round(result[f"{key}/{name}"]["cpu_ms_median"]
                                                             / result[key]["cpu_ms_median"], 3)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
