"""The rigid body of eq. (1) in pybullet: a 750 g "+" frame quadrotor, NED at its interface.

pybullet integrates the body; we apply the rotors' total thrust and moment (from eq. (2)) each 1 kHz step
in the body frame, with pybullet's own damping off.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as pb

from control import so3
from control.params import GRAVITY, QuadrotorParams
from sim import frames
from sim.motors import Motors

FRAME_HALF_HEIGHT = 0.04  # m: the body's centre sits this high above the floor when landed
WIND_DRAG_KG_PER_M = 0.03
"""Quadratic air drag of the vehicle, 0.5 rho C_d A [kg/m]: air 1.2 kg/m^3, C_d A = 0.05 m^2 (a 40 cm frame
with its phone and propellers, side-on). A 5 m/s wind pushes with 0.75 N (a tenth of the weight)."""


@dataclass
class RigidBodyState:
    """True state. p_w [m], v_w [m/s], R_wb (3, 3), omega_b [rad/s], a_w [m/s^2] (mean over the last step)."""

    t: float
    p_w: np.ndarray
    v_w: np.ndarray
    R_wb: np.ndarray
    omega_b: np.ndarray
    a_w: np.ndarray

    @property
    def specific_force_b(self) -> np.ndarray:
        """What an ideal accelerometer at the centre of mass reads: R_wb^T (a_w - g e3) [m/s^2]."""
        return self.R_wb.T @ (self.a_w - np.array([0.0, 0.0, GRAVITY]))


class Vehicle:
    """pybullet body + motors. Create in a client that already has (or will have) the room."""

    def __init__(self, client: int, params: QuadrotorParams, p0_w=(0.0, 0.0, -0.05), yaw0: float = 0.0,
                 dt: float = 1e-3, motor_lag: bool = True):
        self.client = client
        self.params = params
        self.dt = dt
        half = [0.2, 0.2, FRAME_HALF_HEIGHT]
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=client)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.2, 0.2, 0.2, 1],
                                   physicsClientId=client)
        q0 = pb.getQuaternionFromEuler([0.0, 0.0, -yaw0])  # yaw about NED z = -yaw about z-up
        self.body = pb.createMultiBody(params.mass, col, vis, frames.vec_w_to_p(np.asarray(p0_w, float)).tolist(),
                                       q0, physicsClientId=client)
        Jx, Jy, Jz = params.inertia
        pb.changeDynamics(self.body, -1, linearDamping=0.0, angularDamping=0.0,
                          localInertiaDiagonal=[Jx, Jy, Jz], lateralFriction=0.8, restitution=0.0,
                          physicsClientId=client)
        self.motors = Motors(params.motor_time_constant if motor_lag else 0.0, 0.0, params.motor_force_max, dt)
        self._drag = np.array(params.linear_drag)
        self._has_drag = bool(self._drag.any())
        self._wind_w: np.ndarray | None = None
        self.wind_drag = WIND_DRAG_KG_PER_M
        self.t = 0.0
        self.state = self._read()

    def _read(self) -> RigidBodyState:
        c = self.client
        pos, q = pb.getBasePositionAndOrientation(self.body, physicsClientId=c)
        lin, ang = pb.getBaseVelocity(self.body, physicsClientId=c)
        R_wb = so3.quat_to_rot(frames.quat_xyzw_p_to_wxyz_w(q))
        omega_w = (ang[0], -ang[1], -ang[2])
        omega_b = np.array([R_wb[0, 0] * omega_w[0] + R_wb[1, 0] * omega_w[1] + R_wb[2, 0] * omega_w[2],
                            R_wb[0, 1] * omega_w[0] + R_wb[1, 1] * omega_w[1] + R_wb[2, 1] * omega_w[2],
                            R_wb[0, 2] * omega_w[0] + R_wb[1, 2] * omega_w[1] + R_wb[2, 2] * omega_w[2]])
        return RigidBodyState(self.t, np.array([pos[0], -pos[1], -pos[2]]), np.array([lin[0], -lin[1], -lin[2]]),
                              R_wb, omega_b, np.zeros(3))

    def command_motors(self, u: np.ndarray) -> None:
        """Commanded motor forces (4,) [N]; limits and lag apply."""
        self.motors.command(u)

    def set_wind(self, wind_w: np.ndarray | None) -> None:
        """The air's velocity (3,) [m/s] NED from now on (None or zeros: still air). Its force on the body is
        the quadratic drag at the air-relative velocity minus the still-air drag, F = k (|w - v| (w - v) +
        |v| v), k = ``wind_drag`` [kg/m]: zero in still air, where the body's drag stays the linear_drag
        model's, and k |w|^2 toward the wind's direction at rest."""
        self._wind_w = None if wind_w is None or not np.any(wind_w) else np.asarray(wind_w, float)

    def apply_forces(self) -> list[float]:
        """Apply this step's rotor and drag forces to the body (before stepSimulation). Returns f (4) [N]."""
        f1, f2, f3, f4 = f = self.motors.step()
        d, cq = self.params.arm_length, self.params.yaw_coefficient
        tau = f1 + f2 + f3 + f4  # eq. (2)
        M1, M2, M3 = d * (f4 - f2), d * (f1 - f3), cq * (f2 + f4 - f1 - f3)
        c = self.client
        # Thrust along -b3 (FRD) is +z in the FLU body; FLU moment = D M.
        pb.applyExternalForce(self.body, -1, (0.0, 0.0, tau), (0.0, 0.0, 0.0), pb.LINK_FRAME, physicsClientId=c)
        pb.applyExternalTorque(self.body, -1, (M1, -M2, -M3), pb.LINK_FRAME, physicsClientId=c)
        if self._has_drag:  # from the body's velocity now (not the last sampled state), at the centre of mass
            lin, _ = pb.getBaseVelocity(self.body, physicsClientId=c)
            _, q = pb.getBasePositionAndOrientation(self.body, physicsClientId=c)
            R_pb = np.array(pb.getMatrixFromQuaternion(q)).reshape(3, 3)
            drag_flu = -self._drag * (R_pb.T @ np.asarray(lin))  # D diag(c) D = diag(c): same in FLU and FRD
            pb.applyExternalForce(self.body, -1, drag_flu.tolist(), (0.0, 0.0, 0.0), pb.LINK_FRAME,
                                  physicsClientId=c)
        if self._wind_w is not None:
            lin, _ = pb.getBaseVelocity(self.body, physicsClientId=c)
            pos, _ = pb.getBasePositionAndOrientation(self.body, physicsClientId=c)
            v = frames.vec_p_to_w(np.asarray(lin, float))
            rel = self._wind_w - v
            f_w = self.wind_drag * (np.linalg.norm(rel) * rel + np.linalg.norm(v) * v)
            pb.applyExternalForce(self.body, -1, frames.vec_w_to_p(f_w).tolist(), pos, pb.WORLD_FRAME,
                                  physicsClientId=c)
        return f

    def after_step(self, read: bool = True) -> RigidBodyState:
        """Advance the clock by dt after pybullet stepped. With ``read`` the state is read back and the
        acceleration is the mean over the time since the last read (what an IMU sample integrates);
        without it the last state is returned unchanged (saves the calls on steps nobody samples)."""
        self.t += self.dt
        if not read:
            return self.state
        prev = self.state
        s = self._read()
        s.a_w = (s.v_w - prev.v_w) / (self.t - prev.t)
        self.state = s
        return s

    def step(self, read: bool = True) -> RigidBodyState:
        """One physics step of dt: motors, forces, pybullet, then (optionally) read the state back."""
        self.apply_forces()
        pb.stepSimulation(physicsClientId=self.client)
        return self.after_step(read)

    def touching(self) -> list[tuple[float, float, float]]:
        """Contact normals (on the other body, NED world) of everything the vehicle touches now."""
        return [tuple(frames.vec_p_to_w(c[7])) for c in
                pb.getContactPoints(bodyA=self.body, physicsClientId=self.client)]

    def reset(self, p_w, R_wb, v_w=(0, 0, 0), omega_b=(0, 0, 0)) -> None:
        """Teleport the body (tests, initial conditions)."""
        c = self.client
        R_wb = np.asarray(R_wb, float)
        pb.resetBasePositionAndOrientation(self.body, frames.vec_w_to_p(np.asarray(p_w, float)).tolist(),
                                           frames.quat_wxyz_w_to_xyzw_p(so3.rot_to_quat(R_wb)), physicsClientId=c)
        omega_w = R_wb @ np.asarray(omega_b, float)
        pb.resetBaseVelocity(self.body, frames.vec_w_to_p(np.asarray(v_w, float)).tolist(),
                             frames.vec_w_to_p(omega_w).tolist(), physicsClientId=c)
        self.state = self._read()
        self.state.v_w = np.asarray(v_w, float)


def close_physics_client(client: int) -> None:
    """Disconnect a client (idempotent)."""
    try:
        pb.disconnect(client)
    except pb.error:
        pass


def new_physics_client(dt: float = 1e-3) -> int:
    """A headless pybullet client with NED-consistent gravity (-g along pybullet z) and a fixed step."""
    c = pb.connect(pb.DIRECT)
    pb.setGravity(0.0, 0.0, -GRAVITY, physicsClientId=c)
    pb.setTimeStep(dt, physicsClientId=c)
    pb.setPhysicsEngineParameter(numSolverIterations=10, physicsClientId=c)
    return c
