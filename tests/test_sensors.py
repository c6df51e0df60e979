"""Sensor models: noise levels follow the stated densities; biases walk; the Vicon is unbiased."""
import math

import numpy as np

from control import so3
from sim.imu import ImuModel, ImuOptions
from sim.vicon import Vicon, ViconOptions


def test_imu_white_noise_matches_density_and_turn_on_bias_is_constant_offset():
    o = ImuOptions(gyro_bias_walk=0.0, accel_bias_walk=0.0, scale_misalignment=0.0)
    imu = ImuModel(o, np.random.default_rng(0))
    f_b, w_b = np.array([0.0, 0.0, -9.81]), np.array([0.1, -0.2, 0.3])
    S = [imu.measure(k / o.rate_hz, f_b, w_b) for k in range(20000)]
    acc = np.array([s.accel_b for s in S])
    gyr = np.array([s.gyro_b for s in S])
    assert np.allclose(acc.std(0), o.accel_noise_density * math.sqrt(o.rate_hz), rtol=0.03)
    assert np.allclose(gyr.std(0), o.gyro_noise_density * math.sqrt(o.rate_hz), rtol=0.03)
    # 4 sigma of the mean of 20000 samples
    assert np.allclose(acc.mean(0) - f_b, imu.b_a, atol=4 * o.accel_noise_density * math.sqrt(o.rate_hz / 20000))
    assert np.allclose(gyr.mean(0) - w_b, imu.b_g, atol=4 * o.gyro_noise_density * math.sqrt(o.rate_hz / 20000))


def test_bias_random_walk_grows_like_sqrt_time():
    o = ImuOptions(gyro_noise_density=0.0, accel_noise_density=0.0, gyro_turn_on_bias=0.0,
                   accel_turn_on_bias=0.0, scale_misalignment=0.0)
    T, runs = 4.0, 300
    finals = []
    for r in range(runs):
        imu = ImuModel(o, np.random.default_rng(r))
        for k in range(int(T * o.rate_hz)):
            imu.measure(0.0, np.zeros(3), np.zeros(3))
        finals.append(imu.b_g.copy())
    assert np.isclose(np.std(finals), o.gyro_bias_walk * math.sqrt(T), rtol=0.1)


def test_scale_and_misalignment_is_applied_as_a_matrix():
    o = ImuOptions.ideal()
    imu = ImuModel(ImuOptions(gyro_noise_density=0, accel_noise_density=0, gyro_bias_walk=0,
                              accel_bias_walk=0, gyro_turn_on_bias=0, accel_turn_on_bias=0,
                              scale_misalignment=5e-3), np.random.default_rng(1))
    f = np.array([1.0, 2.0, 3.0])
    assert np.allclose(imu.measure(0, f, np.zeros(3)).accel_b, imu.A_a @ f)
    assert 1e-4 < np.abs(imu.A_a - np.eye(3)).max() < 0.03
    ideal = ImuModel(o, np.random.default_rng(2))
    assert np.allclose(ideal.measure(0, f, f).accel_b, f) and np.allclose(ideal.measure(0, f, f).gyro_b, f)


def test_vicon_noise_is_small_and_unbiased():
    v = Vicon(ViconOptions(), np.random.default_rng(3))
    R = so3.from_euler_zyx(0.1, 0.2, 0.3)
    p = np.array([1.0, -2.0, -1.5])
    S = [v.measure(0.0, p, R) for _ in range(4000)]
    P = np.array([s.p_wb for s in S])
    assert np.allclose(P.mean(0), p, atol=1e-4) and np.allclose(P.std(0), 1e-3, rtol=0.1)
    ang = [so3.angle_between(so3.quat_to_rot(s.q_wb_wxyz), R) for s in S]
    assert np.mean(ang) < 3e-3
