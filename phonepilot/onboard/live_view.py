"""The VIO backend's live view (the paper's Fig. 5) as a rerun stream: to a ``.rrd`` file or to a viewer.

Fed by the backend process at each keyframe estimate (phonepilot/onboard/backend.py), never by the control
loop. Entities (world W is NED, RIGHT_HAND_Z_DOWN; the conventions and helpers of evaluation/rerun_log.py):
  world/room                      Boxes3D, the room's boxes (static, when given)
  world/estimate                  Transform3D over time: every keyframe's pose; FRD body axes below it (static)
  world/estimate/camera           camera pose T_bc + Pinhole (static): the frustum, blue
  world/path/estimate/NNNN        LineStrips3D over time, yellow: the keyframe positions in pieces of
                                  ``path_piece`` + 1 points (consecutive pieces share their end point), so
                                  that a send re-logs one short piece, never the whole path
  world/map/past                  Points3D over time, green: points known but not observed now
  world/map/current               Points3D over time, red: points observed in the newest keyframe
Time is the timeline ``sim_time`` (a duration: the estimate's t [s]); no wall clock, no log tick.

Sent in batches: the keyframes gathered over ``send_period_s`` of sim time go out as one column of poses plus
the path's current piece (each rerun call wakes rerun's threads: at 30 keyframes/s one call per keyframe cost
1.1-1.5 ms of CPU per keyframe, batches of 6 about 0.4 ms, measured); the map at most every ``map_period_s``
(it is the costly part: thousands of points), with a batch.

A file target is streamed as it is written (rerun's batcher flushes about every 200 ms): readable while it is
written and after a kill (minus the last batch, without rerun's footer); :meth:`LiveView.close` writes the
footer. A viewer target is a rerun gRPC URL (``rerun+http://HOST:PORT/proxy``, e.g. a ``rerun`` viewer or
``rerun --port PORT --save FILE``); it must be listening when the view opens.
"""
from __future__ import annotations

import math
import os
import uuid
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from control import so3
from evaluation.rerun_log import TIMELINE, RerunCamera, RerunLogError, log_body, log_camera, log_world, xyzw

URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")
PAST_RGB, CURRENT_RGB, PATH_RGB, CAMERA_RGB = (40, 180, 60), (230, 30, 30), (240, 200, 0), (40, 90, 230)
"""Fig. 5's colours: past points green, current red, the path yellow, the camera blue."""

MapPoints = tuple[np.ndarray, np.ndarray, np.ndarray]
"""(ids (N,) int64, p_w (N, 3) [m], observed (N,) bool): what Smoother.map_points / EkfVio.map_points give."""


class LiveViewError(ValueError):
    """A bad live-view target (an unwritable path, a bad URL, no viewer there) or bad options."""


@dataclass(frozen=True)
class LiveViewOptions:
    """Options of the live view (defaults in brackets)."""

    send_period_s: float = 0.2
    """Sim time over which keyframes are gathered into one send [s] [0.2: the view updates at 5 Hz]."""
    map_period_s: float = 0.5
    """Least sim time between two map logs [s] [0.5: at most 2 Hz]."""
    max_points: int = 5000
    """Most points kept in the view's memory of past points; the one reported longest ago leaves [5000]."""
    path_piece: int = 200
    """Path points per LineStrips3D piece (the most a keyframe's path log sends) [200]."""
    connect_timeout_s: float = 5.0
    """How long opening a viewer URL waits for the viewer to take the first data [s] [5]."""
    frustum_m: float = 0.25
    """The frustum's depth (its image plane distance) [m] [0.25]."""
    app_id: str = "phonepilot"
    """The recording's application id ["phonepilot"]."""

    def __post_init__(self) -> None:
        if not (self.send_period_s >= 0 and self.map_period_s >= 0 and self.max_points >= 0 and self.path_piece >= 1
                and self.connect_timeout_s > 0 and self.frustum_m > 0):
            raise LiveViewError(f"bad LiveViewOptions: {self}")


def is_url(target: str) -> bool:
    """True if target is a rerun gRPC URL (else it is a file path)."""
    return str(target).startswith(URL_SCHEMES)


