"""Flight plans computed off the loop (phonepilot/onboard/planner_thread.py, vehicle.py): while a plan is being
computed the vehicle flies on as it was and answers later; the plan is put in place timed from then (no jump);
a landing, a failsafe or a disarm in the meantime supersedes it; the GCS server withholds the command's ACK
until the answer, sends one, and does not run a copy of the command twice."""
import os
import threading
import time
from concurrent.futures import Future

os.environ["MAVLINK20"] = "1"

import numpy as np
import pytest

from bridge.codec import MAV, MavEndpoint
from bridge.gcs_server import GcsOptions, GcsServer, default_params
from bridge.modes import AUTO_LAND, AUTO_LOITER, AUTO_MISSION
from bridge.pipe import pipe_pair
from phonepilot.experiments import GROUND_Z
from phonepilot.onboard.planner_thread import InlinePlanner, ThreadPlanner
from phonepilot.onboard.plans import PlanError
from phonepilot.onboard.vehicle import PLAN_TIMEOUT_S, OnboardVehicle
from phonepilot.phone import StateEstimate

LO, HI = np.array([-2.0, -1.5, -3.0]), np.array([2.0, 1.5, 0.0])
HOVER = np.array([0.0, 0.0, -1.0])
FIGURE8, STEP = 1, 0


class GatedPlanner:
    """Holds each job until ``release()``, which runs it on the caller's thread: a plan that takes as long as the
    test wants."""

    def __init__(self):
        self.jobs: list[tuple] = []

    def submit(self, fn):
        fut = Future()
        self.jobs.append((fn, fut))
        return fut

    def release(self):
        fn, fut = self.jobs.pop(0)
        try:
            fut.set_result(fn())
        except BaseException as e:
            fut.set_exception(e)

    def close(self):
        pass


def _hovering(planner):
    """A vehicle hovering at 1 m (take-off planned at once), then planning with ``planner``; step(dt) runs one
    loop of a perfect follower."""
    v = OnboardVehicle(default_params(), LO, HI, [0.0, 0.0, GROUND_Z], 0.0)
    v.sensors_ok = v.estimator_ready = True
    clock = {"t": 0.0}

    def step(n=1):
        for _ in range(n):
            t = clock["t"]
            d = v.plan.sample(t)
            v.update(t, StateEstimate(t, np.asarray(d.p_w, float), np.asarray(d.v_w, float), np.eye(3)),
                     np.zeros(3))
            clock["t"] = t + 0.005
    assert v.arm().ok and v.takeoff(1.0).ok
    step(1200)
    assert v.mode == AUTO_LOITER
    v.planner = planner
    return v, step, clock


def test_a_plan_being_computed_leaves_the_hover_then_starts_from_it_without_a_jump():
    v, step, clock = _hovering(GatedPlanner())
    res = v.run_experiment(FIGURE8, 0.9)
    assert res.result == MAV.MAV_RESULT_IN_PROGRESS and res.pending is not None and res.pending.result is None
    step(60)  # 0.3 s of planning: the loop goes on, the hover stays
    assert v.mode == AUTO_LOITER and v.plan.kind == "takeoff"  # the take-off's plan, ended: its hover
    assert v.plan.sample(clock["t"]).p_w == pytest.approx(HOVER, abs=1e-9)
    busy = v.run_experiment(STEP, 1.0)  # one plan at a time
    assert busy.result == MAV.MAV_RESULT_DENIED and "planning the experiment" in busy.text
    assert len(v.planner.jobs) == 1
    v.planner.release()
    t_install = clock["t"]
    step()
    assert res.pending.result.ok and v.mode == AUTO_MISSION and v.plan.kind == "experiment"
    assert v.plan.t0 == pytest.approx(t_install)  # timed from when it was put in place
    assert v.plan.sample(t_install).p_w == pytest.approx(HOVER, abs=1e-9)  # from the hover: no jump
    assert any("experiment figure8 at 0.9 m/s" in s.text for s in v.status.pop(10))


def test_a_plan_asked_for_in_a_climb_is_computed_again_from_where_the_setpoint_went():
    v = OnboardVehicle(default_params(), LO, HI, [0.0, 0.0, GROUND_Z], 0.0, planner=GatedPlanner())
    v.sensors_ok = v.estimator_ready = True
    v.planner, gated = InlinePlanner(), v.planner
    assert v.arm().ok and v.takeoff(1.0).ok
    v.planner = gated
    t = 0.0

    def step():
        nonlocal t
        t += 0.005
        d = v.plan.sample(t)
        v.update(t, StateEstimate(t, np.asarray(d.p_w, float), np.zeros(3), np.eye(3)), np.zeros(3))
    for _ in range(300):  # 1.5 s into the climb
        step()
    v._t_plan = -1e9
    res = v.run_experiment(STEP, 1.0)
    p_asked = v.plan.sample(t).p_w.copy()
    replans = -1
    while res.pending.result is None:
        for _ in range(60):  # each plan takes 0.3 s
            step()
        assert len(gated.jobs) == 1 and t < 20.0
        gated.release()
        replans += 1
        step()
    assert replans >= 1  # computed again: the climb went on
    assert res.pending.result.ok and v.plan.kind == "experiment"
    p_start = v.plan.sample(t).p_w
    assert np.linalg.norm(p_start - p_asked) > 0.05  # not from where the command found the setpoint
    assert np.linalg.norm(p_start - v.plan.sample(t - 0.005).p_w) < 0.02  # from where it was when put in place


