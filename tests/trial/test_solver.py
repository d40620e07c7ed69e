"""When MPC solutions take effect: the worker process answers what the inline solver answers (the
paper's MPC and the delay-aware one), never blocks the loop, and a dead worker is a clear device error."""

from __future__ import annotations

import functools
import time

import numpy as np
import pytest

from fesexo.control.delay_mpc import DelayAwareMPC, PlanRequest
from fesexo.control.mpc import LinearMPC
from fesexo.dynamics import MuscleDynamics, PlantParams
from fesexo.errors import DeviceError
from fesexo.protocol import Protocol
from fesexo.trial.solver import InlineSolver, LatencyModel, ProcessSolver, delay_samples

PLANT = PlantParams(0.1, 2.5, -0.7, 0.18, 0.039)


MUSCLES = (MuscleDynamics(0.045, 0.09), MuscleDynamics(0.065, 0.12))


def _request(n: int, target: float) -> np.ndarray:
    return LinearMPC.pack(
        -0.7, 0.1, np.full(n + 1, target), np.zeros(n + 1), np.full(n, -0.4), np.full(n, 0.9)
    )


def _delay_aware_request(mpc: DelayAwareMPC, target: float) -> np.ndarray:
    n = mpc.settings.horizon
    flight = (np.full(mpc.delays[0], 0.2), np.zeros(mpc.delays[1]))
    torque = (np.full(n, 2.0), np.full(n, -1.5))
    state = (0.1, 0.0, 0.0, 0.0)
    plan = PlanRequest(-0.7, 0.1, np.full(n + 1, target), np.zeros(n + 1), torque, state, flight, (0.2, 0.0))
    return DelayAwareMPC.pack(plan)


def _ready(solver: ProcessSolver) -> None:
    deadline = time.monotonic() + 60.0
    while not solver.ready():
        assert time.monotonic() < deadline
        time.sleep(0.01)


def _result(solver: ProcessSolver, k: int) -> object:
    deadline = time.monotonic() + 10.0
    while (result := solver.poll(k)) is None:
        assert time.monotonic() < deadline
        time.sleep(0.0005)
    return result


@pytest.mark.realtime
@pytest.mark.parametrize("planner", ["paper", "delay-aware"])
def test_the_worker_process_answers_what_the_mpc_answers_in_process(protocol: Protocol, planner: str) -> None:
    n, s = protocol.control.mpc.horizon, protocol.control.mpc
    if planner == "paper":
        factory = functools.partial(LinearMPC, PLANT, s, with_fes=True)

        def request(target: float) -> np.ndarray:
            return _request(n, target)
    else:
        factory = functools.partial(DelayAwareMPC, PLANT, s, MUSCLES, 2)

        def request(target: float) -> np.ndarray:
            return _delay_aware_request(reference, target)  # type: ignore[arg-type]

    reference = factory()
    solver = ProcessSolver(factory)
    try:
        _ready(solver)
        for k, target in enumerate([-0.5, -0.45, -0.4]):  # successive solves share the warm start
            expected = reference.solve_packed(request(target))
            solver.submit(k, request(target))
            assert solver.busy()  # handing over the request does not wait for the solve
            result = _result(solver, k)
            assert result.tau_exo_nm == pytest.approx(expected.tau_exo_nm, abs=1e-9)  # type: ignore[attr-defined]
            assert result.tau_fes_nm == pytest.approx(expected.tau_fes_nm, abs=1e-9)  # type: ignore[attr-defined]
            assert result.alpha == expected.alpha  # type: ignore[attr-defined]
            assert result.cost_shift == expected.cost_shift  # type: ignore[attr-defined]
            assert result.success and not solver.busy()  # type: ignore[attr-defined]
    finally:
        solver.close()


@pytest.mark.realtime
def test_a_dead_worker_is_a_device_error_not_a_hang(protocol: Protocol) -> None:
    solver = ProcessSolver(functools.partial(LinearMPC, PLANT, protocol.control.mpc, with_fes=False))
    try:
        _ready(solver)
        solver._proc.kill()  # the worker crashes (out of memory, a bug in a solver library)
        solver._proc.join(5.0)
        with pytest.raises(DeviceError, match="MPC worker process died"):
            solver.submit(0, _request(protocol.control.mpc.horizon, -0.5))
            _result(solver, 0)
    finally:
        solver.close()


def test_in_lockstep_a_solution_takes_effect_after_its_solve_time(protocol: Protocol) -> None:
    solver = InlineSolver(LinearMPC(PLANT, protocol.control.mpc, with_fes=True), period_s=1e-3)  # measured
    solver.submit(100, _request(protocol.control.mpc.horizon, -0.5))
    ready_k = 100 + delay_samples(solver._pending.solve_time_s, 1e-3)  # type: ignore[union-attr]
    assert all(solver.poll(k) is None for k in range(100, ready_k))
    assert solver.busy()
    assert solver.poll(ready_k) is not None and not solver.busy()
    assert delay_samples(0.0, 1e-3) == 1 and delay_samples(2.5e-3, 1e-3) == 3


def _latencies(protocol: Protocol, changes: dict[str, object], seed: int, solves: int = 200) -> list[float]:
    model = LatencyModel(protocol.derive(changes).control.mpc_latency, seed)
    return [model.latency_s(host_solve_s=0.123) for _ in range(solves)]


def test_lockstep_latency_comes_from_the_protocols_model_not_the_host(protocol: Protocol) -> None:
    fixed = _latencies(
        protocol, {"control.mpc_latency.model": "fixed", "control.mpc_latency.fixed_ms": 2.5}, 1
    )
    assert set(fixed) == {0.0025}  # the host's 123 ms does not enter
    drawn = _latencies(protocol, {"control.mpc_latency.model": "lognormal"}, 7, solves=20_000)
    assert drawn == _latencies(
        protocol, {"control.mpc_latency.model": "lognormal"}, 7, solves=20_000
    )  # seeded
    assert drawn != _latencies(protocol, {"control.mpc_latency.model": "lognormal"}, 8, solves=20_000)
    assert np.median(drawn) == pytest.approx(0.6e-3, rel=0.03)  # the stated distribution
    assert np.percentile(drawn, 99) == pytest.approx(2.0e-3, rel=0.08)
    assert set(_latencies(protocol, {"control.mpc_latency.model": "measured"}, 1)) == {0.123}


def test_a_modelled_latency_sets_when_the_result_acts(protocol: Protocol) -> None:
    settings = protocol.derive({"control.mpc_latency.fixed_ms": 4.2}).control.mpc_latency
    solver = InlineSolver(LinearMPC(PLANT, protocol.control.mpc, True), 1e-3, LatencyModel(settings))
    solver.submit(100, _request(protocol.control.mpc.horizon, -0.5))
    assert all(solver.poll(k) is None for k in range(100, 105))
    result = solver.poll(105)
    assert result is not None and result.latency_s == pytest.approx(0.0042) and 0 < result.solve_time_s < 0.1
