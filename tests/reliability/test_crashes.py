"""Killed at random moments, `fesexo calibrate` and `fesexo run` never lose a finished step or trial.

Each round snapshots what the session file holds (a digest per finished calibration step and per
trial), starts the command, kills it a random delay after it has begun its work (its first line
printed; SIGKILL mostly, SIGINT and SIGTERM too), then checks that the file opens with plain h5py,
that everything finished before is still there and unchanged, and that only a trial in progress can
be missing or marked aborted. A trial a SIGKILL cut short leaves its journal, which the next command
keeps in the session as aborted before it resumes; at the end calibration and the trials asked for
complete, and every trial a kill cut short is in the session.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from fesexo.session.journal import journal_paths, read_journal
from fesexo.workflow.trials import INTERRUPTED
from tests.conftest import SUBJECTS

pytestmark = pytest.mark.slow

STEP_GROUPS = ("calibration/gravity", "calibration/recruitment", "calibration/torque_map")


def _digest(item: h5py.Group | h5py.Dataset) -> str:
    h = hashlib.sha256()

    def visit(name: str, obj: Any) -> None:
        h.update(name.encode())
        for k in sorted(obj.attrs):
            h.update(k.encode() + repr(obj.attrs[k]).encode())
        if isinstance(obj, h5py.Dataset):
            data = np.asarray(obj[()])
            h.update(data.tobytes() if data.dtype.kind in "biuf" else repr(data.tolist()).encode())

    visit("", item)
    if isinstance(item, h5py.Group):
        item.visititems(visit)
    return h.hexdigest()


def _snapshot(path: Path) -> dict[str, tuple[str, str]]:
    """Finished things in the file: name -> (status, digest). A muscle's recruitment sequence and a
    torque-map visit are finished before their step is: kept in progress, then in the step, the same
    either way."""
    if not path.exists():
        return {}
    with h5py.File(path, "r") as f:  # plain h5py, as any reader
        out = {}
        for g in STEP_GROUPS:
            if g in f and f[g].attrs.get("complete", False):
                out[g] = ("complete", _digest(f[g]))
        for where in ("calibration_in_progress/recruitment", "calibration/recruitment"):
            for muscle, g in f.get(where, {}).items():
                out[f"recruitment/{muscle}"] = ("finished", _digest(g))
        for where in ("calibration_in_progress/torque_map", "calibration/torque_map"):
            if where in f:
                g = f[where]
                muscles = sorted(m for m in g if isinstance(g[m], h5py.Group))
                for i, angle in enumerate(g["order"][()]):
                    point = np.array([angle, *(g[m][k][i] for m in muscles for k in ("theta", "max_torque"))])
                    out[f"torque-map visit {i + 1}"] = ("finished", point.tobytes().hex())
        for name, trial in f.get("trials", {}).items():
            status = str(trial.attrs["status"])
            if status == "aborted" and str(trial.attrs["detail"]).startswith(INTERRUPTED):
                status = "recovered"  # cut short by a kill, kept from its journal by the next command
            out[f"trials/{name}"] = (status, _digest(trial))
        return out


def _start(args: list[str]) -> tuple[subprocess.Popen[str], threading.Event]:
    """The command, and an event set once it has printed its first line: its imports are done and it
    has begun its work. Its output is read to the end in a thread, so it never waits on a full pipe."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "fesexo", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    begun = threading.Event()

    def read() -> None:
        assert proc.stdout is not None
        for _line in proc.stdout:
            begun.set()
        begun.set()  # ended without a line

    threading.Thread(target=read, daemon=True).start()
    return proc, begun


def _round(
    args: list[str], path: Path, delay_s: float, sig: signal.Signals
) -> tuple[int | None, dict[str, Any]]:
    """One kill, ``delay_s`` after the command began its work (a kill timed from the process's start
    would mostly land in its imports, which take longer than a trial)."""
    before = _snapshot(path)
    journal_before = journal_paths(path)[0].exists()
    proc, begun = _start(args)
    if not begun.wait(timeout=120):
        proc.kill()
        raise AssertionError(f"fesexo {args[0]} printed nothing within 120 s")
    time.sleep(delay_s)
    proc.send_signal(sig)
    code = proc.wait(timeout=120)
    after = _snapshot(path)
    for name, (status, digest) in before.items():
        assert after.get(name) == (status, digest), f"{name} changed or vanished after {sig.name}"
    new = {n: v for n, v in after.items() if n not in before}
    aborted = [n for n, (status, _) in new.items() if status == "aborted"]
    assert len(aborted) <= 1, f"more than the trial in progress was marked aborted: {aborted}"
    if sig == signal.SIGKILL:
        assert not aborted  # a killed process writes nothing more
    recovered = [n for n, (status, _) in new.items() if status == "recovered"]
    assert len(recovered) <= journal_before, f"recovered {recovered} without a journal left before"
    return code, new


def _interleaved(kills: int, each: int) -> list[signal.Signals]:
    """SIGKILLs with ``each`` SIGINT and SIGTERM spread among them (not all at the end, where the
    command may have finished what it had to do)."""
    gentle = [signal.SIGINT, signal.SIGTERM] * each
    out: list[signal.Signals] = []
    step = kills // len(gentle)
    for sig in gentle:
        out += [signal.SIGKILL] * step + [sig]
    return out + [signal.SIGKILL] * (kills - step * len(gentle))


