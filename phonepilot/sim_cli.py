"""``phonepilot sim``: the real-time simulated vehicle (sim/realtime.py) as a process an onboard app flies.

Prints the MAVLink and sensor addresses, runs until Ctrl-C (SIGINT or SIGTERM: the loop stops, render workers
close, logs flush) or ``--duration`` seconds of sim time, then prints a one-line summary. Exit status 0, or 3
when the vehicle crashed.

Signing: ``--signing-key-file PATH`` (default: the key in $PHONEPILOT_MAVLINK_KEY, if set; else unsigned) signs
the autopilot's link: what it sends is signed, what arrives unsigned (but HEARTBEAT and RADIO_STATUS), with
another key or replayed is dropped and counted in the summary line. Only the key's fingerprint is printed.
"""
from __future__ import annotations

import argparse
import signal
import sys
from functools import partial

from phonepilot.seeds import sensor_rng

# The same values as sim.realtime / sim.sensor_link (tests check it); not imported here, so that building the
# CLI parser does not load pybullet.
REALTIME_ROOMS = ("grasp_lab", "ces_stage")
CAMERA_KINDS = ("landmarks", "render", "none")
DEFAULT_MAVLINK_PORT, DEFAULT_SENSOR_PORT = 14580, 14590


def add_sim_parser(sub) -> None:
    """Register the ``sim`` subcommand on an argparse subparsers object."""
    s = sub.add_parser("sim", help="run the simulated vehicle in real time for an onboard app (MAVLink over "
                                   "UDP, phone sensors over TCP)")
    s.add_argument("--room", choices=REALTIME_ROOMS, default="grasp_lab", help="the room (default grasp_lab)")
    s.add_argument("--camera", choices=CAMERA_KINDS, default="landmarks",
                   help="landmarks (default: feature observations), render (gray images) or none")
    s.add_argument("--seed", type=int, default=0, help="room and sensor seed (default 0)")
    s.add_argument("--mavlink-port", type=int, default=DEFAULT_MAVLINK_PORT,
                   help=f"UDP port the autopilot binds on 127.0.0.1 (default {DEFAULT_MAVLINK_PORT})")
    s.add_argument("--sensor-port", type=int, default=DEFAULT_SENSOR_PORT,
                   help=f"TCP port of the sensor link on 127.0.0.1 (default {DEFAULT_SENSOR_PORT})")
    s.add_argument("--duration", type=float, metavar="S", help="stop after S seconds of sim time (default: Ctrl-C)")
    s.add_argument("--speed", type=float, default=1.0, help="sim seconds per wall second (default 1.0)")
    s.add_argument("--tlog", metavar="PATH", help="write a .tlog of the MAVLink link")
    s.add_argument("--truth", metavar="PATH", help="write the true state at 200 Hz (text: t p v q_wxyz)")
    s.add_argument("--signing-key-file", metavar="PATH",
                   help="sign the autopilot link with this key (64 hex digits or 32 bytes, mode 600; default: "
                        "$PHONEPILOT_MAVLINK_KEY if set, else unsigned)")
    s.add_argument("--quiet", action="store_true", help="print the addresses only")


def main_sim(a: argparse.Namespace) -> int:
    """Run the sim for parsed arguments; returns the exit status."""
    from bridge.signing import MessageSigner, key_from_file_or_env
    from sim.realtime import RealtimeError, RealtimeOptions, RealtimeSim
    if a.duration is not None and not a.duration > 0:
        raise RealtimeError(f"--duration must be > 0 s, got {a.duration}")
    key = key_from_file_or_env(a.signing_key_file)
    signer = None if key is None else MessageSigner(key)
    options = RealtimeOptions(room=a.room, camera=a.camera, seed=a.seed, speed=a.speed,
                              mavlink_port=a.mavlink_port, sensor_port=a.sensor_port, truth_path=a.truth,
                              tlog_path=a.tlog)
    # Ctrl-C reaches the whole process group: the render workers inherit an ignored SIGINT (so only this
    # process reacts, and closes them); Ctrl-C is therefore ignored while they start.
    previous = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        sim = RealtimeSim(options, partial(sensor_rng, a.seed), signer=signer)
    except BaseException:
        for s, h in previous.items():
            signal.signal(s, h)
        raise
    for s in previous:
        signal.signal(s, lambda *_: sim.stop())
    try:
        mh, mp = sim.mavlink_address
        sh, sp = sim.sensor_address
        print(f"phonepilot sim: MAVLink udp:{mh}:{mp} (autopilot system 1 component 1), sensors tcp:{sh}:{sp}, "
              f"room {a.room}, camera {a.camera}"
              f"{'' if key is None else f', signed (key {key.fingerprint})'}; Ctrl-C stops", flush=True)
        result = sim.run(a.duration)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        sim.close()
    st, ml = result.stats, result.mavlink
    if not a.quiet:
        print(f"phonepilot sim: {result.sim_duration_s:.1f} s sim in {result.wall_s:.1f} s wall, "
              f"{st.overruns} overruns, CPU (loop) {100 * st.busy_s / max(st.wall_s, 1e-9):.0f} %, "
              f"IMU sent {result.sensor['imu_sent']}, frames sent {result.sensor['frames_sent']} dropped "
              f"{result.sensor['frames_dropped']}, MAVLink received {result.mavlink['received']}"
              + ("" if signer is None else f", {signer.rejection_text()}")
              + f", dropped {ml['bad_packets']} bad and {ml['oversized']} oversized, refused {ml['refused_setpoints']} "
                f"setpoints and {ml['refused_poses']} poses and {ml['foreign_system']} from other systems, "
                f"{ml['message_errors']} message errors"
              + (f"; CRASHED: {result.crash_reason}" if result.crashed else ""), flush=True)
    elif result.crashed:
        print(f"phonepilot sim: CRASHED: {result.crash_reason}", file=sys.stderr)
    return 3 if result.crashed else 0
