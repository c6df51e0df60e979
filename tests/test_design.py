"""The CasADi gain design: its model is the controller we fly, its Jacobian is right, its gains meet the spec,
and the shipped defaults are what it designs."""
import math

import numpy as np
import pytest

from control import so3
from control.design import (DesignInfeasibleError, DesignSpec, ModelOptions, closed_loop, design_gains,
                            gain_vector, hover_state, linear_metrics, linearize, load_default_gains, print_design,
                            spec_violations)
from control.flat import FlatOutput
from control.params import GRAVITY, QuadrotorParams
from control.se3 import AttitudeController, AttitudeGains, PositionController, PositionGains

P = QuadrotorParams(linear_drag=(0.1, 0.1, 0.2))
K = np.array([5.6, 5.6, 8.0, 3.4, 3.4, 4.3, 1.5, 1.5, 0.8, 0.14, 0.14, 0.12])
TAU = 0.006


def flat(d):
    return FlatOutput(p_w=d[0:3], v_w=d[3:6], a_w=d[6:9], j_w=d[9:12], s_w=d[12:15], yaw=d[15], yaw_rate=d[16],
                      yaw_acc=d[17])


def numpy_closed_loop(x, d, params=P, k=K, tau=TAU):
    """xdot from control/se3.py's controllers and a numpy rigid body; dOmega_c by differencing Omega_c along
    the motion (as the autopilot does); phi_dot solved from d/dt exp(phi) = R hat(omega)."""
    pg = PositionGains(k_x=tuple(k[0:3]), k_v=tuple(k[3:6]))
    ag = AttitudeGains(k_R=tuple(k[6:9]), k_Omega=tuple(k[9:12]))
    pc, ac = PositionController(params, pg), AttitudeController(params, ag)
    m, J = params.mass, params.J

    def acc(R, v, T):
        return GRAVITY * np.array([0, 0, 1.0]) - T / m * R[:, 2] - R @ (np.array(params.linear_drag) * (R.T @ v)) / m

    def command(x, d):
        R = so3.exp(x[6:9])
        return pc.compute(x[0:3], x[3:6], R, flat(d), acc(R, x[3:6], x[12]))

    v, phi, w, T, M = x[3:6], x[6:9], x[9:12], x[12], x[13:16]
    R = so3.exp(phi)
    h = 1e-6
    dexp = np.column_stack([((so3.exp(phi + h * e) - so3.exp(phi - h * e)) / (2 * h)).ravel() for e in np.eye(3)])
    phi_dot = np.linalg.lstsq(dexp, (R @ so3.hat(w)).ravel(), rcond=None)[0]
    w_dot = np.linalg.solve(J, M - np.cross(w, J @ w))
    cmd = command(x, d)
    x_dot = np.concatenate([v, acc(R, v, T), phi_dot, w_dot, [(cmd.thrust - T) / tau], np.zeros(3)])
    d_dot = np.concatenate([d[3:15], np.zeros(3), [d[16], d[17], 0.0]])
    dw_c = (command(x + h * x_dot, d + h * d_dot).omega_c - command(x - h * x_dot, d - h * d_dot).omega_c) / (2 * h)
    M_cmd = ac.moment(R, w, cmd.R_c, cmd.omega_c, dw_c)
    x_dot[13:16] = (M_cmd - M) / tau
    return x_dot


def near_hover(rng):
    x = hover_state(P) + np.concatenate([rng.normal(0, 0.3, 6), rng.normal(0, 0.1, 3), rng.normal(0, 0.5, 3),
                                         [rng.normal(0, 0.5)], rng.normal(0, 0.02, 3)])
    d = np.concatenate([rng.normal(0, 0.3, 15), rng.normal(0, 0.5, 3)])
    return x, d


def test_casadi_model_is_the_flown_controller():
    f = closed_loop(P, ModelOptions(time_constant=TAU))
    rng = np.random.default_rng(3)
    for _ in range(6):
        x, d = near_hover(rng)
        ours, ref = np.array(f(x, d, K)[0]).ravel(), numpy_closed_loop(x, d)
        assert np.allclose(ours, ref, rtol=1e-7, atol=1e-6 * (1 + np.abs(ref).max()))


def test_model_follows_the_time_constant_and_feedforward_options():
    rng = np.random.default_rng(4)
    x, d = near_hover(rng)
    slow = np.array(closed_loop(P, ModelOptions(time_constant=0.03))(x, d, K)[0]).ravel()
    assert np.allclose(slow, numpy_closed_loop(x, d, tau=0.03), rtol=1e-7, atol=1e-5)
    none = np.array(closed_loop(P, ModelOptions(omega_dot_feedforward="none"))(x, d, K)[0]).ravel()
    assert not np.allclose(none[13:16], numpy_closed_loop(x, d)[13:16])  # the dOmega_c term matters
    with pytest.raises(ValueError, match="time_constant"):
        ModelOptions(time_constant=0.0)