def _kill_calibration(sessions: Path, rng: np.random.Generator) -> None:
    """A fresh subject's calibration killed 12 times in its steps, then completed."""
    subject = "K01"
    cal_args = ["calibrate", "--subject", subject, "--sessions", str(sessions), "--yes"]
    path = sessions / f"{subject}.h5"
    signals = _interleaved(8, 2)
    for sig in signals:
        code, _ = _round(cal_args, path, float(rng.uniform(0.5, 5.0)), sig)
        if sig != signal.SIGKILL and code not in (0,):
            assert code == {signal.SIGINT: 130, signal.SIGTERM: 143}[sig]
    reached = _snapshot(path)
    assert "calibration/gravity" in reached, f"the kills never let a step finish: {sorted(reached)}"
    done = subprocess.run(
        [sys.executable, "-m", "fesexo", *cal_args], capture_output=True, text=True, check=False
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert all(g in _snapshot(path) for g in STEP_GROUPS)


def _journal_attempt(path: Path) -> str | None:
    """The attempt number of the trial whose journal lies beside the session file, if one does."""
    left = read_journal(path)
    return None if left is None else f"{int(left.header['attempt']):02d}"


def _kill_trials(sessions: Path, source: Path, subject: str, rng: np.random.Generator) -> None:
    """A calibrated subject's trials killed 18 times during trials and their writing, then resumed."""
    shutil.copy(source, sessions / f"{subject}.h5")
    path = sessions / f"{subject}.h5"
    run_args = ["run", "--subject", subject, "--sessions", str(sessions), "--yes"]
    signals = _interleaved(12, 3)
    finished = 0
    cut_short: set[str] = set()  # the attempts a SIGKILL left a journal of
    for sig in signals:
        pending = _journal_attempt(path)  # a trial an earlier kill cut short, not kept yet
        code, new = _round(run_args, path, float(rng.uniform(0.2, 3.0)), sig)
        finished += sum(status == "complete" for status, _ in new.values())
        left = _journal_attempt(path)
        if left is not None:
            # a gentle stop ends its trial in the session file: only SIGKILL leaves a journal of its own
            assert sig == signal.SIGKILL or left == pending, f"{sig.name} left trial {left}'s journal"
            cut_short.add(left)
        if sig == signal.SIGINT and code is not None and code != 0:
            assert code == 130  # also while loading, before the rig is armed
        if sig == signal.SIGTERM and code is not None and code != 0:
            assert code == 143
    assert finished >= 3, f"only {finished} trials finished between the kills: they missed the trials"
    done = subprocess.run(
        [sys.executable, "-m", "fesexo", *run_args, "--trials", "2"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert not any(p.exists() for p in journal_paths(path))  # every journal kept and removed
    final = _snapshot(path)
    recovered = {n.split("/")[1] for n, (status, _) in final.items() if status == "recovered"}
    # every trial a kill cut short is in the session: kept from its journal, or written just before
    kept = {n.split("/")[1] for n in final if n.startswith("trials/")}
    assert cut_short <= kept, (cut_short, sorted(final))
    assert recovered <= cut_short, (recovered, cut_short)
    assert recovered, f"no SIGKILL of {signals.count(signal.SIGKILL)} cut a trial short: {sorted(final)}"
    with h5py.File(path, "r") as f:
        trials = list(f["trials"].values())
        complete = [t for t in trials if t.attrs["status"] == "complete"]
        assert len(complete) >= 2
        slots = [int(t.attrs["schedule_index"]) for t in complete]
        assert len(slots) == len(set(slots))  # no slot recorded twice as complete
        for t in trials:
            n = t["t"].shape[0]
            assert all(t[name].shape[0] == n for name in ("theta", "tau_exo", "phase"))


def test_calibrate_and_run_survive_thirty_kills_and_resume(
    calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path
) -> None:
    """The calibration's kills and the trials' run side by side (two subjects, one sessions folder),
    each at moments drawn from its own seeded generator."""
    sessions = tmp_path / "sessions"
    sessions.mkdir()
    subject = SUBJECTS[4]
    with ThreadPoolExecutor(max_workers=2) as pool:
        drills = [
            pool.submit(_kill_calibration, sessions, np.random.default_rng(2026)),
            pool.submit(_kill_trials, sessions, calibrated[subject][1], subject, np.random.default_rng(2027)),
        ]
        for drill in drills:
            drill.result()
    assert not list(sessions.glob(".*.tmp"))  # working copies of killed writers are cleaned up


@pytest.mark.parametrize("delay_s", [0.12, 0.2, 0.3, 0.45, 0.7, 1.0, 1.6])
def test_ctrl_c_while_fesexo_starts_is_one_line_and_exit_130(delay_s: float, tmp_path: Path) -> None:
    """While Python still imports fesexo's dependencies: no traceback, no death by signal (−2)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "fesexo", "rig", "serve"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"},
    )
    time.sleep(delay_s)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    if "simulated rig up" in out:  # it had started: Ctrl-C is how a served rig is stopped
        assert proc.returncode == 0 and "stopped" in out
        return
    assert proc.returncode == 130, (proc.returncode, err)
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and "SIGINT" in err, err


def test_a_signal_after_the_command_has_ended_leaves_its_exit_status() -> None:
    """Ctrl-C as fesexo ends (its output written): the command's own one-line stop and 130 if it came
    before the command returned, else the command's exit status, never a death by signal (−2:
    before, 48 of 60 such signals killed it while the interpreter exited)."""
    for delay_s in np.linspace(0.0, 0.03, 12):
        proc = subprocess.Popen(
            [sys.executable, "-m", "fesexo", "--version"], stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )
        assert proc.stdout is not None
        assert os.read(proc.stdout.fileno(), 100).startswith(b"fesexo ")  # done: it is exiting
        time.sleep(float(delay_s))
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        if proc.returncode == 130:  # the command had not returned yet: its guard's stop
            assert len(err.strip().splitlines()) == 1 and b"SIGINT" in err, err
        else:
            assert proc.returncode == 0, (delay_s, proc.returncode, err)