def test_a_landing_failsafe_or_disarm_while_planning_supersedes_the_plan():
    v, step, clock = _hovering(GatedPlanner())
    res = v.run_experiment(FIGURE8, 0.9)
    step(10)
    assert v.land().ok and v.mode == AUTO_LAND
    v.planner.release()
    step()
    assert res.pending.result.result == MAV.MAV_RESULT_FAILED and "superseded" in res.pending.result.text
    assert v.mode == AUTO_LAND and v.plan.kind == "land"

    v, step, clock = _hovering(GatedPlanner())
    res = v.start_mission([])  # an empty mission still needs a plan (it holds, then hovers)
    v.failsafe("test divergence")
    v.planner.release()
    step()
    assert res.pending.result.result == MAV.MAV_RESULT_FAILED and v.mode == AUTO_LAND

    v = OnboardVehicle(default_params(), LO, HI, [0.0, 0.0, GROUND_Z], 0.0, planner=GatedPlanner(),
                       on_takeoff=lambda t: starts.append(t))
    starts: list = []
    v.sensors_ok = v.estimator_ready = True
    assert v.arm().ok
    res = v.takeoff(1.0)
    assert res.pending is not None and starts == []  # the motors start with the plan, not before
    assert v.disarm(False).ok
    v.planner.release()
    v.update(0.01, v.est, np.zeros(3))
    assert res.pending.result.result == MAV.MAV_RESULT_FAILED and not v.armed and starts == []


def test_a_plan_that_cannot_be_flown_is_denied_and_one_that_never_comes_fails():
    v, step, clock = _hovering(GatedPlanner())

    def cannot():
        raise PlanError("cannot plan it")
    res = v._plan("experiment", lambda t, p, yaw: cannot(), lambda plan: pytest.fail("installed"))
    v.planner.release()
    step()
    assert res.pending.result.result == MAV.MAV_RESULT_DENIED and res.pending.result.text == "cannot plan it"
    assert v.mode == AUTO_LOITER

    v, step, clock = _hovering(GatedPlanner())
    v._t_plan = -1e9
    res = v.run_experiment(STEP, 1.0)
    step(int(PLAN_TIMEOUT_S / 0.005) + 2)  # never released
    assert res.pending.result.result == MAV.MAV_RESULT_FAILED and "no plan after" in res.pending.result.text
    assert v.mode == AUTO_LOITER and v.run_experiment(STEP, 1.0).pending is not None  # the slot is free again


def test_on_a_thread_the_loop_runs_while_the_plan_is_computed():
    planner = ThreadPlanner()
    try:
        v, step, clock = _hovering(planner)
        res = v.run_experiment(FIGURE8, 0.9)
        assert res.pending is not None
        loops_while_planning = 0
        deadline = time.monotonic() + 30.0
        while res.pending.result is None:
            assert time.monotonic() < deadline, "no plan in 30 s"
            step()
            loops_while_planning += res.pending.result is None
            time.sleep(0.001)
        assert res.pending.result.ok and v.mode == AUTO_MISSION and loops_while_planning > 0
        assert threading.current_thread() is threading.main_thread()
    finally:
        planner.close()


def test_the_server_withholds_the_ack_until_the_answer_and_runs_a_copy_once():
    v, step, clock = _hovering(GatedPlanner())
    params = default_params()
    gcs_end, srv_end = pipe_pair()
    srv = GcsServer(v, srv_end, GcsOptions(), params=params, status=v.status)
    gcs = MavEndpoint(gcs_end, 255, 190)

    def loop(messages=()):
        for m in messages:
            gcs.send(m)
        step()
        srv.step(clock["t"])
        return [m for m in gcs.poll() if m.get_type() == "COMMAND_ACK"]
    cmd = 31010  # the phonepilot experiment
    first = gcs.mav.command_long_encode(1, 1, cmd, 0, FIGURE8, 0.9, 0, 0, 0, 0, 0)
    again = gcs.mav.command_long_encode(1, 1, cmd, 1, FIGURE8, 0.9, 0, 0, 0, 0, 0)
    assert loop([first]) == []
    acks = [a for _ in range(20) for a in loop([again] if _ == 5 else [])]  # a retransmission meanwhile
    assert acks == [] and len(v.planner.jobs) == 1 and v.busy_refusals == 0 and srv.commands_handled == 1
    v.planner.release()
    acks = loop() + loop()
    assert [(a.command, a.result) for a in acks] == [(cmd, MAV.MAV_RESULT_ACCEPTED)]
    assert v.mode == AUTO_MISSION
    assert [(a.command, a.result) for a in loop([again])] == [(cmd, MAV.MAV_RESULT_ACCEPTED)]  # the ACK, again
    assert srv.commands_handled == 1


def test_inline_planning_answers_at_once():
    v, step, clock = _hovering(InlinePlanner())
    res = v.run_experiment(STEP, 1.0)
    assert res.ok and res.pending is None and v.mode == AUTO_MISSION
