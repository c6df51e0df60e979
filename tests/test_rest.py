"""estimator/rest.py: the end of an IMU record's initial rest, and the attitude gravity gives at rest."""
import numpy as np
import pytest

from control import so3
from estimator.rest import RestError, RestOptions, gravity_attitude, rest_end

G = 9.81


def _record(t_move: float | None, T: float = 6.0, rate: float = 200.0, seed: int = 0, vib: float = 0.0):
    """A level IMU at rest (phone-like noise, plus optional vibration) that starts to climb and turn at
    t_move (None: never)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(T * rate)) / rate
    acc = np.tile([0.0, 0.0, -G], (len(t), 1)) + rng.normal(0, 0.04 + vib, (len(t), 3))
    gyr = rng.normal(0, 0.0024 + vib / 10, (len(t), 3)) + [0.003, -0.002, 0.001]
    if t_move is not None:
        m = t >= t_move
        ramp = np.clip(t[m] - t_move, 0, None)
        acc[m, 2] -= 2.0 * ramp  # thrust building up: the specific force grows along -z
        gyr[m, 2] += 0.5 * ramp
    return t, acc, gyr


@pytest.mark.parametrize("vib, latest", [(0.0, 3.0), (0.3, 3.0), (0.5, 3.1)])
def test_rest_ends_just_before_the_motion(vib, latest):
    """With strong vibration (0.5 m/s^2 per sample) the slow ramp's first 0.1 s hides in the noise (then the
    vehicle has moved under 1 mm)."""
    t, a, g = _record(3.0, vib=vib)
    r = rest_end(t, a, g)
    assert r is not None and 2.6 < r < latest


def test_no_rest_or_no_motion_is_none():
    t, a, g = _record(0.7)  # moves before min_rest_s
    assert rest_end(t, a, g) is None
    t, a, g = _record(None)  # never leaves the rest
    assert rest_end(t, a, g) is None
    assert rest_end(t[:5], a[:5], g[:5]) is None  # too short to tell


def test_options_move_the_threshold():
    t, a, g = _record(3.0)
    strict, loose = rest_end(t, a, g, RestOptions(sigmas=4.0)), rest_end(t, a, g, RestOptions(sigmas=30.0))
    assert strict <= loose


def test_bad_arrays_are_refused():
    t, a, g = _record(3.0)
    with pytest.raises(RestError, match="expected, got"):
        rest_end(t, a[:, :2], g)
    a[5, 1] = np.nan
    with pytest.raises(RestError, match="non-finite"):
        rest_end(t, a, g)
    with pytest.raises(RestError, match="strictly increase"):
        rest_end(t[::-1], np.zeros_like(g), g)


@pytest.mark.parametrize("roll, pitch, yaw", [(0.0, 0.0, 0.0), (0.2, -0.1, 1.0), (-0.5, 0.4, -2.5)])
def test_gravity_attitude_recovers_roll_and_pitch_with_zero_yaw(roll, pitch, yaw):
    R = so3.from_euler_zyx(roll, pitch, yaw)
    f_b = R.T @ [0.0, 0.0, -G]  # specific force at rest in NED
    R_est = gravity_attitude(np.tile(f_b, (10, 1)))
    r, p, y = so3.euler_zyx(R_est)
    assert (r, p, y) == pytest.approx((roll, pitch, 0.0), abs=1e-12)
    np.testing.assert_allclose(R_est.T @ [0, 0, -G], f_b, atol=1e-12)
    np.testing.assert_allclose(R_est @ R_est.T, np.eye(3), atol=1e-12)


def test_gravity_attitude_needs_gravity():
    with pytest.raises(RestError, match="too small"):
        gravity_attitude(np.zeros(3))
    with pytest.raises(RestError, match="finite"):
        gravity_attitude(np.array([np.nan, 0, -G]))
