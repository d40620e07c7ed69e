"""`fesexo report`: its numbers against an independent computation from the raw session datasets."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

import fesexo.analysis.report as report_module
from fesexo.analysis.metrics import SubjectResults, read_subject
from fesexo.analysis.report import build_report, to_json
from fesexo.cli import app
from fesexo.session.store import Session
from fesexo.workflow.trials import write_trial
from tests.analysis.synthetic import synthetic_session, synthetic_trial

CONDITIONS = ("pd", "pd-fes", "mpc", "mpc-fes")
# (rms error in rad, exo torque in N·m): FES halves the exo torque, MPC tracks better
EFFECTS = {"pd": (0.012, 1.6), "pd-fes": (0.013, 0.8), "mpc": (0.006, 1.7), "mpc-fes": (0.007, 0.6)}
runner = CliRunner()


def _report(*args: str) -> tuple[int, dict[str, Any] | None, str]:
    result = runner.invoke(app, ["report", *args, "--json"])
    try:
        doc = json.loads(result.stdout)
    except json.JSONDecodeError:
        doc = None
    return result.exit_code, doc, result.stderr


def _independent(path: Path) -> dict[str, tuple[float, float, int]]:
    """Per condition (mean of mean τ_exo², mean of RMS error in deg, aborted count), with h5py only."""
    sq: dict[str, list[float]] = {}
    rms: dict[str, list[float]] = {}
    aborted: dict[str, int] = {}
    with h5py.File(path, "r") as f:
        for g in f["trials"].values():
            c = g.attrs["condition"]
            if g.attrs["status"] != "complete":
                aborted[c] = aborted.get(c, 0) + 1
                continue
            task = g["phase"][()] == 1
            err = g["theta"][()][task] - g["theta_d"][()][task]
            sq.setdefault(c, []).append(float(np.mean(g["tau_exo"][()][task] ** 2)))
            rms.setdefault(c, []).append(math.degrees(math.sqrt(float(np.mean(err**2)))))
    return {c: (float(np.mean(sq[c])), float(np.mean(rms[c])), aborted.get(c, 0)) for c in sq}


@pytest.fixture
def four_subjects(tmp_path: Path) -> Path:
    for i in range(4):
        synthetic_session(tmp_path, f"S{i + 1:02d}", EFFECTS, seed=i, aborted=("mpc",) if i == 0 else ())
    return tmp_path


def test_report_numbers_equal_an_independent_computation(four_subjects: Path, tmp_path: Path) -> None:
    code, doc, _ = _report("--sessions", str(four_subjects), "--out", str(tmp_path / "figs"))
    assert code == 0 and doc is not None
    expected = {p.stem: _independent(p) for p in sorted(four_subjects.glob("*.h5"))}
    assert [s["subject"] for s in doc["subjects"]] == list(expected)
    for s in doc["subjects"]:
        truth = expected[s["subject"]]
        for c in CONDITIONS:
            got = s["conditions"][c]
            assert got["mean_sq_tau_exo_nm2"] == pytest.approx(truth[c][0], rel=1e-12)
            assert got["rms_error_deg"] == pytest.approx(truth[c][1], rel=1e-12)
            assert got["normalized_sq_tau_exo"] == pytest.approx(truth[c][0] / truth["pd"][0], rel=1e-12)
            assert got["aborted_trials"] == truth[c][2]
            assert got["complete_trials"] == 2
    group = doc["group"]
    for c in CONDITIONS:
        for measure, k in (("mean_sq_tau_exo_nm2", 0), ("rms_error_deg", 1)):
            x = np.array([expected[s][c][k] for s in expected])
            summary = group[measure]["per_condition"][c]
            assert summary["mean"] == pytest.approx(x.mean(), rel=1e-12)
            assert summary["sem"] == pytest.approx(x.std(ddof=1) / 2.0, rel=1e-9)
        norm = np.array([expected[s][c][0] / expected[s]["pd"][0] for s in expected])
        assert group["normalized_sq_tau_exo"]["per_condition"][c]["mean"] == pytest.approx(norm.mean())
    # the known effects are found: FES halves the squared torque, MPC lowers the error
    fes = {r["effect"]: r for r in group["mean_sq_tau_exo_nm2"]["anova"]}["fes"]
    assert fes["p"] < 0.01
    ctl = {r["effect"]: r for r in group["rms_error_deg"]["anova"]}["controller"]
    assert ctl["p"] < 0.01


def test_json_is_complete_and_figures_are_written(four_subjects: Path, tmp_path: Path) -> None:
    out = tmp_path / "figs"
    code, doc, _ = _report("--sessions", str(four_subjects), "--out", str(out))
    assert code == 0 and doc is not None
    assert doc["n_subjects_in_group"] == 4 and doc["group_missing"] is None and doc["skipped_files"] == []
    for measure in ("mean_sq_tau_exo_nm2", "rms_error_deg"):
        m = doc["group"][measure]
        assert set(m["per_condition"]) == set(CONDITIONS)
        assert [r["effect"] for r in m["anova"]] == ["controller", "fes", "controller × fes"]
        assert len(m["paired_t_tests"]) == 4
        assert all(
            {"p", "p_bonferroni", "significant", "cohens_dz", "t", "df"} <= set(t)
            for t in m["paired_t_tests"]
        )
    names = sorted(p.name for p in out.iterdir() if p.name != "report-sources.json")
    assert names == sorted(f"{n}.{e}" for n in ("position", "torque", "outcomes") for e in ("png", "pdf"))
    assert (out / "report-sources.json").is_file()  # which sessions these figures belong to
    assert all((out / n).stat().st_size > 1000 for n in names)


def test_terminal_report_has_the_controller_by_fes_tables(four_subjects: Path, tmp_path: Path) -> None:
    result = runner.invoke(
        app,
        ["report", "--sessions", str(four_subjects), "--out", str(tmp_path / "f")],
        env={"COLUMNS": "200"},
    )
    assert result.exit_code == 0, result.output
    for text in (
        "without FES",
        "with FES",
        "difference",
        "p (Bonferroni)",
        "repeated-measures ANOVA",
        "MPC − PD",
    ):
        assert text in result.stdout
    assert "1 aborted trial(s) excluded" in result.stdout


def test_fewer_than_three_subjects_report_per_subject_numbers_and_say_why(tmp_path: Path) -> None:
    for i in range(2):
        synthetic_session(tmp_path, f"S{i:02d}", EFFECTS, seed=i)
    code, doc, _ = _report("--sessions", str(tmp_path), "--out", str(tmp_path / "f"))
    assert code == 0 and doc is not None
    assert doc["group"] is None and "at least 3 subjects" in doc["group_missing"]
    assert len(doc["subjects"]) == 2 and doc["subjects"][0]["conditions"]["pd"]["mean_sq_tau_exo_nm2"] > 0


def test_a_subject_missing_a_condition_is_left_out_of_the_group_with_the_reason(tmp_path: Path) -> None:
    for i in range(3):
        synthetic_session(tmp_path, f"S{i:02d}", EFFECTS, seed=i)
    synthetic_session(tmp_path, "S09", {c: EFFECTS[c] for c in ("pd", "pd-fes", "mpc")}, seed=9)
    code, doc, _ = _report("--sessions", str(tmp_path), "--out", str(tmp_path / "f"))
    assert code == 0 and doc is not None
    s09 = next(s for s in doc["subjects"] if s["subject"] == "S09")
    assert not s09["in_group_statistics"] and "mpc-fes" in s09["excluded_because"]
    assert doc["n_subjects_in_group"] == 3


def test_empty_and_corrupt_files_are_named_and_the_others_still_reported(
    four_subjects: Path, tmp_path: Path
) -> None:
    (four_subjects / "empty.h5").write_bytes(b"")
    (four_subjects / "garbage.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(range(256)) * 8)
    with h5py.File(four_subjects / "foreign.h5", "w") as f:
        f["x"] = 1
    code, doc, err = _report("--sessions", str(four_subjects), "--out", str(tmp_path / "f"))
    assert code == 2 and doc is not None
    assert len(doc["subjects"]) == 4 and doc["n_subjects_in_group"] == 4
    skipped = {Path(s["file"]).name for s in doc["skipped_files"]}
    assert skipped == {"empty.h5", "garbage.h5", "foreign.h5"}
    lines = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(lines) == 3 and all("skipped" in line for line in lines)


def test_no_session_files_is_one_clear_error(tmp_path: Path) -> None:
    out = tmp_path / "figures"
    result = runner.invoke(app, ["report", "--sessions", str(tmp_path), "--out", str(out)])
    assert result.exit_code == 2
    assert "no session files" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_a_kept_reading_is_used_until_its_session_changes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = synthetic_session(tmp_path, "S01", EFFECTS, seed=1)
    reads: list[Path] = []

    def counted(p: Path) -> SubjectResults:
        reads.append(p)
        return read_subject(p)

    monkeypatch.setattr(report_module, "read_subject", counted)
    reader = report_module.SubjectReader()
    first = reader(path)
    assert reader(tmp_path / "." / "S01.h5") is first and len(reads) == 1  # the same file, however named
    # a trial more (a durable update replaces the file): read again, and it counts
    store = Session.open(path)
    rng = np.random.default_rng(7)
    write_trial(store, 99, 8, synthetic_trial("pd", 0.01, 1.5, rng, fes=False), [])
    again = reader(path)
    assert len(reads) == 2 and again.count("pd") == first.count("pd") + 1
    assert reader(path) is again and len(reads) == 2


def test_a_report_read_through_kept_readings_equals_one_read_afresh(four_subjects: Path) -> None:
    paths = sorted(four_subjects.glob("*.h5"))
    reader = report_module.SubjectReader()
    for p in paths[:2]:  # what a study reads while its last subjects run
        reader(p)
    assert to_json(build_report(paths, reader)) == to_json(build_report(paths))
