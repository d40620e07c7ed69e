"""A calibration shared between protocols that differ in trial settings only (a sweep's points): the
copy is the calibration the protocol would have run, and the trials after it are the same."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from fesexo.cli import app
from fesexo.errors import SessionError
from fesexo.protocol import Protocol
from fesexo.session.store import Session
from fesexo.workflow.calibrate import calibrate
from fesexo.workflow.cohort import SubjectTask, _Reporting, _share_calibration
from fesexo.workflow.operator import Unattended
from fesexo.workflow.trials import run_schedule
from tests.conftest import hdf5_group, same_values
from tests.quick import QUICK_SESSION

# a change in every table only trials read (TRIAL_ONLY_SETTINGS), each a valid value
TRIAL_CHANGES: dict[str, Any] = {
    "study.name": "another-study",
    "conditions.mpc-fes.label": "MPC with FES, relabelled",
    "schedule.inter_trial_rest_s": 3.0,
    "trajectory.lead_in_s": 2.5,
    "control.model.arm_mass_kg": 2.4,
    "control.pd.kp": 110.0,
    "control.pd_fes.kp_fes": 30.0,
    "control.mpc.r_du_fes": 20.0,
    "control.mpc_latency.fixed_ms": 2.0,
    "control.allocation.c2": 1200.0,
}
CALIBRATION_CHANGES: dict[str, Any] = {  # one change in each table calibration reads
    "calibration.hold.kp": 90.0,
    "control.loop_rate_hz": 500.0,
    "stimulation.frequency_hz": 45.0,
    "safety.exo_torque_max_nm": 9.0,
    "rig.cohort_seed": 7,
}


def test_the_calibration_identity_ignores_every_trial_setting_and_follows_the_others(
    protocol: Protocol,
) -> None:
    for key, value in TRIAL_CHANGES.items():
        changed = protocol.derive({key: value})
        assert changed.sha256 != protocol.sha256, key
        assert changed.calibration_sha256 == protocol.calibration_sha256, key
    for key, value in CALIBRATION_CHANGES.items():
        assert protocol.derive({key: value}).calibration_sha256 != protocol.calibration_sha256, key


def test_a_calibration_is_shared_only_when_complete_and_between_protocols_that_calibrate_alike(
    protocol: Protocol, tmp_path: Path
) -> None:
    donor = Session.create(tmp_path / "a" / "V01.h5", "V01", protocol, {}, None)
    other = protocol.derive(CALIBRATION_CHANGES)
    with pytest.raises(SessionError, match="calibrated under settings that differ"):
        Session.create_with_calibration(tmp_path / "b" / "V01.h5", other, donor)
    with pytest.raises(SessionError, match="no complete calibration to share"):
        Session.create_with_calibration(tmp_path / "b" / "V01.h5", protocol.derive(TRIAL_CHANGES), donor)
    with pytest.raises(SessionError, match="already exists"):
        Session.create_with_calibration(donor.path, protocol, donor)
    assert not (tmp_path / "b").exists() or not list((tmp_path / "b").iterdir())  # nothing half-written


def test_a_sweep_task_whose_donor_has_no_complete_calibration_leaves_the_calibration_to_itself(
    protocol: Protocol, tmp_path: Path
) -> None:
    trials = protocol.derive(TRIAL_CHANGES)
    donor = tmp_path / "a" / "V01.h5"
    task = SubjectTask(
        "b/V01", "V01", str(trials.save(tmp_path / "b" / "p.toml")), str(tmp_path / "b"), str(donor)
    )
    _share_calibration(task, trials, _Reporting(task, lambda _r: None))  # no donor file yet
    Session.create(donor, "V01", protocol, {}, None)  # one without its steps
    _share_calibration(task, trials, _Reporting(task, lambda _r: None))
    assert not task.path.exists()  # calibrate() makes the session and runs every step


@pytest.mark.slow
def test_a_shared_calibration_is_the_one_the_protocol_would_run_and_the_trials_after_it_are_thesame_values(
    protocol: Protocol, tmp_path: Path
) -> None:
    """V01 calibrated under a short protocol, and under one that changes every trial-only table: the
    second's own calibration and the first's, shared into a session of the second, are identical
    dataset by dataset, and so are the two sessions' trials."""
    base = protocol.derive(QUICK_SESSION)
    trials = base.derive(TRIAL_CHANGES)
    donor = calibrate(tmp_path / "donor" / "V01.h5", "V01", base, Unattended()).session
    own = calibrate(tmp_path / "own" / "V01.h5", "V01", trials, Unattended()).session
    shared = Session.create_with_calibration(tmp_path / "shared" / "V01.h5", trials, donor)
    assert shared.calibration_source() == ("V01.h5", base.sha256) and own.calibration_source() is None
    shown = CliRunner().invoke(app, ["session", "show", "V01", "--sessions", str(shared.path.parent)])
    assert (
        shown.exit_code == 0
        and f"calibration copied from V01.h5 of protocol {base.sha256[:12]}" in shown.output
    )
    for group in ("calibration", "subject", "simulator/truth"):
        assert same_values(hdf5_group(own.path, group), hdf5_group(shared.path, group)), group
    assert calibrate(shared.path, "V01", trials, Unattended()).session.steps_done() == own.steps_done()
    for session in (own, shared):
        run_schedule(session, trials, Unattended())
    own_trials, shared_trials = own.trials(), shared.trials()
    assert [t.condition for t in own_trials] == [t.condition for t in shared_trials]
    assert all(t.status == "complete" for t in own_trials + shared_trials)
    physics = (
        "theta",
        "theta_dot",
        "tau_exo",
        "tau_fes_cmd",
        "tau_fes_est",
        "pw_biceps",
        "pw_triceps",
        "flags",
    )
    a, b = own.trial_arrays(physics), shared.trial_arrays(physics)  # (the host's solve times differ)
    assert a.keys() == b.keys() and all(same_values(a[n], b[n]) for n in a)
