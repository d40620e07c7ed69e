"""A trial cut short by SIGKILL (or a crash, or the power lost) is not lost: the next command keeps it
in the session as aborted, with the samples its journal holds, before it does anything else."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from fesexo.protocol import Protocol
from fesexo.session.journal import RecoveredTrial, journal_paths, read_journal
from fesexo.session.store import Session
from fesexo.trial.runner import ARRAYS
from fesexo.workflow.operator import SampleView, Unattended
from fesexo.workflow.trials import INTERRUPTED, run_schedule
from tests.conftest import SUBJECTS, fesexo_cli

pytestmark = pytest.mark.slow

CUT_AFTER_SAMPLES = 1500  # the kill comes once the journal holds 1.5 s of the trial


def _killed_mid_trial(sessions: Path, subject: str) -> RecoveredTrial:
    """`fesexo run --trials 1 --realtime` SIGKILLed once its trial's journal holds CUT_AFTER_SAMPLES."""
    path = sessions / f"{subject}.h5"
    proc = subprocess.Popen(
        [sys.executable, "-m", "fesexo", "run", "--subject", subject, "--sessions", str(sessions),
         "--trials", "1", "--realtime", "--yes"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    samples = journal_paths(path)[1]
    deadline = time.monotonic() + 120.0
    try:
        while not (samples.exists() and samples.stat().st_size >= CUT_AFTER_SAMPLES * len(ARRAYS) * 8):
            assert proc.poll() is None, "the run ended before its trial was 1.5 s in"
            assert time.monotonic() < deadline, "the trial's journal did not grow within 120 s"
            time.sleep(0.02)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    left = read_journal(path)
    assert left is not None and left.samples >= CUT_AFTER_SAMPLES
    with h5py.File(path, "r") as f:
        assert "trials" not in f  # a killed process writes nothing more to the session file
    return left


def _session(calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path, i: int) -> tuple[Path, str]:
    subject = SUBJECTS[i]
    sessions = tmp_path / "sessions"
    sessions.mkdir()
    shutil.copy(calibrated[subject][1], sessions / f"{subject}.h5")
    return sessions, subject


def test_a_trial_cut_short_by_sigkill_is_kept_as_aborted_with_its_samples_by_the_next_run(
    calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path
) -> None:
    sessions, subject = _session(calibrated, tmp_path, 1)
    left = _killed_mid_trial(sessions, subject)
    shown = fesexo_cli("session", "show", subject, "--sessions", str(sessions), "--json")
    assert shown.returncode == 0, shown.stderr
    pending = json.loads(shown.stdout)["trial_cut_short"]  # a reader is told; only a recorder keeps it
    assert (pending["attempt"], pending["slot"], pending["samples"]) == (1, 0, left.samples)
    rerun = fesexo_cli("run", "--subject", subject, "--sessions", str(sessions), "--trials", "1")
    assert rerun.returncode == 0, rerun.stderr
    assert "never reached the session file: kept as aborted" in rerun.stdout
    assert not any(p.exists() for p in journal_paths(sessions / f"{subject}.h5"))
    with h5py.File(sessions / f"{subject}.h5", "r") as f:  # plain h5py, as any reader
        cut, full = f["trials/01"], f["trials/02"]
        assert cut.attrs["status"] == "aborted" and str(cut.attrs["detail"]).startswith(INTERRUPTED)
        assert f"{left.samples / 1000:.1f} s of samples kept" in str(cut.attrs["detail"])
        assert int(cut.attrs["schedule_index"]) == int(full.attrs["schedule_index"]) == 0  # the slot redone
        assert full.attrs["status"] == "complete"
        n = left.samples
        for name, values in left.columns.items():
            assert cut[name].dtype == full[name].dtype, name  # kept as a trial of its own run would be
            if name != "cost_shift":  # (carried forward over the samples between plans)
                np.testing.assert_array_equal(cut[name][()], values, err_msg=name)
        # the cut trial's time base and reference are the first samples of the same slot's full trial
        for name in ("t", "phase", "theta_d"):
            np.testing.assert_array_equal(cut[name][()], full[name][:n], err_msg=name)
        # and its arm followed that reference (the columns are the samples, in their places)
        assert math.degrees(float(np.max(np.abs(cut["theta"][()] - cut["theta_d"][()])))) < 5.0
    shown = fesexo_cli("session", "show", subject, "--sessions", str(sessions), "--json")
    assert json.loads(shown.stdout)["trial_cut_short"] is None
    assert [t["status"] for t in json.loads(shown.stdout)["trials"]] == ["aborted", "complete"]


def test_a_trial_cut_short_forbids_redoing_the_calibration_it_ran_on(
    calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path
) -> None:
    """The subject was stimulated and moved on that calibration: the kept trial counts as one."""
    sessions, subject = _session(calibrated, tmp_path, 2)
    _killed_mid_trial(sessions, subject)
    redo = fesexo_cli("calibrate", "--subject", subject, "--sessions", str(sessions), "--step", "gravity",
                      "--redo", "--yes")  # fmt: skip
    assert redo.returncode == 2, redo.stdout + redo.stderr
    assert "1 trial attempt recorded" in redo.stderr
    with h5py.File(sessions / f"{subject}.h5", "r") as f:
        assert str(f["trials/01"].attrs["detail"]).startswith(INTERRUPTED)


class _ViewThatFails(Unattended):
    """A lab's own operator whose trial view breaks as the trial ends (a GUI gone, say)."""

    @contextmanager
    def trial_view(self, header: str) -> Iterator[SampleView | None]:
        yield None
        raise RuntimeError("the view's window was closed")


def test_a_finished_trial_an_operators_view_broke_before_its_write_is_kept_by_the_next_run(
    calibrated: dict[str, tuple[dict[str, Any], Path]], protocol: Protocol, tmp_path: Path
) -> None:
    sessions, subject = _session(calibrated, tmp_path, 3)
    session = Session.open(sessions / f"{subject}.h5", subject)
    with pytest.raises(RuntimeError, match="window was closed"):
        run_schedule(session, protocol, _ViewThatFails(), trials=1)
    assert not session.trials() and read_journal(session.path) is not None
    operator = Unattended()
    run_schedule(session, protocol, operator, trials=1)
    kept, full = session.trials()
    assert kept.status == "aborted" and kept.detail.startswith(INTERRUPTED) and full.status == "complete"
    assert any("never reached the session file" in text for _, text in operator.said)
    arrays = session.trial_arrays(("theta",))
    assert len(arrays["01"]["theta"]) == len(arrays["02"]["theta"])  # every sample of the finished trial
