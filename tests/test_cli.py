"""The command line: help, version, module entry point, and honest not-yet-available commands."""

from __future__ import annotations

import subprocess
import sys

from typer.testing import CliRunner

from fesexo import __version__
from fesexo.cli import app

runner = CliRunner()
COMMANDS = ["calibrate", "run", "report", "study", "rig", "session", "protocol"]


def test_help_lists_every_command() -> None:
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in COMMANDS:
        assert command in result.output


def test_version_prints_the_package_version() -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert __version__ in result.output


def test_python_dash_m_fesexo_runs_the_cli() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "fesexo", "--version"], capture_output=True, text=True, check=False
    )
    assert done.returncode == 0
    assert f"fesexo {__version__}" in done.stdout


def test_unknown_command_is_a_usage_error() -> None:
    result = runner.invoke(app, ["frobnicate"])
    assert result.exit_code == 2
