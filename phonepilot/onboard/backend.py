"""The VIO backend in its own process: the estimator (front end + smoother, or the EKF VIO) fed the phone IMU and
the camera frames over a pipe, its keyframe estimates sent back over the same pipe.

GTSAM and OpenCV hold the GIL for milliseconds, which the 200 Hz control loop cannot afford; a process keeps
them off it. The child runs the lockstep flights' own state source (phonepilot/estimators.py, unchanged) with
its take-off time unknown (``start_time`` infinite) until the app sends it: until then every IMU sample is a
static one on the pad. The main process propagates with its own preintegration front (estimator/front.py),
re-anchored at every estimate that comes back.

Pipe messages (plain ``multiprocessing`` pipes, written by the calling thread: no Queue feeder threads):
  parent -> child: ("imu", [(t, accel_b, gyro_b), ...]) raw samples (the source applies the IMU calibration); ("frame", record) a sim/sensor_link.py FeatureRecord or ImageRecord; ("start", t) the take-off
  time [s]; ("failsafe", FailsafeOptions); ("stats",); None to stop.
  child -> parent: ("ready",); ("anchor", NavEstimate) the static start, then each keyframe estimate;
  ("diverged", reason); ("frame_done", frame_index, ms); ("stats", dict); ("error", traceback text, or the
  reason a live view could not open).

Live view (``BackendConfig.live_view``): the child logs each keyframe estimate, the path, the frustum and the
estimator's map points to a rerun .rrd file or viewer (phonepilot/onboard/live_view.py); the control loop pays
nothing for it. A target that cannot be opened fails the start (:class:`BackendError` says why); a logging
failure later turns the view off (the flight goes on) and is reported in the stats' ``live_view``.
"""
from __future__ import annotations

import math
import multiprocessing as mp
import os
import signal
import time
import traceback
from dataclasses import dataclass

import numpy as np

from phonepilot.failsafe import FailsafeOptions

ESTIMATORS = ("smoother", "ekf")
KEEP = 2000  # timing entries / static samples kept in the child (its lists would grow without bound)


class BackendError(RuntimeError):
    """The backend process failed to start or died."""


@dataclass(frozen=True)
class BackendConfig:
    """estimator: smoother or ekf; camera_model: sim.camera.CameraModel; images: rendered frames (else landmark
    tracks); initial: estimator.types.NavEstimate on the pad (t ignored); imu_calibration: ImuCalibration or
    None; failsafe: the divergence thresholds; nice: added to the child's scheduling niceness (the estimator
    yields the CPU to the 200 Hz control loop, as a phone's vision thread yields to its control thread) [15];
    live_view: a rerun target for the live view, a ``.rrd`` path (parent folders are made) or a viewer's gRPC
    URL such as ``rerun+http://127.0.0.1:9876/proxy`` [None: off]; live_view_room: the simulator room whose
    boxes the view draws (sim.world.ROOMS) [None: none]; live_view_options: a live_view.LiveViewOptions
    [None: its defaults]."""

    estimator: str
    camera_model: object
    images: bool
    initial: object
    imu_calibration: object = None
    failsafe: FailsafeOptions = FailsafeOptions()
    nice: int = 15
    live_view: str | None = None
    live_view_room: str | None = None
    live_view_options: object = None


def _make_source(c: BackendConfig):
    from phonepilot.estimators import EkfStateSource, SmootherStateSource
    cls = SmootherStateSource if c.estimator == "smoother" else EkfStateSource
    return cls(c.initial, c.camera_model, start_time=math.inf, images=c.images, failsafe=c.failsafe,
               imu_calibration=c.imu_calibration)


def _make_live_view(c: BackendConfig):
    """The live view of the config (None when off); LiveViewError if its target cannot be opened."""
    if not c.live_view:
        return None
    from phonepilot.onboard.live_view import LiveView, LiveViewError, LiveViewOptions, room_boxes
    boxes = ()
    if c.live_view_room:
        try:
            boxes = room_boxes(c.live_view_room)
        except ValueError as e:  # sim.world.RoomError
            raise LiveViewError(f"live view: {e}") from None
    return LiveView(c.live_view, c.camera_model, boxes, c.live_view_options or LiveViewOptions())


class _LiveViewTask:
    """The live view in the child: each keyframe estimate with the estimator's map points (the smoother's or the
    EKF's ``map_points``); its own wall time per keyframe; off after a failure (the flight goes on)."""

    def __init__(self, view, src):
        self.view = self._view = view  # while it is on; for its counters
        est = getattr(src, "smoother", None) or getattr(src, "ekf", None)
        self.map_points = getattr(est, "map_points", None)
        self.ms: list[float] = []
        self.logged = 0
        self.error = ""

    def keyframe(self, est) -> None:
        if self.view is None:
            return
        t0 = time.perf_counter()
        try:
            self.view.log(est, self.map_points)
            self.logged += 1
        except Exception as e:  # noqa: BLE001 - the view is not worth the flight
            self.error = f"{type(e).__name__}: {e}"
            self.close()
        self.ms.append(1e3 * (time.perf_counter() - t0))
        if len(self.ms) > 2 * KEEP:
            del self.ms[:-KEEP]

    def stats(self) -> dict:
        return {"on": self.view is not None, "keyframes": self.logged,
                "map_logs": self._view.map_logs,
                "ms_median": float(np.median(self.ms)) if self.ms else None,
                "ms_p99": float(np.percentile(self.ms, 99)) if self.ms else None, "error": self.error}

    def close(self) -> None:
        view, self.view = self.view, None
        if view is not None:
            try:
                view.close()
            except Exception:  # noqa: BLE001
                pass