def check_target(target: str, timeout_s: float = 2.0) -> None:
    """A quick look at a target without rerun (for a command line, before anything starts): a viewer URL must
    have a listener, a path must end in .rrd, with a folder that exists or can be made and is writable, and not
    be a folder itself; else LiveViewError (the view itself checks again when it opens)."""
    if is_url(target):
        _probe(target, timeout_s)
        return
    path = Path(target)
    if path.suffix != ".rrd":
        raise LiveViewError(f"live view {str(target)!r}: a path ending in .rrd, or a rerun URL "
                            f"({', '.join(s + '...' for s in URL_SCHEMES)})")
    if path.is_dir():
        raise LiveViewError(f"live view: {path} is a folder")
    folder = next((q for q in [path.parent, *path.parent.parents] if q.exists()), Path("."))
    if not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK):
        raise LiveViewError(f"live view: cannot write {path}: {folder} is not a writable folder")


def numbered_target(target: str, k: int) -> str:
    """The target of the k-th backend of one run (k = 0: ``target`` itself): a URL is shared (each backend is a
    recording of its own there), a file gets ``-k`` before ``.rrd``, so that a backend started beside a running
    one (an estimator switch) never writes over its file."""
    if k == 0 or is_url(target):
        return str(target)
    path = Path(target)
    return str(path.with_name(f"{path.stem}-{k}{path.suffix}"))


def room_boxes(name: str) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """The boxes (min_w (3,), max_w (3,)) [m] of the simulator's room ``name``, from a throwaway headless
    pybullet client (about 0.1 s with the texture cache warm)."""
    import pybullet as p

    from sim.world import build_room
    cid = p.connect(p.DIRECT)
    try:
        return build_room(cid, name).boxes
    finally:
        p.disconnect(cid)


