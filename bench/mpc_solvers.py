"""MPC solve time of every solver fesexo offers, on the mpc-fes problem over a full trial.

The protocol's horizon and sampling time; lockstep simulated rig, so every solver sees the same
subject and the same trajectory. "Solve time" is the whole controller call (linearization,
discretization, argument packing, solve). Tracking figures beside each solver show what a faster
solver costs in accuracy (target: default p99 ≤ 1 ms, ≥ 5× faster than IPOPT's p99, RMS at most
5 % above IPOPT's), and the delay-aware shared control's solve on the same trial (its own horizon:
target p99 ≤ 1 ms).
It also times the hand-over of a request to the wall clock's worker process (`ProcessSolver.submit`,
which the 1 kHz loop calls and which must not wait for the solve: target p99 ≤ 0.2 ms).

    python bench/mpc_solvers.py
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import functools
import time

import numpy as np

from bench.common import percentiles_ms, run_one_trial, save, table, with_solver
from fesexo.control.mpc import LinearMPC
from fesexo.dynamics import PlantParams
from fesexo.protocol import MPC_SOLVERS, MPCSettings, load_protocol
from fesexo.trial.solver import ProcessSolver

HANDOVER_P99_MAX_MS = 0.2


def handover(settings: MPCSettings, requests: int = 300) -> dict[str, float]:
    """Wall time of ProcessSolver.submit, the loop's only call into the worker per MPC tick."""
    n = settings.horizon
    solver = ProcessSolver(
        functools.partial(LinearMPC, PlantParams(0.1, 2.5, -0.7, 0.18, 0.039), settings, True)
    )
    times = []
    try:
        while not solver.ready():
            time.sleep(0.01)
        for k in range(requests):
            request = LinearMPC.pack(
                -0.7, 0.1, np.full(n + 1, -0.5), np.zeros(n + 1), np.full(n, -0.4), np.full(n, 0.9)
            )
            start = time.perf_counter()
            solver.submit(k, request)
            times.append(time.perf_counter() - start)
            while solver.poll(k) is None:
                time.sleep(0.0005)
    finally:
        solver.close()
    return percentiles_ms(np.array(times))


def main() -> dict[str, object]:
    protocol = load_protocol()
    default = protocol.control.mpc.solver
    results: dict[str, dict[str, float]] = {}
    for solver in MPC_SOLVERS:
        data = run_one_trial(with_solver(protocol, solver), "mpc-fes")
        solves = data.solve_time_host[data.solve_time > 0]  # the host's computation of each solve
        results[solver] = {
            **percentiles_ms(solves),
            "rms_error_deg": data.rms_error_deg,
            "mean_sq_tau_exo_nm2": data.mean_sq_tau_exo,
            "status": data.status,
        }
    ipopt = results["ipopt"]
    rows = []
    for solver, r in results.items():
        rows.append(
            [
                solver + (" (default)" if solver == default else ""),
                r["median_ms"],
                r["p99_ms"],
                r["max_ms"],
                ipopt["p99_ms"] / r["p99_ms"],
                r["rms_error_deg"],
                r["rms_error_deg"] / ipopt["rms_error_deg"],
                r["mean_sq_tau_exo_nm2"],
            ]
        )
    c = protocol.control.mpc
    table(
        f"mpc-fes, N = {c.horizon}, T_s = {c.sample_time_s * 1e3:.0f} ms, one full trial per solver",
        ["solver", "median ms", "p99 ms", "max ms", "IPOPT p99 / p99", "RMS °", "RMS / IPOPT", "τ_exo² N²m²"],
        rows,
    )
    # the delay-aware shared control (its own horizon and weights, the default solver), beside the paper's
    aware = run_one_trial(protocol, "mpc-fes-da")
    aware_solves = aware.solve_time_host[aware.solve_time > 0]
    delay_aware = {**percentiles_ms(aware_solves), "rms_error_deg": aware.rms_error_deg,
                   "mean_sq_tau_exo_nm2": aware.mean_sq_tau_exo, "status": aware.status}  # fmt: skip
    ahead_ms = protocol.conditions["mpc-fes-da"].params.get("horizon_ms", c.horizon * c.sample_time_s * 1e3)
    table(
        f"delay-aware mpc-fes-da ({ahead_ms:g} ms ahead) beside mpc-fes (N = {c.horizon}), {default}",
        ["condition", "median ms", "p99 ms", "max ms", "RMS °", "τ_exo² N²m²"],
        [[name, r["median_ms"], r["p99_ms"], r["max_ms"], r["rms_error_deg"], r["mean_sq_tau_exo_nm2"]]
         for name, r in (("mpc-fes", results[default]), ("mpc-fes-da", delay_aware))],
    )  # fmt: skip
    d = results[default]
    verdict = {
        "default": default,
        "default_p99_le_1ms": d["p99_ms"] <= 1.0,
        "default_5x_faster_than_ipopt_p99": ipopt["p99_ms"] / d["p99_ms"] >= 5.0,
        # the target is accuracy lost to speed: tracking better than IPOPT's meets it
        "tracking_no_worse_than_ipopt_by_5pct": d["rms_error_deg"] <= 1.05 * ipopt["rms_error_deg"],
        "delay_aware_p99_le_1ms": delay_aware["p99_ms"] <= 1.0,
    }
    hand = handover(c)
    table("hand-over of a request to the worker process", ["", "median ms", "p99 ms", "max ms"],
          [["ProcessSolver.submit", hand["median_ms"], hand["p99_ms"], hand["max_ms"]]])  # fmt: skip
    verdict["handover_p99_le_0_2ms"] = hand["p99_ms"] <= HANDOVER_P99_MAX_MS
    print(verdict)
    out = {
        "horizon": c.horizon,
        "sample_time_s": c.sample_time_s,
        "solvers": results,
        "delay_aware": delay_aware,
        "handover": hand,
        "targets": verdict,
    }
    save("mpc_solvers", out)
    return out


if __name__ == "__main__":
    main()
