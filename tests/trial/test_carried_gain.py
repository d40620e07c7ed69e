"""Each trial of a delay-aware condition starts its FES gain estimate where the session's last
trial of that condition left it, not at 1: the muscles are as tired, and the calibrated map as
far off, as they were a rest ago."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from fesexo.protocol import Protocol, load_protocol
from fesexo.session.store import Session
from fesexo.trial.runner import TrialData, run_trial
from fesexo.workflow.trials import last_fes_gains, write_trial
from tests.analysis.synthetic import synthetic_trial
from tests.exact_model import exact_rig


def _with_gains(condition: str, bi: float, tri: float, status: str = "complete") -> TrialData:
    data = synthetic_trial(condition, 0.01, 1.0, np.random.default_rng(0), status=status)
    n = data.t.size
    return dataclasses.replace(
        data,
        fes_gain_biceps=np.linspace(1.0, bi, n),
        fes_gain_triceps=np.linspace(1.0, tri, n),
        tau_fes_delivered_est=np.zeros(n),
        cost_shift=np.zeros(n),
    )


def test_the_last_complete_trial_of_each_condition_gives_its_gains(tmp_path: Path) -> None:
    session = Session.create(tmp_path / "G01.h5", "G01", load_protocol(), {}, None)
    write_trial(session, 1, 0, _with_gains("mpc-fes-da", 0.8, 0.9), [])
    write_trial(session, 2, 1, synthetic_trial("mpc-fes", 0.01, 1.0, np.random.default_rng(1)), [])
    write_trial(session, 3, 2, _with_gains("mpc-fes-da", 0.7, 0.6), [])
    write_trial(session, 4, 3, _with_gains("mpc-fes-da", 0.2, 0.2, status="aborted"), [])
    carried = last_fes_gains(session)
    assert carried.keys() == {"mpc-fes-da"}  # mpc-fes estimates no gain (its datasets read as NaN)
    assert carried["mpc-fes-da"] == pytest.approx((0.7, 0.6))  # the last complete one's last sample


@pytest.mark.slow
def test_a_trial_starts_from_the_gain_it_is_carried(protocol: Protocol) -> None:
    """Two short trials on the controllers' own body: the second starts from the first one's last
    estimate (and without it, from 1)."""
    p = protocol.derive({"rig.body.effects": [], "trajectory.lead_in_s": 1.0, "trajectory.duration_s": 6.0})
    with exact_rig(p, "C07") as r:
        r.rig.move(r.start_rad, 1.0)
        first = run_trial(
            p, r.supervisor, r.rig.loop, "mpc-fes-da", r.model, r.trajectory, carried_fes_gain=(0.6, 1.4)
        )
        r.rig.move(r.start_rad, 1.0)
        fresh = run_trial(p, r.supervisor, r.rig.loop, "mpc-fes-da", r.model, r.trajectory)
    assert (first.fes_gain_biceps[0], first.fes_gain_triceps[0]) == pytest.approx((0.6, 1.4), abs=0.02)
    assert (fresh.fes_gain_biceps[0], fresh.fes_gain_triceps[0]) == pytest.approx((1.0, 1.0), abs=0.02)
