"""Render camera frames in separate processes (pybullet's renderer holds the GIL for ~20 ms a frame).

Each worker process builds its own pybullet DIRECT client with the same room and renders one horizontal band of
every requested frame (``processes`` bands; the tiny renderer's cost is per pixel, so two bands on two cores halve
a frame's latency). The image depends only on (pose, frame_index, seeds), not on the band count but for a few
texel-boundary roundings: the pixel noise generator is seeded per frame from (noise_seed, frame_index).
Usage: ``submit`` at capture time (returns at once), ``collect`` at capture time + latency (blocks until ready).

Requests and results go over plain pipes, written by the calling thread: a ``multiprocessing.Queue``'s feeder
thread competes for the GIL with the flight loop and, descheduled while it holds it on a busy 2-core machine,
stalled the loop's numpy calls for milliseconds (measured: the mean of a 3-vector norm 0.96 ms, p99 13 ms).
"""
from __future__ import annotations

import multiprocessing as mp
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
                 rgb: bool, band: tuple[int, int], conn) -> None:
    """Child process: build the room, then render requests until a ``None`` arrives or the parent dies."""
    try:
        import pybullet as p

        from sim.camera import RenderedCamera
        from sim.world import build_room

        cid = p.connect(p.DIRECT)
        build_room(cid, room_name, room_seed)
        cam = RenderedCamera(cid, model, options, seed=None)
        cam.band(*band)
        conn.send(("ready", None, None))
    except Exception:  # noqa: BLE001 - report any start-up failure to the parent
        conn.send(("error", None, traceback.format_exc()))
        return
    parent = mp.parent_process()
    try:
        while True:
            if not conn.poll(1.0):
                if parent is not None and not parent.is_alive():
                    break
                continue
            req = conn.recv()
            if req is None:
                break
            frame_index, t_capture, R_wc, p_wc = req
            try:
                gray, color = cam.render(R_wc, p_wc, rng=frame_rng(noise_seed, frame_index), rgb=rgb, band=band)
                conn.send(("frame", frame_index, (gray, color)))
            except Exception:  # noqa: BLE001
                conn.send(("error", frame_index, traceback.format_exc()))
    except (EOFError, OSError):  # the parent closed its end
        pass
    p.disconnect(cid)


def _shutdown(procs, conns) -> None:
    """Stop the children (finaliser; also called by close())."""
    for proc, conn in zip(procs, conns):
        if proc.is_alive():
            try:
                conn.send(None)
            except Exception:  # noqa: BLE001
                pass
    for proc in procs:
        proc.join(timeout=3.0)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=2.0)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=2.0)
    for conn in conns:
        conn.close()


