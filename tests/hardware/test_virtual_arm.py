"""The realistic virtual arm's effects, each against its source and the body's hidden truth
(docs/virtual-arm.md): the stimulator's command latency, and the compliant cuff between the exo's
link (where the encoder is) and the forearm."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from fesexo.devices import STIMULATOR_MODELS
from fesexo.dynamics import gravity_torque
from fesexo.errors import SafetyStop
from fesexo.hardware import sciencemode2 as sm
from fesexo.hardware.connect import open_devices
from fesexo.hardware.sim.body import Body
from fesexo.hardware.sim.physics import FULL_EXTENSION_RAD, FULL_FLEXION_RAD
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.hardware.sim.stimulator import SimulatedRehaStim2
from fesexo.hardware.sim.subject import draw_subject, virtual_subject
from fesexo.hardware.stimulator import RehaStim2
from fesexo.protocol import Protocol
from fesexo.safety import supervise
from tests.hardware.test_rig import stops_within_its_latency

LATENCY_S = STIMULATOR_MODELS["rehastim2"].command_latency_s  # [SM2] 10–24 ms


@pytest.fixture
def realistic(protocol: Protocol) -> Protocol:
    """The default study with every effect the virtual arm has."""
    return protocol.derive({"rig.body.effects": ["stimulator_latency", "compliance"]})


def _latencies(protocol: Protocol, commands: int) -> tuple[list[float], list[float], float, float]:
    """Lockstep: send a pulse-width change, step the rig until the device delivers it; the delays,
    the times of delivery, and the device's pulse train (first pulse, period)."""
    out, at = [], []
    with SimulatedRig(protocol, "S31") as rig:
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        try:
            sup = supervise(protocol, devices)
            st = sup.arm(protocol.stimulation.frequency_hz)
            channel = protocol.rig.stimulator.channels["biceps"]
            for i in range(commands):
                pw = 30e-6 if i % 2 == 0 else 0.0
                sup.set_pulse_widths({"biceps": pw, "triceps": 0.0})
                sent = rig.now()
                for _ in range(80):
                    st = sup.command_torque(max(-8.0, min(8.0, 30.0 * (-0.6 - st.theta_rad))))
                    if math.isclose(rig.outputs.pulse_width_s(channel), pw, abs_tol=1e-12):
                        break
                out.append(rig.now() - sent)
                at.append(rig.now())
            stimulator = rig.stimulator
            assert isinstance(stimulator, SimulatedRehaStim2) and stimulator.train_start_s is not None
            train = stimulator.train_start_s, stimulator.train_period_s
            sup.release()
        finally:
            devices.close()
    return out, at, *train


def _on_the_train(at: list[float], first_s: float, period_s: float, step_s: float) -> bool:
    """Each delivery is seen within two body periods after one of the train's pulses (the body reads
    the outputs at its next period, and the rig's clock has moved on by one more when it is seen)."""
    return all(0.0 <= (t - first_s) % period_s <= 2 * step_s + 1e-9 for t in at)


def test_a_stimulation_command_acts_at_the_pulse_after_the_rehastim2s_documented_latency(
    realistic: Protocol,
) -> None:
    """A RehaStim 2 executes a command 10–24 ms after it arrives, and applies a new pulse width at its
    next pulse: the first command starts the train, each later one waits for the train's pulse."""
    protocol = realistic
    delays, at, first_s, period_s = _latencies(protocol, 60)
    assert LATENCY_S is not None
    lo, hi = LATENCY_S
    step_s = protocol.control.loop_period_s
    assert period_s == pytest.approx(1.0 / protocol.stimulation.frequency_hz)
    assert all(lo <= d <= hi + period_s + step_s + 1e-9 for d in delays), delays
    assert _on_the_train(at[1:], first_s, period_s, step_s)
    assert max(delays) > hi  # the wait for the pulse adds to the latency
    assert _latencies(protocol, 60) == (delays, at, first_s, period_s)  # lockstep: the same every run


