"""The ``phonepilot`` command line: fly, estimate, compare, campaign, report, design."""
from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

from phonepilot.config import CAMERAS, ESTIMATORS, EXPERIMENTS, IMU_CALIBRATIONS, ConfigError, FlightConfig


def _speed(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"speed must be a number in (0, 3] m/s, got {text!r}") from None
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="phonepilot", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    f = sub.add_parser("fly", help="fly one experiment in simulation and write a run folder")
    f.add_argument("--experiment", choices=EXPERIMENTS, help="step, figure8 (default) or ces")
    f.add_argument("--speed", type=_speed, help="peak speed of the trajectory [m/s], in (0, 3]; default 0.9")
    f.add_argument("--estimator", choices=ESTIMATORS,
                   help="state source for the controller: smoother (default), ekf (the paper's EKF VIO + UKF) or truth")
    f.add_argument("--camera", choices=CAMERAS, help="render (default) or landmarks (fast)")
    f.add_argument("--seed", type=int, help="run seed (default 0)")
    f.add_argument("--imu-calibration", metavar="{sim,none,PATH}",
                   help="the IMU scale/misalignment calibration the smoother applies: sim (default: the "
                        "simulator's one-time calibration, written to the run folder's imu_calibration.json), "
                        "none, or an imu_calibration.json file")
    f.add_argument("--no-motor-lag", action="store_true", help="ideal motors (no 30 ms lag)")
    f.add_argument("--bias-sweep", type=float, metavar="DEG",
                   help="turn on the spot by DEG and back after the take-off, so that the estimators tell the "
                        "accelerometer bias from a tilt (default 0: off, the paper's missions as they are)")
    f.add_argument("--faults", metavar="FILE.json|PRESET",
                   help="fault events: a JSON file holding a list of fault objects (sim/faults.py), or a preset: "
                        "a fault kind's name (its worst setting at 15 s) or none; replaces the config file's")
    f.add_argument("--config", type=Path, help="take every option from this JSON file (a run's config.json)")
    f.add_argument("--out", type=Path, help="run folder to create (default runs/<experiment>-...)")
    f.add_argument("--rerun", type=Path, metavar="FILE.rrd", help="also write a rerun recording")
    f.add_argument("--export-dataset", type=Path, metavar="DIR",
                   help="also write the flight as an EuRoC ASL folder (images, IMU, ground truth, calibration)")
    f.add_argument("--no-batch", action="store_true",
                   help="skip the smoother's batch reference (no whole-graph recording; metrics batch_ate_m null)")
    f.add_argument("--quiet", action="store_true", help="no progress or summary")

    e = sub.add_parser("estimate", help="run the VIO offline on an EuRoC ASL folder; write TUM trajectories "
                                        "and metrics")
    e.add_argument("--dataset", type=Path, required=True, metavar="DIR",
                   help="the EuRoC ASL folder (holding mav0/, or mav0 itself), e.g. a --export-dataset folder")
    e.add_argument("--out", type=Path, help="output folder to create (default runs/estimate-<dataset name>)")
    e.add_argument("--seed", type=int, default=0, help="seed of the front end's RANSAC sampling (default 0)")
    e.add_argument("--start-time", type=float, metavar="S",
                   help="start S seconds after the first IMU sample, the IMU before it being at rest (default: "
                        "the end of the initial rest found in the IMU, else the first image)")
    e.add_argument("--latency", type=float, default=0.0, metavar="S",
                   help="frame processing latency to replay [s] (default 0; 0.02 replays a phonepilot flight)")
    e.add_argument("--imu-calibration", metavar="{none,PATH}",
                   help="an imu_calibration.json file to correct the IMU's scale/misalignment with, or none; "
                        "default: the dataset's mav0/imu0/imu_calibration.json if present, else none")
    e.add_argument("--quiet", action="store_true", help="no progress or summary")

    c = sub.add_parser("compare", help="fly the paper's experiments with each estimation pipeline on the same "
                                       "seeds and write one comparison report (resumable)")
    c.add_argument("--suite", default="paper", help="paper (default: step, figure-8 at 0.5/0.9/1.8/2.3 m/s, "
                                                    "ces) or quick (one figure-8)")
    c.add_argument("--seeds", default="0,1,2", help="seeds, e.g. 0,1,2 (default) or 0-9")
    c.add_argument("--pipelines", default="ekf,smoother",
                   help="estimators to compare, comma separated (default ekf,smoother)")
    c.add_argument("--camera", choices=CAMERAS, default="landmarks",
                   help="landmarks (default: fast) or render (the rendered camera)")
    c.add_argument("--workers", type=int, help="flights at a time (default: the machine's cores; half of them with --camera render)")
    c.add_argument("--batch", action="store_true", help="also compute each smoother flight's batch reference")
    c.add_argument("--bias-sweep", type=float, metavar="DEG",
                   help="the missions' turn after the take-off [deg] (default 0: the paper's missions as they are)")
    c.add_argument("--out", type=Path, help="comparison folder (default runs/compare-<suite>); an existing "
                                            "one is resumed: finished flights are not flown again")
    c.add_argument("--quiet", action="store_true", help="no progress or summary")

    g = sub.add_parser("campaign", help="fly N seeded flights of one experiment, optionally randomised and with "
                                        "faults, and summarise the failures and accuracy (resumable)")
    g.add_argument("--flights", type=int, required=True, metavar="N", help="how many flights")
    g.add_argument("--experiment", choices=EXPERIMENTS, required=True, help="step, figure8 or ces")
    g.add_argument("--camera", choices=CAMERAS, default="landmarks",
                   help="landmarks (default: fast) or render (the rendered camera)")
    g.add_argument("--estimator", choices=ESTIMATORS, default="smoother", help="smoother (default), ekf or truth")
    g.add_argument("--seed", type=int, default=0, metavar="BASE",
                   help="flight k has seed BASE + k and draws its random values from (BASE, k) (default 0)")
    g.add_argument("--randomize", action="store_true",
                   help="randomise each flight's pad offset, start yaw, speed, textures, sensor noise and wind "
                        "within the documented ranges (phonepilot/campaign.py, README)")
    g.add_argument("--faults", default="none", metavar="FILE|PRESET|none",
                   help="faults drawn into each flight: a JSON file of fault templates, a fault kind's name (its "
                        "worst setting), worst (one kind per flight at its worst setting), or none (default)")
    g.add_argument("--workers", type=int,
                   help="flights at a time (default: the machine's cores, half with --camera render; with --ray "
                        "the cluster's CPUs)")
    g.add_argument("--out", type=Path, help="campaign folder (default runs/campaign-<experiment>); an existing one "
                                            "is resumed: finished flights are not flown again")
    g.add_argument("--ray", nargs="?", const="auto", metavar="auto|ADDRESS",
                   help="run the flights as Ray tasks: on the cluster at ADDRESS, or (auto, the default when "
                        "given bare) the running one or a new local instance")
    g.add_argument("--quiet", action="store_true", help="no progress or summary")

    r = sub.add_parser("report", help="rebuild report.html from a run folder")
    r.add_argument("run_dir", type=Path)

    d = sub.add_parser("design", help="design the controller gains with CasADi and print the spec they meet")
    d.add_argument("--write", action="store_true", help="write the result to control/default_gains.json")

    from phonepilot.sim_cli import add_sim_parser
    add_sim_parser(sub)
    from phonepilot.onboard.cli import add_onboard_parser
    from phonepilot.stack import add_stack_parser
    add_onboard_parser(sub)
    add_stack_parser(sub)
    return p


