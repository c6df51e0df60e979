"""Camera speed: rendered frames (in process, 320 x 240 and 640 x 480), the distortion remap, the render worker's
round trip and the landmark camera. Prints JSON with medians in milliseconds.

Run: python benchmarks/bench_render.py [--frames N] [--room grasp_lab]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pybullet as p

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from control.so3 import from_euler_zyx  # noqa: E402
from sim.camera import CameraModel, RenderedCamera, RenderOptions  # noqa: E402
from sim.landmarks import LandmarkCamera  # noqa: E402
from sim.render_process import RenderWorker  # noqa: E402
from sim.world import build_room  # noqa: E402


def _poses(model: CameraModel, n: int):
    """A slow yaw sweep at 1 m altitude around the room centre."""
    for k in range(n):
        yaw = 0.6 * np.sin(2 * np.pi * k / max(n, 1))
        yield model.camera_pose(from_euler_zyx(0.0, 0.05, yaw), np.array([0.2 * np.cos(k / 5), 0.0, -1.0]))


def _median_ms(samples: list[float]) -> float:
    return round(1e3 * float(np.median(samples)), 3)


def bench_in_process(cid: int, model: CameraModel, frames: int, scale: float) -> dict:
    cam = RenderedCamera(cid, model, RenderOptions(render_scale=scale))
    total, pinhole, remap, post = [], [], [], []
    for R_wc, p_wc in _poses(model, frames):
        t0 = time.perf_counter()
        rgba = cam.render_pinhole(R_wc, p_wc)
        t1 = time.perf_counter()
        gray = cv2.cvtColor(rgba, cv2.COLOR_RGBA2GRAY)
        tr = time.perf_counter()
        gray = cam.warp(gray)
        tw = time.perf_counter()
        cam.add_noise(gray, None)
        t2 = time.perf_counter()
        pinhole.append(t1 - t0)
        remap.append(tw - tr)
        post.append(t2 - t1)
        total.append(t2 - t0)
    corners = cv2.goodFeaturesToTrack(cam.render(*next(_poses(model, 1)))[0], 2000, 0.01, 7)
    return {"render_size": [cam.render_width, cam.render_height], "render_scale": scale,
            "frame_ms": _median_ms(total), "pinhole_render_ms": _median_ms(pinhole),
            "remap_ms": _median_ms(remap),
            "gray_remap_noise_ms": _median_ms(post), "corners_first_frame": 0 if corners is None else len(corners)}


def bench_worker(room: str, model: CameraModel, frames: int) -> dict:
    t0 = time.perf_counter()
    with RenderWorker(room, 0, model, noise_seed=0) as worker:
        start_s = time.perf_counter() - t0
        rtt, pipelined = [], []
        for k, (R_wc, p_wc) in enumerate(_poses(model, frames)):
            t = time.perf_counter()
            worker.submit(k, k / 30, R_wc, p_wc)
            worker.collect(k)
            rtt.append(time.perf_counter() - t)
        # pipelined: keep two frames in flight, as the sim loop does (submit at capture, collect later)
        base = frames
        t = time.perf_counter()
        poses = list(_poses(model, frames))
        worker.submit(base, 0.0, *poses[0])
        for k in range(1, frames):
            worker.submit(base + k, k / 30, *poses[k])
            worker.collect(base + k - 1)
        worker.collect(base + frames - 1)
        per_frame = (time.perf_counter() - t) / frames
    return {"worker_start_s": round(start_s, 3), "worker_round_trip_ms": _median_ms(rtt),
            "worker_pipelined_ms_per_frame": round(1e3 * per_frame, 3)}


def bench_landmarks(cid: int, room_info, model: CameraModel, frames: int) -> dict:
    cam = LandmarkCamera(room_info, model)
    ts, counts = [], []
    for k, (R_wc, p_wc) in enumerate(_poses(model, frames)):
        t = time.perf_counter()
        ob = cam.observe(k / 30, R_wc, p_wc)
        ts.append(time.perf_counter() - t)
        counts.append(len(ob))
    return {"landmark_camera_ms": _median_ms(ts), "landmarks_in_map": int(len(room_info.landmarks_w)),
            "landmarks_observed_median": int(np.median(counts))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--room", default="grasp_lab")
    args = ap.parse_args()
    cid = p.connect(p.DIRECT)
    info = build_room(cid, args.room, 0)
    qvga, vga = CameraModel(), CameraModel.vga()
    out = {"room": args.room, "frames": args.frames,
           "qvga_320x240": bench_in_process(cid, qvga, args.frames, 0.8),
           "qvga_320x240_full_scale": bench_in_process(cid, qvga, args.frames, 1.0),
           "vga_640x480": bench_in_process(cid, vga, max(5, args.frames // 2), 0.8)}
    out.update(bench_landmarks(cid, info, qvga, args.frames * 5))
    p.disconnect(cid)
    out["worker_320x240"] = bench_worker(args.room, qvga, args.frames)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
