"""`fesexo study`: a whole virtual study, unattended, on the simulated rig, then its report.

Each virtual subject is one task of the cohort executor (fesexo.workflow.cohort): calibrated and taken
through its 20 trials with exactly the code paths of `fesexo calibrate --yes` and `fesexo run --yes`, in
a local worker process (up to --jobs at once) or on a Dask cluster (--scheduler). Every finished step and
trial is durable in the subject's session file, so rerunning the command resumes the study.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import queue
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from fesexo.cli.cohort import SchedulerOption, run_with_progress
from fesexo.cli.report_folder import report_folder
from fesexo.cli.ui import console, err_console, guarded
from fesexo.errors import ConfigError, SessionError
from fesexo.protocol import Protocol, load_protocol
from fesexo.session.store import session_path, sessions_folder
from fesexo.workflow.cohort import SubjectTask, executor_for, units_total, virtual_subject_ids

if TYPE_CHECKING:
    from fesexo.analysis.report import SubjectReader

subject_ids = virtual_subject_ids  # (the name the study's tests and tools know)


def seeded_protocol(protocol: Protocol, seed: int, folder: Path) -> Path:
    """A copy of the protocol whose cohort_seed is `seed`, written into folder (the study's record)."""
    return protocol.derive({"rig.cohort_seed": seed}).save(folder / f"{protocol.path.stem}-seed{seed}.toml")


class _ReportMeanwhile:
    """The report's work that need not wait for the last subject, on a thread while the subjects run,
    neither before their workers start nor after they end: loading its modules (matplotlib, statsmodels,
    pandas: ~1.4 s), then reading each subject's session as the subject finishes (~0.14 s each). A
    failure here is left to the report itself, which reads that file again and says what is wrong."""

    def __init__(self) -> None:
        self._finished: queue.SimpleQueue[Path | None] = queue.SimpleQueue()
        self._reader: SubjectReader | None = None
        self._thread = threading.Thread(target=self._work, name="fesexo-report-meanwhile", daemon=True)
        self._thread.start()

    def finished(self, task: SubjectTask) -> None:
        self._finished.put(task.path)

    def _work(self) -> None:
        with contextlib.suppress(Exception):
            importlib.import_module("fesexo.cli.report")
            from fesexo.analysis.report import SubjectReader

            self._reader = SubjectReader()
        while (path := self._finished.get()) is not None:
            if self._reader is not None:
                with contextlib.suppress(Exception):
                    self._reader(path)

    def reader(self) -> SubjectReader | None:
        """Once the reads handed over are done: the reader that keeps them (None if it failed to load)."""
        self._finished.put(None)
        self._thread.join()
        return self._reader


def run_study(
    subjects: int,
    seed: int | None,
    sessions: Path,
    jobs: int,
    protocol_file: Path | None,
    out: Path | None,
    scheduler: str | None = None,
) -> int:
    sessions_folder(sessions, create=True)  # a file or a read-only folder fails before any work
    figures = report_folder(sessions, out)
    protocol = load_protocol(protocol_file)
    if protocol.rig.kind != "sim":
        raise ConfigError(
            f"{protocol.path} names a {protocol.rig.kind} rig; a study runs on the simulated rig",
            hint='use a protocol with [rig] kind = "sim", or run fesexo calibrate/run per subject',
        )
    if seed is not None and seed != protocol.rig.cohort_seed:
        protocol_file = seeded_protocol(protocol, seed, sessions)
        protocol = load_protocol(protocol_file)
    ids = subject_ids(subjects)
    console.print(
        f"study: {subjects} virtual subjects (cohort seed {protocol.rig.cohort_seed}), "
        + (f"on the Dask cluster at {scheduler}" if scheduler else f"{jobs} at a time")
        + f", sessions in {sessions}"
    )
    started = time.monotonic()
    meanwhile = _ReportMeanwhile()
    # absolute paths: a cluster's workers need not share this process's working directory
    source = str(Path(protocol_file if protocol_file is not None else protocol.path).resolve())
    tasks = [SubjectTask(s, s, source, str(sessions.resolve())) for s in ids]
    results = run_with_progress(
        executor_for(scheduler, jobs), tasks, units_total(protocol), finished=meanwhile.finished
    )
    errors = {label: why for label, why in results.items() if why}
    console.print(f"study finished in {time.monotonic() - started:.0f} s")
    for s, why in errors.items():
        err_console.print(f"[bold red]error:[/] {s}: {why}", highlight=False, soft_wrap=True)
    paths = [session_path(sessions, s) for s in ids if session_path(sessions, s).exists()]
    if not paths:
        raise SessionError("no subject finished", hint="see the errors above")
    read = meanwhile.reader()
    # (loaded by now; an import error is raised here)
    from fesexo.analysis.report import SubjectReader
    from fesexo.cli.report import produce_report

    code = produce_report(paths, figures, as_json=False, read=read or SubjectReader())
    return 2 if errors else code


def study(
    subjects: Annotated[int, typer.Option("--subjects", min=1, max=999, help="Number of virtual subjects.")],
    seed: Annotated[
        int | None, typer.Option("--seed", min=0, help="Cohort seed (default: the protocol's).")
    ] = None,
    sessions: Annotated[Path, typer.Option("--sessions", help="Folder of session files.")] = Path("sessions"),
    jobs: Annotated[
        int | None, typer.Option("--jobs", min=1, help="Subjects run in parallel (default: the cores).")
    ] = None,
    protocol_file: Annotated[Path | None, typer.Option("--protocol", help="Protocol TOML file.")] = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Folder for the report's figures (default: report/ beside the sessions)."),
    ] = None,
    scheduler: SchedulerOption = None,
) -> None:
    """Run a whole virtual study on the simulated rig (calibration and 20 trials per subject), then report."""
    code = guarded(run_study)(
        subjects, seed, sessions, jobs or os.cpu_count() or 1, protocol_file, out, scheduler
    )
    if code:
        raise typer.Exit(code)
