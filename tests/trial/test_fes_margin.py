"""The delay-aware plan's FES margin on the realistic body: the muscles are asked for a little less
than the task needs, so the exo tops up with them rather than pushing back a surplus."""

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


def test_a_fes_margin_keeps_the_exo_from_pushing_against_the_muscles(
    protocol: Protocol, calibrated: dict[str, tuple[dict[str, Any], Path]]
) -> None:
    assert protocol.conditions[CONDITION].params["fes_margin"] > 0.0
    without = protocol.derive({f"conditions.{CONDITION}.params.fes_margin": 0.0})
    none, default = [], []
    for subject in SUBJECTS[:3]:  # a trial each, without the margin and with the default's
        path = calibrated[subject][1]
        none.append(_opposing_and_tracking(without, subject, path))
        default.append(_opposing_and_tracking(protocol, subject, path))
    # the exo opposes the muscles in far fewer samples (S11–S13 on 2026-12-18: 26 % → 11 %; the cohort
    # 29 % → 10 %, docs/virtual-arm.md), and the arm still tracks as the delay-aware condition does
    # (0.13–0.23° here; the paper's mpc-fes about 0.5°)
    share = [float(np.mean([o[0] for o in trials])) for trials in (none, default)]
    assert share[1] < 0.6 * share[0], (none, default)
    assert max(o[2] for o in default) < 0.4, default
