"""Many virtual subjects at once: one task per subject (its calibration, then its schedule), run by
local worker processes or on a Dask distributed cluster, with progress reported by the tasks.

A task is resumable by construction: every finished calibration step and trial is durable in the
subject's session file, and a task that starts again (a rerun of the command, or a cluster rerunning
it after its worker died) continues from there. A worker killed mid-write leaves the file whole (the
session store's atomic update); what it was running is rerun, at most ``RERUNS`` times.
"""

from __future__ import annotations

import dataclasses
import importlib
import multiprocessing
import os
import queue
import socket
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from typing import Protocol as Interface

from fesexo.errors import ConfigError, FesexoError, OperatorStop, SessionError
from fesexo.protocol import Protocol, load_protocol
from fesexo.session.store import STEPS, Session, session_path
from fesexo.workflow.operator import SampleView, Unattended

RERUNS = 2  # a subject whose worker died is run again this many times, then reported failed
POLL_S = 0.2  # how often an executor looks at its workers when no report comes
TERMINATE_GRACE_S = 5.0  # Ctrl-C / SIGTERM: how long a worker may take to reach its safe state
PROGRESS_TOPIC = "fesexo-progress"  # the Dask event topic the tasks report on


@dataclass(frozen=True)
class SubjectTask:
    """One virtual subject of a study or of one sweep point. Paths are strings (a task crosses
    processes and hosts); on a cluster they must name storage every worker shares."""

    label: str  # how progress and errors name it: "V03", or "r_du_fes=10/V03" in a sweep
    subject: str
    protocol_file: str
    sessions: str
    # a session of the same subject under a protocol that calibrates alike, whose calibration this task's
    # new session starts from when it is complete (a sweep's other points; '' for none)
    calibration_from: str = ""

    @property
    def path(self) -> Path:
        return session_path(Path(self.sessions), self.subject)


@dataclass(frozen=True)
class TaskReport:
    """What a task says about itself: how far its subject is, what it does now, where it runs."""

    label: str
    done: int  # finished calibration steps plus complete trials (of units_total)
    state: str
    worker: str  # host:pid of the process running it


Report = Callable[[TaskReport], None]
StopRequested = Callable[[], bool]  # the task's operator has asked it to stop (checked between steps)


def _never() -> bool:
    return False


def virtual_subject_ids(n: int) -> list[str]:
    """The cohort's first n virtual subjects, V01 … (zero-padded to the cohort's size)."""
    width = max(2, len(str(n)))
    return [f"V{i:0{width}d}" for i in range(1, n + 1)]


def units_total(protocol: Protocol) -> int:
    """A subject's units of work: its calibration steps and its scheduled trials."""
    return len(STEPS) + protocol.schedule.repetitions * len(protocol.schedule.conditions)


def units_done(path: Path, subject: str) -> int:
    """Finished calibration steps plus complete trials, as the session file says (0: no file yet)."""
    if not path.exists():
        return 0
    try:
        session = Session.open(path, subject)
        return len(session.steps_done()) + sum(
            1 for _, status in session.trial_statuses() if status == "complete"
        )
    except (SessionError, OSError, KeyError):
        return 0


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


class _Reporting(Unattended):
    """An unattended operator that reports the task's progress at each step and each trial, and stops
    the task there once its own operator asks (the step or trial before it is durable, the next one
    has not begun)."""

    def __init__(self, task: SubjectTask, report: Report, stop_requested: StopRequested = _never) -> None:
        super().__init__()
        self._task, self._report, self._stop_requested = task, report, stop_requested

    def tell(self, state: str) -> None:
        t = self._task
        self._report(TaskReport(t.label, units_done(t.path, t.subject), state, _worker_name()))

    def check_stop(self) -> None:
        if self._stop_requested():
            raise OperatorStop(
                "stopped by the operator of the study or sweep",
                hint="rerun the same command: each subject resumes where it stopped",
            )

    def step(self, number: int, total: int, title: str) -> None:
        self.check_stop()
        super().step(number, total, title)
        self.tell(f"calibrating: {title}")

    @contextmanager
    def trial_view(self, header: str) -> Iterator[SampleView | None]:
        self.check_stop()
        self.tell(header)
        yield None


