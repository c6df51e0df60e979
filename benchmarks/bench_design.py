"""Time of one gain design (NLP build + ipopt + metrics) and its result; prints JSON (medians of 3 runs)."""
import json
import statistics
import time

from control.design import design_gains


def main(repeats: int = 3) -> None:
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = design_gains()
        times.append(time.perf_counter() - t0)
    m = result.metrics
    print(json.dumps({"design_s_median": statistics.median(times), "iterations": result.solver["iterations"],
                      "k_x": result.position_gains.k_x, "k_v": result.position_gains.k_v,
                      "k_R": result.attitude_gains.k_R, "k_Omega": result.attitude_gains.k_Omega,
                      "settle_s": {a: m[a]["settle_time_s"] for a in ("horizontal", "vertical", "roll_pitch", "yaw")},
                      "min_damping": m["min_damping"], "bandwidth_separation": m["bandwidth_separation"]}))


if __name__ == "__main__":
    main()
