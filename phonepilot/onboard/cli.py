"""The ``onboard`` subcommand's parser (light: building it loads neither GTSAM nor pybullet); the command itself is
phonepilot/onboard/app.py main_onboard."""
from __future__ import annotations

DEFAULT_GCS_PORT = 14550


def add_onboard_parser(sub) -> None:
    """Register the ``onboard`` subcommand."""
    s = sub.add_parser("onboard", help="run the phone app (VIO, control, planner, GCS server) against a running "
                                       "`phonepilot sim`")
    s.add_argument("--sensor-port", type=int, default=14590, help="the sim's sensor link TCP port (default 14590)")
    s.add_argument("--autopilot-port", type=int, default=14580, help="the sim's autopilot UDP port (default 14580)")
    s.add_argument("--gcs-port", type=int, default=DEFAULT_GCS_PORT,
                   help=f"UDP port for ground stations on --gcs-host (default {DEFAULT_GCS_PORT}; 0: any)")
    s.add_argument("--gcs-host", default="127.0.0.1", help="address the GCS port binds (default 127.0.0.1)")
    s.add_argument("--gcs-peer", metavar="HOST:PORT", help="also send to a ground station listening there")
    s.add_argument("--estimator", choices=("smoother", "ekf"), default="smoother")
    s.add_argument("--room", choices=("grasp_lab", "ces_stage"), help="default: the sim's")
    s.add_argument("--imu-calibration", default="sim", metavar="{sim,none,PATH}")
    s.add_argument("--tlog", metavar="PATH", help="write a .tlog of the GCS link")
    s.add_argument("--rerun", metavar="PATH_OR_URL",
                   help="live view of the VIO (path, map points, camera): write this .rrd, or stream to a rerun "
                        "viewer at rerun+http://HOST:PORT/proxy")
    s.add_argument("--signing-key-file", metavar="PATH",
                   help="the vehicle's signing key: signs the GCS link and the autopilot link (default: "
                        "$PHONEPILOT_MAVLINK_KEY if set, else unsigned)")
    s.add_argument("--autopilot-key-file", metavar="PATH",
                   help="a separate key for the autopilot link (the sim's --signing-key-file; default: the "
                        "vehicle's key)")
    s.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    s.add_argument("--stats", metavar="PATH", help="write the loop summary (JSON) here at the end")
    s.add_argument("--quiet", action="store_true")
