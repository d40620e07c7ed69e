"""The local executor's hand-off: a finished task's worker is given its next task when the result
arrives, not at the next look at the workers."""

from __future__ import annotations

import multiprocessing
import queue
import threading
import time

from fesexo.workflow.cohort import POLL_S, SubjectTask, TaskReport, _drain_local, _Worker


def test_a_result_is_taken_the_moment_it_arrives_not_when_the_wait_ends() -> None:
    ctx = multiprocessing.get_context("spawn")
    outbox = ctx.Queue()
    task = SubjectTask("V01", "V01", "study.toml", "sessions")
    workers = [_Worker(process=None, inbox=None, task=task)]
    reports: list[TaskReport] = []
    results: dict[str, str] = {}
    threading.Timer(0.05, lambda: outbox.put(("result", ("V01", "")))).start()
    waited_s = 60.0  # far longer than the result takes to come
    start = time.monotonic()
    _drain_local(outbox, reports.append, results, workers, wait_s=waited_s)
    took_s = time.monotonic() - start
    assert results == {"V01": ""} and workers[0].task is None  # the worker is free for its next task
    assert took_s < waited_s / 2


def test_what_has_arrived_is_all_handed_on_in_one_drain() -> None:
    # a queue with both messages in it already (a multiprocessing queue's feeder thread writes them later)
    outbox: queue.Queue[tuple[str, object]] = queue.Queue()
    report = TaskReport("V01", 3, "trial 1/20 (pd)", "host:1")
    outbox.put(("report", report))
    outbox.put(("result", ("V02", "failed: why")))
    reports: list[TaskReport] = []
    results: dict[str, str] = {}
    _drain_local(outbox, reports.append, results, [], wait_s=POLL_S)
    assert reports == [report] and results == {"V02": "failed: why"}
