"""While a rig is connected, the process's maths libraries keep to one thread: an OpenBLAS worker
thread spinning beside the 1 kHz loop takes a core from the other subject of a study, from the MPC's
worker process and from the wall clock's loop."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from fesexo.control.mpc import MPCResult
from fesexo.protocol import Protocol
from fesexo.trial.solver import ProcessSolver
from fesexo.workflow.rig import connected_rig


def _pools() -> dict[str, int]:
    return {p["filepath"]: p["num_threads"] for p in threadpool_info()}


def test_a_connected_rig_keeps_the_maths_libraries_to_one_thread_and_gives_them_back(
    protocol: Protocol,
) -> None:
    with threadpool_limits(limits=2):  # what a 2-core machine starts with
        before = _pools()
        if not before or any(n != 2 for n in before.values()):
            pytest.skip("this machine's maths libraries cannot run two threads: nothing to hold back")
        with connected_rig(protocol, "S01"):
            inside = _pools()
            assert all(n == 1 for n in inside.values()), inside
            np.linalg.solve(np.eye(200) * 2.0, np.ones(200))  # the maths still works
        assert _pools() == before  # a notebook's own maths gets its threads back


class _Threads:
    """Stands in for an MPC in the worker process: answers with the most threads any pool there has."""

    def solve_packed(self, _request: np.ndarray) -> MPCResult:
        most = max(p["num_threads"] for p in threadpool_info())
        return MPCResult(float(most), 0.0, 0.0, True)


def _threads_planner() -> Any:
    return _Threads()


@pytest.mark.realtime
def test_the_mpc_worker_process_solves_on_one_maths_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")  # the worker's libraries would start with two
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    solver = ProcessSolver(_threads_planner)
    try:
        deadline = time.monotonic() + 60.0
        while not solver.ready():
            assert time.monotonic() < deadline
            time.sleep(0.01)
        solver.submit(0, np.zeros(4))
        while (result := solver.poll(0)) is None:
            assert time.monotonic() < deadline
            time.sleep(0.001)
        assert result.tau_exo_nm == 1.0
    finally:
        solver.close()
