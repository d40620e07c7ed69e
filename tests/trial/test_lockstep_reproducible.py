"""Lockstep is reproducible on any host: the same protocol, subject and seed give the same session,
bit for bit, whether the machine is idle or busy (MPC latency comes from the protocol's model)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fesexo.analysis.report import build_report, to_json
from fesexo.devices import MOTOR_MODELS
from fesexo.hardware.sim.subject import draw_subject
from fesexo.protocol import Protocol
from fesexo.session.store import Session
from fesexo.workflow.operator import Unattended
from fesexo.workflow.trials import run_schedule
from tests.conftest import IDEAL_GEARED, SUBJECTS

HOST_MEASUREMENTS = {"solve_time_host"}  # datasets that measure the host, not the experiment


@contextmanager
def cpu_hog(processes: int = 2) -> Iterator[None]:
    """Every core busy with other work while inside."""
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(processes)]
    try:
        yield
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()


def _one_trial(source: Path, folder: Path, protocol: Protocol, condition: str) -> dict[str, Any]:
    """The next trial of the condition, run on a copy of a calibrated session; its samples."""
    folder.mkdir()
    target = folder / source.name
    shutil.copy(source, target)
    session = Session.open(target, source.stem)
    result = run_schedule(session, protocol, Unattended(), condition=condition)
    assert [t.condition for t in result.trials] == [condition]
    (samples,) = Session.open(target, source.stem).trial_arrays().values()
    return samples


@pytest.mark.slow
@pytest.mark.parametrize("condition", ["mpc-fes", "pd-fes"])
def test_a_lockstep_trial_is_the_same_bit_for_bit_beside_a_cpu_hog(
    protocol: Protocol, calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path, condition: str
) -> None:
    source = calibrated[SUBJECTS[0]][1]
    idle = _one_trial(source, tmp_path / "idle", protocol, condition)
    with cpu_hog():
        busy = _one_trial(source, tmp_path / "busy", protocol, condition)
    for name, values in idle.items():
        if name in HOST_MEASUREMENTS:
            continue
        assert values.tobytes() == busy[name].tobytes(), f"{name} differs between an idle and a busy host"
    if condition == "mpc-fes":
        latency = idle["solve_time"][idle["solve_time"] > 0]
        assert latency.size > 1000 and np.all(latency == protocol.control.mpc_latency.fixed_s)
        assert np.any(idle["solve_time_host"] != busy["solve_time_host"])  # the host did differ


@pytest.mark.slow
def test_a_simulated_trial_keeps_the_forearms_true_angle_at_its_samples(
    protocol: Protocol, calibrated_ideal: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path
) -> None:
    """Ideal body: the forearm is the link, so the truth kept at each sample is the drive's reading to
    within what the wire resolves (the MIT frame's 16-bit position, plus the encoder's step), one
    sample shifted it is not; and the report gives the forearm's RMS error beside the encoder's."""
    protocol = protocol.derive(IDEAL_GEARED)
    source = calibrated_ideal[SUBJECTS[1]][1]
    samples = _one_trial(source, tmp_path / "t", protocol, "pd")
    session = Session.open(tmp_path / "t" / source.name, source.stem)
    (truth,) = session.trial_truth().values()
    encoder = draw_subject(source.stem, protocol.rig.cohort_seed).exo.encoder_resolution_rad
    wire = 2 * MOTOR_MODELS[protocol.rig.exo.motor_model].position_max_rad / (2**16 - 1)
    forearm, measured = truth["theta_forearm"], samples["theta"]
    assert np.max(np.abs(forearm - measured)) <= wire + encoder
    aligned = np.sqrt(np.mean((forearm - measured) ** 2))
    for shifted in (forearm[1:] - measured[:-1], forearm[:-1] - measured[1:]):  # one sample off
        assert np.sqrt(np.mean(shifted**2)) > 1.5 * aligned
    report = build_report([tmp_path / "t" / source.name])
    pd_results = to_json(report)["subjects"][0]["conditions"]["pd"]
    assert pd_results["rms_error_forearm_deg"] == pytest.approx(pd_results["rms_error_deg"], abs=0.01)
