"""Lockstep throughput: simulated seconds per wall-clock second for a full trial of each condition.

The simulated rig in lockstep, through the real drivers, codecs and supervisor, exactly as
`fesexo run` (targets: issue #19's ≥ 25× real time for pd and ≥ 12× for mpc-fes; ≥ 20× for pd-fes
and ≥ 5× for mpc, as before).
Each condition runs REPEATS times; the table gives the median and the worst repeat (the host
runs a trial 20 % faster or slower from one minute to the next).

    python bench/lockstep_throughput.py
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import run_one_trial, save, table
from fesexo.protocol import load_protocol

REPEATS = 5
TARGETS = {"pd": 25.0, "pd-fes": 20.0, "mpc": 5.0, "mpc-fes": 12.0}


def main() -> dict[str, object]:
    protocol = load_protocol()
    results: dict[str, dict[str, float]] = {}
    for condition in protocol.schedule.conditions:
        speeds = []
        for _ in range(REPEATS):
            data = run_one_trial(protocol, condition)
            speeds.append((len(data.t) * protocol.control.loop_period_s) / data.wall_s)
        results[condition] = {
            "median_x_real_time": statistics.median(speeds),
            "worst_x_real_time": min(speeds),
            "target_x_real_time": TARGETS[condition],
            "simulated_s": len(data.t) * protocol.control.loop_period_s,
        }
    table(
        "lockstep throughput (simulated s per wall s), one full trial",
        ["condition", "median ×", "worst ×", "target ×", "met"],
        [
            [
                c,
                r["median_x_real_time"],
                r["worst_x_real_time"],
                r["target_x_real_time"],
                "yes" if r["median_x_real_time"] >= r["target_x_real_time"] else "NO",
            ]
            for c, r in results.items()
        ],
    )
    out = {"repeats": REPEATS, "conditions": results}
    save("lockstep_throughput", out)
    return out


if __name__ == "__main__":
    main()
