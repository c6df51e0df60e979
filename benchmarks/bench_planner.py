"""How long a flight plan stalls a 200 Hz loop: the figure-8 experiment's plan (phonepilot/onboard/plans.py)
computed on the loop's own thread (what the onboard app did) against on a ThreadPlanner
(phonepilot/onboard/planner_thread.py), side by side in one run. The loop sleeps to its next 5 ms tick; a step's
delay is how late the tick ran [ms]. Prints JSON: per mode, the median over repeats of each plan's worst
delay, and of the p99 delay over the loop's ticks while planning.

Run: python benchmarks/bench_planner.py [--repeats 5]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from phonepilot.onboard import plans
from phonepilot.onboard.planner_thread import InlinePlanner, ThreadPlanner

PERIOD_S = 0.005
LO, HI = np.array([-2.0, -1.5, -3.0]), np.array([2.0, 1.5, 0.0])


def _make(speed: float):
    return lambda: plans.experiment(0.0, [0.0, 0.0, -1.0], 0.0, 1, speed, LO, HI, False)


def _loop_while_planning(planner, speed: float) -> tuple[float, float, float]:
    """Run a 200 Hz loop that submits one plan at its 10th tick and goes on until the plan is done and 10 more
    ticks passed: (worst tick delay, p99 tick delay [ms], plan wall time [s])."""
    delays: list[float] = []
    next_tick = time.perf_counter() + PERIOD_S
    fut, k, t_submit, t_done, after = None, 0, 0.0, 0.0, 0
    while after < 10:
        time.sleep(max(0.0, next_tick - time.perf_counter()))
        now = time.perf_counter()
        delays.append(now - next_tick)
        next_tick += PERIOD_S
        if now > next_tick:  # a stall: the ticks it covered are not run late, they are lost
            next_tick = now + PERIOD_S
        k += 1
        if k == 10:
            t_submit = time.perf_counter()
            fut = planner.submit(_make(speed))
        if fut is not None and fut.done():
            if not t_done:
                t_done = time.perf_counter()
            after += 1
    fut.result()
    d = np.asarray(delays) * 1e3
    return float(d.max()), float(np.percentile(d, 99)), t_done - t_submit


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    _make(0.9)()  # CasADi builds and caches its solvers on the first plan
    thread = ThreadPlanner()
    rows: dict[str, list] = {"inline": [], "thread": []}
    try:
        for i in range(a.repeats):
            speed = 0.9 + 0.05 * i
            rows["inline"].append(_loop_while_planning(InlinePlanner(), speed))
            rows["thread"].append(_loop_while_planning(thread, speed))
    finally:
        thread.close()
    out: dict = {"repeats": a.repeats, "period_ms": PERIOD_S * 1e3}
    for mode, r in rows.items():
        out[mode] = {"worst_delay_ms_median": statistics.median(x[0] for x in r),
                     "p99_delay_ms_median": statistics.median(x[1] for x in r),
                     "plan_s_median": statistics.median(x[2] for x in r)}
    out["worst_delay_ratio_inline_over_thread"] = (out["inline"]["worst_delay_ms_median"]
                                                   / max(out["thread"]["worst_delay_ms_median"], 1e-9))
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
