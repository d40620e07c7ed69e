"""`fesexo study`: a whole virtual study from an empty folder, then its report."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import pytest

from tests.conftest import fesexo_cli, write_protocol

pytestmark = pytest.mark.slow


def test_a_three_subject_study_completes_from_an_empty_folder(tmp_path: Path) -> None:
    sessions, out = tmp_path / "sessions", tmp_path / "reports"
    done = fesexo_cli(
        "study",
        "--subjects",
        "3",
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
            assert sorted(h["calibration"]) == ["gravity", "recruitment", "torque_map"]
            statuses = [g.attrs["status"] for g in h["trials"].values()]
            assert statuses.count("complete") == 20
    report = fesexo_cli("report", "--sessions", str(sessions), "--out", str(out), "--json", timeout_s=300)
    assert report.returncode == 0, report.stderr
    doc = json.loads(report.stdout)
    assert doc["n_subjects_in_group"] == 3
    for measure in ("mean_sq_tau_exo_nm2", "rms_error_deg"):
        assert set(doc["group"][measure]["per_condition"]) == {"pd", "pd-fes", "mpc", "mpc-fes"}
    for s in doc["subjects"]:
        assert all(s["conditions"][c]["complete_trials"] == 5 for c in ("pd", "pd-fes", "mpc", "mpc-fes"))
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