def run_subject(task: SubjectTask, report: Report, stop_requested: StopRequested = _never) -> str:
    """Calibrate the task's virtual subject and run its schedule, resuming what its session file holds;
    '' when done, else the error's one line (with its fix). ``stop_requested`` is asked before each
    calibration step and each trial: once it says so, the task ends there ("stopped")."""
    # imported by the process that runs the task: a study's parent only hands tasks out, and its
    # workers start sooner when it does not first load the rig, the controllers and the fits (~0.7 s)
    from fesexo.workflow.calibrate import calibrate
    from fesexo.workflow.trials import run_schedule

    operator = _Reporting(task, report, stop_requested)
    operator.tell("starting")
    try:
        operator.check_stop()
        protocol = load_protocol(Path(task.protocol_file))
        _share_calibration(task, protocol, operator)
        result = calibrate(task.path, task.subject, protocol, operator)
        run_schedule(result.session, protocol, operator)
    except OperatorStop as exc:
        operator.tell("stopped")
        return exc.message
    except FesexoError as exc:
        operator.tell("failed")
        return exc.message + (f" — fix: {exc.hint}" if exc.hint else "")
    operator.tell("done")
    return ""


def _share_calibration(task: SubjectTask, protocol: Protocol, operator: _Reporting) -> None:
    """A new session that starts from the task's donor calibration, if the donor finished one; else the
    task calibrates its subject itself (the same numbers, in the time a calibration takes)."""
    donor_path = Path(task.calibration_from)
    if not task.calibration_from or task.path.exists() or not donor_path.exists():
        return
    donor = Session.open(donor_path, task.subject)
    if not donor.steps_missing():
        Session.create_with_calibration(task.path, protocol, donor)
        operator.tell("calibration shared")


class Executor(Interface):
    """Runs subject tasks to the end; ``report`` gets every task's reports as they come."""

    def run(self, tasks: Sequence[SubjectTask], report: Report) -> dict[str, str]:
        """Each task's label -> '' (done) or why it failed."""
        ...


# ------------------------------------------------------------------------------ local processes


def _local_worker(inbox: Any, outbox: Any) -> None:
    """A local worker process: runs the tasks its parent hands it, one at a time, until told to stop."""
    while (task := inbox.get()) is not None:
        try:
            error = run_subject(task, lambda r: outbox.put(("report", r)))
        except Exception as exc:  # a bug: reported against this subject, the worker goes on
            error = f"{type(exc).__name__}: {exc}"
        outbox.put(("result", (task.label, error)))


@dataclass
class _Worker:
    process: Any
    inbox: Any
    task: SubjectTask | None = None


class LocalExecutor:
    """Worker processes of this machine (spawned, so each starts clean), ``jobs`` of them. The parent
    hands each its next task, so a worker that dies is known with its task: the task goes to another
    worker, and a new worker takes the dead one's place."""

    def __init__(self, jobs: int) -> None:
        self.jobs = jobs

    def run(self, tasks: Sequence[SubjectTask], report: Report) -> dict[str, str]:
        ctx = multiprocessing.get_context("spawn")
        outbox = ctx.Queue()
        todo = list(tasks)
        results: dict[str, str] = {}
        died: dict[str, int] = {}
        workers: list[_Worker] = []

        def start() -> _Worker:
            inbox = ctx.Queue()
            process = ctx.Process(
                target=_local_worker, args=(inbox, outbox), name="fesexo-subject", daemon=True
            )
            process.start()
            return _Worker(process, inbox)

        try:
            workers = [start() for _ in range(min(self.jobs, len(todo)))]
            while len(results) < len(tasks):
                for i, w in enumerate(workers):
                    if not w.process.is_alive():
                        if w.task is not None:  # it died with a subject in its hands
                            label = w.task.label
                            died[label] = died.get(label, 0) + 1
                            if died[label] <= RERUNS:
                                todo.append(w.task)
                            else:
                                results[label] = f"its worker process died {died[label]} times"
                        workers[i] = w = start()
                    if w.task is None and todo:
                        w.task = todo.pop(0)
                        w.inbox.put(w.task)
                # until something arrives (a finished task's worker gets its next one at once), or POLL_S
                # to look at the workers again
                _drain_local(outbox, report, results, workers, wait_s=POLL_S)
            for w in workers:
                w.inbox.put(None)
            for w in workers:
                w.process.join(timeout=TERMINATE_GRACE_S)
            _drain_local(outbox, report, results, workers)
        except BaseException:
            # Ctrl-C reaches the workers too, SIGTERM only this process: end them either way
            for w in workers:
                w.process.terminate()  # a worker driving its rig trips to the safe state …
            for w in workers:
                w.process.join(timeout=TERMINATE_GRACE_S)
                if w.process.is_alive():  # … and would go on to its next subject: stop it
                    w.process.kill()
            raise
        return results


