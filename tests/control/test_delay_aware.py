"""The delay-aware shared-control MPC and the online FES estimate, in isolation (no rig)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fesexo.control.delay_mpc import DelayAwareMPC, PlanRequest
from fesexo.control.fes_estimate import EstimatorSettings, FesGainEstimator
from fesexo.dynamics import (
    NUMPY,
    Activation,
    MuscleDynamics,
    PlantParams,
    activation_zoh,
    gravity_torque,
)
from fesexo.hardware.sim.physics import rk4_step
from fesexo.protocol import Protocol

PLANT = PlantParams(0.1, 2.5, -0.7, 0.18, 0.039)
MUSCLES = (MuscleDynamics(0.045, 0.09), MuscleDynamics(0.065, 0.12))


def _request(mpc: DelayAwareMPC, theta: float, target: float, in_flight: tuple[float, float] = (0.0, 0.0),
             state: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)) -> PlanRequest:  # fmt: skip
    n = mpc.settings.horizon
    return PlanRequest(
        theta, 0.0, np.full(n + 1, target), np.zeros(n + 1), (np.full(n, 2.0), np.full(n, -1.5)), state,
        (np.full(mpc.delays[0], in_flight[0]), np.full(mpc.delays[1], in_flight[1])), in_flight,
    )  # fmt: skip


@pytest.fixture
def mpc(protocol: Protocol) -> DelayAwareMPC:
    return DelayAwareMPC(PLANT, protocol.control.mpc, MUSCLES)


def test_the_prediction_starts_from_the_stimulation_already_commanded(mpc: DelayAwareMPC) -> None:
    """Biceps commands in flight (α = 0.5) from a resting muscle: over the delay the plan's FES torque
    is exactly what the activation dynamics make of them, whatever the plan decides later."""
    mpc.solve(_request(mpc, -0.7, -0.7, in_flight=(0.5, 0.0)))
    ts, d = mpc.settings.sample_time_s, mpc.delays[0]
    (a11, a12), (a21, a22) = activation_zoh(MUSCLES[0].time_to_peak_s, ts)[0]
    b1, b2 = activation_zoh(MUSCLES[0].time_to_peak_s, ts)[1]
    a = r = 0.0
    expected = []
    for _ in range(d):
        na, r = a11 * a + a12 * r + b1 * 0.5, a21 * a + a22 * r + b2 * 0.5
        expected.append(2.0 * 0.5 * (a + na))
        a = na
    assert np.allclose(mpc.plan_fes_nm[:d], expected, atol=1e-9)
    assert mpc.plan_fes_nm[0] > 0.0  # it arrives at once: the command was sent a delay ago


def test_the_exo_plan_makes_room_for_fes_that_is_on_its_way(mpc: DelayAwareMPC, protocol: Protocol) -> None:
    """Holding against gravity with no FES in flight, the exo carries the load over the muscles' delay;
    with FES on its way that carries it, the exo plans to hand over as the torque arrives."""
    theta = 0.0  # 40° above rest: gravity pulls into extension by 2.5 sin(0.7) ≈ 1.6 N·m
    alone = DelayAwareMPC(PLANT, protocol.control.mpc, MUSCLES)
    alone.solve(_request(alone, theta, theta))
    helped = DelayAwareMPC(PLANT, protocol.control.mpc, MUSCLES)
    need = 2.5 * np.sin(0.7) / 2.0  # the biceps activation that holds the arm alone
    helped.solve(_request(helped, theta, theta, in_flight=(need, 0.0), state=(need, 0.0, 0.0, 0.0)))
    d = helped.delays[0]
    assert abs(alone.plan_exo_nm[:d]).mean() > 1.0  # nothing can arrive sooner: the exo holds
    assert abs(helped.plan_exo_nm[:d]).mean() < 0.3  # the muscle holds; the exo only trims
    assert helped.plan_fes_nm[:d].mean() == pytest.approx(2.5 * np.sin(0.7), rel=0.05)


def test_the_plan_counts_on_the_torque_its_model_misses(protocol: Protocol) -> None:
    """Held against gravity, the plant model estimated 0.5 N·m short of what really holds the arm:
    the plan asks the exo and the muscles for that much less."""
    theta = 0.0
    plans = []
    for missed in (0.0, 0.5):
        mpc = DelayAwareMPC(PLANT, protocol.control.mpc, MUSCLES)
        request = replace(_request(mpc, theta, theta), model_error_nm=np.full(mpc.settings.horizon, missed))
        for _ in range(20):
            mpc.solve(request)
        plans.append(mpc.plan_exo_nm + mpc.plan_fes_nm)
    assert plans[0][0] - plans[1][0] == pytest.approx(0.5, abs=0.02)  # what it applies now


def test_the_plan_keeps_within_its_bounds(mpc: DelayAwareMPC) -> None:
    """A reference far above the joint: the exo at its bound, the activations within [0, 1]."""
    for _ in range(5):
        result = mpc.solve(_request(mpc, -0.7, 0.3))
    assert result.success
    assert abs(result.tau_exo_nm) <= mpc.settings.tau_exo_max_nm + 1e-6
    assert result.alpha is not None and all(-1e-9 <= a <= 1 + 1e-9 for a in result.alpha)
    assert result.alpha[0] > 0.5 and result.alpha[1] == pytest.approx(0.0, abs=1e-6)


def _estimated(
    gain_bi: float,
    gain_tri: float,
    seconds: float = 6.0,
    noise: float = 0.0,
    arm: PlantParams = PLANT,
    settings: EstimatorSettings | None = None,
) -> FesGainEstimator:
    """Simulate an arm (by default the model's own) moved by exo PD plus FES of known gains, and
    estimate them with the model PLANT."""
    dt = 1e-3
    est = FesGainEstimator(PLANT, dt, settings)
    true_bi, true_tri = Activation(MUSCLES[0], dt), Activation(MUSCLES[1], dt)
    model_bi, model_tri = Activation(MUSCLES[0], dt), Activation(MUSCLES[1], dt)
    rng = np.random.default_rng(3)
    theta, theta_dot = -0.7, 0.0
    for k in range(int(seconds / dt)):
        t = k * dt
        target = -0.7 + 0.6 * np.sin(2 * np.pi * 0.3 * t)
        alpha_bi = max(0.0, 0.6 * np.sin(2 * np.pi * 0.3 * t)) + 0.1 * (k // 25 % 2)
        alpha_tri = max(0.0, -0.6 * np.sin(2 * np.pi * 0.3 * t))
        r_bi, r_tri = 2.0, -1.5
        tau_fes = gain_bi * r_bi * true_bi.step(alpha_bi) + gain_tri * r_tri * true_tri.step(alpha_tri)
        tau_exo = 30.0 * (target - theta) - 1.0 * theta_dot
        est.update(theta, theta_dot + noise * rng.standard_normal(), tau_exo + noise * rng.standard_normal(),
                   r_bi * model_bi.step(alpha_bi), r_tri * model_tri.step(alpha_tri))  # fmt: skip
        theta, theta_dot = rk4_step(theta, theta_dot, tau_exo, tau_fes, arm, dt)
    return est


@pytest.mark.parametrize(("gain_bi", "gain_tri"), [(1.0, 1.0), (0.6, 1.3), (0.35, 0.8)])
def test_the_fes_gain_estimate_finds_the_true_gain_of_each_muscle(gain_bi: float, gain_tri: float) -> None:
    est = _estimated(gain_bi, gain_tri, noise=0.01)
    assert est.gains[0] == pytest.approx(gain_bi, rel=0.05)
    assert est.gains[1] == pytest.approx(gain_tri, rel=0.05)


# an arm whose gravity model is off as the realistic body's calibration is (M 15 %, θ_rest 3°)
ARM_OFF_MODEL = replace(
    PLANT, gravity_gain_nm=1.15 * PLANT.gravity_gain_nm, theta_rest_rad=PLANT.theta_rest_rad + 0.05
)


def test_the_plant_models_error_is_estimated_apart_from_the_fes_gains() -> None:
    """The gravity model is off: the estimator finds the torque it misses (a sin θ + b cos θ, the
    hidden truth's M and θ_rest against the model's) and the muscles' gains unbiased by it."""
    settings = EstimatorSettings(model_error_time_s=5.0)
    est = _estimated(0.6, 1.3, seconds=40.0, noise=0.01, arm=ARM_OFF_MODEL, settings=settings)
    theta = np.linspace(-1.2, 0.4, 50)
    missed = gravity_torque(theta, ARM_OFF_MODEL, NUMPY) - gravity_torque(theta, PLANT, NUMPY)
    assert np.max(np.abs(est.model_error_nm(theta) - missed)) < 0.15 * np.max(np.abs(missed))
    assert est.gains[0] == pytest.approx(0.6, rel=0.05)
    assert est.gains[1] == pytest.approx(1.3, rel=0.05)


def test_without_the_model_error_estimate_a_wrong_gravity_model_biases_the_gains() -> None:
    """The same arm, the model's error not estimated: it lands in the gains."""
    est = _estimated(0.6, 1.3, seconds=20.0, noise=0.01, arm=ARM_OFF_MODEL)
    assert max(abs(est.gains[0] / 0.6 - 1.0), abs(est.gains[1] / 1.3 - 1.0)) > 0.10
    assert est.model_error == [0.0, 0.0]


def test_the_fes_gain_estimate_keeps_within_its_bounds() -> None:
    est = _estimated(0.05, 5.0)
    s = est.settings
    assert est.gains[0] == pytest.approx(s.gain_min) and est.gains[1] == pytest.approx(s.gain_max)


def test_a_resting_muscle_keeps_its_gain() -> None:
    """No stimulation of a muscle: nothing to learn about it, its gain stays where it was."""
    dt = 1e-3
    est = FesGainEstimator(PLANT, dt)
    est.gains[1] = 0.7
    for _ in range(3000):
        est.update(-0.7, 0.0, 0.0, 0.0, 0.0)
    assert est.gains == [1.0, 0.7]


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ({"horizon_ms": 5.0}, "horizon_ms must be 20 to 2000"),
        ({"horizon": 25}, "takes no parameter 'horizon'"),
        ({"r_du_fes": 0}, "r_du_fes must be a number above 0"),
        ({"sample_time_ms": 500.0}, "sample_time_ms must be 1 to 100"),
        ({"estimate_gain": "yes"}, "estimate_gain must be true or false"),
        ({"r_oppose": 3.0}, "takes no parameter 'r_oppose'"),
        ({"fes_margin": 1.5}, "fes_margin must be a fraction from 0 to 1"),
        ({"fes_margin": -0.1}, "fes_margin must be a fraction from 0 to 1"),
        ({"fes_margin": True}, "fes_margin must be a fraction from 0 to 1"),
        ({"hill_curvature": 0.25}, "hill_curvature needs max_shortening_rad_s"),
        ({"carry_gain": 1}, "carry_gain must be true or false"),
        ({"max_shortening_rad_s": -12.5}, "max_shortening_rad_s must be a number above 0"),
        ({"model_error_forgetting_s": 0.0}, "model_error_forgetting_s must be a number above 0"),
    ],
)
def test_the_delay_aware_controller_refuses_bad_params_naming_them(
    params: dict[str, object], message: str
) -> None:
    from fesexo.trial.controllers import DelayAwareMPCController

    with pytest.raises(ValueError, match=message):
        DelayAwareMPCController.check_params(params)


def test_a_trials_plans_do_not_depend_on_the_trials_the_process_ran_before(
    protocol: Protocol, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Its built step is shared by the trials of a condition (see LinearMPC's own test): what a trial
    plans after others is what it plans in a process of its own."""
    from fesexo.control import mpc as mpc_module

    targets = np.linspace(-0.7, 0.4, 12)
    before = DelayAwareMPC(PLANT, protocol.control.mpc, MUSCLES)
    for target in targets[::-1]:
        before.solve(_request(before, -0.2, target, in_flight=(0.3, 0.1)))

    def plans() -> list[tuple[float, ...]]:
        mpc = DelayAwareMPC(PLANT, protocol.control.mpc, MUSCLES)
        return [tuple(mpc.plan_exo_nm) for t in targets if mpc.solve(_request(mpc, 0.1, t)) is not None]

    after = plans()
    monkeypatch.setattr(mpc_module, "_BUILT_STEPS", {})  # a process that has built nothing yet
    assert plans() == after and len(after) == len(targets)
