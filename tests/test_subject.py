"""The virtual subject: reproducible cohort, recruitment, activation dynamics, fatigue, noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fesexo.dynamics import gravity_torque
from fesexo.hardware.sim.body import Body
from fesexo.hardware.sim.subject import VirtualSubject, draw_subject

IDS = [f"S{i:02d}" for i in range(1, 11)]


def test_same_id_gives_the_same_subject() -> None:
    assert draw_subject("S07").to_dict() == draw_subject("S07").to_dict()
    assert draw_subject("S07", cohort_seed=1).to_dict() != draw_subject("S07").to_dict()


def test_ten_ids_give_ten_different_subjects_within_method_ranges() -> None:
    subjects = [draw_subject(i) for i in IDS]
    assert len({s.gravity_gain_nm for s in subjects}) == 10
    for s in subjects:
        assert 1.2 <= s.arm_mass_kg <= 2.3
        assert 0.25 <= s.forearm_length_m <= 0.35
        assert 0.22 <= s.forearm_circumference_m <= 0.30
        assert 0.035 <= s.exo.inertia_kgm2 <= 0.065
        assert 1.5 <= s.gravity_gain_nm <= 3.5
        assert -48.0 <= math.degrees(s.theta_rest_rad) <= -32.0
        assert 0.5 <= s.biceps.peak_torque_nm <= 3.0
        assert 0.3 <= s.triceps.peak_torque_nm <= 2.0
        for m in s.muscles.values():
            assert 11e-6 <= m.pw_threshold_s <= 26e-6
            assert 25e-6 <= m.pw_saturation_span_s <= 36e-6
            assert 0.2e6 <= m.steepness_per_s <= 0.8e6
            assert 0.055 <= m.nominal_current_a <= 0.065
            assert 0.020 <= m.delay_s <= 0.040
            assert 0.060 <= m.time_to_peak_s <= 0.150
            assert 0.2 <= m.fatigue_min <= 0.5
            assert 60 <= m.fatigue_time_s <= 300 and 50 <= m.recovery_time_s <= 120


def test_true_parameters_export_to_plain_numbers() -> None:
    d = draw_subject("S01").to_dict()

    def plain(x: object) -> bool:
        if isinstance(x, dict):
            return all(isinstance(k, str) and plain(v) for k, v in x.items())
        return isinstance(x, int | float | str)

    assert plain(d)
    assert d["biceps"]["sign"] == 1.0 and d["triceps"]["sign"] == -1.0


def test_recruitment_curve_is_zero_below_threshold_and_one_at_saturation() -> None:
    m = draw_subject("S02").biceps
    assert m.recruitment(m.pw_threshold_s * 0.99) == 0.0
    assert m.recruitment(m.pw_threshold_s + m.pw_saturation_span_s) == pytest.approx(1.0)
    pws = np.linspace(0, 80e-6, 200)
    values = [m.recruitment(pw) for pw in pws]
    assert np.all(np.diff(values) >= 0)
    assert max(values) < 1.2


def test_max_torque_curves_peak_where_the_muscles_are_strongest() -> None:
    for sid in IDS:
        s = draw_subject(sid)
        grid = np.radians(np.linspace(-65, 20, 86))
        bi = np.array([s.biceps.max_torque_nm(a) for a in grid])
        tri = np.array([s.triceps.max_torque_nm(a) for a in grid])
        assert np.all(bi > 0) and np.all(tri > 0)
        assert 0.0 <= math.degrees(grid[np.argmax(bi)]) <= 15.0 + 1.0
        assert math.degrees(grid[np.argmax(tri)]) <= -55.0


def _held_body(subject: VirtualSubject, angle_rad: float, **kw: bool) -> Body:
    return Body(subject, theta0_rad=angle_rad, **kw)


def _hold_step(body: Body, angle_rad: float, pw_bi: float = 0.0, pw_tri: float = 0.0) -> None:
    """An exo holding the angle: gravity compensation plus a stiff PD, as a calibration hold does."""
    tau = (
        -gravity_torque(body.theta_rad, body.plant)
        - 200.0 * (body.theta_rad - angle_rad)
        - 3.0 * body.theta_dot_rad_s
    )
    body.step(tau, pw_bi, pw_tri, 0.06, 0.06)


@pytest.mark.parametrize("subject_id", IDS[:5])
@pytest.mark.parametrize("muscle", ["biceps", "triceps"])
def test_steady_torque_at_constant_pw_equals_recruitment_times_max_torque(
    subject_id: str, muscle: str
) -> None:
    subject = draw_subject(subject_id)
    truth = subject.muscles[muscle]
    angle = math.radians(-20.0)
    body = _held_body(subject, angle, noise=False, fatigue=False)
    pw = truth.pw_threshold_s * (truth.nominal_current_a / 0.06) + 0.6 * truth.pw_saturation_span_s
    for _ in range(1500):
        _hold_step(body, angle, pw if muscle == "biceps" else 0.0, pw if muscle == "triceps" else 0.0)
    expected = truth.sign * truth.recruitment(pw, 0.06) * truth.max_torque_nm(body.theta_rad)
    assert body.muscles[muscle].torque_nm(body.theta_rad) == pytest.approx(expected, rel=1e-3)
    assert body.fes_torque_nm() == pytest.approx(expected, rel=1e-3)


@pytest.mark.parametrize("subject_id", IDS[:5])
def test_pw_step_shows_transport_delay_and_time_to_peak(subject_id: str) -> None:
    subject = draw_subject(subject_id)
    truth = subject.biceps
    angle = 0.0
    body = _held_body(subject, angle, noise=False, fatigue=False)
    activation = []
    for _ in range(800):
        _hold_step(body, angle, pw_bi=truth.comfort_pw_at(0.06))
        activation.append(body.muscles["biceps"].activation)
    a = np.array(activation)
    t = (np.arange(len(a)) + 1) * body.dt_s
    onset = t[np.argmax(a > 1e-9)]
    assert onset == pytest.approx(truth.delay_s, abs=2e-3)
    # the step response's steepest rise (the twitch peak) comes T_p after the delay
    rate = np.diff(a) / body.dt_s
    peak = t[np.argmax(rate)] - onset
    assert peak == pytest.approx(truth.time_to_peak_s, rel=0.10)


def test_sustained_stimulation_fatigues_and_rest_restores() -> None:
    subject = draw_subject("S04")
    truth = subject.biceps
    angle = 0.0
    body = _held_body(subject, angle, noise=False)
    pw = truth.comfort_pw_at(0.06)
    for _ in range(1000):
        _hold_step(body, angle, pw_bi=pw)
    fresh = body.fes_torque_nm()
    for _ in range(60_000):
        _hold_step(body, angle, pw_bi=pw)
    tired = body.fes_torque_nm()
    assert tired < 0.85 * fresh
    body.rest(5 * truth.recovery_time_s)
    for _ in range(1000):
        _hold_step(body, angle, pw_bi=pw)
    assert body.fes_torque_nm() > 0.97 * fresh


def test_noise_and_drift_make_trials_differ_by_a_few_percent() -> None:
    subject = draw_subject("S05")
    gains = []
    body = Body(subject)
    for k in range(30):
        body.start_trial(k)
        gains.append(body.muscles["biceps"].gain)
    assert 0.005 < float(np.std(gains)) < 0.08
    reading = body.sense()
    q = subject.exo.encoder_resolution_rad
    assert reading.theta_rad / q == pytest.approx(round(reading.theta_rad / q))


def test_exo_torque_saturates_at_the_actuator_limit() -> None:
    body = Body(draw_subject("S01"), noise=False, torque_limit_nm=18.0)
    body.step(50.0)
    assert body.tau_exo_nm == 18.0


def test_the_body_state_stays_in_python_floats() -> None:
    """numpy scalars anywhere in the state make every 1 kHz step's arithmetic numpy arithmetic:
    the same numbers, several times slower (lockstep throughput of a trial halves)."""
    subject = draw_subject("S01")
    body = Body(subject)
    for _ in range(50):
        body.step(0.5, subject.biceps.comfort_pw_at(0.06), 0.0, 0.06, 0.0)
    reading = body.sense()
    state = [body.theta_rad, body.theta_dot_rad_s, body.fes_torque_nm(), *reading]
    state += [m.activation for m in body.muscles.values()]
    assert all(type(x) is float for x in state), [type(x) for x in state]
