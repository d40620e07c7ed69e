"""The calibration wizard through the CLI: scripted answers, bad answers, resume after a kill."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest
from typer.testing import CliRunner

from fesexo.cli import app
from fesexo.protocol import load_protocol
from tests.quick import QUICK

pytestmark = pytest.mark.slow


def _digest(path: Path, group: str) -> str:
    h = hashlib.sha256()
    with h5py.File(path, "r") as f:

        def visit(name: str, obj: object) -> None:
            h.update(name.encode())
            if isinstance(obj, h5py.Dataset):
                h.update(obj[()].tobytes() if hasattr(obj[()], "tobytes") else repr(obj[()]).encode())
            for k, v in sorted(obj.attrs.items()):  # type: ignore[attr-defined]
                h.update(f"{k}={v}".encode())

        f[group].visititems(visit)
    return h.hexdigest()


def test_interactive_wizard_with_scripted_and_bad_answers(tmp_path: Path) -> None:
    answers = (
        "\n".join(
            [
                "abc",  # circumference: not a number
                "99",  # out of range
                "",  # accept the default
                "",  # length: default
                "n",
                "y",
                "y",
                "y",
                "y",  # the checklist insists on every item
                "maybe",
                "type",  # biceps: not a choice, then type the range in
                "25",
                "20",
                "45",  # pw_max below pw_min is refused, then accepted
                "type",
                "30",
                "50",  # triceps
            ]
        )
        + "\n"
    )
    # the short calibration: the wizard's questions are the same, its measurements shorter
    quick = load_protocol().derive(QUICK).save(tmp_path / "quick.toml")
    result = CliRunner().invoke(
        app,
        ["calibrate", "--subject", "S21", "--sessions", str(tmp_path), "--protocol", str(quick)],
        input=answers,
    )
    out = result.output
    assert result.exit_code == 0, out[-3000:]
    assert "'abc' is not a number" in out
    assert "99 is out of range" in out
    assert "cannot start until every item is confirmed" in out
    assert "'maybe' is not one of" in out
    assert "pw_max 20 µs is not above pw_min 25 µs" in out
    for n in range(1, 6):
        assert f"Step {n}/5" in out
    assert "calibration of S21 complete" in out
    shown = CliRunner().invoke(app, ["session", "show", "S21", "--sessions", str(tmp_path), "--json"])
    recruitment = json.loads(shown.output)["calibration"]["recruitment"]
    assert recruitment["biceps"]["pw_min_us"] == pytest.approx(25.0)
    assert recruitment["biceps"]["pw_max_us"] == pytest.approx(45.0)
    assert recruitment["triceps"]["pw_min_us"] == pytest.approx(30.0)
    assert recruitment["triceps"]["pw_max_us"] == pytest.approx(50.0)


def test_killed_during_recruitment_resumes_there_without_repeating_gravity(tmp_path: Path) -> None:
    argv = [
        sys.executable,
        "-m",
        "fesexo",
        "calibrate",
        "--subject",
        "S22",
        "--sessions",
        str(tmp_path),
        "--yes",
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"}
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    assert proc.stdout is not None
    deadline = time.monotonic() + 300
    for line in proc.stdout:
        # the biceps' thresholds are found: its conditioning, trains and ramps follow (about 1 s here)
        if "biceps: pw_min" in line or time.monotonic() > deadline:
            break
    time.sleep(0.3)  # inside the biceps' stimulation sequence, well before the step ends
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    path = tmp_path / "S22.h5"
    with h5py.File(path, "r") as f:  # plain h5py opens it: the file is intact
        assert f["calibration/gravity"].attrs["complete"]
        assert "calibration/recruitment" not in f
    gravity_before = _digest(path, "calibration/gravity")
    # a SIGKILL during a durable update leaves that writer's working copy, never another's
    assert {p.name for p in tmp_path.glob(".*.tmp")} <= {f".S22.h5.{proc.pid}.tmp"}

    rerun = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=600, check=False)
    assert rerun.returncode == 0, rerun.stdout[-3000:]
    assert not list(tmp_path.glob(".*.tmp"))  # the next writer removed the killed writer's copy
    assert "done so far: zero, gravity" in rerun.stdout
    assert "Step 3/5" not in rerun.stdout and "Step 4/5" in rerun.stdout
    assert _digest(path, "calibration/gravity") == gravity_before
    with h5py.File(path, "r") as f:
        assert f["calibration/torque_map"].attrs["complete"]


def test_redo_without_step_and_unknown_step_are_usage_errors(tmp_path: Path) -> None:
    runner = CliRunner()
    redo = runner.invoke(app, ["calibrate", "--subject", "S23", "--sessions", str(tmp_path), "--redo"])
    assert redo.exit_code == 2 and "--redo needs --step" in redo.output
    step = runner.invoke(
        app, ["calibrate", "--subject", "S23", "--sessions", str(tmp_path), "--step", "magic"]
    )
    assert step.exit_code == 2 and "not a calibration step" in step.output
    assert not list(tmp_path.iterdir())  # nothing written


def test_a_session_file_of_another_subject_is_refused(tmp_path: Path) -> None:
    runner = CliRunner()
    done = runner.invoke(
        app, ["calibrate", "--subject", "S24", "--sessions", str(tmp_path), "--yes", "--step", "gravity"]
    )
    assert done.exit_code == 0, done.output
    (tmp_path / "S24.h5").rename(tmp_path / "S25.h5")
    result = runner.invoke(app, ["calibrate", "--subject", "S25", "--sessions", str(tmp_path), "--yes"])
    assert result.exit_code == 2
    assert "belongs to subject 'S24'" in result.output


def test_a_muscle_with_no_measurable_torque_ends_the_wizard_with_one_line_and_keeps_gravity(
    tmp_path: Path,
) -> None:
    """A subject whose muscle gives no measurable torque up to the comfort limit (here: a protocol that
    asks for 2 N·m before a response counts) stops the wizard with exit 5 and one line saying what to
    change; the gravity step is in the file, and the wizard resumes at the recruitment step."""
    protocol = load_protocol().derive(
        {"rig.body.effects": [], "calibration.recruitment.measurable_torque_nm": 2.0}
    )
    protocol_file = protocol.save(tmp_path / "strict.toml")
    sessions = tmp_path / "sessions"
    args = [
        "calibrate",
        "--subject",
        "S24",
        "--sessions",
        str(sessions),
        "--yes",
        "--protocol",
        str(protocol_file),
    ]
    failed = CliRunner().invoke(app, args)
    assert failed.exit_code == 5, failed.output
    lines = [line for line in failed.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "no measurable" in lines[0] and "rig.stimulator.current_ma" in lines[0], lines
    with h5py.File(sessions / "S24.h5", "r") as f:
        assert "calibration/gravity" in f and "calibration/recruitment" not in f