def _drain_local(
    outbox: Any, report: Report, results: dict[str, str], workers: list[_Worker], wait_s: float = 0.0
) -> None:
    """Hand on what the workers have sent, the first message waited for up to ``wait_s``."""
    while True:
        try:
            kind, body = outbox.get(timeout=wait_s) if wait_s else outbox.get_nowait()
        except queue.Empty:
            return
        wait_s = 0.0
        if kind == "report":
            report(body)
        else:
            label, error = body
            results[label] = error
            for w in workers:
                if w.task is not None and w.task.label == label:
                    w.task = None


def _drain(reports: Any, report: Report) -> None:
    while True:
        try:
            report(reports.get_nowait())
        except queue.Empty:
            return


# ------------------------------------------------------------------------------ Dask distributed


def _distributed() -> Any:
    """dask.distributed, imported when a cluster is asked for (an optional extra)."""
    try:
        return importlib.import_module("distributed")
    except ImportError as exc:
        raise ConfigError(
            "--scheduler needs dask.distributed, which is not installed", hint='pip install "fesexo[cluster]"'
        ) from exc


def _dask_task(task: SubjectTask, stop_event: str) -> str:
    """A subject on a Dask worker: it reports on PROGRESS_TOPIC and stops between steps and trials once
    the run's ``stop_event`` (a Dask Event on the scheduler) is set. A Dask task cannot be interrupted
    from outside; this is how its client's Ctrl-C reaches it."""
    distributed = _distributed()
    worker, stop = distributed.get_worker(), distributed.Event(stop_event)

    def report(r: TaskReport) -> None:
        worker.log_event(PROGRESS_TOPIC, dataclasses.asdict(r))  # a dict: msgpack carries it

    return run_subject(task, report, stop.is_set)


class DaskExecutor:
    """The tasks on an existing Dask distributed cluster (``pip install "fesexo[cluster]"``): the
    scheduler at ``address`` (or a Client given), the sessions on storage the workers share. A task
    whose worker dies is rerun on another by the scheduler (up to its allowed failures). Interrupted
    (Ctrl-C, SIGTERM), the queued tasks are dropped and the running ones stop at their next calibration
    step or trial."""

    def __init__(self, address: str | Any) -> None:
        self.address = address

    def _client(self) -> Any:
        distributed = _distributed()
        if not isinstance(self.address, str):
            return self.address
        try:
            return distributed.Client(self.address, timeout=10, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise ConfigError(
                f"no Dask scheduler answers at {self.address}: {exc}",
                hint="start one (dask scheduler; dask worker ADDRESS on each host) or omit --scheduler",
            ) from exc

    def run(self, tasks: Sequence[SubjectTask], report: Report) -> dict[str, str]:
        distributed = _distributed()
        client = self._client()
        inbox: queue.Queue[TaskReport] = queue.Queue()
        client.subscribe_topic(PROGRESS_TOPIC, lambda event: inbox.put(TaskReport(**event[1])))
        token = f"{os.getpid()}-{time.time_ns()}"
        stop_event = f"fesexo-stop-{token}"
        futures = {
            client.submit(_dask_task, t, stop_event, key=f"fesexo-{t.label}-{token}", pure=False): t.label
            for t in tasks
        }
        results: dict[str, str] = {}
        try:
            while len(results) < len(futures):
                for future, label in futures.items():
                    if label in results or not future.done():
                        continue
                    try:
                        results[label] = future.result()
                    except distributed.client.FutureCancelledError:
                        results[label] = "cancelled on the cluster"
                    except Exception as exc:  # KilledWorker (died too often) or a bug: this subject fails
                        results[label] = f"{type(exc).__name__}: {exc}"
                _drain(inbox, report)
                time.sleep(POLL_S)
            _drain(inbox, report)
        except BaseException as exc:
            # running tasks stop at their next step or trial (the event stays set on the scheduler for
            # them: one name per interrupted run), queued ones are dropped
            try:
                distributed.Event(stop_event, client=client).set()
                client.cancel(list(futures))
            except Exception as cancel_exc:  # the scheduler is gone (the interruption is still raised)
                exc.add_note(f"the cluster's running subjects could not be told to stop: {cancel_exc}")
            raise
        finally:
            client.unsubscribe_topic(PROGRESS_TOPIC)
            if isinstance(self.address, str):
                client.close()
        return results


def executor_for(scheduler: str | None, jobs: int) -> Executor:
    """The Dask cluster at ``scheduler`` if given, else ``jobs`` local worker processes."""
    return DaskExecutor(scheduler) if scheduler else LocalExecutor(jobs)
