"""The 1 kHz loop on the wall clock: lateness and deadline misses per condition, a full trial each.

The simulated rig in real-time mode (its devices run on the wall clock beside the loop), the
MPC solving alongside in its worker process. A miss is a period that ended more than the
protocol's threshold late; each is attributed to what that period did besides the torque
command: an FES update, an MPC request/result, or nothing of fesexo's own (host scheduling).
Target: p99 lateness ≤ 0.2 ms and no miss over 1 ms caused by fesexo itself. A first row runs
a bare 1 kHz sleep loop of the same length in the same process, under the same scheduling as
the control loop (SCHED_FIFO and the CPU wake-up latency request where allowed): the host's own
misses, which no code of fesexo's can remove (a shared VM without an RT kernel or an isolated
core). The bare loop also runs without the CPU latency request, alternating with it over three
rounds in the one run: what the request buys on this host.

    python bench/realtime_loop.py
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import fesexo.loop
from bench.common import percentiles_ms, run_one_trial, save, table
from fesexo.errors import FesexoError
from fesexo.loop import realtime_scheduling
from fesexo.protocol import load_protocol
from fesexo.trial.runner import TrialData

ROUNDS = 3  # of the bare loop with and without the CPU latency request, alternating


def bare_loop_lateness_s(samples: int, period_s: float, threshold_s: float) -> np.ndarray:
    """Lateness of a loop that only sleeps to its next period (the host's scheduling noise)."""
    late = np.zeros(samples)
    next_tick = time.perf_counter()
    for k in range(samples):
        next_tick += period_s
        lateness = time.perf_counter() - next_tick
        if lateness < 0.0:
            time.sleep(-lateness)
            lateness = 0.0
        elif lateness > threshold_s:
            next_tick = time.perf_counter()  # as the control loop does after a miss
        late[k] = lateness
    return late


@contextmanager
def no_cpu_latency_request() -> Iterator[None]:
    """realtime_scheduling without its PM QoS request (as on a system that has none)."""
    device = fesexo.loop.PM_QOS_CPU_LATENCY_DEVICE
    fesexo.loop.PM_QOS_CPU_LATENCY_DEVICE = "/nonexistent/cpu_dma_latency"
    try:
        yield
    finally:
        fesexo.loop.PM_QOS_CPU_LATENCY_DEVICE = device


def row(
    status: str, late: np.ndarray, threshold_s: float, fes_every: int = 0, mpc_every: int = 0
) -> dict[str, object]:
    """One row: lateness and misses, each miss attributed to an FES update (every fes_every-th
    period, 0: none), else an MPC request (every mpc_every-th, 0: none), else to nothing of ours."""
    k = np.nonzero(late > threshold_s)[0]
    fes = (k % fes_every == 0) if fes_every else np.zeros(k.size, dtype=bool)
    mpc = ((k % mpc_every == 0) & ~fes) if mpc_every else np.zeros(k.size, dtype=bool)
    return {
        "status": status,
        "samples": int(late.size),
        "lateness": percentiles_ms(late),
        "misses": int(k.size),
        "misses_by_cause": {
            "fes update": int(fes.sum()),
            "mpc request": int(mpc.sum()),
            "other": int((~fes & ~mpc).sum()),
        },
        "worst_miss_ms": float(late.max() * 1e3) if late.size else float("nan"),
    }


def main() -> dict[str, object]:
    protocol = load_protocol()
    c = protocol.control
    threshold_s = protocol.safety.deadline_miss_threshold_s
    fes_every = round(c.fes_update_period_s / c.loop_period_s)
    mpc_every = round(c.mpc.sample_time_s / c.loop_period_s)
    results: dict[str, dict[str, object]] = {}
    scheduling = "not run"
    for r in range(1, ROUNDS + 1):
        with no_cpu_latency_request(), realtime_scheduling():
            without = bare_loop_lateness_s(13_001, c.loop_period_s, threshold_s)
        with realtime_scheduling() as held:
            host = bare_loop_lateness_s(13_001, c.loop_period_s, threshold_s)
        scheduling = held
        results[f"host, no CPU latency request ({r})"] = row("complete", without, threshold_s)
        results[f"host (bare loop) ({r})"] = row("complete", host, threshold_s)
    for condition in protocol.schedule.conditions:
        declared = protocol.conditions[condition]
        try:
            data: TrialData | None = run_one_trial(protocol, condition, realtime=True)
            status = "complete"
        except FesexoError as exc:
            status = f"stopped: {exc.message}"
            data = getattr(exc, "trial", None)  # none if it stopped before the trial
        if data is None:
            results[condition] = row(status + " (before the trial)", np.zeros(0), threshold_s)
            continue
        results[condition] = row(
            status,
            data.late,
            threshold_s,
            fes_every if declared.fes else 0,
            mpc_every if declared.controller == "mpc" else 0,
        )
    table(
        f"real-time loop at {1 / c.loop_period_s:.0f} Hz, one full trial each "
        f"(miss: > {threshold_s * 1e3:.1f} ms late; {scheduling})",
        ["condition", "status", "median ms", "p99 ms", "max ms", "misses", "fes", "mpc", "other"],
        [
            [
                cond,
                r["status"],
                r["lateness"]["median_ms"],
                r["lateness"]["p99_ms"],
                r["lateness"]["max_ms"],
                r["misses"],
                *r["misses_by_cause"].values(),
            ]
            for cond, r in results.items()
        ],
    )
    out = {"threshold_ms": threshold_s * 1e3, "scheduling": scheduling, "conditions": results}
    save("realtime_loop", out)
    return out


if __name__ == "__main__":
    main()
