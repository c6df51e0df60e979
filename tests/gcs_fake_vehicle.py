"""A kinematic stand-in vehicle behind a GcsServer on a real UDP port, for the GCS tests (not a test file).

FakeVehicle: take-off climbs at 0.5 m/s then holds (AUTO.LOITER, as PX4 does after take-off); landing descends
at 0.5 m/s and disarms on the floor; a mission flies straight legs at ``cruise_m_s``; every rate is scaled by
``time_scale`` so tests need not wait out real seconds. ``ServerThread`` steps vehicle and server at ~100 Hz.
"""
from __future__ import annotations

import threading
import time
from typing import Sequence

import numpy as np

from bridge.codec import MAV
from bridge.gcs_server import GcsOptions, GcsServer
from bridge.mission import BoxGeofence, GeoHome, Waypoint, WaypointCheck
from bridge.modes import AUTO_LAND, AUTO_LOITER, AUTO_MISSION, AUTO_TAKEOFF, POSCTL, FlightMode
from bridge.udp import UdpTransport
from bridge.vehicle_api import ACCEPTED, CommandResult, VehicleTelemetry, denied

CLIMB_M_S = 0.5


class FakeVehicle:
    def __init__(self, time_scale: float = 1.0, cruise_m_s: float = 1.0, fence: BoxGeofence = BoxGeofence()):
        self.home = GeoHome()
        self.time_scale = time_scale
        self.cruise = cruise_m_s
        self.fence = fence
        self.lock = threading.Lock()
        self.t = 0.0
        self.p = np.zeros(3)
        self.v = np.zeros(3)
        self.armed = False
        self.mode: FlightMode = POSCTL
        self.landed = MAV.MAV_LANDED_STATE_ON_GROUND
        self.target_alt = 0.0
        self.waypoints: list[Waypoint] = []
        self.wp_index = 0
        self.mission_current = -1
        self.mission_reached = -1
        self.calls: list[tuple] = []

    # ------------------------------------------------------------------ Vehicle protocol
    def telemetry(self) -> VehicleTelemetry:
        with self.lock:
            return VehicleTelemetry(self.t, self.p.copy(), self.v.copy(), np.array([1.0, 0.0, 0.0, 0.0]),
                                    np.zeros(3), self.armed, self.landed, self.mode,
                                    mission_current=self.mission_current, mission_reached=self.mission_reached,
                                    battery_v=12.3, battery_remaining=80)

    def arm(self) -> CommandResult:
        self.calls.append(("arm",))
        with self.lock:
            if self.landed != MAV.MAV_LANDED_STATE_ON_GROUND:
                return denied("arm: not on the ground")
            self.armed = True
        return ACCEPTED

    def disarm(self, force: bool) -> CommandResult:
        self.calls.append(("disarm", force))
        with self.lock:
            if self.landed != MAV.MAV_LANDED_STATE_ON_GROUND and not force:
                return denied("disarm: in the air")
            self.armed = False
        return ACCEPTED

    def takeoff(self, altitude_m: float) -> CommandResult:
        self.calls.append(("takeoff", altitude_m))
        with self.lock:
            if not self.armed:
                return denied("take-off: not armed")
            if not self.fence.alt_min <= altitude_m <= self.fence.alt_max:
                return denied(f"take-off altitude {altitude_m} m outside the room")
            self.target_alt = altitude_m
            self.mode = AUTO_TAKEOFF
            self.landed = MAV.MAV_LANDED_STATE_TAKEOFF
        return ACCEPTED

    def land(self) -> CommandResult:
        self.calls.append(("land",))
        with self.lock:
            if self.landed == MAV.MAV_LANDED_STATE_ON_GROUND:
                return ACCEPTED
            self.mode = AUTO_LAND
            self.landed = MAV.MAV_LANDED_STATE_LANDING
        return ACCEPTED

    def set_mode(self, mode: FlightMode) -> CommandResult:
        self.calls.append(("set_mode", mode))
        if mode == AUTO_LAND:
            return self.land()
        with self.lock:
            self.mode = mode
        return ACCEPTED

    def run_experiment(self, experiment: int, speed_m_s: float) -> CommandResult:
        self.calls.append(("experiment", experiment, speed_m_s))
        return ACCEPTED

    def start_mission(self, waypoints: Sequence[Waypoint]) -> CommandResult:
        self.calls.append(("start_mission", [w.seq for w in waypoints]))
        with self.lock:
            if not self.armed:
                return denied("mission: not armed")
            self.waypoints = list(waypoints)
            self.wp_index = 0
            self.mission_current = self.waypoints[0].seq
            self.mode = AUTO_MISSION
            if self.landed == MAV.MAV_LANDED_STATE_ON_GROUND:
                self.landed = MAV.MAV_LANDED_STATE_TAKEOFF
        return ACCEPTED

    def validate_waypoint(self, wp: Waypoint, previous: Waypoint | None) -> WaypointCheck:
        return self.fence(wp, previous)

    # ------------------------------------------------------------------ kinematics
    def advance(self, dt_wall: float) -> None:
        dt = dt_wall * self.time_scale
        with self.lock:
            self.t += dt
            if self.mode == AUTO_TAKEOFF:
                self._move_to(np.array([self.p[0], self.p[1], -self.target_alt]), CLIMB_M_S, dt)
                if self._at(np.array([self.p[0], self.p[1], -self.target_alt])):
                    self.mode, self.landed = AUTO_LOITER, MAV.MAV_LANDED_STATE_IN_AIR
            elif self.mode == AUTO_LAND:
                self._descend(dt)
            elif self.mode == AUTO_MISSION and self.wp_index < len(self.waypoints):
                wp = self.waypoints[self.wp_index]
                if wp.command == MAV.MAV_CMD_NAV_LAND:
                    self.mode, self.landed = AUTO_LAND, MAV.MAV_LANDED_STATE_LANDING
                    self.mission_reached, self.mission_current = wp.seq, -1
                    return
                goal = np.where(np.isnan(wp.p_w), self.p, wp.p_w)
                self._move_to(goal, self.cruise, dt)
                if self.p[2] < -0.05:
                    self.landed = MAV.MAV_LANDED_STATE_IN_AIR
                if self._at(goal):
                    self.mission_reached = wp.seq
                    self.wp_index += 1
                    if self.wp_index < len(self.waypoints):
                        self.mission_current = self.waypoints[self.wp_index].seq
                    else:
                        self.mission_current = -1
                        self.mode = AUTO_LOITER
            else:
                self.v[:] = 0.0

    def _at(self, goal: np.ndarray) -> bool:
        return float(np.linalg.norm(goal - self.p)) < 1e-3

    def _move_to(self, goal: np.ndarray, speed: float, dt: float) -> None:
        d = goal - self.p
        n = float(np.linalg.norm(d))
        step = min(n, speed * dt)
        self.v = d / n * speed if n > 1e-9 else np.zeros(3)
        self.p = goal.copy() if step >= n else self.p + d / n * step

    def _descend(self, dt: float) -> None:
        self.p[2] = min(0.0, self.p[2] + CLIMB_M_S * dt)
        self.v = np.array([0.0, 0.0, CLIMB_M_S])
        if self.p[2] >= 0.0:
            self.v[:] = 0.0
            self.landed, self.armed, self.mode = MAV.MAV_LANDED_STATE_ON_GROUND, False, POSCTL


class ServerThread:
    """A FakeVehicle + GcsServer on UdpTransport(bind=127.0.0.1:0, peer), stepped in a thread at rate_hz."""

    def __init__(self, vehicle: FakeVehicle | None = None, options: GcsOptions = GcsOptions(),
                 peer: tuple[str, int] | None = None, rate_hz: float = 100.0):
        self.vehicle = vehicle or FakeVehicle()
        self.transport = UdpTransport(bind=("127.0.0.1", 0), peer=peer)
        self.server = GcsServer(self.vehicle, self.transport, options)
        self.port = self.transport.address[1]
        self.period = 1.0 / rate_hz
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.server_lock = threading.Lock()

    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            self.vehicle.advance(now - last)
            last = now
            with self.server_lock:
                self.server.step(now)
            self._stop.wait(self.period)

    def __enter__(self) -> "ServerThread":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.transport.close()
