"""The workflow as a library: calibrating and running a subject from Python, with no terminal."""

from __future__ import annotations

import re
import shutil
from pathlib import Path
from typing import Any

import pytest

from fesexo.errors import OperatorStop
from fesexo.hardware.sim.body import Body
from fesexo.protocol import Protocol
from fesexo.session.store import Session
from fesexo.workflow.calibrate import calibrate
from fesexo.workflow.operator import Unattended
from fesexo.workflow.trials import run_schedule
from tests.conftest import SUBJECTS

PACKAGE = Path(__file__).resolve().parents[2] / "fesexo"


def test_a_calibration_step_runs_from_python_and_says_nothing_on_the_terminal(
    protocol: Protocol, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    operator = Unattended()
    result = calibrate(tmp_path / "W01.h5", "W01", protocol, operator, step="gravity")
    assert result.ran == ["zero", "gravity"] and result.remaining == ["recruitment", "torque-map"]
    assert result.session.steps_done() == ["zero", "gravity"]  # nothing is armed before the zero
    assert ("step", "Step 1/5: subject details and pre-session checklist") in operator.said
    assert any("reference posture" in text for _, text in operator.said)
    assert any("checklist" in q for q in operator.asked)  # the checklist was put (and confirmed)
    out = capsys.readouterr()
    assert out.out == "" and out.err == ""
    again = calibrate(tmp_path / "W01.h5", "W01", protocol, Unattended(), step="gravity")
    assert again.ran == []  # done already; repeating it needs redo


def test_an_unattended_operator_never_answers_for_a_subjects_comfort() -> None:
    with pytest.raises(OperatorStop, match="nobody is there"):
        Unattended().confirm("biceps at 40 µs: is it comfortable?", subject=True)
    assert Unattended().confirm("checklist: emergency stop tested?") is True


@pytest.mark.slow
def test_a_schedule_runs_from_python_with_an_unattended_operator(
    calibrated: dict[str, tuple[dict[str, Any], Path]], protocol: Protocol, tmp_path: Path
) -> None:
    subject = SUBJECTS[3]
    path = tmp_path / f"{subject}.h5"
    shutil.copy(calibrated[subject][1], path)
    result = run_schedule(Session.open(path, subject), protocol, Unattended(), trials=2)
    assert len(result.trials) == 2 and all(t.status == "complete" for t in result.trials)
    assert result.complete == 2 and result.total == 20 and result.trials_left
    frame = Session.open(path, subject).trials_frame()
    assert list(frame["status"]) == ["complete", "complete"]


@pytest.mark.slow
def test_the_kth_trial_of_each_condition_meets_the_same_drift_also_after_a_resume(
    calibrated: dict[str, tuple[dict[str, Any], Path]],
    protocol: Protocol,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The virtual subject's trial-to-trial drift belongs to a condition's k-th trial (paired
    comparisons of controllers), and a session resumed on a new rig (as a new `fesexo run` process
    builds) meets the same drift."""
    subject = SUBJECTS[2]
    path = tmp_path / f"{subject}.h5"
    shutil.copy(calibrated[subject][1], path)
    drawn: list[tuple[int, tuple[float, ...]]] = []
    start_trial = Body.start_trial

    def recording(body: Body, repetition: int) -> None:
        start_trial(body, repetition)
        drawn.append((repetition, tuple(m.gain for m in body.muscles.values())))

    monkeypatch.setattr(Body, "start_trial", recording)
    run_schedule(Session.open(path, subject), protocol, Unattended(), trials=3)
    run_schedule(Session.open(path, subject), protocol, Unattended(), trials=3)  # a new rig, resumed
    frame = Session.open(path, subject).trials_frame().sort_values("schedule_index")
    conditions = list(frame["condition"])
    assert [rep for rep, _ in drawn] == [conditions[:k].count(c) for k, c in enumerate(conditions)]
    by_repetition: dict[int, set[tuple[float, ...]]] = {}
    for rep, gains in drawn:
        by_repetition.setdefault(rep, set()).add(gains)
    assert all(len(gains) == 1 for gains in by_repetition.values())  # one drift per repetition
    assert len({next(iter(g)) for g in by_repetition.values()}) == len(by_repetition)  # and they differ


def test_nothing_below_the_cli_imports_the_terminal_ui_or_the_cli() -> None:
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        rel = path.relative_to(PACKAGE).as_posix()
        if rel.startswith("cli/") or rel == "__main__.py":
            continue
        text = path.read_text(encoding="utf-8")
        if re.search(r"^\s*(import|from) (typer|rich)\b", text, re.M) or re.search(
            r"^\s*(import|from) fesexo\.cli\b", text, re.M
        ):
            offenders.append(rel)
    assert offenders == []
