"""Readers never disturb a writer: h5py, `fesexo session show` and `fesexo report` while
`fesexo run` or `fesexo calibrate` writes the same session file."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import h5py
import pytest
from typer.testing import CliRunner

from fesexo.cli import app
from tests.conftest import SUBJECTS

pytestmark = pytest.mark.slow


def _read_while(writer: subprocess.Popen[str], path: Path, subject: str, out: Path) -> tuple[int, set[str]]:
    """Read the file every way a user can until the writer exits; every read must see a whole file."""
    runner = CliRunner()
    reads, seen = 0, set()
    while writer.poll() is None:
        with h5py.File(path, "r") as f:  # a plain reader holding the file open
            for name, trial in f.get("trials", {}).items():
                n = trial["t"].shape[0]
                assert all(trial[k].shape[0] == n for k in ("theta", "theta_d", "tau_exo", "phase", "flags"))
                seen.add(name)
            seen.update(f"calibration/{step}" for step in f.get("calibration", {}))
        shown = runner.invoke(app, ["session", "show", subject, "--sessions", str(path.parent), "--json"])
        assert shown.exit_code == 0, shown.output
        assert json.loads(shown.stdout)["subject"] == subject
        if reads % 3 == 0:
            reported = runner.invoke(app, ["report", str(path), "--out", str(out), "--json"])
            assert reported.exit_code == 0, reported.output
            assert subject in {s["subject"] for s in json.loads(reported.stdout)["subjects"]}
        reads += 1
    return reads, seen


def _read_while_writing(
    calibrated: dict[str, tuple[dict[str, Any], Path]], subject: str, folder: Path, *command: str
) -> tuple[int, set[str], Path]:
    """Run ``fesexo COMMAND --subject S --sessions FOLDER`` on a copy of the subject's calibrated
    file and read it all the while; the writer must succeed too."""
    path = folder / f"{subject}.h5"
    shutil.copy(calibrated[subject][1], path)
    # the readers' first report imports and draws for seconds: done before the writer starts, it does
    # not take the time in which the writer's updates are to be seen
    warm = CliRunner().invoke(app, ["report", str(path), "--out", str(folder / "reports"), "--json"])
    assert warm.exit_code == 0, warm.output
    writer = subprocess.Popen(
        [sys.executable, "-m", "fesexo", *command, "--subject", subject, "--sessions", str(folder)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    reads, seen = _read_while(writer, path, subject, folder / "reports")
    assert writer.returncode == 0, writer.stderr.read() if writer.stderr else ""
    return reads, seen, path


def test_readers_see_whole_files_while_trials_are_written(
    calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path
) -> None:
    reads, seen, path = _read_while_writing(
        calibrated, SUBJECTS[0], tmp_path, "run", "--yes", "--trials", "6"
    )
    trials = {name for name in seen if not name.startswith("calibration/")}
    assert reads > 5 and len(trials) >= 2  # the readers ran throughout and saw trials appear
    with h5py.File(path, "r") as f:
        assert sum(1 for t in f["trials"].values() if t.attrs["status"] == "complete") == 6


def test_readers_see_whole_files_while_a_calibration_step_is_written(
    calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path
) -> None:
    reads, seen, _ = _read_while_writing(
        calibrated, SUBJECTS[1], tmp_path, "calibrate", "--yes", "--step", "recruitment", "--redo"
    )
    assert reads > 3 and "calibration/recruitment" in seen
