"""When an MPC solution takes effect: one solver, never two solves at once, latency honoured.

Both schedulers take a solve request at an MPC tick (if the solver is free) and hand the result
back from ``poll`` once it is available; the runner applies it at that sample.

- ``InlineSolver`` (lockstep rigs): solves at once, but releases the result only after its
  latency has passed on the simulated clock, so computation delay is part of the experiment. The
  latency comes from the protocol's model (``LatencyModel``: fixed, or drawn from a lognormal with a
  seed), so the same protocol, subject and seed give the same session on an idle and on a loaded
  host; the model "measured" takes the host's own solve time instead.
- ``ProcessSolver`` (wall-clock rigs): solves in a worker process, so the 1 kHz loop never waits
  for the solver (a CasADi solve in a thread of the loop's process stalls it for milliseconds).

A tick that finds the solver still busy is skipped and counted: the previous input stays applied.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any, Protocol

import numpy as np

from fesexo.control.mpc import MPCResult
from fesexo.errors import DeviceError
from fesexo.loop import one_maths_thread
from fesexo.protocol import MPCLatency


class Planner(Protocol):
    """An MPC as the schedulers drive it: one packed request vector in, one result out."""

    def solve_packed(self, request: np.ndarray) -> MPCResult: ...


# builds the planner (in the worker process on the wall clock: a picklable callable, e.g. a partial)
PlannerFactory = Callable[[], Planner]


def delay_samples(solve_time_s: float, period_s: float) -> int:
    """Loop samples from a request to the sample where its result is applied (at least the next)."""
    return max(1, math.ceil(solve_time_s / period_s))


class LatencyModel:
    """The latency of each MPC solve in lockstep: the protocol's model, its draws seeded by the
    protocol's seed and the trial's own (``trial_seed``), so they repeat on any host."""

    P99_NORMAL_QUANTILE = 2.3263478740408408  # Φ⁻¹(0.99)

    def __init__(self, settings: MPCLatency, trial_seed: int = 0) -> None:
        self.settings = settings
        self._rng = np.random.default_rng([settings.seed, trial_seed])
        self._mu = math.log(settings.median_s)
        self._sigma = (math.log(settings.p99_s) - self._mu) / self.P99_NORMAL_QUANTILE

    def latency_s(self, host_solve_s: float) -> float:
        model = self.settings.model
        if model == "fixed":
            return self.settings.fixed_s
        if model == "lognormal":
            return float(self._rng.lognormal(self._mu, self._sigma))
        return host_solve_s  # "measured": this host's own time (not reproducible across hosts)


class InlineSolver:
    """Solve now; release the result once its latency has passed in simulated time."""

    def __init__(self, planner: Planner, period_s: float, latency: LatencyModel | None = None) -> None:
        self._mpc = planner
        self._period_s = period_s
        self._latency = latency
        self._pending: MPCResult | None = None
        self._ready_k = 0

    def busy(self) -> bool:
        return self._pending is not None

    def submit(self, k: int, request: np.ndarray) -> None:
        result = self._mpc.solve_packed(request)
        latency_s = (
            result.solve_time_s if self._latency is None else self._latency.latency_s(result.solve_time_s)
        )
        result.latency_s = latency_s
        self._pending = result
        self._ready_k = k + delay_samples(latency_s, self._period_s)

    def poll(self, k: int) -> MPCResult | None:
        if self._pending is None or k < self._ready_k:
            return None
        result, self._pending = self._pending, None
        return result

    def close(self) -> None:
        pass


def _serve(conn: Connection, factory: PlannerFactory) -> None:
    """Worker process: build the MPC once, then answer each request (one float64 buffer: pickling a
    tuple of arrays costs the loop ~10× more) with its result; on one maths thread, beside the loop's
    process."""
    with one_maths_thread():
        mpc = factory()
        conn.send_bytes(b"ready")
        while True:
            buffer = conn.recv_bytes()
            if not buffer:  # the loop is done
                return
            r = mpc.solve_packed(np.frombuffer(buffer, dtype=float))
            alpha = r.alpha if r.alpha is not None else (math.nan, math.nan)
            reply = [r.tau_exo_nm, r.tau_fes_nm, r.solve_time_s, r.success, r.cost_shift, *alpha]
            conn.send_bytes(np.array(reply, dtype=float).tobytes())


def _worker_gone(what: str) -> DeviceError:
    """The one error for a worker that crashed, was killed or ran out of memory."""
    return DeviceError(f"the MPC worker process {what}", hint="rerun the trial; see --debug")


class ProcessSolver:
    """The MPC in a worker process: submit never blocks, poll returns the result when it is there."""

    STARTUP_TIMEOUT_S = 60.0

    def __init__(self, factory: PlannerFactory) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, factory), daemon=True)
        self._proc.start()
        child.close()
        self._busy = False
        self._sent_at = 0.0

    def _receive(self, what: str) -> bytes:
        try:
            return self._conn.recv_bytes()
        except (EOFError, OSError) as exc:  # the worker is gone (crashed, killed, out of memory)
            raise _worker_gone(what) from exc

    def ready(self) -> bool:
        """True once the worker has built its solver (call until it is, holding the arm meanwhile)."""
        if self._conn.poll():
            if self._receive("died while starting") != b"ready":
                raise DeviceError("the MPC worker process did not start", hint="rerun with --debug")
            return True
        if not self._proc.is_alive():
            raise _worker_gone("died while starting")
        return False

    def busy(self) -> bool:
        return self._busy

    def submit(self, k: int, request: np.ndarray) -> None:
        try:
            self._conn.send_bytes(np.ascontiguousarray(request, dtype=float).tobytes())
        except OSError as exc:  # BrokenPipeError: the worker is gone
            raise _worker_gone("died") from exc
        self._busy = True
        self._sent_at = time.perf_counter()

    def poll(self, k: int) -> MPCResult | None:
        if not self._busy:
            return None
        if not self._conn.poll():
            if not self._proc.is_alive():
                raise _worker_gone("died")
            return None
        tau_exo, tau_fes, solve_s, success, shift, a_bi, a_tri = np.frombuffer(
            self._receive("died"), dtype=float
        )
        self._busy = False
        # the latency that matters on a wall-clock rig: from request to result in the loop
        latency_s = time.perf_counter() - self._sent_at
        alpha = None if math.isnan(a_bi) else (float(a_bi), float(a_tri))
        return MPCResult(
            float(tau_exo), float(tau_fes), float(solve_s), bool(success), latency_s, float(shift), alpha
        )

    def close(self) -> None:
        with contextlib.suppress(BrokenPipeError, OSError):  # the worker is gone already: nothing to stop
            self._conn.send_bytes(b"")
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=2.0)
        self._conn.close()


def wait_ready(solver: ProcessSolver, hold: Any) -> None:
    """Keep calling hold() (one short stretch of the loop holding the arm) until the worker is ready."""
    deadline = time.monotonic() + ProcessSolver.STARTUP_TIMEOUT_S
    while not solver.ready():
        if time.monotonic() > deadline:
            raise DeviceError(
                "the MPC worker process did not get ready in time", hint="check the machine's load"
            )
        hold()
