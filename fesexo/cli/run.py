"""`fesexo run`: the randomized trials of a calibrated subject, each trial durable before the next.

The work is ``fesexo.workflow.trials.run_schedule``; this command supplies the operator's side."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from fesexo.cli.operator import RichOperator
from fesexo.cli.ui import CanChannelOpt, CanInterfaceOpt, StimulatorPortOpt, guarded, show_next
from fesexo.errors import ConfigError
from fesexo.hardware.connect import Wiring
from fesexo.hardware.trace import TRACE_FORMATS
from fesexo.protocol import load_protocol
from fesexo.session.store import Session, session_path, sessions_folder
from fesexo.workflow.trials import ScheduleResult, check_condition, run_schedule


def run(
    subject: Annotated[str, typer.Option("--subject", help="Subject id.")],
    condition: Annotated[
        str | None, typer.Option("--condition", help="Run the next trial of this condition only.")
    ] = None,
    trials: Annotated[
        int | None, typer.Option("--trials", min=1, help="Run at most this many trials.")
    ] = None,
    sessions: Annotated[Path, typer.Option("--sessions", help="Folder of session files.")] = Path("sessions"),
    protocol_file: Annotated[Path | None, typer.Option("--protocol", help="Protocol TOML file.")] = None,
    realtime: Annotated[
        bool, typer.Option("--realtime", help="Run the simulated rig on the wall clock.")
    ] = False,
    yes: Annotated[bool, typer.Option("--yes", help="Confirm rest breaks automatically.")] = False,
    can_interface: CanInterfaceOpt = None,
    can_channel: CanChannelOpt = None,
    stimulator_port: StimulatorPortOpt = None,
    wire_trace: Annotated[
        str | None,
        typer.Option(
            "--wire-trace",
            help="Record every CAN frame and stimulator byte into a log beside the session: blf or asc.",
        ),
    ] = None,
) -> None:
    """Run the randomized trials of a calibrated subject (or the next trial of one condition)."""
    guarded(run_trials)(
        subject,
        condition,
        trials,
        sessions,
        protocol_file,
        realtime,
        yes,
        Wiring(can_interface, can_channel, stimulator_port),
        wire_trace,
    )


def run_trials(
    subject: str,
    condition: str | None,
    trials: int | None,
    sessions: Path,
    protocol_file: Path | None,
    realtime: bool,
    yes: bool,
    wiring: Wiring | None = None,
    wire_trace: str | None = None,
) -> ScheduleResult:
    if wire_trace is not None and wire_trace not in TRACE_FORMATS:
        raise ConfigError(
            f"--wire-trace {wire_trace!r} is not a trace format",
            hint=f"use one of {', '.join(TRACE_FORMATS)}",
        )
    protocol = load_protocol(protocol_file)
    check_condition(protocol, condition)
    sessions_folder(sessions, create=False)
    session = Session.open(session_path(sessions, subject), subject)
    result = run_schedule(
        session, protocol, RichOperator(yes), condition, trials, realtime, wiring, wire_trace
    )
    if result.trials_left:
        show_next(f"fesexo run --subject {subject}", sessions, protocol_file)
    else:
        show_next("fesexo report", sessions)
    return result
