"""`fesexo run`: refuses an uncalibrated subject; a full 20-trial session; resumes after kills."""

from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import h5py
import pytest
from typer.testing import CliRunner

from fesexo.cli import app
from fesexo.cli import operator as operator_cli
from fesexo.cli.operator import live_line
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.session.store import Session
from tests.conftest import SUBJECTS

pytestmark = pytest.mark.slow


def _copy(calibrated: dict[str, tuple[dict[str, Any], Path]], subject: str, dest: Path) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copy(calibrated[subject][1], dest / f"{subject}.h5")
    return dest


def _trials(path: Path) -> list[tuple[str, str, int]]:
    with h5py.File(path, "r") as f:
        if "trials" not in f:
            return []
        return [
            (str(g.attrs["condition"]), str(g.attrs["status"]), int(g.attrs["schedule_index"]))
            for _, g in sorted(f["trials"].items())
        ]


def test_run_refuses_an_uncalibrated_subject_naming_the_step(tmp_path: Path) -> None:
    runner = CliRunner()
    assert (
        runner.invoke(
            app, ["calibrate", "--subject", "S31", "--sessions", str(tmp_path), "--yes", "--step", "gravity"]
        ).exit_code
        == 0
    )
    result = runner.invoke(app, ["run", "--subject", "S31", "--sessions", str(tmp_path), "--yes"])
    assert result.exit_code == 2
    assert "missing recruitment" in result.output


def test_a_full_twenty_trial_session_completes(
    calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path
) -> None:
    subject = SUBJECTS[1]
    sessions = _copy(calibrated, subject, tmp_path)
    result = CliRunner().invoke(app, ["run", "--subject", subject, "--sessions", str(sessions), "--yes"])
    assert result.exit_code == 0, result.output[-3000:]
    assert "rest break" in result.output
    trials = _trials(sessions / f"{subject}.h5")
    assert len(trials) == 20 and all(s == "complete" for _, s, _ in trials)
    assert sorted(i for _, _, i in trials) == list(range(20))
    shown = CliRunner().invoke(app, ["session", "show", subject, "--sessions", str(sessions)])
    assert "mpc-fes" in shown.output and "trials: 20" in shown.output
    again = CliRunner().invoke(app, ["run", "--subject", subject, "--sessions", str(sessions), "--yes"])
    assert "every scheduled trial is complete" in again.output


