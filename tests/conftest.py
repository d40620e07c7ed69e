"""Shared fixtures: the default protocol and helpers to write modified protocol files."""

from __future__ import annotations

from pathlib import Path

import pytest

from fesexo.protocol import Protocol, default_protocol_path, load_protocol


@pytest.fixture(scope="session")
def protocol() -> Protocol:
    return load_protocol()


@pytest.fixture(scope="session")
def default_text() -> str:
    return default_protocol_path().read_text(encoding="utf-8")


def write_protocol(tmp_path: Path, text: str, name: str = "study.toml") -> Path:
    """Write protocol text beside a copy of the default trajectory file."""
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    csv = default_protocol_path().parent / "cup_task_elbow.csv"
    (tmp_path / csv.name).write_bytes(csv.read_bytes())
    return path
