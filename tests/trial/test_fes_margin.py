"""The delay-aware plan on the realistic body: the muscles' force-velocity relation in its model (a
shortening muscle pulls less than the calibration's isometric torque, a lengthening one more) and its
FES margin (the muscles are asked for a little less than the task needs, so the exo tops up with them
rather than pushing back a surplus)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fesexo.analysis.metrics import opposing_share
from fesexo.protocol import Protocol
from fesexo.session.store import Session
from fesexo.trial.trajectory import PHASE_TASK
from fesexo.workflow.trials import lone_trial_and_truth
from tests.conftest import SUBJECTS

pytestmark = pytest.mark.slow

CONDITION = "mpc-fes-da"


def _opposing_and_tracking(protocol: Protocol, subject: str, path: Path) -> tuple[float, float, float]:
    """One trial of the delay-aware condition: the share of task samples in which the exo torque
    opposes the FES torque the virtual muscles delivered (the simulator's truth), τ_exo² and RMS °."""
    data, truth = lone_trial_and_truth(Session.open(path, subject), protocol, CONDITION)
    assert truth is not None
    task = data.phase == PHASE_TASK
    fes = truth["tau_biceps"] + truth["tau_triceps"]
    return opposing_share(data.tau_exo[task], fes[task]), data.mean_sq_tau_exo, data.rms_error_deg


KNOWING = ("max_shortening_rad_s",)  # the plan's force-velocity relation
Outcome = tuple[float, float, float]  # share of task samples opposed, τ_exo² N²·m², RMS °


@pytest.fixture(scope="module")
def plans(protocol: Protocol, calibrated: dict[str, tuple[dict[str, Any], Path]]) -> dict[str, list[Outcome]]:
    """One trial each on S11–S13 of the default's plan without margin and without the force-velocity
    relation ("plain"), without margin ("knowing"), and the default itself."""
    params = dict(protocol.conditions[CONDITION].params)
    assert params["fes_margin"] > 0.0 and set(KNOWING) <= params.keys()
    knowing = protocol.derive({f"conditions.{CONDITION}.params.fes_margin": 0.0})
    plain = knowing.derive(
        {
            f"conditions.{CONDITION}.params": {
                k: v for k, v in knowing.conditions[CONDITION].params.items() if k not in KNOWING
            }
        }
    )
    variants = {"plain": plain, "knowing": knowing, "default": protocol}
    return {
        name: [_opposing_and_tracking(p, subject, calibrated[subject][1]) for subject in SUBJECTS[:3]]
        for name, p in variants.items()
    }


def _mean(trials: list[Outcome]) -> np.ndarray:
    return np.mean(np.array(trials), axis=0)


def test_knowing_the_muscles_force_velocity_relation_lowers_exo_torque_and_opposition(
    plans: dict[str, list[Outcome]],
) -> None:
    """Without margin, the plan that knows a shortening muscle pulls less and a lengthening one more
    needs less exo torque than the one that plans with isometric torque, is opposed by the exo in
    fewer samples and tracks better (S11–S13 on 2026-12-18: τ² 0.854 → 0.836 N²·m², opposed 26 % →
    24 %, 0.154° → 0.127°)."""
    plain, knowing = _mean(plans["plain"]), _mean(plans["knowing"])
    assert knowing[0] < plain[0], plans
    assert knowing[1] < plain[1], plans
    assert knowing[2] < plain[2], plans


def test_a_fes_margin_keeps_the_exo_from_pushing_against_the_muscles(plans: dict[str, list[Outcome]]) -> None:
    """With the default's margin the exo opposes the muscles in far fewer samples (S11–S13 on
    2026-12-18: 24 % → 10 %; the cohort, docs/virtual-arm.md), and the arm still tracks as the
    delay-aware condition does (0.14–0.18° here; the paper's mpc-fes about 0.5°)."""
    none, default = _mean(plans["knowing"]), _mean(plans["default"])
    assert default[0] < 0.6 * none[0], plans
    assert max(o[2] for o in plans["default"]) < 0.4, plans
