import numpy as np
import pytest

from control.mixer import Mixer, allocation_matrix
from control.params import QuadrotorParams

P = QuadrotorParams()


def make():
    return Mixer(P.arm_length, P.yaw_coefficient, P.motor_force_min, P.motor_force_max)


def test_eq2_round_trip():
    mx = make()
    rng = np.random.default_rng(0)
    for _ in range(50):
        f = rng.uniform(0.1, 3.5, 4)
        tau, M = mx.forward(f)
        assert np.allclose(mx.inverse(tau, M), f)


def test_matrix_is_eq2_for_plus_frame():
    d, c = 0.2, 0.01
    A = allocation_matrix(d, c)
    # Motor 2 (right, +b2) lifting rolls left-side-up -> negative roll moment about b1 (FRD): M1 = -d f2.
    assert A[1, 1] == -d and A[1, 3] == d and A[2, 0] == d and A[2, 2] == -d
    assert np.allclose(A[3], [-c, c, -c, c])


def test_mix_is_exact_when_feasible():
    mx = make()
    rng = np.random.default_rng(1)
    for _ in range(50):
        f = rng.uniform(0.5, 3.0, 4)
        tau, M = mx.forward(f)
        assert np.allclose(mx.mix(tau, M), f)


def test_saturation_drops_yaw_before_roll_pitch_and_thrust():
    mx = make()
    tau, M = P.weight, np.array([0.05, -0.03, 0.5])  # far too much yaw
    f = mx.mix(tau, M)
    assert np.all(f >= P.motor_force_min - 1e-12) and np.all(f <= P.motor_force_max + 1e-12)
    tau2, M2 = mx.forward(f)
    assert np.isclose(tau2, tau) and np.allclose(M2[:2], M[:2])
    assert 0.0 <= M2[2] < M[2]


def test_saturation_keeps_roll_pitch_over_collective_thrust():
    mx = make()
    tau, M = 0.97 * P.thrust_max, np.array([0.3, 0.0, 0.0])
    f = mx.mix(tau, M)
    tau2, M2 = mx.forward(f)
    assert np.allclose(M2[:2], M[:2]) and tau2 < tau
    assert np.all(f <= P.motor_force_max + 1e-12)


def test_extreme_roll_pitch_is_scaled_within_limits():
    mx = make()
    f = mx.mix(P.weight, np.array([5.0, 5.0, 1.0]))
    assert np.all(f >= P.motor_force_min - 1e-12) and np.all(f <= P.motor_force_max + 1e-12)
    _, M2 = mx.forward(f)
    assert np.isclose(M2[0] / M2[1], 1.0)  # direction of the roll/pitch demand kept


def test_bad_parameters_raise():
    with pytest.raises(ValueError, match="mixer"):
        Mixer(0.0, 0.01, 0.0, 1.0)
