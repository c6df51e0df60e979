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

Flight plans (take-off, mission, experiment) are computed by the ``planner`` (phonepilot/onboard/planner_thread.py):
the app's ThreadPlanner works off the loop (an experiment takes 0.1-0.3 s), so the command's answer is pending
(bridge/vehicle_api.py PendingResult; the server sends the ACK when it comes) while the vehicle flies on as it
was. The plan starts from the setpoint (a new plan starts at rest: a hover) and is put in place at the first
``update`` after it is done, timed from then; if the setpoint moved on more than REPLAN_M meanwhile (a command
during a climb), it is computed again from there. Its answer is ACCEPTED then, DENIED
if it cannot be flown (PlanError), FAILED if something replaced the plan meanwhile (a landing, a failsafe, a
disarm) or if planning took over PLAN_TIMEOUT_S. The default InlinePlanner plans at once (the answer is final).

Floods: one new flight plan at most every PLAN_INTERVAL_S and one at a time; a request sooner is denied ("busy",
counted in ``busy_refusals``). Landing is never refused for this, and a LAND while landing keeps the landing
under way.
"""
from __future__ import annotations

import math
from concurrent.futures import Future
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from bridge.codec import MAV
from bridge.mission import BoxGeofence, GeoHome, Waypoint, WaypointCheck
from bridge.modes import AUTO_LAND, AUTO_LOITER, AUTO_MISSION, AUTO_TAKEOFF, OFFBOARD, POSCTL, FlightMode
from bridge.params import ParamTable
from bridge.vehicle_api import (ACCEPTED, CommandResult, PendingResult, StatusQueue, VehicleHealth,
                                VehicleTelemetry, denied)
from control import so3
from control.minsnap import Limits
from control.planner import MissionOptions
from phonepilot.experiments import GROUND_Z
from phonepilot.failsafe import FailsafeOptions, hold_and_land
from phonepilot.onboard import plans
from phonepilot.onboard.planner_thread import InlinePlanner, Planner
from phonepilot.onboard.plans import Plan, PlanError
from phonepilot.phone import StateEstimate

GROUND = (MAV.MAV_LANDED_STATE_ON_GROUND,)
PREFLIGHT_DISARM_S = 10.0
"""Armed on the ground without a take-off for this long: disarm (PX4's COM_DISARM_PRFLT) [s]."""
TAKEOFF_GROUND_S = 0.1
"""Motors off this long after a take-off command: the estimator's static start ends there [s]."""
PLAN_INTERVAL_S = 1.0
"""At most one new flight plan (take-off, mission, experiment) this often [s] (see Floods)."""
PLAN_TIMEOUT_S = 5.0
"""A flight plan not done this long after its command is given up: the command FAILED [s]."""
REPLAN_M = 0.01
"""A plan from the air whose start the setpoint has left by more than this while it was computed is computed
again from the setpoint then [m] (a command during a climb or a mission; a hover does not move)."""


@dataclass
class _PlanJob:
    """A flight plan being computed by ``make(t, p_w, yaw)`` from ``p_start``: ``install(plan)`` puts it in place
    (on the loop thread) and answers; ``from_air``: it starts from the setpoint (else from the pad)."""

    what: str
    make: Callable[[float, np.ndarray, float], Plan]
    install: Callable[[Plan], CommandResult]
    from_air: bool
    p_start: np.ndarray
    generation: int
    t_submit: float
    pending: PendingResult
    future: Future | None = None


class OnboardVehicle:
    """params: the server's ParamTable (MIS_TAKEOFF_ALT, MPC_XY_CRUISE, MPC_LAND_SPEED, COM_DISARM_LAND read
    live); fence_lo / fence_hi (3,) the room's flight box NED [m]; pad_p_w (3,), pad_yaw: where the vehicle
    stands; on_takeoff(t): called with the motors' start time of a take-off (the estimator's static start);
    planner: where flight plans are computed (default InlinePlanner: at once; the app's: a ThreadPlanner)."""

    def __init__(self, params: ParamTable, fence_lo, fence_hi, pad_p_w, pad_yaw: float,
                 on_takeoff: Callable[[float], None] | None = None, home: GeoHome = GeoHome(),
                 status: StatusQueue | None = None, planner: Planner | None = None):
        self.planner: Planner = planner if planner is not None else InlinePlanner()
        self._job: _PlanJob | None = None
        self._generation = 0  # counts plans put in place: a job planned against an older one is stale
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
        self._generation += 1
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
        if self._job is not None:
            self.busy_refusals += 1
            return denied(f"busy: planning the {self._job.what} ({self.t - self._job.t_submit:.2f} s so far)")
        wait = self._t_plan + PLAN_INTERVAL_S - self.t
        if wait > 0.0:
            self.busy_refusals += 1
            return denied(f"busy: a flight plan was made {self.t - self._t_plan:.2f} s ago (one per "
                          f"{PLAN_INTERVAL_S:g} s)")
        self._t_plan = self.t
        return None

    def _plan(self, what: str, make: Callable[[float, np.ndarray, float], Plan],
              install: Callable[[Plan], CommandResult]) -> CommandResult:
        """Compute a flight plan ``make(t, p_w, yaw)`` on the planner, from the setpoint in the air, from the
        estimate on the pad; the command's result now, or pending."""
        from_air = self._airborne()
        p, yaw = self._setpoint() if from_air else (np.array(self.est.p_w, float), self._yaw())
        job = _PlanJob(what, make, install, from_air, p, self._generation, self.t, PendingResult())
        self._submit(job, p, yaw)
        res = self._finish(job) if job.future.done() else None
        if res is not None:
            return res
        self._job = job
        return CommandResult(MAV.MAV_RESULT_IN_PROGRESS, "", pending=job.pending)

    def _submit(self, job: _PlanJob, p: np.ndarray, yaw: float) -> None:
        t, job.p_start = self.t, p
        job.future = self.planner.submit(lambda: job.make(t, p, yaw))

    def _finish(self, job: _PlanJob, timed_out: bool = False) -> CommandResult | None:
        """Put a computed plan in place if nothing replaced the plan it started from; the command's result, or
        None if it is being computed again (the setpoint moved on meanwhile)."""
        if timed_out:
            res = CommandResult(MAV.MAV_RESULT_FAILED, f"{job.what}: no plan after {PLAN_TIMEOUT_S:g} s")
        elif job.generation != self._generation or self.failsafe_reason or not self.armed:
            res = CommandResult(MAV.MAV_RESULT_FAILED, f"{job.what}: superseded while planning ({self.mode.name})")
        else:
            try:
                plan = job.future.result()
            except PlanError as e:
                res = denied(str(e)[:200])
            except Exception as e:  # a bug in planning must not stop the loop
                res = CommandResult(MAV.MAV_RESULT_FAILED, f"{job.what}: {type(e).__name__}: {e}"[:200])
            else:
                p, yaw = self._setpoint()
                if job.from_air and float(np.linalg.norm(p - job.p_start)) > REPLAN_M:
                    self._submit(job, p, yaw)
                    return None
                res = job.install(plan)
        job.pending.result = res
        return res

    def _put_in_place(self, plan: Plan, mode: FlightMode, from_ground: bool) -> CommandResult:
        """A computed plan flown from now: from the pad after TAKEOFF_GROUND_S (the motors start then), else from
        this step."""
        if from_ground:
            self._set_plan(replace(plan, t0=self._start_motors()), mode, MAV.MAV_LANDED_STATE_TAKEOFF)
        else:
            self._set_plan(replace(plan, t0=self.t), mode)
        return ACCEPTED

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
        lo, hi = self.fence_lo, self.fence_hi
        if self._airborne():  # in the air: climb or descend to the altitude, then hold
            climb = Limits(0.5, 1.5, math.radians(15.0))

            def make_climb(t: float, p: np.ndarray, yaw: float) -> Plan:
                wp = Waypoint(0, MAV.MAV_CMD_NAV_WAYPOINT, np.array([p[0], p[1], -altitude_m]))
                return plans.waypoints(t, p, yaw, [wp], climb, lo, hi, False, altitude_m)

            return self._plan("take-off", make_climb, lambda plan: self._put_in_place(plan, AUTO_TAKEOFF, False))
        return self._plan("take-off", lambda t, p, yaw: plans.takeoff(t + TAKEOFF_GROUND_S, p, yaw, altitude_m),
                          lambda plan: self._put_in_place(plan, AUTO_TAKEOFF, True))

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
        dt = TAKEOFF_GROUND_S if on_ground else 0.0
        lo, hi, index = self.fence_lo, self.fence_hi, int(experiment)

        def install(plan: Plan) -> CommandResult:
            self.status.push(f"experiment {plans.EXPERIMENT_NAMES[index]} at {speed:g} m/s, "
                             f"{plan.mission.duration:.0f} s")
            return self._put_in_place(plan, AUTO_MISSION, on_ground)
        return self._plan("experiment", lambda t, p, yaw: plans.experiment(t + dt, p, yaw, index, speed, lo, hi,
                                                                          on_ground), install)

    def start_mission(self, waypoints: Sequence[Waypoint]) -> CommandResult:
        bad = self._can_fly() or self._plan_slot()
        if bad is not None:
            return bad
        on_ground = not self._airborne()
        dt = TAKEOFF_GROUND_S if on_ground else 0.0
        wps, limits, lo, hi = list(waypoints), self._limits(), self.fence_lo, self.fence_hi
        alt, land_speed = float(self.params.get("MIS_TAKEOFF_ALT")), self._land_speed()

        def install(plan: Plan) -> CommandResult:
            res = self._put_in_place(plan, AUTO_MISSION, on_ground)
            self.mission_current = wps[0].seq if wps else -1  # after _set_plan, which clears it
            return res
        return self._plan("mission", lambda t, p, yaw: plans.waypoints(t + dt, p, yaw, wps, limits, lo, hi, on_ground,
                                                                      alt, land_speed), install)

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
        job = self._job
        if job is not None and (job.future.done() or t - job.t_submit > PLAN_TIMEOUT_S):
            if self._finish(job, timed_out=not job.future.done()) is not None:
                self._job = None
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