class LiveView:
    """Open with a target (a ``.rrd`` path, or a rerun gRPC URL), the camera (a :class:`RerunCamera`, or a
    model with width, height, fx, fy, cx, cy, T_bc such as sim.camera.CameraModel) and the room's boxes; then
    :meth:`log` at each keyframe estimate and :meth:`close` at the end. ``keyframes``, ``map_logs`` and
    ``points_known`` count what was logged."""

    def __init__(self, target: str, camera: Any, boxes: Sequence[tuple[Sequence[float], Sequence[float]]] = (),
                 options: LiveViewOptions = LiveViewOptions()):
        import rerun as rr

        self.options = o = options
        self.target = str(target)
        cam = camera if isinstance(camera, RerunCamera) else RerunCamera.from_model(camera)
        self._rec = rec = rr.RecordingStream(o.app_id, recording_id=uuid.uuid4(), make_default=False,
                                             make_thread_default=False)
        self._open = False
        try:
            rec.set_log_time_enabled(False)  # sim time only
            rec.set_log_tick_enabled(False)
            if is_url(self.target):
                _probe(self.target, o.connect_timeout_s)  # fails fast where no viewer listens
                try:
                    rec.connect_grpc(self.target)
                except RuntimeError as e:
                    raise LiveViewError(f"live view {self.target!r}: {e}") from None
            else:
                check_target(self.target)
                path = Path(self.target)
                try:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    rec.save(path)
                except (OSError, RuntimeError) as e:  # rerun reports I/O failures as RuntimeError
                    raise LiveViewError(f"live view: cannot write {path}: {getattr(e, 'strerror', None) or e}") \
                        from None
            self._open = True
            try:
                log_world(rec, boxes)
                log_body(rec, "world/estimate")
                log_camera(rec, "world/estimate/camera", cam, CAMERA_RGB, o.frustum_m)
            except RerunLogError as e:
                raise LiveViewError(f"live view: {e}") from None
            if is_url(self.target):
                try:
                    rec.flush(timeout_sec=o.connect_timeout_s)
                except RuntimeError as e:
                    raise LiveViewError(f"live view: no rerun viewer took the data at {self.target} ({e})") \
                        from None
        except BaseException:
            self._open = False
            _quiet_disconnect(rec)
            raise
        self._piece = np.empty((o.path_piece + 1, 3), np.float32)  # the current piece's points
        self._piece_n = self._piece_k = 0
        self._piece_t = 0.0  # time of the current piece's last point [s]
        self._pending: list[tuple[float, np.ndarray, np.ndarray]] = []  # (t, p_w, q_xyzw) not sent yet
        self._known: OrderedDict[int, np.ndarray] = OrderedDict()  # id -> p_w, least recently reported first
        self._t_send = self._t_map = -math.inf
        self.keyframes = self.map_logs = 0

    @property
    def points_known(self) -> int:
        return len(self._known)

    def log(self, est: Any, map_points: Callable[[], MapPoints] | None = None) -> None:
        """Take one keyframe estimate (a NavEstimate: t [s], R_wb (3, 3), p_w (3,)); send what was gathered once
        ``send_period_s`` has passed since the last send, with the map when ``map_period_s`` has passed since the
        last map log: ``map_points()`` is called then only (so its cost is throttled too)."""
        if not self._open:
            return
        t = float(est.t)
        self._pending.append((t, np.asarray(est.p_w, float), xyzw(so3.rot_to_quat(est.R_wb))))
        self.keyframes += 1
        o = self.options
        if t >= self._t_send + o.send_period_s - 1e-9:
            self._t_send = t
            due = map_points is not None and t >= self._t_map + o.map_period_s - 1e-9
            self._send(map_points() if due else None)
            if due:
                self._t_map = t

    def _send(self, points: MapPoints | None) -> None:
        """The gathered poses as one column, the path pieces they touch, the map points if given."""
        import rerun as rr

        rec, pend = self._rec, self._pending
        if not pend:
            return
        self._pending = []
        ts = np.array([t for t, _, _ in pend])
        rec.send_columns("world/estimate", indexes=[rr.TimeColumn(TIMELINE, duration=ts)],
                         columns=rr.Transform3D.columns(translation=np.array([p for _, p, _ in pend]),
                                                        quaternion=np.array([q for _, _, q in pend])))
        for t, p_w, _ in pend:
            if self._piece_n == len(self._piece):  # full: log it, the next piece starts at its end point
                self._log_piece(rec, self._piece_t)
                self._piece_k += 1
                self._piece[0] = self._piece[-1]
                self._piece_n = 1
            self._piece[self._piece_n] = p_w
            self._piece_n += 1
            self._piece_t = t
        self._log_piece(rec, self._piece_t)
        if points is not None:
            self._log_map(rec, *points)

    def _log_piece(self, rec: Any, t: float) -> None:
        import rerun as rr

        rec.set_time(TIMELINE, duration=t)
        rec.log(f"world/path/estimate/{self._piece_k:04d}",
                rr.LineStrips3D([self._piece[:self._piece_n]], colors=[PATH_RGB], radii=0.006))

    def _log_map(self, rec: Any, ids: np.ndarray, p_w: np.ndarray, observed: np.ndarray) -> None:
        import rerun as rr

        ids = np.asarray(ids, np.int64)
        p_w = np.asarray(p_w, np.float32).reshape(-1, 3)
        observed = np.asarray(observed, bool)
        if not (len(ids) == len(p_w) == len(observed)):
            raise LiveViewError(f"map points: ids {ids.shape}, p_w {p_w.shape}, observed {observed.shape} "
                                "must have one row each")
        known = self._known
        for j, p in zip(ids.tolist(), p_w):
            known[j] = p
            known.move_to_end(j)
        while len(known) > self.options.max_points:
            known.popitem(last=False)
        now = set(ids[observed].tolist())
        past = [p for j, p in known.items() if j not in now]
        rec.log("world/map/past", rr.Points3D(np.array(past, np.float32).reshape(-1, 3), colors=[PAST_RGB],
                                              radii=0.012))
        rec.log("world/map/current", rr.Points3D(p_w[observed], colors=[CURRENT_RGB], radii=0.02))
        self.map_logs += 1

    def close(self) -> None:
        """Send what is gathered, flush and close the stream (the file gets rerun's footer); idempotent."""
        if self._open:
            self._open = False
            try:
                self._send(None)
                self._rec.flush(timeout_sec=2.0)
            except RuntimeError:
                pass  # a viewer that went away: nothing more to do
            _quiet_disconnect(self._rec)

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _probe(url: str, timeout_s: float) -> None:
    """A TCP connection to the URL's host and port (default 9876, rerun's; 443 for https), or LiveViewError: rerun's
    own connect waits 5 s and then retries in the background."""
    import socket
    from urllib.parse import urlsplit
    try:
        u = urlsplit(url)
        host, port = u.hostname or "127.0.0.1", u.port or (443 if url.startswith("rerun+https") else 9876)
    except ValueError as e:
        raise LiveViewError(f"live view {url!r}: {e}") from None
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as e:
        raise LiveViewError(f"live view: no rerun viewer listens at {url} ({e.strerror or e})") from None


def _quiet_disconnect(rec: Any) -> None:
    try:
        rec.disconnect()
    except RuntimeError:
        pass
