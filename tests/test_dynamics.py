"""The elbow model: rest, holding torque, friction, RK4 accuracy and the CasADi linearization."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from fesexo.dynamics import (
    FRICTION_TANH_GAIN,
    JointStops,
    PlantParams,
    acceleration,
    casadi_dynamics,
    force_velocity,
    gravity_torque,
    linearize,
    state_derivative,
)
from fesexo.hardware.sim import physics
from fesexo.hardware.sim.body import Body
from fesexo.hardware.sim.physics import rk4_step
from fesexo.hardware.sim.subject import draw_subject

SUBJECTS = [f"S{i:02d}" for i in range(1, 6)]


@pytest.mark.parametrize("subject_id", SUBJECTS)
def test_arm_without_input_settles_at_its_rest_angle(subject_id: str) -> None:
    subject = draw_subject(subject_id)
    body = Body(subject, noise=False, theta0_rad=math.radians(10.0))
    for _ in range(15_000):
        body.step(0.0)
    assert abs(math.degrees(body.theta_rad - subject.theta_rest_rad)) < 0.5


@pytest.mark.parametrize("angle_deg", [-65.0, -40.0, -10.0, 0.0, 20.0])
def test_holding_torque_keeps_the_arm_still_at_any_angle(angle_deg: float) -> None:
    subject = draw_subject("S03")
    p = subject.plant()
    body = Body(subject, noise=False, theta0_rad=math.radians(angle_deg))
    hold = -gravity_torque(body.theta_rad, p)
    assert hold == pytest.approx(p.gravity_gain_nm * math.sin(body.theta_rad - p.theta_rest_rad))
    for _ in range(2000):
        body.step(hold)
    assert abs(body.theta_rad - math.radians(angle_deg)) < 1e-9
    assert abs(body.theta_dot_rad_s) < 1e-9


def _energy(p: PlantParams, theta: float, theta_dot: float) -> float:
    return 0.5 * p.inertia_kgm2 * theta_dot**2 + p.gravity_gain_nm * (
        1.0 - math.cos(theta - p.theta_rest_rad)
    )


@pytest.mark.parametrize("subject_id", SUBJECTS)
def test_with_friction_energy_only_decreases(subject_id: str) -> None:
    p = draw_subject(subject_id).plant()
    theta, theta_dot = math.radians(15.0), 2.0
    energy = _energy(p, theta, theta_dot)
    for _ in range(5000):
        theta, theta_dot = rk4_step(theta, theta_dot, 0.0, 0.0, p, 1e-3)
        e = _energy(p, theta, theta_dot)
        assert e <= energy + 1e-12
        energy = e
    assert energy < 1e-3


def test_rk4_step_matches_solve_ivp_over_two_seconds() -> None:
    p = draw_subject("S02").plant()

    def tau_exo(t: float) -> float:
        return 1.5 * math.sin(3.0 * t)

    dt = 1e-3
    theta, theta_dot = math.radians(-20.0), 0.5
    # zero-order hold per step, as the simulator applies torques
    sol_theta = [theta]
    state = np.array([theta, theta_dot])
    for k in range(2000):
        tau = tau_exo(k * dt)
        theta, theta_dot = rk4_step(theta, theta_dot, tau, 0.2, p, dt)
        ref = solve_ivp(
            lambda _t, x, tau=tau: state_derivative(x, np.array([tau, 0.2]), p),
            (0.0, dt),
            state,
            rtol=1e-12,
            atol=1e-12,
            method="DOP853",
        )
        state = ref.y[:, -1]
        sol_theta.append(theta)
        assert abs(theta - state[0]) < 1e-6
    assert abs(theta - state[0]) < 1e-6


@settings(max_examples=60, deadline=None)
@given(
    theta=st.floats(-1.3, 0.5),
    theta_dot=st.floats(-3.0, 3.0),
    tau_exo=st.floats(-8.0, 8.0),
    tau_fes=st.floats(-2.0, 3.0),
)
def test_casadi_linearization_matches_finite_differences(
    theta: float, theta_dot: float, tau_exo: float, tau_fes: float
) -> None:
    p = draw_subject("S04").plant()
    x = np.array([theta, theta_dot])
    u = np.array([tau_exo, tau_fes])
    a, b = linearize(p, x, u)
    h = 1e-6
    fd_a = np.column_stack(
        [(state_derivative(x + h * e, u, p) - state_derivative(x - h * e, u, p)) / (2 * h) for e in np.eye(2)]
    )
    fd_b = np.column_stack(
        [(state_derivative(x, u + h * e, p) - state_derivative(x, u - h * e, p)) / (2 * h) for e in np.eye(2)]
    )
    np.testing.assert_allclose(a, fd_a, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(b, fd_b, rtol=1e-6, atol=1e-9)


def test_casadi_and_numeric_models_are_the_same_expression() -> None:
    p = draw_subject("S05").plant()
    f = casadi_dynamics(p)
    for theta, theta_dot, tau_exo, tau_fes in [(0.1, 0.2, 1.0, -0.5), (-1.0, -2.0, -3.0, 1.0)]:
        xdot = np.asarray(f([theta, theta_dot], [tau_exo, tau_fes])).ravel()
        assert xdot[1] == pytest.approx(acceleration(theta, theta_dot, tau_exo, tau_fes, p), rel=1e-12)


def test_friction_is_smooth_coulomb_plus_viscous() -> None:
    p = PlantParams(1.0, 0.0, 0.0, 0.18, 0.039)
    assert acceleration(0.0, 1.0, 0.0, 0.0, p) == pytest.approx(
        -(0.18 * math.tanh(FRICTION_TANH_GAIN) + 0.039)
    )
    assert acceleration(0.0, 0.0, 0.0, 0.0, p) == 0.0


def _textbook_rk4(
    theta: float, theta_dot: float, tau_exo: float, tau_fes: float, p: PlantParams, dt: float
) -> tuple[float, float]:
    def f(th: float, v: float) -> float:
        return float(acceleration(th, v, tau_exo, tau_fes, p))

    a1 = f(theta, theta_dot)
    a2 = f(theta + 0.5 * dt * theta_dot, theta_dot + 0.5 * dt * a1)
    a3 = f(theta + 0.5 * dt * (theta_dot + 0.5 * dt * a1), theta_dot + 0.5 * dt * a2)
    a4 = f(theta + dt * (theta_dot + 0.5 * dt * a2), theta_dot + dt * a3)
    v2, v3, v4 = theta_dot + 0.5 * dt * a1, theta_dot + 0.5 * dt * a2, theta_dot + dt * a3
    return (
        theta + dt / 6.0 * (theta_dot + 2.0 * v2 + 2.0 * v3 + v4),
        theta_dot + dt / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
    )


STOPS = JointStops(math.radians(-73.6), math.radians(28.6))  # the protocol's hard joint limits


@settings(max_examples=300, deadline=None)
@given(
    theta=st.one_of(st.floats(-1.6, 0.8), st.sampled_from([STOPS.theta_min_rad, STOPS.theta_max_rad])),
    theta_dot=st.floats(-6.0, 6.0),
    tau_exo=st.floats(-12.0, 12.0),
    tau_fes=st.floats(-5.0, 5.0),
)
def test_rk4_step_with_end_stops_is_exactly_the_textbook_step(
    theta: float, theta_dot: float, tau_exo: float, tau_fes: float
) -> None:
    """The step leaves the stops' torque out where it is zero: it must change no number, in the
    stops, at their edges or anywhere between."""
    p = draw_subject("S02").plant(STOPS)
    for dt in (1e-3, 0.05):  # 50 ms: stages far from the start, into or out of a stop
        assert rk4_step(theta, theta_dot, tau_exo, tau_fes, p, dt) == _textbook_rk4(
            theta, theta_dot, tau_exo, tau_fes, p, dt
        )


_FLOATS = st.floats(-1e3, 1e3, allow_nan=False)


@given(
    theta=st.floats(-3.0, 3.0),
    theta_dot=st.floats(-50.0, 50.0),
    tau_exo=_FLOATS,
    tau_fes=_FLOATS,
    stopped=st.booleans(),
)
@example(theta=math.radians(25.0) + 5e-5, theta_dot=0.3, tau_exo=0.0, tau_fes=0.0, stopped=True)  # barely in
@example(theta=math.radians(-70.0) - 0.2, theta_dot=-2.0, tau_exo=1.0, tau_fes=0.0, stopped=True)
def test_the_simulators_float_acceleration_is_the_plant_expression_bit_for_bit(
    theta: float, theta_dot: float, tau_exo: float, tau_fes: float, stopped: bool
) -> None:
    """The simulator's compiled period computes the plant on floats (leaving the stops' torque out
    inside them); it must compute exactly what the one plant expression computes, compiled or not,
    or the virtual arm would drift from the model it documents."""
    stops = JointStops(math.radians(-70.0), math.radians(25.0)) if stopped else None
    p = PlantParams(0.09, 2.3, math.radians(-60.0), 0.12, 0.05, stops)
    k = physics.plant_constants(p)
    args = (
        theta,
        theta_dot,
        tau_exo,
        tau_fes,
        p.friction_kinetic_nm,
        p.friction_viscous_nms,
        p.gravity_gain_nm,
        p.theta_rest_rad,
        p.inertia_kgm2,
        *k[[physics.STOP_LO, physics.STOP_HI, physics.STOP_STIFFNESS, physics.STOP_DAMPING]].tolist(),
    )
    expected = acceleration(theta, theta_dot, tau_exo, tau_fes, p)
    assert physics.acceleration(*args) == expected
    assert physics.acceleration.py_func(*args) == expected


@given(st.floats(0.0, 30.0), st.floats(5.0, 20.0), st.floats(0.1, 0.5))
def test_a_muscle_pulls_less_the_faster_it_shortens_and_more_while_lengthened(
    speed_rad_s: float, max_shortening_rad_s: float, curvature: float
) -> None:
    """Hill's hyperbola while shortening (1 isometric, 0 at the maximum shortening velocity),
    rising toward 1.5 x isometric while lengthening, continuous through zero."""
    shortening = force_velocity(speed_rad_s, max_shortening_rad_s, curvature)
    lengthening = force_velocity(-speed_rad_s, max_shortening_rad_s, curvature)
    assert 0.0 <= shortening <= 1.0 <= lengthening < 1.5
    faster = force_velocity(speed_rad_s + 0.5, max_shortening_rad_s, curvature)
    assert (
        faster <= shortening
        and force_velocity(-speed_rad_s - 0.5, max_shortening_rad_s, curvature) >= lengthening
    )
    assert force_velocity(0.0, max_shortening_rad_s, curvature) == 1.0
    assert force_velocity(max_shortening_rad_s, max_shortening_rad_s, curvature) == 0.0
    assert force_velocity(-1e-9, max_shortening_rad_s, curvature) == pytest.approx(1.0, abs=1e-6)
