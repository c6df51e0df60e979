"""A flight written as a rerun .rrd is non-empty, starts with rerun's magic and reads back."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evaluation.rerun_log import RerunCamera, RerunLogError, write_rerun

ROOM = [((-2.5, -2.0, -5.0), (2.5, 2.0, 0.0)), ((1.0, 1.0, -1.0), (1.5, 1.5, 0.0))]  # room, a pillar


def flight(n: int = 400) -> dict[str, np.ndarray]:
    t = np.arange(n) * 0.005
    p = np.c_[np.sin(t), np.cos(t) - 1.0, -1.0 - 0.1 * t]
    yaw = 0.5 * t
    q = np.c_[np.cos(yaw / 2), 0 * t, 0 * t, np.sin(yaw / 2)]
    return {"t": t, "p_w": p, "q_wxyz": q, "p_d": p + 0.01, "p_est": p + 0.02, "q_est": q}


@pytest.fixture(autouse=True)
def _home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HOME", str(tmp_path))


def test_rrd_written_and_readable(tmp_path: Path) -> None:
    imgs = [(0.1, np.zeros((24, 32, 3), np.uint8)), (0.5, np.full((24, 32, 3), 200, np.uint8))]
    cam = RerunCamera.forward_looking(32, 24, 70.0, images=imgs)
    out = write_rerun(tmp_path / "flight.rrd", flight(), ROOM, cam)
    assert out == tmp_path / "flight.rrd" and out.stat().st_size > 1000
    assert out.read_bytes()[:4] == b"RRF2"  # rerun's file magic
    assert not list(tmp_path.glob(".*tmp"))

    from rerun.chunk import RrdReader

    reader = RrdReader(out)
    assert [r.application_id for r in reader.recordings()] == ["phonepilot"]
    chunks = reader.stream().to_chunks()
    rows: dict[str, int] = {}
    for c in chunks:
        rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
    for e in ("/world", "/world/room", "/world/path/flown", "/world/path/setpoint", "/world/path/estimate",
              "/world/vehicle", "/world/estimate", "/world/vehicle/camera", "/plots/position_error_m"):
        assert e in rows, e
    timed = [c for c in chunks if c.entity_path == "/world/vehicle" and not c.is_static]
    assert sum(c.num_rows for c in timed) == 400 and all(c.timeline_names == ["sim_time"] for c in timed)
    cam_timed = [c for c in chunks if c.entity_path == "/world/vehicle/camera" and not c.is_static]
    assert sum(c.num_rows for c in cam_timed) == 2


def test_camera_as_mapping_and_no_camera(tmp_path: Path) -> None:
    f = flight(50)
    del f["p_est"], f["q_est"]
    cam = dict(width=32, height=24, fx=20.0, fy=20.0, cx=16.0, cy=12.0, T_bc=np.eye(4))
    assert write_rerun(tmp_path / "a.rrd", f, ROOM, cam).stat().st_size > 0
    assert write_rerun(tmp_path / "b.rrd", f, []).stat().st_size > 0


def test_bad_input_raises_and_leaves_nothing(tmp_path: Path) -> None:
    f = flight(10)
    with pytest.raises(RerunLogError, match="p_d"):
        write_rerun(tmp_path / "x.rrd", {**f, "p_d": np.zeros((9, 3))}, ROOM)
    with pytest.raises(RerunLogError, match="room box 0"):
        write_rerun(tmp_path / "x.rrd", f, [((0, 0, 0), (-1, 1, 1))])
    cam = RerunCamera.forward_looking(32, 24, images=[(0.0, np.zeros((24, 32), np.uint8))])
    with pytest.raises(RerunLogError, match="image 0"):
        write_rerun(tmp_path / "x.rrd", f, ROOM, cam)
    assert not list(tmp_path.glob("*.rrd")) and not list(tmp_path.glob(".*tmp"))
