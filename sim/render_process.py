"""Render camera frames in a separate process (pybullet's renderer holds the GIL for ~20 ms a frame).

The worker builds its own pybullet DIRECT client with the same room and renders on request. The image depends only
on (pose, frame_index, seeds): the pixel noise generator is seeded per frame from (noise_seed, frame_index).
Usage: ``submit`` at capture time (returns at once), ``collect`` at capture time + latency (blocks until ready).
"""
from __future__ import annotations

import multiprocessing as mp
import queue
import traceback
import weakref

import numpy as np

from sim.camera import CameraImage, CameraModel, RenderOptions


class RenderWorkerError(RuntimeError):
    """The render worker failed or is not running."""


def frame_rng(noise_seed: int, frame_index: int) -> np.random.Generator:
    """The pixel-noise generator of one frame."""
    return np.random.default_rng(np.random.SeedSequence([int(noise_seed), int(frame_index)]))


def _worker_main(room_name: str, room_seed: int, model: CameraModel, options: RenderOptions, noise_seed: int,
                 rgb: bool, requests, results) -> None:
    """Child process: build the room, then render requests until a ``None`` arrives or the parent dies."""
    results.cancel_join_thread()  # never block the child's exit on a parent that stopped reading
    try:
        import pybullet as p

        from sim.camera import RenderedCamera
        from sim.world import build_room

        cid = p.connect(p.DIRECT)
        build_room(cid, room_name, room_seed)
        cam = RenderedCamera(cid, model, options, seed=None)
        results.put(("ready", None, None))
    except Exception:  # noqa: BLE001 - report any start-up failure to the parent
        results.put(("error", None, traceback.format_exc()))
        return
    parent = mp.parent_process()
    while True:
        try:
            req = requests.get(timeout=1.0)
        except queue.Empty:
            if parent is not None and not parent.is_alive():
                break
            continue
        if req is None:
            break
        frame_index, t_capture, R_wc, p_wc = req
        try:
            gray, color = cam.render(R_wc, p_wc, rng=frame_rng(noise_seed, frame_index), rgb=rgb)
            results.put(("frame", frame_index, CameraImage(frame_index, t_capture, gray, color)))
        except Exception:  # noqa: BLE001
            results.put(("error", frame_index, traceback.format_exc()))
    p.disconnect(cid)


def _shutdown(proc, requests) -> None:
    """Stop the child (finaliser; also called by close())."""
    if proc.is_alive():
        try:
            requests.put_nowait(None)
        except Exception:  # noqa: BLE001
            pass
        proc.join(timeout=3.0)
    if proc.is_alive():
        proc.terminate()
        proc.join(timeout=2.0)
    if proc.is_alive():
        proc.kill()
        proc.join(timeout=2.0)


class RenderWorker:
    """A rendering process for one room and one camera model.

    ``RenderWorker(room_name, room_seed, camera_model, noise_seed)``; use as a context manager or call close().
    """

    def __init__(self, room_name: str, room_seed: int, camera_model: CameraModel, noise_seed: int = 0,
                 options: RenderOptions = RenderOptions(), rgb: bool = False, start_timeout: float = 60.0) -> None:
        from sim.world import ROOMS

        if room_name not in ROOMS:
            raise ValueError(f"unknown room {room_name!r}; valid rooms: {', '.join(ROOMS)}")
        ctx = mp.get_context("spawn")
        self._requests = ctx.Queue()
        self._results = ctx.Queue()
        self._done: dict[int, CameraImage] = {}
        self._pending: set[int] = set()
        self._proc = ctx.Process(
            target=_worker_main, name=f"phonepilot-render-{room_name}", daemon=True,
            args=(room_name, int(room_seed), camera_model, options, int(noise_seed), bool(rgb),
                  self._requests, self._results))
        self._proc.start()
        self._finalizer = weakref.finalize(self, _shutdown, self._proc, self._requests)
        try:
            kind, _, payload = self._results.get(timeout=start_timeout)
        except queue.Empty:
            self.close()
            raise RenderWorkerError(f"render worker did not start within {start_timeout} s") from None
        if kind != "ready":
            self.close()
            raise RenderWorkerError(f"render worker failed to start:\n{payload}")

    @property
    def alive(self) -> bool:
        """True while the worker process runs."""
        return self._proc.is_alive()

    def submit(self, frame_index: int, t_capture: float, R_wc: np.ndarray, p_wc: np.ndarray) -> None:
        """Queue a render of the camera pose (R_wc (3, 3), p_wc (3,) NED) captured at t_capture [s]."""
        if not self._proc.is_alive():
            raise RenderWorkerError("render worker is not running")
        frame_index = int(frame_index)
        if frame_index in self._pending or frame_index in self._done:
            raise ValueError(f"frame {frame_index} was already submitted")
        R_wc, p_wc = np.asarray(R_wc, float), np.asarray(p_wc, float)
        if R_wc.shape != (3, 3) or p_wc.shape != (3,):
            raise ValueError(f"R_wc must be (3, 3) and p_wc (3,), got {R_wc.shape}, {p_wc.shape}")
        self._pending.add(frame_index)
        self._requests.put((frame_index, float(t_capture), R_wc, p_wc))

    def collect(self, frame_index: int, timeout: float = 30.0) -> CameraImage:
        """Block until frame ``frame_index`` is rendered and return it."""
        frame_index = int(frame_index)
        if frame_index in self._done:
            return self._done.pop(frame_index)
        if frame_index not in self._pending:
            raise ValueError(f"frame {frame_index} was never submitted")
        while True:
            try:
                kind, idx, payload = self._results.get(timeout=timeout)
            except queue.Empty:
                alive = self._proc.is_alive()
                raise RenderWorkerError(
                    f"frame {frame_index} not ready after {timeout} s (worker {'alive' if alive else 'dead'})"
                ) from None
            if kind == "error":
                self._pending.discard(idx)
                raise RenderWorkerError(f"render worker failed on frame {idx}:\n{payload}")
            self._pending.discard(idx)
            if idx == frame_index:
                return payload
            self._done[idx] = payload

    def close(self) -> None:
        """Stop the worker process (idempotent)."""
        self._finalizer()
        for q in (self._requests, self._results):
            q.cancel_join_thread()
            q.close()

    def __enter__(self) -> "RenderWorker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
