"""Session files that are not what they should be: one clear error line, exit 2, nothing written."""

from __future__ import annotations

import hashlib
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import pytest
from typer.testing import CliRunner

from fesexo.cli import app
from tests.conftest import SUBJECTS

pytestmark = pytest.mark.slow
runner = CliRunner()


def _other_subject(src: Path, dest: Path) -> None:
    shutil.copy(src, dest)  # S11's file under another subject's name


def _truncated(src: Path, dest: Path) -> None:
    dest.write_bytes(src.read_bytes()[: src.stat().st_size // 2])


def _foreign(_src: Path, dest: Path) -> None:
    with h5py.File(dest, "w") as f:
        f["data"] = [1, 2, 3]


def _newer_format(src: Path, dest: Path) -> None:
    shutil.copy(src, dest)
    with h5py.File(dest, "r+") as f:
        f.attrs["format_version"] = 99
        f["subject"].attrs["id"] = dest.stem


def _garbage(_src: Path, dest: Path) -> None:
    dest.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00\xff" * 500)


BAD: dict[str, tuple[Callable[[Path, Path], None], str]] = {
    "another subject's file": (_other_subject, "belongs to subject"),
    "a truncated file": (_truncated, "not a readable HDF5 file"),
    "a foreign HDF5 file": (_foreign, "not a fesexo session file"),
    "a newer format version": (_newer_format, "session format 99"),
    "garbage bytes": (_garbage, "not a readable HDF5 file"),
}
COMMANDS = {
    "run": ["run", "--subject", "X01", "--yes"],
    "calibrate": ["calibrate", "--subject", "X01", "--yes"],
    "session show": ["session", "show", "X01"],
}


def _state(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("bad", list(BAD))
def test_a_bad_session_file_is_refused_with_one_line_and_nothing_written(
    bad: str, command: str, calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path
) -> None:
    make, message = BAD[bad]
    sessions = tmp_path / "sessions"
    sessions.mkdir()
    make(calibrated[SUBJECTS[0]][1], sessions / "X01.h5")
    before = _state(sessions)
    result = runner.invoke(app, [*COMMANDS[command], "--sessions", str(sessions)])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], result.stderr
    assert "fix:" in lines[0]
    assert _state(sessions) == before  # nothing written, nothing removed
