"""How far the front end's tracks drift off their points on rendered images, against the true geometry.

Each track's point is found by casting a pybullet ray through its first observation from the true camera pose
(the rendered room's own geometry); its later observations are compared with that point's true projection.
Prints JSON: per track age [frames] the median and 90th percentile of the error [px] and the number of
observations; the mean tracks per frame and the front end's median CPU ms per frame. The front end refines its
tracks against their anchors on every ``--anchor-every``-th frame, as the smoother's keyframes ask it to.
Optional front-end option variants (``--config NAME KWARGS``) run on the same images.
Run: cd /work/main && /work/venv/bin/python benchmarks/bench_track_drift.py [--frames 300] [--room grasp_lab]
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
from estimator.frontend import Frontend, FrontendOptions  # noqa: E402
from phonepilot.vio_data import intrinsics_of, render_sequence, track_errors  # noqa: E402
from sim.camera import CameraModel  # noqa: E402

MODEL = CameraModel()
DT = 1.0 / 30.0
AGES = (1, 2, 5, 10, 20, 40, 80, 160)


def camera_pose(t: float) -> tuple[np.ndarray, np.ndarray]:
    """A flight-like motion [s] -> (R_wc, p_wc): a figure-8 of 1.2 x 0.6 m at 1 m height with small tilts and a
    slow yaw oscillation (a 0.6 m/s figure-8 of the paper, roughly)."""
    w = 2.0 * np.pi / 8.0
    R_wb = from_euler_zyx(0.05 * np.sin(2 * w * t), 0.04 * np.cos(w * t), 0.15 * np.sin(0.5 * w * t))
    p_wb = np.array([0.6 * np.sin(w * t), 0.3 * np.sin(2 * w * t), -1.0 - 0.1 * np.sin(0.7 * w * t)])
    return MODEL.camera_pose(R_wb, p_wb)


def run(room: str, images: list[np.ndarray], options: FrontendOptions, anchor_every: int = 5) -> dict:
    fe = Frontend(intrinsics_of(MODEL), options)
    poses = [camera_pose(k * DT) for k in range(len(images))]
    frames, cpu = [], []
    for k, img in enumerate(images):
        R_rel = poses[k][0].T @ poses[k - 1][0] if k else None
        c0 = time.process_time()
        frames.append(fe.process(k * DT, img, R_rel, anchor=k % anchor_every == 0))
        cpu.append((time.process_time() - c0) * 1e3)
    err = track_errors(room, poses, frames, MODEL)
    by_age = {a: err[err[:, 0] == a, 2] for a in AGES}
    return {"error_px": {str(a): {"median": round(float(np.median(e)), 3) if len(e) else None,
                                  "p90": round(float(np.percentile(e, 90)), 3) if len(e) else None, "n": len(e)}
                         for a, e in by_age.items()},
            "tracks_per_frame": round(float(np.mean([len(f) for f in frames])), 1),
            "cpu_ms_median": round(float(np.median(cpu)), 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--room", default="grasp_lab")
    ap.add_argument("--anchor-every", type=int, default=5,
                    help="refine against the anchors on every k-th frame (the smoother's keyframes) [5]")
    ap.add_argument("--config", nargs=2, action="append", default=[], metavar=("NAME", "KWARGS"),
                    help="a FrontendOptions variant, e.g. --config noref 'reference_refine=False'")
    a = ap.parse_args()
    images = render_sequence(a.room, [camera_pose(k * DT) for k in range(a.frames)], MODEL, seed=0)
    k = a.anchor_every
    out = {"room": a.room, "frames": a.frames, "anchor_every": k, "default": run(a.room, images, FrontendOptions(), k)}
    for name, kw in a.config:
        out[name] = run(a.room, images, replace(FrontendOptions(), **eval(f"dict({kw})")), k)  # noqa: S307
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