def _trim(src) -> None:
    for v in src.timing.values():
        if len(v) > 2 * KEEP:
            del v[:-KEEP]
    if len(src.vio_estimates) > 2 * KEEP:
        del src.vio_estimates[:-KEEP]
    src.forget_static_samples(KEEP)  # the pad's samples before the take-off: the latest suffice


def _child_main(conn, config: BackendConfig) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the group: the parent stops us
    if config.nice > 0:
        os.nice(config.nice)
    view = None
    try:
        from phonepilot.onboard.live_view import LiveViewError
        try:  # first: a bad target fails at once; after os.nice: rerun's threads inherit the niceness
            view = _make_live_view(config)
        except LiveViewError as e:
            conn.send(("error", str(e)))
            return
        src = _make_source(config)
        conn.send(("ready",))
    except Exception:  # noqa: BLE001
        if view is not None:
            view.close()
        conn.send(("error", traceback.format_exc()))
        return
    task = None if view is None else _LiveViewTask(view, src)
    try:
        _serve(conn, src, task)
    finally:
        if task is not None:
            task.close()  # a normal stop: the .rrd gets its footer


def _serve(conn, src, view: _LiveViewTask | None) -> None:
    """The child's message loop (returns on None, a closed pipe or a dead parent)."""
    from estimator.types import ImuSample
    parent = mp.parent_process()
    announced, diverged, n_est = False, None, 0
    frames = 0
    frame_ms: list[float] = []
    try:
        while True:
            if not conn.poll(1.0):
                if parent is not None and not parent.is_alive():
                    return
                continue
            msg = conn.recv()
            if msg is None:
                return
            kind = msg[0]
            if kind == "imu":
                for t, a, g in msg[1]:
                    src.on_imu(ImuSample(t, np.asarray(a, float), np.asarray(g, float)))
                if not announced and src.started:
                    announced = True
                    conn.send(("anchor", src.initial_estimate))  # the static start: attitude and biases from the pad
                if diverged is None and src.diverged:
                    diverged = src.diverged
                    conn.send(("diverged", diverged))
            elif kind == "frame":
                t0 = time.perf_counter()
                rec = msg[1]
                before = len(src.vio_estimates)
                src.on_frame(rec)
                ms = 1e3 * (time.perf_counter() - t0)
                frames += 1
                frame_ms.append(ms)
                if len(src.vio_estimates) > before:  # a keyframe estimate: the parent re-anchors on it
                    n_est += 1
                    conn.send(("anchor", src.vio_estimates[-1]))
                conn.send(("frame_done", int(rec.frame_index), ms))
                if view is not None and len(src.vio_estimates) > before:  # after the parent has its anchor
                    view.keyframe(src.vio_estimates[-1])
                _trim(src)
                if len(frame_ms) > 2 * KEEP:
                    del frame_ms[:-KEEP]
            elif kind == "start":
                src.start_time = float(msg[1])
            elif kind == "failsafe":
                src.failsafe_options = msg[1]
                if src.monitor is not None:
                    src.monitor.options = msg[1]
            elif kind == "stats":
                health = getattr(getattr(src, "smoother", None), "health", None) or \
                    getattr(getattr(src, "ekf", None), "health", {})
                conn.send(("stats", {"frames": frames, "keyframes": n_est, "started": bool(src.started),
                                     "frame_ms_median": float(np.median(frame_ms)) if frame_ms else None,
                                     "frame_ms_p99": float(np.percentile(frame_ms, 99)) if frame_ms else None,
                                     "cpu_s": time.process_time(),
                                     "live_view": None if view is None else view.stats(),
                                     "health": {k: v for k, v in dict(health).items()
                                                if isinstance(v, (int, float, str, bool))}}))
    except (EOFError, OSError, BrokenPipeError):
        return
    except Exception:  # noqa: BLE001 - report to the parent: it treats it as a divergence
        try:
            conn.send(("error", traceback.format_exc()))
        except Exception:  # noqa: BLE001
            pass


