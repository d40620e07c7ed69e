"""The disk fills up while a trial is being written: nothing finished is lost, the rig is made safe,
and the trial whose write failed is kept from its journal by the next run."""

from __future__ import annotations

import errno
import hashlib
import shutil
from pathlib import Path
from typing import Any

import h5py
import pytest
from typer.testing import CliRunner

from fesexo.cli import app
from fesexo.safety import Supervisor
from fesexo.session import store
from fesexo.workflow.trials import INTERRUPTED
from tests.conftest import SUBJECTS

pytestmark = pytest.mark.slow


def test_a_full_disk_while_writing_a_trial_loses_nothing_and_the_session_goes_on(
    calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    subject = SUBJECTS[2]
    path = tmp_path / f"{subject}.h5"
    shutil.copy(calibrated[subject][1], path)
    runner = CliRunner()
    first = runner.invoke(
        app, ["run", "--subject", subject, "--sessions", str(tmp_path), "--yes", "--trials", "1"]
    )
    assert first.exit_code == 0, first.output
    before = hashlib.sha256(path.read_bytes()).hexdigest()
    real_copy = shutil.copyfile

    def full_disk(src: Any, dst: Any, **kwargs: Any) -> Any:
        real_copy(src, dst, **kwargs)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(store.shutil, "copyfile", full_disk)
    safe_states: list[str] = []
    real_safe_state = Supervisor.safe_state

    def spy(self: Supervisor) -> None:
        safe_states.append("safe")
        real_safe_state(self)

    monkeypatch.setattr(Supervisor, "safe_state", spy)
    failed = runner.invoke(
        app, ["run", "--subject", subject, "--sessions", str(tmp_path), "--yes", "--trials", "1"]
    )
    assert failed.exit_code == 2
    lines = [line for line in failed.stderr.splitlines() if line.strip()]
    assert lines[-1].startswith("error:") and "No space left" in lines[-1] and "free disk space" in lines[-1]
    assert safe_states  # the rig was made safe (stimulation off, motor released) before exiting
    assert hashlib.sha256(path.read_bytes()).hexdigest() == before  # the last whole file is kept
    assert not list(tmp_path.glob(".*.tmp"))
    monkeypatch.undo()
    again = runner.invoke(
        app, ["run", "--subject", subject, "--sessions", str(tmp_path), "--yes", "--trials", "1"]
    )
    assert again.exit_code == 0, again.output
    assert "never reached the session file" in again.output
    with h5py.File(path, "r") as f:
        # the trial whose write failed is kept from its journal, whole, as aborted; its slot is run again
        assert [g.attrs["status"] for g in f["trials"].values()] == ["complete", "aborted", "complete"]
        kept, rerun = f["trials/02"], f["trials/03"]
        assert str(kept.attrs["detail"]).startswith(INTERRUPTED)
        assert kept["theta"].shape == rerun["theta"].shape  # every sample of the finished trial
        assert int(kept.attrs["schedule_index"]) == int(rerun.attrs["schedule_index"])
