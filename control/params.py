"""Physical parameters of the vehicle, as the controller and the simulator both know them."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GRAVITY = 9.81  # m/s^2, +e3 in the NED world frame


@dataclass(frozen=True)
class QuadrotorParams:
    """A 750 g "+" frame quadrotor (the paper's, eq. (2)).

    Motor j sits on the body axis: 1 front (+b1), 2 right (+b2), 3 back, 4 left (FRD body).
    """

    mass: float = 0.75
    """Total mass [kg]."""
    inertia: tuple[float, float, float] = (4.9e-3, 4.9e-3, 8.8e-3)
    """Principal moments of inertia J = diag(Jxx, Jyy, Jzz) [kg m^2]."""
    arm_length: float = 0.175
    """d: distance from the centre of mass to each rotor [m]."""
    yaw_coefficient: float = 0.016
    """c: reaction moment per unit thrust [m] (yaw moment = c * f)."""
    motor_time_constant: float = 0.03
    """First-order lag of each motor's thrust [s]."""
    motor_force_max: float = 3.68
    """Maximum thrust of one motor [N]; 4 * 3.68 N gives thrust-to-weight 2.0."""
    motor_force_min: float = 0.05
    """Minimum thrust of one spinning motor [N]."""
    linear_drag: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Optional linear drag, body frame, force = -diag(drag) v_b [N s/m]."""

    @property
    def J(self) -> np.ndarray:
        """Inertia matrix (3, 3) [kg m^2]."""
        return np.diag(self.inertia)

    @property
    def weight(self) -> float:
        """m g [N]."""
        return self.mass * GRAVITY

    @property
    def thrust_max(self) -> float:
        """Total maximum thrust [N]."""
        return 4.0 * self.motor_force_max

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}
