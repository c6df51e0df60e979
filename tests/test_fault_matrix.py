"""The fault matrix (issue 6): one flight per fault kind at its documented worst setting (sim/faults.py), plus
the feature-poor CES stage, on the smoother with the landmark camera. Each must be survived: no crash, and the
vehicle ends either landed by a failsafe named in the run's log, or on its trajectory.

"On its trajectory" for a flight that completes: it lands where the mission ends (within 0.15 m: the
fault-free flight lands within 1 cm), its tracking RMSE is within 0.05 m of the fault-free flight's (the step
experiment's own RMSE, 0.20 m, is its setpoint jumps'; 0.05 m is a tenth of the room's 0.5 m wall margin), and
its estimate never leaves the truth by more than 0.3 m (the campaign's divergence limit is 0.5 m). A failsafe
landing must rest on the floor inside the room's flight box, with the failsafe's cause in metrics.json.

The step experiment (1 m setpoint jumps, 31 deg of tilt, thrust saturated) is the hardest of the paper's
flights on the sensors: its rates exceed a 250 deg/s gyro's range. Each flight takes 10-30 s: marked slow
(the whole file: 2.8 minutes with -n 2).
"""
from __future__ import annotations

import numpy as np
import pytest

from phonepilot.config import FlightConfig
from phonepilot.fly import compute_metrics, run_flight
from phonepilot.runner import PHASES
from sim.faults import KINDS, worst_setting
from sim.world import flight_box

T_FAULT = 15.0  # s: during the step experiment's hover at 2 m, 5 s before its x jump
OUTCOME = {"camera_blackout": "land", "imu_dropout": "land", "frame_duplicate": "land"}  # the others complete
"""What each worst setting does (README: Faults and failsafes): a 2 s blackout outlasts the 1.5 s the policy
rides on the IMU; a 2 s IMU dropout outlasts the 0.5 s the phone coasts, and the autopilot lands; with half the
frames duplicated for 10 s, keyframes on duplicates have their tracks gated (for good) and after the y step the
smoother uses fewer than 5 tracks for 1.5 s, and the failsafe lands. Measured since the mid-interval IMU
integration (estimator/preintegration.py), which also turned frames stamped 50 ms late from a landing (views
rejected in the step's turns) into a complete flight, estimate within 26 cm."""


def _fly(config: FlightConfig):
    mission, result, *_ = run_flight(config, record_graph=False)
    return mission, result, compute_metrics(config, mission, result)


@pytest.fixture(scope="module")
def fault_free():
    return _fly(FlightConfig(experiment="step", camera="landmarks", estimator="smoother"))


def _check_survived(config, mission, r, m, reference=None):
    L = r.log
    assert not r.crashed, r.crash_reason
    fs = m["failsafe"]
    lo, hi = flight_box(config.room)
    assert fs["landed"], f"did not end on the floor: {fs['end_p_w']}"
    assert np.all(np.array(fs["end_p_w"][:2]) >= lo[:2]) and np.all(np.array(fs["end_p_w"][:2]) <= hi[:2])
    if fs["landing"]:  # landed by a failsafe: named, with its cause, in the log
        assert m["status"].startswith("failsafe: ") and fs["reason"]
        assert any(a["action"] == "land" and a["cause"] for a in fs["actions"])
        assert PHASES[L["phase"][-1]] == "done" and L["thrust"][-1] == 0.0
        return "land"
    assert m["status"] == "complete" and r.completed
    end = mission.sample(mission.duration).p_w
    assert np.linalg.norm(np.array(fs["end_p_w"][:2]) - end[:2]) < 0.15
    err = np.linalg.norm(L["p_est"] - L["p_w"], axis=1)
    flying = (L["phase"] >= PHASES.index("takeoff")) & (L["phase"] <= PHASES.index("land"))
    assert np.nanmax(err[flying]) < 0.3, f"estimate off by {np.nanmax(err[flying]):.2f} m"
    if reference is not None:
        ref = reference[2]["tracking"]["position_rmse_m"]["norm"]
        assert m["tracking"]["position_rmse_m"]["norm"] < ref + 0.05
    return "complete"


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(KINDS))
def test_each_fault_at_its_worst_setting_is_survived(kind, fault_free):
    fault = worst_setting(kind, T_FAULT)
    config = FlightConfig(experiment="step", camera="landmarks", estimator="smoother", faults=(fault,)).validate()
    mission, r, m = _fly(config)
    applied = m["faults"]["applied"][0]
    assert applied["kind"] == kind and applied["count"] > 0  # the fault did happen
    assert _check_survived(config, mission, r, m, fault_free) == OUTCOME.get(kind, "complete")
    if kind == "imu_spike":  # the IMU test caught it
        assert [a["action"] for a in m["failsafe"]["actions"]][0] == "reject_imu"
    if kind == "imu_dropout":  # the phone handed the vehicle to the autopilot, which landed it
        causes = [a["cause"] for a in m["failsafe"]["actions"] if a["action"] == "autopilot"]
        assert any("landed, disarmed" in c for c in causes)


@pytest.mark.slow
def test_frames_stamped_early_are_caught_too():
    """The offset's other sign: frames stamped 50 ms before their capture."""
    config = FlightConfig(experiment="step", camera="landmarks", faults=(
        {"kind": "camera_imu_offset", "offset_s": -0.05},)).validate()
    mission, r, m = _fly(config)
    assert _check_survived(config, mission, r, m) == "land"
    assert m["failsafe"]["reason"].startswith("the estimator used fewer than 5 of the 20 or more feature tracks")


@pytest.mark.slow
def test_the_feature_poor_ces_stage_is_flown():
    """The CES stage's backdrop (skyline lines, few good corners; with the landmark camera: 260 landmarks in
    the whole room against the lab's 1072)."""
    config = FlightConfig(experiment="ces", camera="landmarks", estimator="smoother").validate()
    mission, r, m = _fly(config)
    assert _check_survived(config, mission, r, m) == "complete"


@pytest.mark.slow
def test_a_short_imu_dropout_reinitialises_and_flies_on(fault_free):
    """0.3 s without IMU samples: the controller coasts, the 200 Hz filter restarts when they return (logged as
    re-initialise), and the flight completes on its trajectory."""
    config = FlightConfig(experiment="step", camera="landmarks", faults=(
        {"kind": "imu_dropout", "t_start": T_FAULT, "duration": 0.3},)).validate()
    mission, r, m = _fly(config)
    assert _check_survived(config, mission, r, m, fault_free) == "complete"
    assert [a for a in m["failsafe"]["actions"] if a["action"] == "reinitialise"][0]["t_s"] == \
        pytest.approx(T_FAULT + 0.3, abs=0.01)

