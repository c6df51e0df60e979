"""The onboard app's vehicle behind the GCS server (bridge/vehicle_api.py Vehicle): modes, arming, the plan the
position loop flies, telemetry from the VIO estimate.

Modes (PX4 names): on the ground POSCTL; take-off AUTO.TAKEOFF, then AUTO.LOITER (hover at the altitude);
AUTO.MISSION flies the uploaded waypoints by minimum snap from the current hover (MISSION_CURRENT /
MISSION_ITEM_REACHED from the planned times), then AUTO.LOITER; AUTO.LAND descends, and on the floor the vehicle
disarms after COM_DISARM_LAND seconds (then POSCTL). An experiment (MAV_CMD_PHONEPILOT_EXPERIMENT) flies as
AUTO.MISSION and lands. POSCTL or AUTO.LOITER in the air: hover at the current setpoint. A diverged estimator:
hold, then land (phonepilot/failsafe.py hold_and_land), and no new flight until restart. Arming needs the phone's
sensors, a ready estimator and a live autopilot link (``autopilot_ok``: the app clears it while nothing accepted
has come from the autopilot for a while: the link is down, or the two ends hold different signing keys).

All methods run on the app's loop thread and return at once. Times are the sim clock of the phone IMU [s].

Floods: a new flight plan (take-off, mission, experiment) is computed on the loop thread (up to ~0.2 s for an
experiment), so one is made at most every PLAN_INTERVAL_S; a request sooner is denied ("busy", counted in
``busy_refusals``). Landing is never refused for this, and a LAND while landing keeps the landing under way.
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

from bridge.codec import MAV
from bridge.mission import BoxGeofence, GeoHome, Waypoint, WaypointCheck
from bridge.modes import AUTO_LAND, AUTO_LOITER, AUTO_MISSION, AUTO_TAKEOFF, OFFBOARD, POSCTL, FlightMode
from bridge.params import ParamTable
from bridge.vehicle_api import (ACCEPTED, CommandResult, StatusQueue, VehicleHealth, VehicleTelemetry,
                                denied)
from control import so3
from control.minsnap import Limits
from control.planner import MissionOptions
from phonepilot.experiments import GROUND_Z
from phonepilot.failsafe import FailsafeOptions, hold_and_land
from phonepilot.onboard import plans
from phonepilot.onboard.plans import Plan, PlanError
from phonepilot.phone import StateEstimate

GROUND = (MAV.MAV_LANDED_STATE_ON_GROUND,)
PREFLIGHT_DISARM_S = 10.0
"""Armed on the ground without a take-off for this long: disarm (PX4's COM_DISARM_PRFLT) [s]."""
TAKEOFF_GROUND_S = 0.1
"""Motors off this long after a take-off command: the estimator's static start ends there [s]."""
PLAN_INTERVAL_S = 1.0
"""At most one new flight plan (take-off, mission, experiment) this often [s] (see Floods)."""


class OnboardVehicle:
    """params: the server's ParamTable (MIS_TAKEOFF_ALT, MPC_XY_CRUISE, MPC_LAND_SPEED, COM_DISARM_LAND read
    live); fence_lo / fence_hi (3,) the room's flight box NED [m]; pad_p_w (3,), pad_yaw: where the vehicle
    stands; on_takeoff(t): called with the motors' start time of a take-off (the estimator's static start)."""

    def __init__(self, params: ParamTable, fence_lo, fence_hi, pad_p_w, pad_yaw: float,
                 on_takeoff: Callable[[float], None] | None = None, home: GeoHome = GeoHome(),
                 status: StatusQueue | None = None):
        self.home = home
        self.params = params
        self.fence_lo, self.fence_hi = np.asarray(fence_lo, float), np.asarray(fence_hi, float)
        self.fence = BoxGeofence(float(self.fence_lo[0]), float(self.fence_hi[0]), float(self.fence_lo[1]),
                                 float(self.fence_hi[1]), 0.2, float(-self.fence_lo[2]))
        self.on_takeoff = on_takeoff
        self.status = status if status is not None else StatusQueue()
        self.t = 0.0
        self.est = StateEstimate(0.0, np.asarray(pad_p_w, float), np.zeros(3), so3.from_euler_zyx(0, 0, pad_yaw))
        self.omega_b = np.zeros(3)
        self.armed = False
        self.mode: FlightMode = POSCTL
        self.landed = MAV.MAV_LANDED_STATE_ON_GROUND
        self.plan: Plan = plans.ground(0.0, pad_p_w, pad_yaw)
        self.mission_current = -1
        self.mission_reached = -1
        self.failsafe_reason = ""
        self.failsafe_options = FailsafeOptions()
        self.sensors_ok = False
        self.estimator_ready = False
        """Enough IMU seen on the pad for the static start, and the backend alive."""
        self.autopilot_ok = True
        """Messages from the autopilot arrive (set by the app; True: not monitored)."""
        self.estimator_started = False
        self._t_landed: float | None = None
        self._t_armed = 0.0
        self._t_plan = -math.inf  # when the last flight plan was computed [s]
        self.busy_refusals = 0
        self.events: list[tuple[float, str]] = []

    # ------------------------------------------------------------------ helpers
    def _yaw(self) -> float:
        return float(so3.euler_zyx(self.est.R_wb)[2])

    def _setpoint(self) -> tuple[np.ndarray, float]:
        """Where the plan is now (position, yaw): what a hover or a new plan starts from."""
        d = self.plan.sample(self.t)
        return np.asarray(d.p_w, float).copy(), float(d.yaw)

    def _set_plan(self, plan: Plan, mode: FlightMode, landed: int | None = None) -> None:
        self.plan = plan
        self.mode = mode
        if landed is not None:
            self.landed = landed
        self.mission_current = -1
        self.events.append((self.t, f"{mode.name}: {plan.kind}"))

    def _airborne(self) -> bool:
        return self.landed != MAV.MAV_LANDED_STATE_ON_GROUND

    @property
    def idle(self) -> bool:
        """Disarmed on the ground: what reconfiguring the estimator needs."""
        return not self.armed and not self._airborne()

    def _can_fly(self) -> CommandResult | None:
        if self.failsafe_reason:
            return denied(f"estimator failsafe: {self.failsafe_reason}"[:200])
        if not self.armed:
            return denied("not armed")
        if not self.estimator_ready:
            return denied("estimator not ready (sensors or VIO backend)")
        return None

    def _plan_slot(self) -> CommandResult | None:
        """None if a new flight plan may be computed now (and takes the slot), else the denial."""
        wait = self._t_plan + PLAN_INTERVAL_S - self.t
        if wait > 0.0:
            self.busy_refusals += 1
            return denied(f"busy: a flight plan was made {self.t - self._t_plan:.2f} s ago (one per "
                          f"{PLAN_INTERVAL_S:g} s)")
        self._t_plan = self.t
        return None

    def _limits(self) -> Limits:
        return Limits(float(self.params.get("MPC_XY_CRUISE")), 2.0, math.radians(20.0))

    def _land_speed(self) -> float:
        return float(self.params.get("MPC_LAND_SPEED"))

    def _start_motors(self) -> float:
        """Time the new plan's motors start (after TAKEOFF_GROUND_S on the pad); tell the estimator."""
        t_start = self.t + TAKEOFF_GROUND_S
        if self.on_takeoff is not None:
            self.on_takeoff(t_start)
        return t_start

    def _inside_fence(self, p_w) -> bool:
        """The estimate inside the room's flight box, horizontally and below its ceiling (the pad, below the
        box's floor, is inside)."""
        lo, hi = self.fence_lo, self.fence_hi
        return bool(lo[0] <= p_w[0] <= hi[0] and lo[1] <= p_w[1] <= hi[1] and p_w[2] >= lo[2])

    # ------------------------------------------------------------------ Vehicle protocol
    def telemetry(self) -> VehicleTelemetry:
        e = self.est
        ok_pos = self.sensors_ok and not self.failsafe_reason
        ap = self.autopilot_ok
        health = VehicleHealth(gyro=self.sensors_ok, accel=self.sensors_ok, mag=True, position=ok_pos,
                               attitude_control=ap, position_control=ok_pos,
                               motors=ap, prearm=ok_pos and self.estimator_ready and ap,
                               geofence=self._inside_fence(e.p_w))
        return VehicleTelemetry(self.t, np.asarray(e.p_w, float), np.asarray(e.v_w, float),
                                so3.rot_to_quat(e.R_wb), self.omega_b.copy(), self.armed, self.landed, self.mode,
                                health, self.mission_current, self.mission_reached)

    def arm(self) -> CommandResult:
        if self.armed:
            return ACCEPTED
        if self._airborne():
            return denied("arm: not on the ground")
        if self.failsafe_reason:
            return denied(f"arm: estimator failsafe: {self.failsafe_reason}"[:200])
        if not (self.sensors_ok and self.estimator_ready):
            return denied("arm: estimator not ready (sensors or VIO backend)")
        if not self.autopilot_ok:
            return denied("arm: no messages from the autopilot (link down or signing key mismatch)")
        self.armed = True
        self._t_landed = None
        self._t_armed = self.t
        return ACCEPTED

    def disarm(self, force: bool) -> CommandResult:
        if self._airborne() and not force:
            return denied("disarm: in the air (force with 21196)")
        self._disarm()
        return ACCEPTED

    def _disarm(self) -> None:
        self.armed = False
        self._set_plan(plans.ground(self.t, self.est.p_w, self._yaw()), POSCTL, MAV.MAV_LANDED_STATE_ON_GROUND)

    def takeoff(self, altitude_m: float) -> CommandResult:
        bad = self._can_fly()
        if bad is not None:
            return bad
        f = self.fence
        if not f.alt_min <= altitude_m <= f.alt_max:
            return denied(f"take-off altitude {altitude_m:g} m outside [{f.alt_min:g}, {f.alt_max:g}] m")
        busy = self._plan_slot()
        if busy is not None:
            return busy
        if self._airborne():  # in the air: climb or descend to the altitude, then hold
            p, yaw = self._setpoint()
            wp = Waypoint(0, MAV.MAV_CMD_NAV_WAYPOINT, np.array([p[0], p[1], -altitude_m]))
            try:
                plan = plans.waypoints(self.t, p, yaw, [wp], Limits(0.5, 1.5, math.radians(15.0)),
                                       self.fence_lo, self.fence_hi, False, altitude_m)
            except PlanError as e:
                return denied(str(e)[:200])
            self._set_plan(plan, AUTO_TAKEOFF)
            return ACCEPTED
        try:
            plan = plans.takeoff(self.t + TAKEOFF_GROUND_S, self.est.p_w, self._yaw(), altitude_m)
        except PlanError as e:
            return denied(str(e)[:200])
        self._start_motors()
        self._set_plan(plan, AUTO_TAKEOFF, MAV.MAV_LANDED_STATE_TAKEOFF)
        return ACCEPTED

    def land(self) -> CommandResult:
        if not self._airborne() or (self.mode == AUTO_LAND and self.landed == MAV.MAV_LANDED_STATE_LANDING):
            return ACCEPTED  # on the ground, or landing already: the landing under way goes on
        p, yaw = self._setpoint()
        self._set_plan(plans.land(self.t, p, yaw, self._land_speed()), AUTO_LAND, MAV.MAV_LANDED_STATE_LANDING)
        return ACCEPTED

    def set_mode(self, mode: FlightMode) -> CommandResult:
        if mode == AUTO_LAND:
            return self.land()
        if mode == AUTO_TAKEOFF:
            return self.takeoff(float(self.params.get("MIS_TAKEOFF_ALT")))
        if mode == OFFBOARD:
            return denied("OFFBOARD: no external setpoint source on this vehicle")
        if mode in (POSCTL, AUTO_LOITER):
            if self._airborne():
                p, yaw = self._setpoint()
                self._set_plan(plans.hover(self.t, p, yaw), mode)
            else:
                self.mode = mode
            return ACCEPTED
        return denied(f"mode {mode.name} not supported")

    def run_experiment(self, experiment: int, speed_m_s: float) -> CommandResult:
        bad = self._can_fly()
        if bad is not None:
            return bad
        speed = float(self.params.get("PP_EXP_SPEED")) if math.isnan(speed_m_s) else float(speed_m_s)
        busy = self._plan_slot()
        if busy is not None:
            return busy
        on_ground = not self._airborne()
        p, yaw = (self.est.p_w, self._yaw()) if on_ground else self._setpoint()
        t0 = self.t + (TAKEOFF_GROUND_S if on_ground else 0.0)
        try:
            plan = plans.experiment(t0, p, yaw, int(experiment), speed, self.fence_lo, self.fence_hi, on_ground)
        except PlanError as e:
            return denied(str(e)[:200])
        if on_ground:
            self._start_motors()
        self._set_plan(plan, AUTO_MISSION, MAV.MAV_LANDED_STATE_TAKEOFF if on_ground else None)
        self.status.push(f"experiment {plans.EXPERIMENT_NAMES[int(experiment)]} at {speed:g} m/s, "
                         f"{plan.mission.duration:.0f} s")
        return ACCEPTED

    def start_mission(self, waypoints: Sequence[Waypoint]) -> CommandResult:
        bad = self._can_fly() or self._plan_slot()
        if bad is not None:
            return bad
        on_ground = not self._airborne()
        p, yaw = (self.est.p_w, self._yaw()) if on_ground else self._setpoint()
        t0 = self.t + (TAKEOFF_GROUND_S if on_ground else 0.0)
        try:
            plan = plans.waypoints(t0, p, yaw, waypoints, self._limits(), self.fence_lo, self.fence_hi, on_ground,
                                   float(self.params.get("MIS_TAKEOFF_ALT")), self._land_speed())
        except PlanError as e:
            return denied(str(e)[:200])
        if on_ground:
            self._start_motors()
        self._set_plan(plan, AUTO_MISSION, MAV.MAV_LANDED_STATE_TAKEOFF if on_ground else None)
        self.mission_current = waypoints[0].seq if waypoints else -1
        return ACCEPTED

    def validate_waypoint(self, wp: Waypoint, previous: Waypoint | None) -> WaypointCheck:
        return self.fence(wp, previous)

    # ------------------------------------------------------------------ the loop
    def failsafe(self, reason: str) -> None:
        """The estimator diverged: hold and land (if flying), refuse new flights."""
        if self.failsafe_reason:
            return
        self.failsafe_reason = reason
        self.status.push(f"estimator failsafe: {reason}"[:200], MAV.MAV_SEVERITY_CRITICAL)
        if self._airborne() or self.plan.phase_at(self.t) not in ("ground", "done"):
            sm = hold_and_land(self.t, self.est.p_w, self.est.R_wb, MissionOptions(ground_z=GROUND_Z),
                               self.failsafe_options)
            self._set_plan(Plan(sm.mission, sm.t0, "land", end_phase="done"), AUTO_LAND,
                           MAV.MAV_LANDED_STATE_LANDING)

    def update(self, t: float, est: StateEstimate, omega_b: np.ndarray) -> Plan:
        """One control step at t [s] with the estimate: mode changes the plan's progress implies. Returns the
        plan the position loop flies now."""
        self.t, self.est, self.omega_b = t, est, np.asarray(omega_b, float)
        plan = self.plan
        phase = plan.phase_at(t)
        if plan.reached:
            done = [s for tr, s in plan.reached if tr <= t - plan.t0 + 1e-9]
            nxt = [s for tr, s in plan.reached if tr > t - plan.t0 + 1e-9]
            if done:
                self.mission_reached = done[-1]
            self.mission_current = nxt[0] if nxt else -1
        if self.landed == MAV.MAV_LANDED_STATE_TAKEOFF and phase not in ("ground", "takeoff"):
            self.landed = MAV.MAV_LANDED_STATE_IN_AIR
        if self.mode == AUTO_TAKEOFF and t > plan.t_end:
            self.mode = AUTO_LOITER
        elif self.mode == AUTO_MISSION and phase == "land":
            self.mode, self.landed = AUTO_LAND, MAV.MAV_LANDED_STATE_LANDING
        elif self.mode == AUTO_MISSION and t > plan.t_end and plan.end_phase == "hover":
            self.mode = AUTO_LOITER
            self.mission_current = -1
        if plan.end_phase == "done" and t > plan.t_end and self._airborne():
            self.landed = MAV.MAV_LANDED_STATE_ON_GROUND
            self._t_landed = t
            self.status.push("landed")
        if self.armed and not self._airborne() and self.plan.phase_at(t) in ("ground", "done"):
            if self._t_landed is not None:
                delay = float(self.params.get("COM_DISARM_LAND"))
                if delay > 0.0 and t - self._t_landed >= delay:
                    self._disarm()
            elif t - self._t_armed >= PREFLIGHT_DISARM_S:
                self._disarm()
        if not self.armed and plan.kind != "ground":
            self._disarm()
        return self.plan
