"""Ctrl-C on a Dask cluster's client reaches the subjects running on its workers: each stops before its
next calibration step or trial, with everything it finished in its session file."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from fesexo.protocol import Protocol
from fesexo.session.store import STEPS, Session
from fesexo.workflow.cohort import (
    PROGRESS_TOPIC,
    DaskExecutor,
    SubjectTask,
    TaskReport,
    run_subject,
    units_done,
    units_total,
)
from tests.quick import QUICK_SESSION


@pytest.mark.slow
def test_ctrl_c_on_the_client_stops_a_running_subject_at_its_next_step_with_its_session_whole(
    protocol: Protocol, tmp_path: Path
) -> None:
    distributed = pytest.importorskip("distributed")
    quick = protocol.derive(QUICK_SESSION).save(tmp_path / "quick.toml")
    task = SubjectTask("V01", "V01", str(quick), str(tmp_path / "sessions"))
    seen: list[TaskReport] = []
    stopped = threading.Event()

    def watch(event: tuple[float, dict[str, object]]) -> None:
        report = TaskReport(**event[1])  # type: ignore[arg-type]
        seen.append(report)
        if report.state in ("stopped", "done", "failed"):
            stopped.set()

    def interrupt_once_under_way(report: TaskReport) -> None:
        if report.state.startswith("calibrating: gravity"):  # the operator presses Ctrl-C here
            raise KeyboardInterrupt

    with (
        distributed.LocalCluster(
            n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        client.subscribe_topic(PROGRESS_TOPIC, watch)
        with pytest.raises(KeyboardInterrupt):
            DaskExecutor(cluster.scheduler_address).run([task], interrupt_once_under_way)
        assert stopped.wait(timeout=120), [r.state for r in seen]
    assert seen[-1].state == "stopped", [r.state for r in seen]
    session = Session.open(task.path, "V01")
    done = session.steps_done()
    # the gravity step it was running finished and is kept; it stopped before its next step
    assert list(done) == list(STEPS[: len(done)]) and "gravity" in done and len(done) < len(STEPS)
    assert not session.trials()
    assert not list((tmp_path / "sessions").glob(".*.tmp"))


def test_a_stop_requested_before_a_subject_starts_leaves_nothing_behind(
    protocol: Protocol, tmp_path: Path
) -> None:
    """The check runs before the first step too: a task the cluster starts after the operator stopped
    writes no session file."""
    quick = protocol.derive(QUICK_SESSION).save(tmp_path / "quick.toml")
    task = SubjectTask("V01", "V01", str(quick), str(tmp_path / "sessions"))
    states: list[str] = []
    error = run_subject(task, lambda r: states.append(r.state), lambda: True)
    assert states == ["starting", "stopped"] and "stopped by the operator" in error
    assert not task.path.exists()


@pytest.mark.slow
def test_a_stop_requested_during_a_trial_keeps_that_trial_and_begins_no_other(
    protocol: Protocol, tmp_path: Path
) -> None:
    quick_protocol = protocol.derive(QUICK_SESSION)
    task = SubjectTask("V01", "V01", str(quick_protocol.save(tmp_path / "quick.toml")), str(tmp_path / "s"))
    states: list[str] = []
    error = run_subject(
        task, lambda r: states.append(r.state), lambda: any(s.startswith("trial 1/") for s in states)
    )
    assert states[-1] == "stopped" and "stopped by the operator" in error, states
    session = Session.open(task.path, "V01")
    assert set(session.steps_done()) == set(STEPS)
    assert [(t.schedule_index, t.status) for t in session.trials()] == [(0, "complete")]
    assert units_done(task.path, "V01") == units_total(quick_protocol) - 1
