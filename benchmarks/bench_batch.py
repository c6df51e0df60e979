"""The batch reference: CPU time of Levenberg-Marquardt on a whole flight's recorded graph (median of repeats)
and the position ATE (no alignment) of the batch against the fixed-lag smoother at the same keyframes, on a
lockstep figure-8 (0.9 m/s by default, default phone IMU, 0.5 px landmark camera), the smoother initialised at
the truth on the ground at 2.9 s and run to the end (63 s: the full mission). Prints JSON, including whether the
issue's "fixed-lag ATE <= 1.15 x batch ATE + 3 mm" holds for the online keyframe estimates. The batch merges
the landmark map's re-identifications (the same data association); "batch_with_map_priors_ate_m" is the graph
as recorded, the map priors kept (they count earlier observations twice). With ``--causal-every S`` also the
causal batch (estimator/batch_causal.py) at one keyframe per S seconds of the tracking phase, with the fixed-lag
online and the full batch estimates of the same keyframes: what an online estimator could at best do, what the
fixed lag loses against it, and what hindsight adds.

Run: python benchmarks/bench_batch.py [--seed S] [--speed V] [--duration T] [--repeats N] [--bias-sweep DEG]
[--causal-every S]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimator.batch import batch_ate, optimize_batch, position_ate  # noqa: E402
from estimator.batch_causal import causal_estimates  # noqa: E402
from estimator.smoother import Smoother, SmootherOptions  # noqa: E402
from phonepilot.config import FlightConfig  # noqa: E402
from phonepilot.experiments import build_mission  # noqa: E402
from phonepilot.vio_data import fly, replay  # noqa: E402

T_START = 2.9


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--speed", type=float, default=0.9, help="figure-8 peak speed [m/s]")
    ap.add_argument("--duration", type=float, default=63.0, help="flight length [s]")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--bias-sweep", type=float, default=0.0, help="the turn after the climb [deg] (default 0: off)")
    ap.add_argument("--causal-every", type=float, default=0.0,
                    help="sample the causal batch every this many seconds (0: off; each sample is one batch)")
    args = ap.parse_args()
    data = fly(False, args.duration, seed=args.seed, speed=args.speed, bias_sweep_deg=args.bias_sweep)
    log = data["log"]
    sm = Smoother(replace(SmootherOptions(), record_graph=True))
    _, online = replay(data, sm, T_START)
    rec = sm.recorded
    links = dict(rec.same_point)
    cpu, res = [], None
    for _ in range(args.repeats):
        c0 = time.process_time()
        res = optimize_batch(rec, same_point=links)
        cpu.append(time.process_time() - c0)
    c0 = time.process_time()
    res_init = optimize_batch(rec, initial="initial", same_point=links)
    cpu_init = time.process_time() - c0
    a_online = batch_ate(rec, log["t"], log["p_w"], online, res)
    a_final = batch_ate(rec, log["t"], log["p_w"], None, res)
    a_priors = batch_ate(rec, log["t"], log["p_w"], online, optimize_batch(rec, same_point={}))
    fl, bt = a_online["fixed_lag_ate_m"], a_online["batch_ate_m"]
    t_track = build_mission(FlightConfig(experiment="figure8", speed=args.speed,
                                         bias_sweep_deg=args.bias_sweep)).phase_window("track")[0]
    causal = causal_block(rec, online, res, log, args.causal_every, t_track) if args.causal_every > 0 else None
    print(json.dumps({
        "seed": args.seed, "speed_mps": args.speed, "duration_s": args.duration, "bias_sweep_deg": args.bias_sweep,
        "keyframes": res.keyframes, "landmarks": res.landmarks, "factors": int(rec.graph.size()),
        "smoother_resets": sm.health["resets"], "reidentified_merged": res.merged, "map_priors_left": res.map_priors,
        "batch_cpu_s_median": float(np.median(cpu)), "batch_iterations": res.iterations,
        "batch_from_initial_cpu_s": cpu_init, "batch_from_initial_iterations": res_init.iterations,
        "graph_error": {"fixed_lag_values": res.error_before, "batch": res.error_after,
                        "batch_from_initial": res_init.error_after},
        "fixed_lag_ate_m": fl, "batch_ate_m": bt, "ratio": fl / bt,
        "optimality_bound_m": 1.15 * bt + 3e-3, "optimality_holds": bool(fl <= 1.15 * bt + 3e-3),
        "final_fixed_lag_values_ate_m": a_final["fixed_lag_ate_m"],
        "batch_with_map_priors_ate_m": a_priors["batch_ate_m"],
        "causal": causal,
    }, indent=1))


def causal_block(rec, online, res, log, every_s: float, t_from: float) -> dict:
    """ATE [m] of the causal batch, the fixed-lag online and the full batch estimates at the keyframes sampled
    from t_from [s] (the tracking phase)."""
    c0 = time.process_time()
    causal = causal_estimates(rec, every_s, t_from=t_from)
    cpu = time.process_time() - c0
    online_at = {round(e.t, 9): e for e in online if e is not None}
    batch_at = {round(e.t, 9): e for e in res.estimates}
    causal = [e for e in causal if round(e.t, 9) in online_at]
    keys = [round(e.t, 9) for e in causal]

    def ate(ests) -> float:
        return position_ate(ests, log["t"], log["p_w"])

    return {"every_s": every_s, "samples": len(causal), "cpu_s": cpu, "causal_batch_ate_m": ate(causal),
            "fixed_lag_ate_m": ate([online_at[k] for k in keys]), "full_batch_ate_m": ate([batch_at[k] for k in keys])}


if __name__ == "__main__":
    main()
