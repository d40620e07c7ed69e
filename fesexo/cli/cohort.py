"""The terminal side of many subjects at once (`fesexo study`, `fesexo sweep`): the executor's tasks
with a progress row per subject, drawn from the tasks' own reports."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from fesexo.cli.ui import console
from fesexo.workflow.cohort import Executor, SubjectTask, TaskReport, units_done

# `--scheduler` of `fesexo study` and `fesexo sweep`
SchedulerOption = Annotated[
    str | None,
    typer.Option(
        "--scheduler",
        help="Run the subjects' tasks on the Dask cluster of this scheduler (tcp://HOST:8786); the "
        "sessions folder must be on storage its workers share. Needs fesexo[cluster].",
    ),
]


def run_with_progress(
    executor: Executor,
    tasks: Sequence[SubjectTask],
    per_task: int,
    finished: Callable[[SubjectTask], None] | None = None,
) -> dict[str, str]:
    """Run the tasks; each task's row shows its units done (calibration steps and trials) and what it
    does now, and ``finished`` is told of each task that reports itself done. Returns each label's
    error ('' for done)."""
    width = max([8, *(len(t.label) for t in tasks)])
    with Progress(
        TextColumn(f"{{task.description:<{width}}}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[state]}"),
        TimeElapsedColumn(),
        console=console,
    ) as progress:
        start = {t.label: units_done(t.path, t.subject) for t in tasks}
        total = per_task * len(tasks)
        overall = progress.add_task("all", total=total, completed=sum(start.values()), state="")
        rows = {
            t.label: progress.add_task(t.label, total=per_task, completed=start[t.label], state="waiting")
            for t in tasks
        }
        done = dict(start)
        by_label = {t.label: t for t in tasks}

        def report(r: TaskReport) -> None:
            if r.label not in rows:
                return
            if r.state == "done" and finished is not None:
                finished(by_label[r.label])
            done[r.label] = r.done
            state = {"done": "[green]done[/]", "failed": "[red]failed[/]"}.get(r.state, r.state)
            progress.update(rows[r.label], completed=r.done, state=f"{state} ({r.worker})")
            progress.update(overall, completed=sum(done.values()))

        return executor.run(tasks, report)
