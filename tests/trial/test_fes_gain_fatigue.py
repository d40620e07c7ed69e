"""The online FES gain follows the truth through fatigue over a long session (issue: within 10 %).

60 trials of the delay-aware condition on one virtual subject (the controllers' own body, with the model
a perfect calibration would give), with short rests so the muscles tire far. The true gain on R(θ) of
a trial is what the muscle's true torque (the simulator's) makes of the model's prediction for the
activations the controller asked: the least-squares ratio over the task samples where the muscle
works. It falls with fatigue (and holds the 1 µs pulse-width steps' loss); the estimate must follow it
within 10 % in every trial, and its estimate of the delivered torque must follow the true torque.
"""

from __future__ import annotations

import numpy as np
import pytest

from fesexo.protocol import Protocol
from fesexo.trial.runner import run_trial
from fesexo.trial.trajectory import PHASE_TASK
from tests.exact_model import exact_rig

TRIALS = 60
REST_S = 2.0  # between trials: too short to recover, so the session fatigues the muscles
TOLERANCE = 0.10  # the issue's: the estimate within 10 % of the true gain
WORKING_NM = 0.3  # a muscle "works" at a sample where its predicted torque (gain 1) is above this


@pytest.mark.slow
def test_the_fes_gain_estimate_follows_the_true_gain_through_60_fatiguing_trials(protocol: Protocol) -> None:
    # the controllers' own body has no force-velocity relation, so neither has the exact model's plan
    params = dict(protocol.conditions["mpc-fes-da"].params)
    params.pop("max_shortening_rad_s", None)
    p = protocol.derive({
        "rig.body.effects": [], "trajectory.lead_in_s": 2.0, "trajectory.duration_s": 6.0,
        "conditions.mpc-fes-da.params": params,
    })  # fmt: skip
    subject = "F38"  # a subject who tires fast (the cohort draw with the shortest fatigue times)
    errors: dict[str, list[float]] = {"biceps": [], "triceps": []}
    truth_lowest = {"biceps": 1.0, "triceps": 1.0}  # each muscle's torque scale (fatigue × drift)
    delivered_errors: list[float] = []
    with exact_rig(p, subject) as r:
        sim, sup, rig, model, trajectory = r.sim, r.supervisor, r.rig, r.model, r.trajectory
        carried: tuple[float, float] | None = None  # each trial starts where the last one left off
        for trial in range(TRIALS):
            rig.move(float(trajectory.sample(1000.0)["theta_d"][0]), 1.0)
            sim.body.start_trial(trial)
            sim.start_recording()
            data = run_trial(
                p, sup, rig.loop, "mpc-fes-da", model, trajectory, seed=trial, carried_fes_gain=carried
            )
            carried = (
                float(data.fes_gain_biceps[-1]),
                float(data.fes_gain_triceps[-1]),
            )  # as `fesexo run` does
            truth = sim.stop_recording()
            at = truth["t"][-1] - (data.t[-1] - data.t)
            task = data.phase == PHASE_TASK
            for m, sign in (("biceps", 1.0), ("triceps", -1.0)):
                true_torque = np.interp(at, truth["t"], truth[f"tau_{m}"])[task]
                estimate = getattr(data, f"fes_gain_{m}")[task]
                delivered = data.tau_fes_delivered_est[task]
                predicted = delivered / estimate  # the model's torque of this muscle at gain 1
                working = sign * predicted > WORKING_NM  # (the other muscle rests there: no co-activation)
                if working.sum() > 200:
                    pred, tau = predicted[working], true_torque[working]
                    true_gain = float(np.dot(pred, tau) / np.dot(pred, pred))
                    errors[m].append(abs(float(np.mean(estimate[working])) / true_gain - 1.0))
                    delivered_errors.append(
                        float(np.median(np.abs(delivered[working] - tau)) / np.median(np.abs(tau)))
                    )
                scale = np.interp(at, truth["t"], truth[f"torque_scale_{m}"])
                truth_lowest[m] = min(truth_lowest[m], float(scale.min()))
            sup.stimulation_off()
            sim.rest(REST_S)
    print(
        {m: np.round(v, 3).tolist() for m, v in errors.items()},
        np.round(delivered_errors, 3).tolist(),
        truth_lowest,
    )
    for m, per_trial in errors.items():
        assert len(per_trial) >= TRIALS // 2, f"{m} worked in too few trials to judge"
        assert max(per_trial) <= TOLERANCE, f"{m}: worst trial {max(per_trial):.1%} off the true gain"
    assert max(delivered_errors) <= TOLERANCE
    assert min(truth_lowest.values()) < 0.8  # the session did tire a muscle: the estimate followed it