def test_without_the_latency_a_command_acts_at_the_next_pulse(realistic: Protocol) -> None:
    ideal = realistic.derive({"rig.body.effects": ["compliance"]})
    delays, at, first_s, period_s = _latencies(ideal, 12)
    step_s = ideal.control.loop_period_s
    assert delays[0] == pytest.approx(step_s)  # the train starts with the first command
    assert all(step_s - 1e-9 <= d <= period_s + step_s + 1e-9 for d in delays)
    assert _on_the_train(at, first_s, period_s, step_s)
    assert len(set(round(d, 6) for d in delays)) > 1  # where in the train's period a command lands


def test_a_device_fault_stops_at_once_and_drops_what_waits(realistic: Protocol) -> None:
    protocol = realistic
    with SimulatedRig(protocol, "S32") as rig:
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        try:
            sup = supervise(protocol, devices)
            sup.arm(protocol.stimulation.frequency_hz)
            stim = devices.stimulator
            assert isinstance(stim, RehaStim2)
            stim.link.write(
                sm.encode(9, sm.StartChannelListMode((sm.ChannelPulse(0, 30, 40), sm.ChannelPulse(0, 0, 0))))
            )
            devices.exo.command_torque(0.0)  # the frame that serves the device: the command waits
            assert rig.outputs.pending_until_s() > rig.now()
            rig.stimulator.report_error(sm.StimulationErrorCode.ELECTRODE)  # e.g. an electrode off
            assert rig.outputs.pending_until_s() == -math.inf and not rig.outputs.delivering()
            rig.outputs.settle()
            assert not rig.outputs.delivering()  # the start that waited never executes
        finally:
            devices.close()


def _held(subject_id: str, angle_rad: float, compliance: bool, steps: int = 4000) -> Body:
    """The body held at an angle by a stiff PD on the encoder's angle, until it is still."""
    subject = draw_subject(subject_id)
    body = Body(subject, noise=False, fatigue=False, theta0_rad=angle_rad, compliance=compliance)
    for _ in range(steps):
        r = body.sense()
        body.step(
            400.0 * (angle_rad - r.theta_rad)
            - 8.0 * r.theta_dot_rad_s
            - gravity_torque(angle_rad, body.plant)
        )
    return body


@pytest.mark.parametrize("subject_id", ["S31", "S32", "S33"])
def test_the_forearm_sags_in_the_cuff_by_the_gravity_torque_over_its_stiffness(subject_id: str) -> None:
    """The encoder sees the exo's link: held still, the forearm hangs below it by τ_g / k."""
    body = _held(subject_id, math.radians(10.0), compliance=True)
    subject = body.subject
    k = subject.interface.stiffness_nm_per_rad
    deflection = body.link_theta_rad - body.theta_rad
    expected = -gravity_torque(body.theta_rad, body.plant) / k
    assert deflection == pytest.approx(expected, rel=0.02)
    assert abs(math.degrees(deflection)) > 0.5  # a real cuff's sag, not a rounding error
    encoder = body.sense().theta_rad
    assert encoder == pytest.approx(body.link_theta_rad, abs=2 * subject.exo.encoder_resolution_rad)
    assert encoder == pytest.approx(math.radians(10.0), abs=1e-3)  # the hold is on the link: it stays there
    rigid = _held(subject_id, math.radians(10.0), compliance=False)
    assert rigid.link_theta_rad == rigid.theta_rad


def test_the_interface_stiffness_is_the_published_range_at_the_cuffs_lever_arm() -> None:
    subjects = [draw_subject(f"V{i:02d}") for i in range(200)]
    k_n_per_m = np.array([s.interface.translational_stiffness_n_per_m for s in subjects])
    assert k_n_per_m.min() >= 2.1e3 and k_n_per_m.max() <= 4.5e3  # Schiebl et al. 2025: 2.1–4.5 N/mm
    lever = np.array([s.interface.lever_arm_m / s.forearm_length_m for s in subjects])
    assert lever.min() >= 0.55 and lever.max() <= 0.75
    rotational = np.array([s.interface.stiffness_nm_per_rad for s in subjects])
    assert rotational.min() > 10.0 and rotational.max() < 600.0  # N·m/rad about the elbow


def test_a_compliant_arm_left_alone_comes_to_rest_at_its_resting_angle() -> None:
    subject = draw_subject("S34")
    body = Body(subject, noise=False, fatigue=False, theta0_rad=math.radians(0.0), compliance=True)
    for _ in range(20000):
        body.step(0.0)
    assert math.degrees(body.theta_rad - subject.theta_rest_rad) == pytest.approx(0.0, abs=0.5)
    assert abs(body.link_theta_rad - body.theta_rad) < 1e-3 and abs(body.theta_dot_rad_s) < 1e-3