def test_hover_is_an_equilibrium_and_the_jacobian_matches_finite_differences():
    A, B = (np.array(M) for M in linearize(P, ModelOptions(time_constant=TAU))(K))
    x0, d0 = hover_state(P), np.zeros(18)
    assert np.allclose(numpy_closed_loop(x0, d0), 0.0, atol=1e-9)
    h = 1e-5
    A_fd = np.column_stack([(numpy_closed_loop(x0 + h * e, d0) - numpy_closed_loop(x0 - h * e, d0)) / (2 * h)
                            for e in np.eye(16)])
    assert np.allclose(A, A_fd, rtol=1e-5, atol=1e-3)
    B_fd = np.column_stack([(numpy_closed_loop(x0, d0 + h * e) - numpy_closed_loop(x0, d0 - h * e)) / (2 * h)
                            for e in np.eye(18)[:3]])
    assert np.allclose(B, B_fd, rtol=1e-5, atol=1e-3)
    assert np.all(np.linalg.eigvals(A).real < 0)  # the old hand gains were stable too


@pytest.fixture(scope="module")
def design():
    return design_gains()


def test_designed_gains_meet_the_spec_in_the_linear_model(design, capsys):
    spec, m = design.spec, design.metrics
    assert spec_violations(m, spec) == []
    for axis in ("horizontal", "vertical"):
        assert m[axis]["settle_time_s"] <= 1.1 and m[axis]["overshoot"] <= 0.05
    assert m["min_damping"] >= 0.7
    assert m["bandwidth_separation"] >= 5.0
    assert m["horizontal"]["peak_tilt_deg"] < math.degrees(design.position_gains.max_tilt)
    # Metrics recomputed independently of the result agree, and the eigenvalues are those of A.
    k = gain_vector(design.position_gains, design.attitude_gains)
    assert linear_metrics(k, design.params, spec)["min_damping"] == pytest.approx(m["min_damping"])
    A, _ = linearize(design.params, spec.model)(k)
    ev = np.linalg.eigvals(np.array(A))
    zeta = np.where(np.abs(ev.imag) > 1e-9, -ev.real / np.abs(ev), 1.0)
    assert zeta.min() == pytest.approx(m["min_damping"], abs=1e-9)
    # Symmetric structure: x and y alike, roll and pitch alike.
    assert design.position_gains.k_x[0] == design.position_gains.k_x[1]
    assert design.attitude_gains.k_R[0] == design.attitude_gains.k_R[1]
    text = print_design(design)
    assert "k_R" in text and "min damping" in capsys.readouterr().out


def test_shipped_defaults_are_the_design(design):
    shipped = load_default_gains()
    for group, gains in (("position", design.position_gains), ("attitude", design.attitude_gains)):
        for name, value in shipped[group].items():
            assert np.allclose(value, getattr(gains, name), rtol=1e-6, atol=1e-12), (group, name)
    assert shipped["spec"]["settle_time"] == design.spec.settle_time
    pg, ag = PositionGains(), AttitudeGains()
    assert np.allclose(pg.k_x, design.position_gains.k_x, rtol=1e-6)
    assert np.allclose(pg.k_v, design.position_gains.k_v, rtol=1e-6)
    assert np.allclose(ag.k_R, design.attitude_gains.k_R, rtol=1e-6)
    assert np.allclose(ag.k_Omega, design.attitude_gains.k_Omega, rtol=1e-6)
    # The model's fixed settings are the flown ones.
    model = design.spec.model
    assert (model.max_tilt, model.max_position_error, model.feedback_derivatives) == (
        pg.max_tilt, pg.max_position_error, pg.feedback_derivatives)
    from sim.autopilot import AutopilotOptions
    opts = AutopilotOptions()
    assert model.time_constant == opts.compensated_time_constant and opts.motor_lag_compensation
    assert design.to_dict()["metrics"]["min_damping"] == pytest.approx(shipped["metrics"]["min_damping"])


def test_infeasible_spec_raises_a_clear_error():
    with pytest.raises(DesignInfeasibleError, match="spec"):
        design_gains(spec=DesignSpec(settle_time=0.05))
    with pytest.raises(ValueError, match="settle_time"):
        DesignSpec(settle_time=-1.0)
    with pytest.raises(ValueError, match="max_peak_tilt"):
        DesignSpec(max_peak_tilt=math.radians(45.0))
