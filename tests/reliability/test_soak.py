"""A soak: 200 consecutive trials in one process, memory and loop timing watched.

Trials on the lockstep simulated rig (the cup task shortened to 2 s over −35…−5° with a 0.5 s
lead-in, so the soak fits in CI): pd and pd-fes in turn, every tenth trial an MPC one (mpc and
mpc-fes alternately), one rig and one supervisor throughout as in `fesexo run`.
Bounds: resident memory grows by less than 40 MiB from trial 20 to trial 200, and the median
wall time per trial of the last 40 trials is within 25 % of the first 40 (no drift in the loop).
"""

from __future__ import annotations

import os
import statistics
from pathlib import Path
from typing import Any

import pytest

from fesexo.calibration.procedures import CalibrationRig
from fesexo.cli.rig import connected_rig
from fesexo.protocol import Protocol, parse_protocol
from fesexo.trial.model import load_subject_model
from fesexo.trial.runner import run_trial
from fesexo.trial.trajectory import load_trajectory
from tests.conftest import SUBJECTS

pytestmark = pytest.mark.slow
TRIALS = 200
MEMORY_GROWTH_MAX_MIB = 40.0
TIMING_DRIFT_MAX = 1.25


def _rss_mib() -> float:
    with open("/proc/self/statm", encoding="ascii") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def test_two_hundred_trials_in_one_process_without_growth_or_drift(
    calibrated: dict[str, tuple[dict[str, Any], Path]], protocol: Protocol, default_text: str
) -> None:
    head, trajectory_section = default_text.split("[trajectory]", 1)
    for old, new in (
        ("duration_s = 10.0", "duration_s = 2.0"),
        ("lead_in_s = 3.0", "lead_in_s = 0.5"),
        ("angle_min_deg = -65.0", "angle_min_deg = -35.0"),
        ("angle_max_deg = 20.0", "angle_max_deg = -5.0"),
    ):
        assert old in trajectory_section
        trajectory_section = trajectory_section.replace(old, new, 1)
    short = head + "[trajectory]" + trajectory_section
    soak = parse_protocol(short, protocol.path)
    subject = SUBJECTS[1]
    model = load_subject_model(calibrated[subject][1], subject, soak)
    trajectory = load_trajectory(soak.trajectory, soak.safety, rest_angle_rad=model.theta_rest_rad)
    walls: list[float] = []
    memory: list[float] = []
    with connected_rig(soak, subject) as (sim, _devices, sup):
        assert sim is not None
        sup.arm(soak.stimulation.frequency_hz)
        rig = CalibrationRig(soak, sup, paced=False)
        for i in range(TRIALS):
            rig.move(model.theta_rest_rad, 0.3)
            sim.body.start_trial()
            condition = ("mpc", "mpc-fes")[(i // 10) % 2] if i % 10 == 9 else ("pd", "pd-fes")[i % 2]
            data = run_trial(soak, sup, rig.loop, condition, model, trajectory)
            assert data.status == "complete" and data.rms_error_deg < 4.0
            walls.append(data.wall_s)
            memory.append(_rss_mib())
            if i % 40 == 39:
                sim.rest(60.0)  # the subject rests now and then, as in the protocol
        sup.release()
    growth = memory[-1] - memory[19]
    assert growth < MEMORY_GROWTH_MAX_MIB, f"memory grew {growth:.1f} MiB over {TRIALS - 20} trials"
    pd_walls = [w for i, w in enumerate(walls) if i % 10 != 9]
    first, last = statistics.median(pd_walls[:40]), statistics.median(pd_walls[-40:])
    assert last / first < TIMING_DRIFT_MAX, f"median trial wall time {first:.3f} s → {last:.3f} s"
