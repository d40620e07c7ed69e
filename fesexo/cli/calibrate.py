"""`fesexo calibrate`: the subject-setup wizard, one numbered step at a time, each step durable.

The work is ``fesexo.workflow.calibrate.calibrate``; this command supplies the operator's side."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from fesexo.cli.operator import RichOperator
from fesexo.cli.ui import CanChannelOpt, CanInterfaceOpt, StimulatorPortOpt, guarded, show_next
from fesexo.errors import ConfigError
from fesexo.hardware.connect import Wiring
from fesexo.protocol import load_protocol
from fesexo.session.store import STEPS, session_path, sessions_folder
from fesexo.workflow.calibrate import CalibrationResult
from fesexo.workflow.calibrate import calibrate as calibrate_subject


def calibrate(
    subject: Annotated[str, typer.Option("--subject", help="Subject id (also picks the virtual subject).")],
    protocol_file: Annotated[Path | None, typer.Option("--protocol", help="Protocol TOML file.")] = None,
    sessions: Annotated[Path, typer.Option("--sessions", help="Folder of session files.")] = Path("sessions"),
    yes: Annotated[bool, typer.Option("--yes", help="Accept every default (unattended runs).")] = False,
    step: Annotated[
        str | None, typer.Option("--step", help="Run one step: zero, gravity, recruitment or torque-map.")
    ] = None,
    redo: Annotated[bool, typer.Option("--redo", help="Repeat the --step even if it is done.")] = False,
    can_interface: CanInterfaceOpt = None,
    can_channel: CanChannelOpt = None,
    stimulator_port: StimulatorPortOpt = None,
) -> None:
    """Calibrate a subject step by step: details, joint zero, gravity, recruitment, torque map."""
    guarded(run_calibration)(
        subject, protocol_file, sessions, yes, step, redo, (can_interface, can_channel, stimulator_port)
    )


def run_calibration(
    subject: str,
    protocol_file: Path | None,
    sessions: Path,
    yes: bool,
    step: str | None,
    redo: bool,
    wiring: tuple[str | None, str | None, str | None] = (None, None, None),
) -> CalibrationResult:
    if not subject or any(c in subject for c in "/\\") or subject.startswith("."):
        raise ConfigError(
            f"subject id {subject!r} cannot name a session file", hint="use letters, digits, - or _"
        )
    if step is not None and step not in STEPS:
        raise ConfigError(f"--step {step!r} is not a calibration step", hint=f"use one of {', '.join(STEPS)}")
    if redo and step is None:
        raise ConfigError(
            "--redo needs --step", hint="say which step to repeat, e.g. --step recruitment --redo"
        )
    sessions_folder(sessions, create=True)  # before the first question: a file or read-only folder fails now
    protocol = load_protocol(protocol_file)
    path = session_path(sessions, subject)
    result = calibrate_subject(path, subject, protocol, RichOperator(yes), step, redo, Wiring(*wiring))
    if result.remaining:
        show_next(
            f"fesexo calibrate --subject {subject} --step {result.remaining[0]}", sessions, protocol_file
        )
    else:
        show_next(f"fesexo run --subject {subject}", sessions, protocol_file)
    return result
