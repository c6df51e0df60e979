"""Per-step costs of the lockstep loop's parts, in microseconds (medians). Prints JSON.

Run: python benchmarks/bench_loop.py [--repeats 2000]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from phonepilot.config import FlightConfig
from phonepilot.experiments import build_mission
from phonepilot.phone import StateEstimate
from phonepilot.runner import LockstepFlight
from sim.world import build_room


def median_us(fn, repeats: int, batches: int = 7) -> float:
    per = []
    for _ in range(batches):
        t0 = time.perf_counter()
        for _ in range(repeats):
            fn()
        per.append((time.perf_counter() - t0) / repeats)
    return 1e6 * statistics.median(per)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=2000)
    n = ap.parse_args().repeats
    mission = build_mission(FlightConfig(speed=1.8))
    f = LockstepFlight(mission, 0, room_builder=lambda c, s: build_room(c, "grasp_lab", s))
    f.run(duration=15.0)  # mid-figure-8: a realistic state
    veh, autopilot, phone = f.vehicle, f.autopilot, f.phone
    s = veh.state
    est = StateEstimate(15.0, s.p_w, s.v_w, s.R_wb, s.a_w)
    d = mission.sample(15.0)
    out = {
        "physics_step_us": median_us(lambda: veh.step(True), n),
        "physics_steps_per_s": 1e6 / median_us(lambda: veh.step(False), n),
        "position_controller_us": median_us(lambda: phone.controller.compute(s.p_w, s.v_w, s.R_wb, d, s.a_w), n),
        "phone_step_us (trajectory + controller + MAVLink send)": median_us(lambda: phone.step(est), n),
        "autopilot_step_us (IMU + estimator + attitude loop + mixer)":
            median_us(lambda: autopilot.step(15.0, s.specific_force_b, s.omega_b), n),
        "attitude_moment_us": median_us(lambda: autopilot.attitude.moment(
            autopilot.R_est, s.omega_b, autopilot._R_c, np.zeros(3), np.zeros(3)), n),
        "mission_sample_us": median_us(lambda: mission.sample(20.0), n),
    }
    f.close()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
