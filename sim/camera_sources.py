"""The phone camera as the lockstep loop sees it: capture at 30 Hz, deliver after the processing latency.

``capture(frame_index, t, R_wb, p_wb)`` is called at the capture time; ``deliver(t)`` returns every frame whose
capture time + latency has passed. The rendered source renders in its own process meanwhile (pipelined).
"""
from __future__ import annotations

from collections import deque

import numpy as np

from sim.camera import CameraModel, RenderOptions
from sim.landmarks import LandmarkCamera, LandmarkCameraOptions
from sim.render_process import RenderWorker


class LandmarkSource:
    """Fast mode: landmark-map projection (CameraObservation per frame)."""

    kind = "landmarks"

    def __init__(self, room, model: CameraModel, rng_seed: int, options=LandmarkCameraOptions()):
        self.model = model
        self.rate_hz = model.rate_hz
        self.latency_s = model.latency_s
        self.camera = LandmarkCamera(room, model, options, seed=rng_seed)
        self._queue: deque = deque()

    def capture(self, frame_index: int, t: float, R_wb: np.ndarray, p_wb: np.ndarray) -> None:
        R_wc, p_wc = self.model.camera_pose(R_wb, p_wb)
        self._queue.append((t, self.camera.observe(t, R_wc, p_wc)))

    def deliver(self, t: float) -> list:
        out = []
        while self._queue and self._queue[0][0] + self.latency_s <= t + 1e-9:
            out.append(self._queue.popleft()[1])
        return out

    def close(self) -> None:
        pass


class RenderedSource:
    """Rendered images from a worker process (CameraImage per frame)."""

    kind = "render"

    def __init__(self, room_name: str, room_seed: int, model: CameraModel, noise_seed: int,
                 options: RenderOptions | None = None):
        """options: the renderer's (default RenderOptions(): 2 grey levels of pixel noise)."""
        self.model = model
        self.rate_hz = model.rate_hz
        self.latency_s = model.latency_s
        self.worker = RenderWorker(room_name, room_seed, model, noise_seed,
                                   **({} if options is None else {"options": options}))
        self._pending: deque = deque()

    def capture(self, frame_index: int, t: float, R_wb: np.ndarray, p_wb: np.ndarray) -> None:
        R_wc, p_wc = self.model.camera_pose(R_wb, p_wb)
        self.worker.submit(frame_index, t, R_wc, p_wc)
        self._pending.append((t, frame_index))

    def deliver(self, t: float) -> list:
        out = []
        while self._pending and self._pending[0][0] + self.latency_s <= t + 1e-9:
            _, idx = self._pending.popleft()
            out.append(self.worker.collect(idx))
        return out

    def close(self) -> None:
        self.worker.close()
