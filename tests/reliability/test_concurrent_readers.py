"""Readers never disturb a run: h5py readers and `fesexo session show` while `fesexo run` writes."""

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


def test_readers_see_whole_files_while_trials_are_written(
    calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path
) -> None:
    subject = SUBJECTS[0]
    shutil.copy(calibrated[subject][1], tmp_path / f"{subject}.h5")
    path = tmp_path / f"{subject}.h5"
    writer = subprocess.Popen(
        [sys.executable, "-m", "fesexo", "run", "--subject", subject, "--sessions", str(tmp_path), "--yes",
         "--trials", "4"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    runner = CliRunner()
    reads, seen = 0, set()
    while writer.poll() is None:
        with h5py.File(path, "r") as f:  # a plain reader holding the file open
            for name, trial in f.get("trials", {}).items():
                n = trial["t"].shape[0]
                assert all(trial[k].shape[0] == n for k in ("theta", "theta_d", "tau_exo", "phase", "flags"))
                seen.add(name)
            reads += 1
        shown = runner.invoke(app, ["session", "show", subject, "--sessions", str(tmp_path), "--json"])
        assert shown.exit_code == 0, shown.output
        assert json.loads(shown.stdout)["subject"] == subject
    assert writer.returncode == 0, writer.stderr.read() if writer.stderr else ""
    assert reads > 5 and len(seen) >= 2  # the readers ran throughout and saw trials appear
    with h5py.File(path, "r") as f:
        assert sum(1 for t in f["trials"].values() if t.attrs["status"] == "complete") == 4