class RenderWorker:
    """Rendering processes for one room and one camera model.

    ``RenderWorker(room_name, room_seed, camera_model, noise_seed, processes=2)``; use as a context manager or
    call close(). ``processes`` (1 to the image height) is the number of bands, one process each.
    """

    def __init__(self, room_name: str, room_seed: int, camera_model: CameraModel, noise_seed: int = 0,
                 options: RenderOptions = RenderOptions(), rgb: bool = False, start_timeout: float = 60.0,
                 processes: int = 2) -> None:
        from sim.world import ROOMS

        if room_name not in ROOMS:
            raise ValueError(f"unknown room {room_name!r}; valid rooms: {', '.join(ROOMS)}")
        if not 1 <= int(processes) <= camera_model.height:
            raise ValueError(f"processes must be 1 to {camera_model.height}, got {processes}")
        n = int(processes)
        ctx = mp.get_context("spawn")
        pipes = [ctx.Pipe(duplex=True) for _ in range(n)]
        self._conns = [parent for parent, _ in pipes]
        self._bands: list[dict[int, tuple]] = [{} for _ in range(n)]  # per band: frame index -> (gray, color)
        self._meta: dict[int, float] = {}  # submitted and not yet collected: frame index -> capture time
        self._procs = [ctx.Process(
            target=_worker_main, name=f"phonepilot-render-{room_name}-{b}", daemon=True,
            args=(room_name, int(room_seed), camera_model, options, int(noise_seed), bool(rgb), (b, n),
                  pipes[b][1])) for b in range(n)]
        for proc in self._procs:
            proc.start()
        for _, child in pipes:
            child.close()  # the children hold their ends: a dead child then reads as EOF here
        self._finalizer = weakref.finalize(self, _shutdown, self._procs, self._conns)
        for b, conn in enumerate(self._conns):
            if not conn.poll(start_timeout):
                self.close()
                raise RenderWorkerError(f"render worker did not start within {start_timeout} s")
            try:
                kind, _, payload = conn.recv()
            except EOFError:
                self.close()
                raise RenderWorkerError(f"render worker (band {b}) died while starting") from None
            if kind != "ready":
                self.close()
                raise RenderWorkerError(f"render worker (band {b}) failed to start:\n{payload}")

    @property
    def alive(self) -> bool:
        """True while every worker process runs."""
        return all(proc.is_alive() for proc in self._procs)

    def submit(self, frame_index: int, t_capture: float, R_wc: np.ndarray, p_wc: np.ndarray) -> None:
        """Queue a render of the camera pose (R_wc (3, 3), p_wc (3,) NED) captured at t_capture [s]."""
        if not self.alive:
            raise RenderWorkerError("render worker is not running")
        frame_index = int(frame_index)
        if frame_index in self._meta:
            raise ValueError(f"frame {frame_index} was already submitted")
        R_wc, p_wc = np.asarray(R_wc, float), np.asarray(p_wc, float)
        if R_wc.shape != (3, 3) or p_wc.shape != (3,):
            raise ValueError(f"R_wc must be (3, 3) and p_wc (3,), got {R_wc.shape}, {p_wc.shape}")
        self._meta[frame_index] = float(t_capture)
        try:
            for conn in self._conns:
                conn.send((frame_index, float(t_capture), R_wc, p_wc))
        except OSError as e:
            raise RenderWorkerError(f"render worker is not running ({e})") from None

    def collect(self, frame_index: int, timeout: float = 30.0) -> CameraImage:
        """Block until frame ``frame_index`` is rendered (every band) and return it."""
        frame_index = int(frame_index)
        if frame_index not in self._meta:
            raise ValueError(f"frame {frame_index} was never submitted (or was collected already)")
        parts = [self._band_of(b, frame_index, timeout) for b in range(len(self._conns))]
        t_capture = self._meta.pop(frame_index)
        gray = parts[0][0] if len(parts) == 1 else np.concatenate([g for g, _ in parts])
        color = None
        if parts[0][1] is not None:
            color = parts[0][1] if len(parts) == 1 else np.concatenate([c for _, c in parts])
        return CameraImage(frame_index, t_capture, gray, color)

    def _band_of(self, b: int, frame_index: int, timeout: float) -> tuple:
        done, conn = self._bands[b], self._conns[b]
        while frame_index not in done:
            try:
                ready = conn.poll(timeout)
                msg = conn.recv() if ready else None
            except (EOFError, OSError):
                msg, ready = None, True
            if msg is None:
                self._meta.pop(frame_index, None)
                state = "dead" if ready or not self._procs[b].is_alive() else "alive"
                raise RenderWorkerError(f"frame {frame_index} not ready after {timeout} s (band {b} worker "
                                        f"{state})")
            kind, idx, payload = msg
            if kind == "error":
                self._meta.pop(idx, None)
                raise RenderWorkerError(f"render worker (band {b}) failed on frame {idx}:\n{payload}")
            done[idx] = payload
        return done.pop(frame_index)

    def close(self) -> None:
        """Stop the worker processes (idempotent)."""
        self._finalizer()

    def __enter__(self) -> "RenderWorker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
