"""A flight as a rerun recording (``.rrd``), written headless with rerun-sdk 0.41.

Entities (world W is NED: ``world`` carries ViewCoordinates RIGHT_HAND_Z_DOWN):
  world/room                 Boxes3D, the room's axis-aligned boxes (static)
  world/path/{flown,setpoint,estimate}   LineStrips3D (static)
  world/vehicle              Transform3D over time (true pose); FRD body axes below it
  world/vehicle/camera       camera pose T_bc (static) + Pinhole (optical RDF); Image over time
  world/estimate             Transform3D over time (the estimate's pose, when given)
  plots/position_error_m     Scalars over time, |p - p_d|
Time is the timeline ``sim_time`` (a duration in seconds). rerun wants quaternions xyzw: converted here
(:func:`xyzw`). :func:`log_world`, :func:`log_body` and :func:`log_camera` log the static parts on any
RecordingStream (the backend's live view, phonepilot/onboard/live_view.py, shares them).
"""
from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evaluation.atomic import temp_path_beside

TIMELINE = "sim_time"


class RerunLogError(ValueError):
    """Bad input for a recording (shapes, boxes, images)."""


@dataclass(frozen=True)
class RerunCamera:
    """A pinhole camera on the body: intrinsics [px], resolution, pose T_bc (4, 4) of the optical frame
    C (x right, y down, z forward) in the body B, and optional images ((t [s], (H, W, 3) uint8), ...)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    T_bc: np.ndarray
    images: tuple[tuple[float, np.ndarray], ...] = ()

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @staticmethod
    def forward_looking(width: int = 320, height: int = 240, hfov_deg: float = 70.0,
                        p_bc: Sequence[float] = (0.1, 0.0, 0.0),
                        images: Sequence[tuple[float, np.ndarray]] = ()) -> RerunCamera:
        """A camera looking along body b1 (optical z = b1, x = b2, y = b3) with a horizontal FOV [deg]."""
        f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2.0)
        T = np.eye(4)
        T[:3, :3] = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # columns: C axes in B
        T[:3, 3] = p_bc
        return RerunCamera(width, height, f, f, width / 2.0, height / 2.0, T, tuple(images))

    @staticmethod
    def from_model(model: Any, images: Sequence[tuple[float, np.ndarray]] = ()) -> RerunCamera:
        """The camera of a model with width, height, fx, fy, cx, cy and T_bc (4, 4) (e.g. sim.camera.CameraModel)."""
        return RerunCamera(int(model.width), int(model.height), float(model.fx), float(model.fy), float(model.cx),
                           float(model.cy), np.asarray(model.T_bc, dtype=float), tuple(images))


def xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """Quaternions (N, 4) or (4,) scalar first -> rerun's xyzw order."""
    q = np.asarray(q_wxyz, dtype=float)
    return np.ascontiguousarray(q[..., [1, 2, 3, 0]])


def _arr(flight: Mapping[str, Any], key: str, n: int | None, cols: int | None) -> np.ndarray:
    if key not in flight:
        raise RerunLogError(f"flight is missing {key!r}")
    a = np.asarray(flight[key], dtype=float)
    want = (a.shape[0] if n is None else n,) + (() if cols is None else (cols,))
    if a.shape != want:
        raise RerunLogError(f"flight[{key!r}] must have shape {want}, got {a.shape}")
    return a


def _check_boxes(room_boxes: Sequence[tuple[Sequence[float], Sequence[float]]]) -> tuple[np.ndarray, np.ndarray]:
    mins, maxs = [], []
    for i, box in enumerate(room_boxes):
        lo, hi = (np.asarray(b, dtype=float) for b in box)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(hi < lo):
            raise RerunLogError(f"room box {i} must be (min (3,), max (3,)) with max >= min, got {lo}, {hi}")
        mins.append(lo)
        maxs.append(hi)
    return np.array(mins).reshape(-1, 3), np.array(maxs).reshape(-1, 3)


def log_world(rec: Any, room_boxes: Sequence[tuple[Sequence[float], Sequence[float]]]) -> None:
    """Static ``world`` (NED: RIGHT_HAND_Z_DOWN) and ``world/room`` (the boxes, grey) on a RecordingStream."""
    import rerun as rr

    mins, maxs = _check_boxes(room_boxes)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)
    if len(mins):
        rec.log("world/room", rr.Boxes3D(mins=mins, sizes=maxs - mins, colors=[160, 160, 160]), static=True)


def log_body(rec: Any, entity: str) -> None:
    """Static FRD view coordinates and body axes (0.2 m arrows: b1 red, b2 green, b3 blue) at ``entity``."""
    import rerun as rr

    rec.log(entity, rr.ViewCoordinates.FRD, static=True)
    rec.log(f"{entity}/body", rr.Arrows3D(vectors=np.eye(3) * 0.2, colors=[[255, 0, 0], [0, 200, 0], [0, 0, 255]]),
            static=True)


