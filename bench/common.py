"""Shared pieces of the benchmarks: a calibrated virtual subject, trial runs, tables and JSON output.

Every benchmark drives the same code paths a user runs (the CLI's calibration, `run_trial` on the
simulated rig through the real drivers and supervisor). Results go to bench/results/<name>.json
with the machine and date beside the numbers.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from fesexo import __version__
from fesexo.protocol import Protocol, load_protocol
from fesexo.session.store import Session, session_path
from fesexo.trial.runner import TrialData
from fesexo.workflow.calibrate import calibrate
from fesexo.workflow.operator import Unattended
from fesexo.workflow.trials import lone_trial

BENCH = Path(__file__).resolve().parent
WORK = BENCH / ".work"  # calibrated sessions reused between runs (gitignored)
RESULTS = BENCH / "results"
SUBJECT = "B01"
console = Console()


def machine() -> dict[str, Any]:
    return {
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "fesexo": __version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "load_average": os.getloadavg(),
    }


def calibrated(protocol: Protocol, subject: str = SUBJECT) -> Path:
    """The session file of a fully calibrated virtual subject (calibrated once, by the workflow the CLI
    runs)."""
    WORK.mkdir(parents=True, exist_ok=True)
    path = session_path(WORK, subject)
    if path.exists():
        session = Session.open(path, subject)
        fresh = session.protocol_sha256 == protocol.sha256 and not session.steps_missing()
        if fresh:
            return path
        path.unlink()
    console.print(f"calibrating virtual subject {subject} once (about two minutes)…")
    calibrate(path, subject, load_protocol(protocol.path), Unattended())
    return path


def with_solver(protocol: Protocol, solver: str) -> Protocol:
    """The protocol with another MPC solver, its results acting after the host's own solve time (as on
    a real rig), so a slow solver's delay shows in the tracking."""
    return protocol.derive({"control.mpc.solver": solver, "control.mpc_latency.model": "measured"})


def run_one_trial(
    protocol: Protocol, condition: str, realtime: bool = False, subject: str = SUBJECT
) -> TrialData:
    """One full trial on the simulated rig, as `fesexo run` runs it (without writing it)."""
    path = calibrated(load_protocol(protocol.path), subject)
    return lone_trial(Session.open(path, subject), protocol, condition, realtime)


def percentiles_ms(values_s: np.ndarray) -> dict[str, float]:
    v = np.asarray(values_s) * 1e3
    if v.size == 0:
        return {"median_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan"), "n": 0}
    return {
        "median_ms": float(np.median(v)),
        "p99_ms": float(np.percentile(v, 99)),
        "max_ms": float(v.max()),
        "n": int(v.size),
    }


@contextmanager
def timed() -> Iterator[dict[str, float]]:
    out: dict[str, float] = {}
    start = time.perf_counter()
    yield out
    out["wall_s"] = time.perf_counter() - start


def table(title: str, columns: list[str], rows: list[list[Any]]) -> None:
    t = Table(title=title)
    for c in columns:
        t.add_column(c, justify="left" if c == columns[0] else "right")
    for r in rows:
        t.add_row(*(f"{x:.3g}" if isinstance(x, float) else str(x) for x in r))
    console.print(t)


def save(name: str, results: dict[str, Any]) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps({"machine": machine(), **results}, indent=2) + "\n", encoding="utf-8")
    console.print(f"numbers written to {path.relative_to(BENCH.parent)}")
    return path
