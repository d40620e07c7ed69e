"""The `fesexo` command line: one Typer app with a sub-command per job.

Each sub-command's module is imported only when that command runs (or its own help is asked for):
loading them all pulls in scipy, CasADi, scikit-learn and matplotlib, about two seconds, which
`fesexo --version`, `fesexo --help` and shell completion of the command names must not pay.
"""

from __future__ import annotations

from typing import Annotated

import typer

from fesexo import __version__
from fesexo.cli.ui import LazyCommands, interrupted, options

# name -> (module, attribute: a Typer app or a command function, one-line help for the root listing)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "calibrate": (
        "fesexo.cli.calibrate",
        "calibrate",
        "Calibrate a subject step by step: details, joint zero, gravity, recruitment, torque map.",
    ),
    "run": (
        "fesexo.cli.run",
        "run",
        "Run the randomized trials of a calibrated subject (or the next trial of one condition).",
    ),
    "report": (
        "fesexo.cli.report",
        "report",
        "Summarize sessions: squared exo torque and RMS error per condition, statistics, figures.",
    ),
    "study": (
        "fesexo.cli.study",
        "study",
        "Run a whole virtual study on the simulated rig (calibration and 20 trials per subject), "
        "then report.",
    ),
    "sweep": (
        "fesexo.cli.sweep",
        "sweep",
        "Sweep protocol changes over a virtual cohort (local or on a Dask cluster): summary, Pareto figure.",
    ),
    "rig": ("fesexo.cli.rig", "app", "Check the rig the protocol names, or serve the simulated rig."),
    "session": ("fesexo.cli.session", "app", "Inspect session files."),
    "protocol": (
        "fesexo.cli.protocol",
        "app",
        "Validate and print study protocols (TOML files under protocols/).",
    ),
}


class FesexoCommands(LazyCommands):
    lazy = COMMANDS


app = typer.Typer(
    name="fesexo",
    help="Hybrid FES + exoskeleton elbow experiments: calibrate a subject, run the trials, report.",
    no_args_is_help=True,
    cls=FesexoCommands,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"fesexo {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
    debug: Annotated[bool, typer.Option("--debug", help="Show full tracebacks on errors.")] = False,
) -> None:
    options.debug = debug


def run_app() -> None:
    """Run the CLI; a Ctrl-C anywhere outside the rig's supervision ends it with one line and 130."""
    try:
        app()
    except KeyboardInterrupt:
        interrupted()


def main() -> None:
    """Console-script entry point (see fesexo.__main__, which also covers start-up)."""
    from fesexo.__main__ import main as entry

    entry()
