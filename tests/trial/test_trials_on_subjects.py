"""The four controllers on five virtual subjects (lockstep simulated rig, calibrated through the CLI)."""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fesexo.calibration.procedures import ArmedRig
from fesexo.hardware.connect import open_devices
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.loop import Recording
from fesexo.protocol import Protocol, load_protocol
from fesexo.safety import supervise
from fesexo.session.store import Session
from fesexo.trial import solver as solver_module
from fesexo.trial.model import load_subject_model
from fesexo.trial.runner import TrialData, run_trial
from fesexo.trial.trajectory import load_trajectory
from tests.conftest import IDEAL_GEARED, SUBJECTS

CONDITIONS = load_protocol().schedule.conditions  # the paper's four, as the default protocol declares them

pytestmark = pytest.mark.slow


def run_conditions(
    protocol: Protocol, subject: str, path: Path, conditions: tuple[str, ...]
) -> dict[str, TrialData]:
    model = load_subject_model(Session.open(path, subject), protocol)
    trajectory = load_trajectory(protocol.trajectory, protocol.safety, rest_angle_rad=model.theta_rest_rad)
    out = {}
    with SimulatedRig(protocol, subject) as rig:
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        sup = supervise(protocol, devices)
        sup.arm(protocol.stimulation.frequency_hz)
        cal = ArmedRig(protocol, sup, paced=False)
        for condition in conditions:
            cal.move(model.theta_rest_rad, 2.0)
            cal.hold(0.5)
            rig.body.start_trial(0)
            out[condition] = run_trial(protocol, sup, cal.loop, condition, model, trajectory)
            rig.rest(protocol.schedule.inter_trial_rest_s)
        sup.release()
        devices.close()
    return out


@pytest.fixture(scope="module")
def trials(
    protocol: Protocol, calibrated: dict[str, tuple[dict[str, Any], Path]]
) -> dict[str, dict[str, TrialData]]:
    # subjects in parallel processes (each trial is one core's work; the machine has two)
    with ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {
            s: pool.submit(run_conditions, protocol, s, calibrated[s][1], CONDITIONS) for s in SUBJECTS
        }
        return {s: f.result() for s, f in futures.items()}


@pytest.mark.parametrize("subject", SUBJECTS)
@pytest.mark.parametrize("condition", CONDITIONS)
def test_every_controller_tracks_the_cup_trajectory(
    trials: dict[str, dict[str, TrialData]], subject: str, condition: str
) -> None:
    data = trials[subject][condition]
    limit = 3.0 if condition.startswith("pd") else 4.0
    assert data.status == "complete"
    assert data.rms_error_deg < limit
    assert len(data.t) == 13_001  # every sample recorded, lead-in included
    assert set(data.phase.tolist()) == {0, 1}


@pytest.mark.parametrize("subject", SUBJECTS)
def test_with_fes_the_exoskeleton_works_less(trials: dict[str, dict[str, TrialData]], subject: str) -> None:
    t = trials[subject]
    assert t["pd-fes"].mean_sq_tau_exo < t["pd"].mean_sq_tau_exo
    assert t["mpc-fes"].mean_sq_tau_exo < t["mpc"].mean_sq_tau_exo
    assert t["pd"].pw_biceps.max() == 0.0 and t["pd-fes"].pw_biceps.max() > 0.0


def test_ipopt_and_the_default_solver_track_alike(
    protocol: Protocol,
    calibrated_ideal: dict[str, tuple[dict[str, Any], Path]],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    subject = SUBJECTS[0]
    # the host's measured solve times decide when results act (the lockstep model would hide them);
    # the ideal body: the solvers are compared on the plant they both model (on the realistic one the
    # linearized QP and the NLP part further, see the closing note of issue #16)
    protocol = protocol.derive({"control.mpc_latency.model": "measured", **IDEAL_GEARED})
    ipopt = protocol.derive({"control.mpc.solver": "ipopt"})
    path = calibrated_ideal[subject][1]

    def both() -> tuple[TrialData, TrialData]:  # each on a fresh rig: the same subject state
        return tuple(run_conditions(p, subject, path, ("mpc-fes",))["mpc-fes"] for p in (protocol, ipopt))  # type: ignore[return-value]

    # latency honoured: IPOPT solves ~10× slower, so its inputs act later; it must not track better
    default, slow = both()
    assert default.rms_error_deg <= 1.05 * slow.rms_error_deg
    assert default.mean_sq_tau_exo <= 1.05 * slow.mean_sq_tau_exo
    solves = [np.median(d.solve_time[d.solve_time > 0]) for d in (default, slow)]
    assert solves[1] > 3 * solves[0] > 0
    # the same computation delay for both (one loop period): the same tracking (the issue asks for
    # 5 %; on S11–S15 they agree to four digits, so 1 % is asserted)
    monkeypatch.setattr(solver_module, "delay_samples", lambda _solve_s, _period_s: 1)
    default, slow = both()
    assert slow.rms_error_deg == pytest.approx(default.rms_error_deg, rel=0.01)
    assert slow.mean_sq_tau_exo == pytest.approx(default.mean_sq_tau_exo, rel=0.01)


def test_the_deadline_budget_is_per_trial_and_misses_before_it_do_not_count(
    protocol: Protocol, calibrated: dict[str, tuple[dict[str, Any], Path]]
) -> None:
    subject = SUBJECTS[2]
    model = load_subject_model(Session.open(calibrated[subject][1], subject), protocol)
    trajectory = load_trajectory(protocol.trajectory, protocol.safety, rest_angle_rad=model.theta_rest_rad)
    budget = protocol.safety.deadline_miss_budget
    with SimulatedRig(protocol, subject) as rig:
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        sup = supervise(protocol, devices)
        sup.arm(protocol.stimulation.frequency_hz)
        cal = ArmedRig(protocol, sup, paced=False)
        cal.move(model.theta_rest_rad, 1.0)
        sup.deadline_misses = budget  # a noisy stretch before the trial used the whole budget

        def five_late_periods(k: int, _data: TrialData, _rec: Recording) -> None:
            if k in (3000, 4000, 5000, 6000, 7000):
                sup.deadline_missed(0.002)  # as the paced loop reports a late period

        data = run_trial(protocol, sup, cal.loop, "pd", model, trajectory, five_late_periods)
        assert data.status == "complete" and data.deadline_misses == 5
        assert sup.deadline_misses == 0  # and the trial's misses do not carry into the next move
        sup.release()
        devices.close()
