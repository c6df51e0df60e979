"""Crash detection on the true state (left the room, hit a wall, a hard or tipped touch-down), shared by the
lockstep runner and the real-time sim."""
from __future__ import annotations

import numpy as np


class CrashCheck:
    """Call :meth:`check` every ~20 ms on a freshly read state of ``vehicle`` (sim.vehicle.Vehicle).

    room: an object with ``contains(p_w, margin)`` or None. A touch-down counts as a crash when the vertical
    speed at the last check before the first contact exceeded ``floor_speed_limit`` [m/s] (at contact
    pybullet has already stopped the body)."""

    def __init__(self, vehicle, room=None, floor_speed_limit: float = 1.5):
        self.vehicle = vehicle
        self.room = room
        self.floor_speed_limit = floor_speed_limit
        self.v_before_contact = 0.0
        """Vertical speed (NED, + down) [m/s] at the last check without contact."""

    def check(self, s) -> tuple[bool, str]:
        """(crashed, reason) for state ``s`` (p_w, v_w, R_wb)."""
        if not np.all(np.isfinite(s.p_w)):
            return True, "non-finite state"
        if self.room is not None and not self.room.contains(s.p_w, 0.0):
            return True, f"left the room at p_w = {np.round(s.p_w, 2).tolist()}"
        if s.p_w[2] > 0.5:
            return True, "fell through the floor"
        touching = self.vehicle.touching()
        for normal_w in touching:
            if abs(normal_w[2]) < 0.7:
                return True, f"hit a wall or obstacle at p_w = {np.round(s.p_w, 2).tolist()}"
            if self.v_before_contact > self.floor_speed_limit:
                return True, f"hit the floor at {self.v_before_contact:.1f} m/s"
            if s.R_wb[2, 2] < 0.5:
                return True, "tipped over on the floor"
        if not touching:
            self.v_before_contact = float(s.v_w[2])
        return False, ""