def test_a_safety_stop_stops_the_realistic_stimulator_within_its_latency(realistic: Protocol) -> None:
    with SimulatedRig(realistic, "S35") as rig:
        devices = open_devices(realistic, rig, zero=rig.exact_zero)
        try:
            sup = supervise(realistic, devices)
            st = sup.arm(realistic.stimulation.frequency_hz)
            hold = st.theta_rad
            for k in range(200):
                if k % 25 == 0:
                    sup.set_pulse_widths({"biceps": 40e-6, "triceps": 0.0})
                tau = 30.0 * (hold - st.theta_rad) - 2.0 * st.theta_dot_rad_s
                st = sup.command_torque(max(-8.0, min(8.0, tau)))
            assert rig.outputs.delivering()
            with pytest.raises(SafetyStop, match="pw-limit"):
                sup.set_pulse_widths({"biceps": 700e-6})
            assert rig.outputs.pending_until_s() > rig.now()  # the stop is at the device, executing
            assert stops_within_its_latency(rig)
        finally:
            devices.close()


# --- passive joint torque -------------------------------------------------------------------------


def _released(subject_id: str, effects: list[str], theta0_rad: float, steps: int = 30000) -> Body:
    """The arm left alone (no motor torque, no stimulation) until it is still."""
    body = Body(draw_subject(subject_id), noise=False, fatigue=False, theta0_rad=theta0_rad, effects=effects)
    for _ in range(steps):
        body.step(0.0)
    return body


def test_the_elbows_passive_torque_is_small_mid_range_and_steep_at_the_ends() -> None:
    for i in range(50):
        p = draw_subject(f"V{i:02d}").passive
        assert 1.0 <= p.torque_nm(FULL_EXTENSION_RAD, 0.0) <= 3.0 + 0.1  # pushes toward flexion
        assert -3.1 <= p.torque_nm(FULL_FLEXION_RAD, 0.0) <= -1.0  # pushes toward extension
        assert abs(p.torque_nm(math.radians(-20.0), 0.0)) < 0.05  # negligible mid-range
        assert p.torque_nm(math.radians(-20.0), 1.0) < 0.0  # the viscous part opposes motion


@pytest.mark.parametrize("subject_id", ["S41", "S42"])
def test_a_released_arm_rests_where_gravity_and_the_passive_torque_balance(subject_id: str) -> None:
    """The hidden truth: the arm's resting angle moves off θ_rest by the passive torque there."""
    subject = draw_subject(subject_id)
    rigid = subject.plant()
    body = _released(subject_id, ["passive_torque"], math.radians(-20.0))

    def balance(theta: float) -> float:
        return gravity_torque(theta, rigid) + subject.passive.torque_nm(theta, 0.0)

    expected = brentq(balance, math.radians(-89.0), math.radians(50.0))
    assert body.theta_rad == pytest.approx(expected, abs=math.radians(0.05))
    assert abs(math.degrees(expected - subject.theta_rest_rad)) > 0.01  # the passive torque shifts it


# --- transmission: static friction, load friction, backlash --------------------------------------


def _pushed(subject_id: str, offset_nm: float, effects: list[str], steps: int = 1000) -> Body:
    """The arm at rest at θ_rest with a constant motor torque beyond what holds it there."""
    subject = draw_subject(subject_id)
    body = Body(subject, noise=False, fatigue=False, theta0_rad=subject.theta_rest_rad, effects=effects)
    for _ in range(steps):
        body.step(offset_nm)
    return body


@pytest.mark.parametrize("subject_id", ["S43", "S44"])
def test_the_link_sticks_below_the_breakaway_torque_and_moves_above_it(subject_id: str) -> None:
    subject = draw_subject(subject_id)
    coulomb = subject.exo.friction_kinetic_nm
    breakaway = subject.transmission.breakaway_ratio * coulomb
    stuck = _pushed(subject_id, 0.95 * breakaway, ["transmission"])
    assert stuck.link_theta_rad == pytest.approx(subject.theta_rest_rad, abs=1e-9)  # not a hair
    moved = _pushed(subject_id, 1.05 * breakaway, ["transmission"])
    assert moved.link_theta_rad - subject.theta_rest_rad > math.radians(1.0)
    ideal = _pushed(subject_id, 0.95 * breakaway, [])  # the controllers' model creeps at any torque
    assert ideal.link_theta_rad - subject.theta_rest_rad > math.radians(1.0)