def log_camera(rec: Any, entity: str, cam: RerunCamera, color: Sequence[int] | None = None,
               image_plane_distance: float | None = None) -> None:
    """Static camera pose T_bc under its body entity and its Pinhole (optical RDF: the frustum) at ``entity``;
    color (RGB) and image_plane_distance [m] of the frustum (None: rerun's defaults)."""
    import rerun as rr

    T_bc = np.asarray(cam.T_bc, dtype=float)
    if T_bc.shape != (4, 4):
        raise RerunLogError(f"camera T_bc must be (4, 4), got {T_bc.shape}")
    rec.log(entity, rr.Transform3D(translation=T_bc[:3, 3], mat3x3=T_bc[:3, :3]), static=True)
    extra = {k: v for k, v in (("color", color), ("image_plane_distance", image_plane_distance)) if v is not None}
    rec.log(entity, rr.Pinhole(image_from_camera=cam.K, resolution=[cam.width, cam.height],
                               camera_xyz=rr.ViewCoordinates.RDF, **extra), static=True)


def write_rerun(path: str | os.PathLike[str], flight: Mapping[str, Any],
                room_boxes: Sequence[tuple[Sequence[float], Sequence[float]]],
                camera: RerunCamera | Mapping[str, Any] | None = None, app_id: str = "phonepilot") -> Path:
    """Write a flight as an ``.rrd`` file at ``path`` (atomically) and return the path.

    flight: ``t`` (N,) [s], ``p_w`` (N, 3), ``q_wxyz`` (N, 4) true pose, ``p_d`` (N, 3) setpoint;
    optional ``p_est`` (N, 3) with ``q_est`` (N, 4). room_boxes: axis-aligned (min, max) corners in W [m].
    camera: a :class:`RerunCamera` (or a mapping of its fields) for the frustum and images.
    """
    import rerun as rr  # heavy import, only here

    t = _arr(flight, "t", None, None)
    n = t.shape[0]
    p_w, q = _arr(flight, "p_w", n, 3), _arr(flight, "q_wxyz", n, 4)
    p_d = _arr(flight, "p_d", n, 3)
    p_est = _arr(flight, "p_est", n, 3) if "p_est" in flight else None
    q_est = _arr(flight, "q_est", n, 4) if "q_est" in flight else None
    _check_boxes(room_boxes)  # bad boxes fail before a file is made
    cam = RerunCamera(**camera) if isinstance(camera, Mapping) else camera
    if cam is not None:
        T_bc = np.asarray(cam.T_bc, dtype=float)
        if T_bc.shape != (4, 4):
            raise RerunLogError(f"camera T_bc must be (4, 4), got {T_bc.shape}")
        for k, (_, img) in enumerate(cam.images):
            img = np.asarray(img)
            if img.shape != (cam.height, cam.width, 3) or img.dtype != np.uint8:
                raise RerunLogError(f"camera image {k} must be ({cam.height}, {cam.width}, 3) uint8, "
                                    f"got {img.shape} {img.dtype}")

    path = Path(path)
    tmp = temp_path_beside(path)
    rec = rr.RecordingStream(app_id, make_default=False, make_thread_default=False)
    ok = False
    try:
        rec.set_log_time_enabled(False)  # sim time only: no wall clock in the recording
        rec.set_log_tick_enabled(False)
        rec.save(tmp)
        log_world(rec, room_boxes)
        rec.log("world/path/flown", rr.LineStrips3D([p_w], colors=[31, 119, 180], radii=0.005), static=True)
        rec.log("world/path/setpoint", rr.LineStrips3D([p_d], colors=[20, 20, 20], radii=0.003), static=True)
        times = [rr.TimeColumn(TIMELINE, duration=t)]
        rec.send_columns("world/vehicle", indexes=times,
                         columns=rr.Transform3D.columns(translation=p_w, quaternion=xyzw(q)))
        log_body(rec, "world/vehicle")
        if p_est is not None:
            rec.log("world/path/estimate", rr.LineStrips3D([p_est], colors=[44, 160, 44], radii=0.003),
                    static=True)
            cols = (rr.Transform3D.columns(translation=p_est, quaternion=xyzw(q_est)) if q_est is not None
                    else rr.Transform3D.columns(translation=p_est))
            rec.send_columns("world/estimate", indexes=times, columns=cols)
        rec.send_columns("plots/position_error_m", indexes=times,
                         columns=rr.Scalars.columns(scalars=np.linalg.norm(p_w - p_d, axis=1)))
        if cam is not None:
            log_camera(rec, "world/vehicle/camera", cam)
            for ti, img in cam.images:
                rec.set_time(TIMELINE, duration=float(ti))
                rec.log("world/vehicle/camera", rr.Image(np.asarray(img)))
        rec.flush()
        rec.disconnect()
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise RerunLogError(f"rerun wrote nothing to {tmp}")
        os.replace(tmp, path)
        ok = True
    finally:
        if not ok:
            rec.disconnect()
            tmp.unlink(missing_ok=True)
    return path
