"""The command line's operator: prompts that re-ask on a bad answer, tables, progress bars and the
live view of a trial; with ``--yes`` every question takes its default."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import typer
from rich.live import Live
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text

from fesexo.cli.ui import console
from fesexo.loop import Recording
from fesexo.trial.runner import TrialData
from fesexo.workflow.operator import Progress as ProgressCallback
from fesexo.workflow.operator import SampleView

STYLES = {"good": "green", "warning": "yellow", "error": "red"}


class RichOperator:
    """The operator at the terminal (``fesexo.workflow.operator.Operator``)."""

    def __init__(self, yes: bool) -> None:
        self.yes = yes

    def say(self, text: str, level: str = "info") -> None:
        style = STYLES.get(level)
        console.print(f"[{style}]{escape(text)}[/]" if style else escape(text), highlight=False)

    def confirm(self, question: str, default: bool = True, subject: bool = False) -> bool:
        if self.yes and not subject:
            return default
        return bool(typer.confirm(question, default=default))

    def choose(self, question: str, options: Sequence[str], default: str) -> str:
        if self.yes:
            return default
        while True:
            text = str(typer.prompt(f"{question} [{'/'.join(options)}]", default=default)).strip().lower()
            if text in options:
                return text
            console.print(f"[red]'{escape(text)}' is not one of {', '.join(options)}[/]")

    def number(self, question: str, default: float, lo: float, hi: float, unit: str) -> float:
        if self.yes:
            return default
        while True:
            text = typer.prompt(f"{question} ({unit}, {lo:g}–{hi:g})", default=f"{default:g}")
            try:
                value = float(text)
            except ValueError:
                console.print(f"[red]'{escape(text)}' is not a number[/] — type a number in {unit}")
                continue
            if not math.isfinite(value) or not lo <= value <= hi:
                console.print(
                    f"[red]{text} is out of range[/] — it must lie between {lo:g} and {hi:g} {unit}"
                )
                continue
            return value

    def table(self, title: str, columns: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
        table = Table(title=title, header_style="bold")
        for column in columns:
            table.add_column(column)
        for row in rows:
            table.add_row(*row)
        console.print(table)

    def step(self, number: int, total: int, title: str) -> None:
        console.rule(f"[bold]Step {number}/{total} — {escape(title)}")

    @contextmanager
    def progress(self, description: str) -> Iterator[ProgressCallback]:
        # drawn when the work reports progress (between a rig's segments), never by a refresh thread
        # of its own: a thread that takes the GIL makes a 1 kHz loop late on the wall clock
        with Progress(
            TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
            TimeElapsedColumn(), console=console, auto_refresh=False,
        ) as bar:  # fmt: skip
            task = bar.add_task(description, total=1.0)
            yield lambda fraction: bar.update(task, completed=fraction, refresh=True)
            bar.update(task, completed=1.0, refresh=True)

    @contextmanager
    def trial_view(self, header: str) -> Iterator[SampleView | None]:
        text = Text(header)
        last = [0.0]

        def on_sample(k: int, d: TrialData, rec: Recording) -> None:
            now = time.perf_counter()
            if k == 0 or now - last[0] < 0.1:
                return
            last[0] = now
            text.plain = live_line(header, k - 1, d, rec)  # the loop's last recorded sample

        with Live(text, console=console, refresh_per_second=4, transient=True):
            yield on_sample


def live_line(header: str, k: int, d: TrialData, rec: Recording) -> str:
    """The live view's line for sample k: the joint as measured, the drive's torque, what was sent."""
    return (
        f"{header}  t {d.t[k]:5.2f} s  θ {math.degrees(rec.theta[k]):6.1f}°  "
        f"θ_d {math.degrees(d.theta_d[k]):6.1f}°  "
        f"τ_exo {rec.tau_exo[k]:+5.2f} N·m  τ_fes {d.tau_fes_cmd[k]:+5.2f} N·m  "
        f"pw {rec.pw_biceps[k] * 1e6:3.0f}/{rec.pw_triceps[k] * 1e6:3.0f} µs"
    )