@pytest.mark.parametrize("subject_id", ["S45", "S46"])
def test_the_encoder_is_behind_the_backlash_on_the_side_the_motor_pushes(subject_id: str) -> None:
    """Held by a torque of either sign, the rotor (encoder) sits half the play beyond the link."""
    subject = draw_subject(subject_id)
    half = 0.5 * subject.transmission.backlash_rad
    body = Body(subject, noise=False, fatigue=False, theta0_rad=math.radians(0.0), effects=["transmission"])
    for tau, side in ((1.0, 1.0), (-1.0, -1.0), (1.0, 1.0)):
        for _ in range(200):
            body.step(tau)
        assert body.encoder_theta_rad - body.link_theta_rad == pytest.approx(side * half, abs=1e-12)
    assert 0.1 <= math.degrees(subject.transmission.backlash_rad) <= 0.3


def test_the_gear_passes_no_torque_while_the_rotor_crosses_the_backlash() -> None:
    subject = draw_subject("S47")
    body = Body(subject, noise=False, fatigue=False, theta0_rad=math.radians(0.0), effects=["transmission"])
    for _ in range(50):
        body.step(0.5)
    passed = []
    for _ in range(30):
        passed.append(body._through_gear(-0.5) == 0.0)
    crossing = sum(passed)
    t = subject.transmission
    expected_steps = math.sqrt(2.0 * t.backlash_rad * t.rotor_inertia_kgm2 / 0.5) / body.dt_s
    assert 1 <= crossing <= expected_steps + 2 and passed[:crossing] == [True] * crossing


# --- what the drive reports -----------------------------------------------------------------------


@pytest.mark.parametrize("subject_id", ["S48", "S49"])
def test_the_drive_delivers_its_true_torque_constants_share_of_what_it_reports(subject_id: str) -> None:
    """Holding the arm still takes a reported torque of τ_gravity / ratio (ripple aside)."""
    angle = math.radians(5.0)
    subject = draw_subject(subject_id)
    body = Body(subject, noise=False, fatigue=False, theta0_rad=angle, effects=["drive_estimates"])
    reported = []
    for k in range(4000):
        r = body.sense()
        tau = 400.0 * (angle - r.theta_rad) - 8.0 * r.theta_dot_rad_s
        body.step(tau)
        if k >= 3000:
            reported.append(r.tau_exo_nm)
    d = subject.drive
    needed = -gravity_torque(body.theta_rad, body.plant)
    ripple = d.ripple_fraction * abs(needed / d.torque_ratio) + d.cogging_nm
    assert np.mean(reported) == pytest.approx(needed / d.torque_ratio, abs=ripple / d.torque_ratio + 1e-3)
    assert 0.6 <= d.torque_ratio <= 1.0


def test_the_drives_velocity_is_its_encoders_differences_over_its_window() -> None:
    subject = draw_subject("S50")
    body = Body(subject, noise=False, fatigue=False, theta0_rad=0.0, effects=["drive_estimates"])
    q = subject.exo.encoder_resolution_rad
    n = subject.drive.velocity_window_steps
    angles = []
    for k in range(600):
        body.step(2.0 * math.sin(2 * math.pi * 2.0 * k * 1e-3) - gravity_torque(body.theta_rad, body.plant))
        angles.append(round(body.encoder_theta_rad / q) * q)
    estimate = body.sense().theta_dot_rad_s
    assert estimate == pytest.approx((angles[-1] - angles[-1 - n]) / (n * body.dt_s), abs=1e-9)
    assert estimate != body.link_theta_dot_rad_s  # lagging and quantized, not the truth
    assert 2 <= n <= 10


# --- FES variability ------------------------------------------------------------------------------


