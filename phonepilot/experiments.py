"""From a FlightConfig to the mission the phone flies (control/trajectories.py), with the metadata the
metrics need (absolute step times, the tracking window)."""
from __future__ import annotations

from control import trajectories
from control.minsnap import TrajectoryError
from control.planner import MissionOptions
from phonepilot.config import ConfigError, FlightConfig
from sim.vehicle import FRAME_HALF_HEIGHT

GROUND_Z = -FRAME_HALF_HEIGHT  # NED z of the body's centre resting on the floor


def build_mission(config: FlightConfig):
    options = MissionOptions(ground_z=GROUND_Z)
    try:
        if config.experiment == "step":
            mission = trajectories.step(options=options)
        elif config.experiment == "figure8":
            mission = trajectories.figure8(config.speed, options=options)
        else:
            mission = trajectories.ces(options=options, max_speed=config.speed)
    except TrajectoryError as e:
        raise ConfigError(f"cannot plan the {config.experiment} mission at {config.speed} m/s: {e}") from None
    t0, t1 = mission.phase_window("track")
    mission.metadata["track_start_s"] = t0
    mission.metadata["track_end_s"] = t1
    if config.experiment == "step":
        md = mission.metadata
        md["step_times_s"] = [t0 + s for s in md["step_times_in_track_s"]]
        md["step_axes"] = list(md["axes"])
        md["step_sizes_m"] = [-md["step_m"] if a == "z" else md["step_m"] for a in md["axes"]]
    return mission
