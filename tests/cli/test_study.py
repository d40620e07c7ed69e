"""`fesexo study`: a whole virtual study from an empty folder, then its report."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest

from fesexo.protocol import Protocol
from tests.conftest import fesexo_cli, write_protocol
from tests.quick import QUICK_SESSION

pytestmark = pytest.mark.slow
CONDITIONS = ("pd", "pd-fes", "mpc", "mpc-fes")


def test_a_three_subject_study_completes_from_an_empty_folder(protocol: Protocol, tmp_path: Path) -> None:
    """The README's first command, on a short session (tests/quick.py: the short calibration, each of
    the four conditions twice) so CI can afford it; the default protocol's whole session is
    tested in tests/cli/test_run.py, and `bench/study.py` times the default study itself."""
    sessions, out = tmp_path / "sessions", tmp_path / "reports"
    quick = protocol.derive(
        {**QUICK_SESSION, "schedule.conditions": list(CONDITIONS), "schedule.repetitions": 2}
    )
    done = fesexo_cli(
        "study",
        "--subjects",
        "3",
        "--protocol",
        str(quick.save(tmp_path / "quick.toml")),
        "--sessions",
        str(sessions),
        "--out",
        str(out),
        "--jobs",
        "3",  # one process per subject: no core idles while the last subject runs alone
        timeout_s=1200,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "study finished" in done.stdout and "repeated-measures ANOVA" in done.stdout
    files = sorted(sessions.glob("*.h5"))
    assert [f.stem for f in files] == ["V01", "V02", "V03"]
    for f in files:
        with h5py.File(f, "r") as h:
            assert sorted(h["calibration"]) == ["gravity", "recruitment", "torque_map", "zero"]
            statuses = [g.attrs["status"] for g in h["trials"].values()]
            assert statuses.count("complete") == 2 * len(CONDITIONS)
    # the study read each session as its subject finished: its report is the one read afresh
    again = fesexo_cli("report", "--sessions", str(sessions), "--out", str(tmp_path / "again"), timeout_s=300)
    assert again.returncode == 0, again.stderr
    tables = again.stdout[: again.stdout.index("figures:")]
    assert tables in done.stdout
    report = fesexo_cli("report", "--sessions", str(sessions), "--out", str(out), "--json", timeout_s=300)
    assert report.returncode == 0, report.stderr
    doc = json.loads(report.stdout)
    assert doc["n_subjects_in_group"] == 3
    for measure in ("mean_sq_tau_exo_nm2", "rms_error_deg"):
        assert set(doc["group"][measure]["per_condition"]) == set(CONDITIONS)
    for s in doc["subjects"]:
        assert all(s["conditions"][c]["complete_trials"] == 2 for c in CONDITIONS)
    assert all(
        (out / f"{name}.{ext}").stat().st_size > 0
        for name in ("position", "torque", "outcomes")
        for ext in ("png", "pdf")
    )


def test_study_refuses_a_hardware_protocol(tmp_path: Path, default_text: str) -> None:
    text = default_text.replace('kind = "sim"', 'kind = "hardware"', 1).replace(
        'port = "auto"', 'port = "/dev/ttyUSB0"'
    )
    proto = write_protocol(tmp_path, text)
    done = fesexo_cli(
        "study", "--subjects", "1", "--protocol", str(proto), "--sessions", str(tmp_path / "s"), timeout_s=120
    )
    assert done.returncode == 2 and "simulated rig" in done.stderr
    assert not (tmp_path / "s").exists()


def _state(pid: int) -> str | None:
    """The process's state letter from /proc (None once it is gone)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return None


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError):
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads processes from /proc")
def test_sigterm_stops_a_study_and_its_workers_promptly(tmp_path: Path) -> None:
    """SIGTERM reaches the study's process only; its workers must not run the study on alone."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "fesexo", "study", "--subjects", "4", "--jobs", "2", "--sessions",
         str(tmp_path / "sessions"), "--out", str(tmp_path / "reports")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    sessions, deadline = tmp_path / "sessions", time.monotonic() + 180
    while not any(sessions.glob("*.h5")) and time.monotonic() < deadline:
        time.sleep(0.5)  # until the workers are calibrating (a session file exists)
    workers = _children(proc.pid)  # the pool's workers (and multiprocessing's resource tracker)
    assert workers, "no worker processes were started"
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err[-2000:]
    assert "stopped by SIGTERM" in err
    deadline = time.monotonic() + 15
    while any(_state(w) not in (None, "Z", "X") for w in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert all(_state(w) in (None, "Z", "X") for w in workers), "workers still running the study"
