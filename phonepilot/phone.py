"""The phone's onboard software in one step: estimate -> plan -> SE(3) position loop -> MAVLink.

It owns a MAVLink endpoint on the phone side of the link and sends, at 200 Hz, SET_ATTITUDE_TARGET and its
pose estimate (ATT_POS_MOCAP), which the autopilot fuses with its own gyro. With ``signing`` (a
bridge.signing.MessageSigner) both directions of that link are signed and checked (see bridge/signing.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bridge.attitude_link import PHONE_COMPONENT, PHONE_SYSTEM, send_attitude_target, send_external_pose
from bridge.codec import MavEndpoint, Transport
from control import so3
from control.flat import FlatOutput
from control.params import QuadrotorParams
from control.se3 import AttitudeCommand, PositionController, PositionGains


@dataclass
class StateEstimate:
    """What the controller sees. t [s]; p_w [m]; v_w [m/s]; R_wb (3, 3); a_w [m/s^2] or None."""

    t: float
    p_w: np.ndarray
    v_w: np.ndarray
    R_wb: np.ndarray
    a_w: np.ndarray | None = None


class Phone:
    """The control side of the phone app (the estimator is passed in each step)."""

    def __init__(self, params: QuadrotorParams, mission, transport: Transport,
                 gains: PositionGains = PositionGains(), pose_every: int = 4, signing=None):
        """pose_every: send the pose estimate every this many control steps (4: 50 Hz); signing: a
        bridge.signing.MessageSigner for the autopilot link (None: unsigned)."""
        self.params = params
        self.mission = mission
        self.controller = PositionController(params, gains)
        self.endpoint = MavEndpoint(transport, PHONE_SYSTEM, PHONE_COMPONENT, signing=signing)
        self.last_command: AttitudeCommand | None = None
        self.last_desired: FlatOutput | None = None
        self.pose_every = pose_every
        self._n_steps = 0

    def step(self, est: StateEstimate) -> tuple[FlatOutput, AttitudeCommand | None, str]:
        """One 200 Hz control step at est.t. Returns (desired, command or None when motors are off, phase)."""
        t = est.t
        phase = self.mission.phase_at(t)
        d = self.mission.sample(t)
        self.last_desired = d
        if self._n_steps % self.pose_every == 0:
            send_external_pose(self.endpoint, t, so3.rot_to_quat(est.R_wb), est.p_w)
        self._n_steps += 1
        if phase in ("ground", "done"):
            self.controller.reset_integral()
            send_attitude_target(self.endpoint, t, so3.rot_to_quat(est.R_wb), np.zeros(3), 0.0)
            self.last_command = None
            return d, None, phase
        cmd = self.controller.compute(est.p_w, est.v_w, est.R_wb, d, est.a_w, t)
        send_attitude_target(self.endpoint, t, so3.rot_to_quat(cmd.R_c), cmd.omega_c,
                             cmd.thrust / self.params.thrust_max)
        self.last_command = cmd
        return d, cmd, phase