class VioBackend:
    """The parent's handle on the backend process. Non-blocking except :meth:`__init__` (waits for "ready")
    and :meth:`close`. ``max_frames_in_flight``: frames sent and not yet processed beyond this are dropped
    (counted in ``frames_dropped``), so that the pipe never fills and blocks the loop; IMU samples are never
    dropped."""

    def __init__(self, config: BackendConfig, max_frames_in_flight: int = 2, start_timeout_s: float = 60.0):
        if config.estimator not in ESTIMATORS:
            raise ValueError(f"estimator {config.estimator!r}: one of {', '.join(ESTIMATORS)}")
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_child_main, args=(child, config), name="phonepilot-vio", daemon=True)
        self.proc.start()
        child.close()
        self.live_view = bool(config.live_view)
        self.max_frames_in_flight = max_frames_in_flight
        self.in_flight = 0
        self.frames_sent = self.frames_dropped = 0
        self.error = ""
        if not self.conn.poll(start_timeout_s):
            self.close()
            raise BackendError(f"the VIO backend did not start within {start_timeout_s} s")
        try:
            msg = self.conn.recv()
        except (EOFError, OSError):
            self.proc.join(timeout=2.0)
            code = self.proc.exitcode
            self.close()
            raise BackendError(f"the VIO backend exited while it started (exit code {code})") from None
        if msg[0] != "ready":
            self.close()
            raise BackendError(f"the VIO backend failed to start: {msg[1] if len(msg) > 1 else msg}")

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def alive(self) -> bool:
        return self.proc.is_alive() and not self.error

    def _send(self, msg) -> None:
        try:
            self.conn.send(msg)
        except (OSError, BrokenPipeError, EOFError) as e:
            self.error = self.error or f"backend pipe closed: {e}"

    def send_imu(self, samples: list[tuple[float, np.ndarray, np.ndarray]]) -> None:
        if samples and not self.error:
            self._send(("imu", samples))

    def send_frame(self, record) -> bool:
        """Forward a camera record; False (dropped) when max_frames_in_flight are still being processed."""
        if self.error or self.in_flight >= self.max_frames_in_flight:
            self.frames_dropped += 1
            return False
        self.in_flight += 1
        self.frames_sent += 1
        self._send(("frame", record))
        return True

    def start(self, t: float) -> None:
        self._send(("start", float(t)))

    def set_failsafe(self, options: FailsafeOptions) -> None:
        self._send(("failsafe", options))

    def request_stats(self) -> None:
        self._send(("stats",))

    def poll(self) -> list[tuple]:
        """Messages that have arrived (never blocks); a dead child sets ``error``."""
        out = []
        try:
            while self.conn.poll(0):
                msg = self.conn.recv()
                if msg[0] == "frame_done":
                    self.in_flight = max(0, self.in_flight - 1)
                elif msg[0] == "error":
                    self.error = self.error or msg[1].strip().splitlines()[-1]
                out.append(msg)
        except (EOFError, OSError):
            self.error = self.error or "backend process exited"
        if not self.error and not self.proc.is_alive():
            self.error = f"backend process exited (code {self.proc.exitcode})"
        return out

    def close(self) -> None:
        """Stop the child (idempotent); with a live view it may take a few seconds more to close the stream."""
        if self.proc.is_alive():
            try:
                self.conn.send(None)
            except Exception:  # noqa: BLE001
                pass
            self.proc.join(timeout=3.0 + (5.0 if self.live_view else 0.0))
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout=2.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=2.0)
        try:
            self.conn.close()
        except OSError:
            pass


def replay_recording(backend: VioBackend, imu, frames, takeoff_t: float, latency_s: float = 0.02,
                     timeout_s: float = 120.0, realtime: bool = False) -> list[tuple]:
    """Feed a recorded flight (phonepilot/vio_data.py ``fly``: imu [ImuSample], frames [FeatureFrame]) through a
    backend as the onboard app would, for tests and benchmarks: the take-off time first, then each frame after
    the IMU up to its capture + latency_s [s], never more than ``max_frames_in_flight`` frames ahead (none
    dropped); realtime: each frame not before its time after the first (else as fast as the backend goes).
    Waits until every frame is processed; returns the messages that came back."""
    from sim.sensor_link import FeatureRecord
    out: list[tuple] = []
    deadline = time.monotonic() + timeout_s
    wall0 = time.monotonic()

    def wait(n: int) -> None:
        while backend.in_flight > n:
            if backend.error or time.monotonic() > deadline:
                raise BackendError(backend.error or f"the backend did not keep up within {timeout_s} s")
            out.extend(backend.poll())
            time.sleep(0.0005)

    backend.start(takeoff_t)
    k = 0
    for i, fr in enumerate(frames):
        batch = []
        while k < len(imu) and imu[k].t <= fr.t + latency_s:
            batch.append((imu[k].t, imu[k].accel_b, imu[k].gyro_b))
            k += 1
        if realtime and frames:
            time.sleep(max(0.0, wall0 + (fr.t - frames[0].t) - time.monotonic()))
        backend.send_imu(batch)
        wait(backend.max_frames_in_flight - 1)
        backend.send_frame(FeatureRecord(fr.t, i, fr.track_ids, fr.uv, fr.descriptors))
        out.extend(backend.poll())
    wait(0)
    return out