def test_next_trial_of_one_condition_with_a_live_view_of_what_was_sent(
    calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    subject = SUBJECTS[2]
    sessions = _copy(calibrated, subject, tmp_path)
    shown: list[tuple[str, float, float]] = []

    def capture(header: str, k: int, d: Any, rec: Any) -> str:
        line = live_line(header, k, d, rec)
        shown.append((line, float(rec.pw_biceps[k] + rec.pw_triceps[k]), float(rec.theta[k])))
        return line

    monkeypatch.setattr(operator_cli, "live_line", capture)
    result = CliRunner().invoke(
        app, ["run", "--subject", subject, "--sessions", str(sessions), "--condition", "mpc-fes"]
    )
    assert result.exit_code == 0, result.output[-3000:]
    assert [c for c, _, _ in _trials(sessions / f"{subject}.h5")] == ["mpc-fes"]
    # the live view shows the loop's own record: the joint as measured and the pulses sent
    assert shown and all(theta != 0.0 for _, _, theta in shown)
    assert any(pw > 0.0 and "pw   0/  0 µs" not in line for line, pw, _ in shown), shown


def _start(subject: str, sessions: Path) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    return subprocess.Popen(
        [sys.executable, "-m", "fesexo", "run", "--subject", subject, "--sessions", str(sessions), "--yes"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )


def _wait_for(proc: subprocess.Popen[str], text: str) -> None:
    assert proc.stdout is not None
    deadline = time.monotonic() + 300
    for line in proc.stdout:
        if text in line:
            return
        assert time.monotonic() < deadline
    raise AssertionError(f"{text!r} never appeared")


def test_killed_between_and_during_trials_it_resumes(
    calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path
) -> None:
    subject = SUBJECTS[3]
    sessions = _copy(calibrated, subject, tmp_path)
    path = sessions / f"{subject}.h5"
    # SIGKILL right after a trial was written: nothing is lost
    proc = _start(subject, sessions)
    _wait_for(proc, "trial 2/20 (")
    proc.kill()
    proc.wait(timeout=30)
    done = _trials(path)
    assert len(done) >= 2 and all(s == "complete" for _, s, _ in done)
    # SIGINT in the middle of a trial: safe state, exit 130, the partial trial kept as aborted
    proc = _start(subject, sessions)
    _wait_for(proc, f"trial {len(done) + 1}/20 (")  # the live view's first line: the trial has begun
    time.sleep(0.5)  # past the trial's set-up (0.3 s was too short on a loaded machine); a trial takes 1-3 s
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    assert proc.returncode == 130
    after = _trials(path)
    aborted = [t for t in after if t[1] == "aborted"]
    assert aborted and after[: len(done)] == done
    with h5py.File(path, "r") as f:
        last = f["trials"][sorted(f["trials"])[-1]]
        assert last.attrs["status"] == "aborted" and 0 < last["t"].shape[0] < 13_001
    # the rerun runs the aborted slot again
    result = CliRunner().invoke(
        app, ["run", "--subject", subject, "--sessions", str(sessions), "--yes", "--trials", "1"]
    )
    assert result.exit_code == 0, result.output[-2000:]
    final = _trials(path)
    assert final[-1][2] == aborted[-1][2] and final[-1][1] == "complete"


def test_a_broken_recruitment_clamp_is_stopped_by_the_subjects_own_pulse_width_ceiling(
    calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The subject's calibrated pw_max is the supervisor's ceiling, not only the inverse's clamp: with the
    inverse broken so that it asks for more than pw_max, a pd-fes trial stops on that ceiling."""
    from fesexo.calibration.recruitment import RecruitmentCurve

    subject = SUBJECTS[2]
    sessions = _copy(calibrated, subject, tmp_path)
    honest = RecruitmentCurve.inverse

    def unclamped(self: RecruitmentCurve, activation: Any) -> Any:
        pw = honest(self, activation)
        return 1.1 * self.pw_max_s if pw > 0.0 else pw  # any stimulation it asks for is past pw_max

    monkeypatch.setattr(RecruitmentCurve, "inverse", unclamped)
    with h5py.File(sessions / f"{subject}.h5", "r") as f:
        limits = {
            f"limit {f[f'calibration/recruitment/{m}/fit'].attrs['pw_max_s'] * 1e6:.0f} µs"
            for m in ("biceps", "triceps")
        }
    result = CliRunner().invoke(
        app,
        ["run", "--subject", subject, "--sessions", str(sessions), "--yes", "--condition", "pd-fes"],
    )
    assert result.exit_code == 3, result.output
    assert "pw-limit" in result.output
    with h5py.File(sessions / f"{subject}.h5", "r") as f:
        kinds = [k.decode() if isinstance(k, bytes) else k for k in f["events/kind"][()]]
        assert "pw-limit" in kinds
        details = [d.decode() if isinstance(d, bytes) else d for d in f["events/detail"][()]]
        assert any(limit in d for d in details for limit in limits), details


def test_after_a_power_cycle_run_refuses_until_the_joint_is_zeroed_again(
    calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The drive powers up with another origin (its turn count lost): `fesexo run` refuses to arm with
    the re-zeroing command, records why and writes no trial; re-zeroed, the trial runs."""
    subject = SUBJECTS[3]
    sessions = _copy(calibrated, subject, tmp_path)
    path = sessions / f"{subject}.h5"
    drawn = SimulatedRig._power_up_offset_rad
    monkeypatch.setattr(
        SimulatedRig,
        "_power_up_offset_rad",
        staticmethod(lambda protocol, subject_id: drawn(protocol, subject_id) + 2 * math.pi / 9),
    )
    args = ["run", "--subject", subject, "--sessions", str(sessions), "--condition", "pd"]
    refused = CliRunner().invoke(app, args, env={"COLUMNS": "300"})
    assert refused.exit_code == 4, refused.output
    assert "refusing to arm" in refused.output
    assert f"fesexo calibrate --subject {subject} --step zero --redo" in refused.output
    assert _trials(path) == []
    events = Session.open(path).events()
    assert any(kind == "joint-zero" and "refused" in detail for _, kind, detail in events)
    rezero = ["calibrate", "--subject", subject, "--sessions", str(sessions), "--step", "zero", "--redo"]
    assert CliRunner().invoke(app, rezero).exit_code == 0
    ran = CliRunner().invoke(app, args, env={"COLUMNS": "300"})
    assert ran.exit_code == 0, ran.output[-3000:]
    assert [(c, s) for c, s, _ in _trials(path)] == [("pd", "complete")]


def test_a_model_step_cannot_be_redone_once_trials_ran_on_it_but_the_zero_can(
    calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path
) -> None:
    """Redoing gravity, recruitment or the torque map after a trial would replace the models the trial
    ran with: refused with one line, exit 2, the file untouched. Re-zeroing the joint (the rig's, after
    a power cycle) stays allowed."""
    subject = SUBJECTS[3]
    sessions = _copy(calibrated, subject, tmp_path)
    path = sessions / f"{subject}.h5"
    run = ["run", "--subject", subject, "--sessions", str(sessions), "--condition", "pd"]
    assert CliRunner().invoke(app, run).exit_code == 0
    before = path.read_bytes()

    def redo(step: str) -> list[str]:
        return [
            "calibrate",
            "--subject",
            subject,
            "--sessions",
            str(sessions),
            "--step",
            step,
            "--redo",
            "--yes",
        ]

    for step in ("gravity", "recruitment", "torque-map"):
        refused = CliRunner().invoke(app, redo(step), env={"COLUMNS": "300"})
        assert refused.exit_code == 2, refused.output
        assert f"redoing {step} would replace the {step} they ran with" in refused.output
        assert f"--subject {subject}-2" in refused.output
        assert path.read_bytes() == before
    assert CliRunner().invoke(app, redo("zero")).exit_code == 0