def test_a_trials_drift_is_its_repetitions_whatever_the_body_did_before() -> None:
    subject = draw_subject("S51")
    fresh = Body(subject, effects=["fes_variability"])
    fresh.start_trial(3)
    used = Body(subject, effects=["fes_variability"])
    for k in (0, 1, 0, 2):
        used.start_trial(k)
    used.start_trial(3)
    assert [m.gain for m in used.muscles.values()] == [m.gain for m in fresh.muscles.values()]
    used.start_trial(4)
    assert [m.gain for m in used.muscles.values()] != [m.gain for m in fresh.muscles.values()]
    with pytest.raises(ValueError, match="counts from 0"):
        used.start_trial(-1)


def test_the_evoked_torque_varies_from_trial_to_trial_at_the_subjects_cv() -> None:
    subject = draw_subject("S51")
    body = Body(subject, effects=["fes_variability"])
    gains = []
    for k in range(2000):
        body.start_trial(k)
        gains.append(body.muscles["biceps"].gain)
    assert np.std(gains) == pytest.approx(subject.fes.trial_cv, rel=0.1)
    assert 0.05 <= subject.fes.trial_cv <= 0.10


def test_some_subjects_find_stimulation_uncomfortable_below_full_recruitment() -> None:
    limited = 0
    for i in range(60):
        subject = virtual_subject(f"V{i:02d}", 2026, ["fes_variability"])
        ideal = draw_subject(f"V{i:02d}")
        for name, m in subject.muscles.items():
            fraction = subject.fes.comfort_fraction[name]
            if fraction < 1.0:
                limited += 1
                assert m.recruitment(m.comfort_pw_s) == pytest.approx(fraction, abs=1e-6)
                assert 0.6 <= fraction <= 0.9
                assert m.comfort_pw_s < ideal.muscles[name].comfort_pw_s
            else:
                assert m.comfort_pw_s == ideal.muscles[name].comfort_pw_s
    assert 0.15 * 120 <= limited <= 0.45 * 120  # about 30 % of muscles


def test_current_spread_recruits_the_antagonist() -> None:
    subject = draw_subject("S52")
    body = Body(subject, noise=False, fatigue=False, effects=["fes_variability"])
    tri = subject.triceps
    pw = tri.pw_threshold_s + tri.pw_saturation_span_s
    for _ in range(1500):
        body.step(0.0, 0.0, pw, 0.0, tri.nominal_current_a)
    expected = subject.fes.spread["triceps"] * tri.recruitment(pw)
    assert body.muscles["biceps"].activation == pytest.approx(expected, rel=1e-3)
    ideal = Body(subject, noise=False, fatigue=False)
    for _ in range(1500):
        ideal.step(0.0, 0.0, pw, 0.0, tri.nominal_current_a)
    assert ideal.muscles["biceps"].activation == 0.0


def test_a_shortening_muscle_pulls_less_and_a_lengthening_one_more() -> None:
    fes = draw_subject("S53").fes
    assert fes.force_velocity(0.0) == 1.0
    assert fes.force_velocity(fes.max_shortening_rad_s) == pytest.approx(0.0)
    assert 0.0 < fes.force_velocity(2.0) < 1.0 < fes.force_velocity(-2.0) < 1.5
    body = Body(draw_subject("S53"), noise=False, fatigue=False, effects=["fes_variability"])
    bi = body.muscles["biceps"]
    bi.activation = 0.5
    assert bi.torque_nm(0.0, 2.0) < bi.torque_nm(0.0, 0.0) < bi.torque_nm(0.0, -2.0)  # flexing shortens it


def test_sustained_stimulation_potentiates_the_muscle_and_rest_lets_it_decay() -> None:
    subject = draw_subject("S54")
    body = Body(subject, noise=False, fatigue=False, effects=["fes_variability"])
    bi = subject.biceps
    pw = bi.pw_threshold_s + bi.pw_saturation_span_s
    for _ in range(int(3 * subject.fes.potentiation_rise_s / 1e-3)):
        body.step(0.0, pw, 0.0, bi.nominal_current_a, 0.0)
    state = body.muscles["biceps"]
    assert state.potentiation == pytest.approx(subject.fes.potentiation_max * state.activation, rel=0.06)
    before = state.potentiation
    body.rest(subject.fes.potentiation_decay_s)
    assert state.potentiation == pytest.approx(before / math.e, rel=1e-9)