def config_from_args(a: argparse.Namespace) -> FlightConfig:
    base = FlightConfig.from_file(a.config) if a.config else FlightConfig()
    over = {k: v for k, v in (("experiment", a.experiment), ("speed", a.speed), ("estimator", a.estimator),
                              ("camera", a.camera), ("seed", a.seed)) if v is not None}
    if a.no_motor_lag:
        over["motor_lag"] = False
    if getattr(a, "bias_sweep", None) is not None:
        over["bias_sweep_deg"] = a.bias_sweep
    if getattr(a, "faults", None) is not None:
        from phonepilot.config import faults_from_arg
        over["faults"] = faults_from_arg(a.faults)
    if a.imu_calibration is not None:  # a file's path is recorded absolute, so config.json flies it again
        c = a.imu_calibration
        over["imu_calibration"] = c if c in IMU_CALIBRATIONS or not c else str(Path(c).absolute())
    config = replace(base, **over).validate()
    if a.speed is not None and config.experiment == "step":
        print("phonepilot: note: --speed is not used by the step experiment (raw setpoint jumps)", file=sys.stderr)
    return config


def _default_out(c: FlightConfig) -> Path:
    from phonepilot.run_folder import default_out
    speed = "" if c.experiment == "step" else f"-{c.speed:g}ms"
    return default_out(Path("runs"), f"{c.experiment}{speed}-{c.estimator}-{c.camera}-seed{c.seed}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "fly":
            from phonepilot.fly import fly
            config = config_from_args(args)
            out = args.out if args.out is not None else _default_out(config)
            metrics = fly(config, out, args.rerun, quiet=args.quiet, export_dir=args.export_dataset,
                          batch=not args.no_batch)
            return 0 if metrics["completed"] else 3
        if args.command == "estimate":
            from phonepilot.estimate import EstimateOptions, estimate
            options = EstimateOptions(start_time=args.start_time, latency_s=args.latency, seed=args.seed,
                                      imu_calibration=args.imu_calibration)
            estimate(args.dataset, args.out, options, quiet=args.quiet)
            return 0
        if args.command == "compare":
            from phonepilot.compare import parse_seeds, run_compare
            pipelines = [p.strip() for p in args.pipelines.split(",") if p.strip()]
            if args.workers is not None and args.workers < 1:
                raise ConfigError(f"--workers must be >= 1, got {args.workers}")
            out = args.out if args.out is not None else Path("runs") / f"compare-{args.suite}"
            run_compare(args.suite, parse_seeds(args.seeds), out, pipelines, args.camera, args.workers,
                        args.batch, args.quiet, args.bias_sweep)
            return 0
        if args.command == "campaign":
            from phonepilot.campaign import main_campaign
            return main_campaign(args, sys.argv[1:] if argv is None else argv)
        if args.command == "report":
            from evaluation.report import write_report
            print(write_report(args.run_dir))
            return 0
        if args.command == "sim":
            from phonepilot.sim_cli import main_sim
            return main_sim(args)
        if args.command == "onboard":
            from phonepilot.onboard.app import main_onboard
            return main_onboard(args)
        if args.command == "stack":
            from phonepilot.stack import main_stack
            return main_stack(args)
        if args.command == "design":
            from control.design import design_gains, print_design, write_default_gains
            result = design_gains()
            print_design(result)  # prints the block
            if args.write:
                print(f"wrote {write_default_gains(result)}")
            return 0
    except ConfigError as e:
        print(f"phonepilot: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("phonepilot: interrupted; no run folder written", file=sys.stderr)
        return 130
    except (OSError, ValueError) as e:
        print(f"phonepilot: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # a bug: one line for the user, the traceback on request
        if os.environ.get("PHONEPILOT_DEBUG"):
            raise
        print(f"phonepilot: internal error: {type(e).__name__}: {e} (set PHONEPILOT_DEBUG=1 for the traceback)",
              file=sys.stderr)
        return 1
    return 1


if __name__ == "__main__":
    sys.exit(main())
