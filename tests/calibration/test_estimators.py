"""Calibration estimators on synthetic data: fit, predict, inverse, and rebuilding from numbers."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from fesexo.calibration.gravity import GravityModel
from fesexo.calibration.recruitment import (
    RecruitmentCurve,
    deconvolve,
    fit_sigmoid,
    fit_twitch,
    step_response,
    train_response,
)
from fesexo.calibration.torque_map import TorqueMap


def test_gravity_fit_recovers_m_and_rest_angle() -> None:
    rng = np.random.default_rng(0)
    theta = np.radians(np.linspace(-65, 20, 8))
    tau = 2.7 * np.sin(theta - math.radians(-38.0)) + rng.normal(0, 0.01, theta.size)
    model = GravityModel().fit(theta, tau)
    assert model.gravity_gain_nm == pytest.approx(2.7, rel=0.01)
    assert math.degrees(model.theta_rest_rad) == pytest.approx(-38.0, abs=0.5)
    assert model.acceptable(0.9)
    back = GravityModel.from_dict(model.to_dict())
    np.testing.assert_allclose(back.predict(theta), model.predict(theta))


def test_gravity_fit_of_noise_is_flagged_poor() -> None:
    rng = np.random.default_rng(1)
    model = GravityModel().fit(np.radians(np.linspace(-65, 20, 8)), rng.normal(0, 1, 8))
    assert not model.acceptable(0.9)


def _curve() -> RecruitmentCurve:
    pw = np.linspace(20e-6, 50e-6, 400)
    true = 1.5 / (1 + np.exp(-0.35e6 * (pw - 20e-6 - 14e-6))) - 1.5 / (1 + np.exp(0.35e6 * 14e-6))
    return RecruitmentCurve(
        pw_min_s=20e-6, pw_max_s=50e-6, current_a=0.06, time_to_peak_s=0.08, delay_s=0.03
    ).fit(pw, true)


@functools.cache
def _fitted_curve() -> RecruitmentCurve:
    return _curve()


def test_recruitment_fit_predict_and_closed_form_inverse() -> None:
    curve = _curve()
    assert float(curve.predict(50e-6)) == pytest.approx(1.0)
    assert float(curve.predict(19e-6)) == 0.0
    pws = np.linspace(25e-6, 50e-6, 20)
    np.testing.assert_allclose(curve.inverse(curve.predict(pws)), pws, atol=1e-8)
    assert float(curve.inverse(0.0)) == 0.0
    assert float(curve.inverse(1.5)) == pytest.approx(50e-6)  # clamped to pw_max
    activations = np.linspace(-0.1, 1.2, 27)
    assert [float(curve.inverse(float(a))) for a in activations] == list(curve.inverse(activations))
    assert math.isnan(float(curve.inverse(math.nan)))  # never stimulation: the supervisor stops on NaN
    curve.threshold_s = 15e-6  # a muscle already active at the device's smallest pulse width
    at_pw_min = float(curve.predict(20e-6))
    assert at_pw_min > 0.0
    assert float(curve.inverse(0.5 * at_pw_min)) == 0.0  # would need a pw below pw_min: none


@settings(max_examples=300, deadline=None)
@given(
    activation=st.one_of(st.floats(-1.0, 10.0), st.floats(0.999, 1.2), st.floats(1.0, 1.0 + 1e-6)),
    pw_min_us=st.floats(20.0, 30.0),
    span_us=st.floats(5.0, 40.0),
    threshold_below_us=st.floats(0.0, 10.0),
)
def test_the_recruitment_inverse_never_leaves_zero_or_pw_min_to_pw_max(
    activation: float, pw_min_us: float, span_us: float, threshold_below_us: float
) -> None:
    """Activations above 1 are clamped at pw_max, and nothing lands between 0 and pw_min (which is at
    least the device's smallest pulse width), for any fitted curve."""
    curve = dataclasses.replace(_fitted_curve())
    curve.pw_min_s, curve.pw_max_s = pw_min_us * 1e-6, (pw_min_us + span_us) * 1e-6
    curve.threshold_s = curve.pw_min_s - threshold_below_us * 1e-6
    pw = float(curve.inverse(activation))
    assert pw == 0.0 or curve.pw_min_s < pw <= curve.pw_max_s
    if activation >= 1.0:
        assert pw == pytest.approx(curve.pw_max_s, abs=1e-12)


def test_the_sigmoid_fit_is_the_least_squares_fit_of_every_ramp_sample() -> None:
    """The fit runs on each pulse width's mean torque (a ramp repeats each one hundreds of times); its
    answer must be the per-sample least-squares minimum, also when the levels are unevenly counted."""
    rng = np.random.default_rng(7)
    levels_us = np.arange(20.0, 46.0)
    pw_s = np.repeat(levels_us, rng.integers(100, 1000, levels_us.size)) * 1e-6
    true = 1.4 / (1 + np.exp(-0.3e6 * (pw_s - 18e-6 - 12e-6))) - 1.4 / (1 + np.exp(0.3e6 * 12e-6))
    torque_nm = true + rng.normal(0.0, 0.08, pw_s.size) * (1.0 + 3.0 * (pw_s > 35e-6))
    a, b, c, p0, rms = fit_sigmoid(pw_s, torque_nm, 20e-6, 45e-6)

    x_us, y = pw_s * 1e6, torque_nm

    def per_sample(p: np.ndarray) -> np.ndarray:
        return (
            np.where(
                x_us > p[3],
                p[0] / (1 + np.exp(-p[1] * (x_us - p[3] - p[2]))) - p[0] / (1 + np.exp(p[1] * p[2])),
                0.0,
            )
            - y
        )

    fitted = np.array([a, b / 1e6, c * 1e6, p0 * 1e6])
    refined = least_squares(per_sample, fitted, x_scale="jac", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    assert refined.cost == pytest.approx(0.5 * np.sum(per_sample(fitted) ** 2), rel=1e-9)
    grid_us = np.linspace(20.0, 45.0, 60)
    fit_curve = RecruitmentCurve(20e-6, 45e-6, 0.06, 0.08, 0.03, a, b, c, p0)
    refined_curve = RecruitmentCurve(
        20e-6,
        45e-6,
        0.06,
        0.08,
        0.03,
        refined.x[0],
        refined.x[1] * 1e6,
        refined.x[2] / 1e6,
        refined.x[3] / 1e6,
    )
    np.testing.assert_allclose(
        fit_curve._torque(grid_us * 1e-6 - p0),
        refined_curve._torque(grid_us * 1e-6 - refined.x[3] / 1e6),
        atol=1e-6,
    )
    assert rms == pytest.approx(np.sqrt(np.mean(per_sample(fitted) ** 2)), rel=1e-12)


def test_recruitment_curve_rebuilds_from_numbers_only() -> None:
    curve = _curve()
    back = RecruitmentCurve.from_dict(curve.to_dict())
    grid = np.linspace(15e-6, 55e-6, 50)
    np.testing.assert_array_equal(back.predict(grid), curve.predict(grid))


def test_twitch_fit_recovers_time_to_peak_and_delay() -> None:
    t = np.arange(0, 1.5, 1e-3)
    y = train_response(t, 0.8, 0.031, 0.095, 0.2) + np.random.default_rng(2).normal(0, 0.005, t.size)
    amplitude, delay, tp = fit_twitch(t, y, 0.2)
    assert tp == pytest.approx(0.095, rel=0.05)
    assert delay == pytest.approx(0.031, abs=0.004)
    assert amplitude == pytest.approx(0.8, rel=0.05)


def test_step_response_is_critically_damped_with_peak_rate_at_tp() -> None:
    t = np.arange(0, 1, 1e-4)
    s = step_response(t, 0.1)
    assert s[0] == 0.0 and s[-1] == pytest.approx(1.0, abs=1e-3)
    assert t[np.argmax(np.diff(s))] == pytest.approx(0.1, abs=1e-3)


def test_deconvolution_undoes_activation_dynamics_and_delay() -> None:
    dt = 1e-3
    t = np.arange(0, 6, dt)
    static = np.clip(np.where(t < 2, t / 2, np.where(t < 4, (4 - t) / 2, 0.0)), 0, 1) ** 2
    # pass the static torque through ω²/(s+ω)² and a 30 ms delay
    w, state, rate, out = 1 / 0.08, 0.0, 0.0, []
    delayed = np.concatenate([np.zeros(30), static[:-30]])
    for u in delayed:
        acc = w * w * (u - state) - 2 * w * rate
        rate += acc * dt
        state += rate * dt
        out.append(state)
    measured = np.array(out)
    recovered = deconvolve(measured, dt, 0.08, 0.03, 2.0, 2, 4)
    assert np.sqrt(np.mean((measured - static) ** 2)) > 0.03
    assert np.sqrt(np.mean((recovered - static) ** 2)) < 0.02


def test_torque_map_predicts_with_uncertainty_and_rebuilds_without_pickle() -> None:
    rng = np.random.default_rng(3)
    theta = np.tile(np.radians(np.linspace(-65, 20, 8)), 3)
    truth = 1.8 * (0.4 + 0.6 * np.exp(-0.5 * ((theta - 0.1) / 0.8) ** 2))
    tm = TorqueMap(sign=1.0).fit(theta, truth + rng.normal(0, 0.03, theta.size))
    grid = np.radians(np.linspace(-65, 20, 30))
    mean, std = tm.predict(grid, return_std=True)
    expected = 1.8 * (0.4 + 0.6 * np.exp(-0.5 * ((grid - 0.1) / 0.8) ** 2))
    assert np.max(np.abs(mean - expected)) < 0.1
    assert np.all(std > 0)
    back = TorqueMap.from_dict(tm.to_dict())
    m2, s2 = back.predict(grid, return_std=True)
    np.testing.assert_allclose(m2, mean, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(s2, std, rtol=1e-9, atol=1e-12)
