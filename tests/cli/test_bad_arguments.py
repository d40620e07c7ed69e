"""Every command with wrong arguments: one clear error line, exit code 2, nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from fesexo.cli import app

S = ["--sessions", "sessions"]
BAD_ARGUMENTS: dict[str, list[str]] = {
    "unknown command": ["frobnicate"],
    "unknown root option": ["--colour"],
    "calibrate without --subject": ["calibrate", *S],
    "calibrate --subject without a value": ["calibrate", "--subject"],
    "calibrate a subject id that is a path": ["calibrate", "--subject", "../elsewhere", "--yes", *S],
    "calibrate an empty subject id": ["calibrate", "--subject", "", "--yes", *S],
    "calibrate an unknown step": ["calibrate", "--subject", "S01", "--step", "wobble", "--yes", *S],
    "calibrate --redo without --step": ["calibrate", "--subject", "S01", "--redo", "--yes", *S],
    "calibrate a missing protocol file": ["calibrate", "--subject", "S01", "--protocol", "no.toml", *S],
    "calibrate with a stray argument": ["calibrate", "--subject", "S01", "extra", *S],
    "run without --subject": ["run", *S],
    "run an unknown condition": ["run", "--subject", "S01", "--condition", "fast", *S],
    "run a declared condition its schedule does not run": [
        "run",
        "--subject",
        "S01",
        "--condition",
        "mpc-fes-da",
        *S,
    ],
    "run zero trials": ["run", "--subject", "S01", "--trials", "0", *S],
    "run a non-numeric number of trials": ["run", "--subject", "S01", "--trials", "some", *S],
    "run a subject id with a slash": ["run", "--subject", "a/b", *S],
    "run an uncalibrated subject": ["run", "--subject", "S01", *S],
    "run with a missing protocol file": ["run", "--subject", "S01", "--protocol", "no.toml", *S],
    "report a missing file": ["report", "missing.h5", "--out", "reports"],
    "report an empty sessions folder": ["report", "--sessions", "nowhere", "--out", "reports"],
    "study without --subjects": ["study", *S],
    "study of zero subjects": ["study", "--subjects", "0", *S],
    "study with zero jobs": ["study", "--subjects", "2", "--jobs", "0", *S],
    "study with a negative seed": ["study", "--subjects", "2", "--seed", "-1", *S],
    "study of a non-numeric number of subjects": ["study", "--subjects", "few", *S],
    "study with a missing protocol file": ["study", "--subjects", "2", "--protocol", "no.toml", *S],
    "rig without a sub-command option": ["rig", "check", "--bogus"],
    "rig check with a missing protocol file": ["rig", "check", "--protocol", "no.toml"],
    "rig serve with a missing protocol file": ["rig", "serve", "--protocol", "no.toml"],
    "session show without a subject": ["session", "show", *S],
    "session show of a missing session": ["session", "show", "S99", *S],
    "session show of a subject id that is a path": ["session", "show", "../S99", *S],
    "protocol check without a file": ["protocol", "check"],
    "protocol check of a missing file": ["protocol", "check", "no.toml"],
    "protocol show of a missing file": ["protocol", "show", "extra"],
    "protocol show with a stray argument": ["protocol", "show", "a.toml", "extra"],
}


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.mark.parametrize("case", list(BAD_ARGUMENTS))
def test_wrong_arguments_get_one_error_line_exit_code_2_and_nothing_written(
    case: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # default folders (sessions/, reports/) would appear here
    result = CliRunner().invoke(app, BAD_ARGUMENTS[case])
    assert result.exit_code == 2, (result.exit_code, result.output)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ") and " — fix: " in lines[0], lines[0]
    assert result.stdout.strip() == ""
    assert _tree(tmp_path) == []
