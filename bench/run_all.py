"""Every benchmark in turn (about 25 minutes on a 2-core machine); each writes bench/results/<name>.json.

python bench/run_all.py
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench import (
    calibration_and_report,
    lockstep_throughput,
    mpc_solvers,
    realtime_loop,
    sample_cost,
    session_size,
    study,
)

if __name__ == "__main__":
    for bench in (
        mpc_solvers,
        lockstep_throughput,
        sample_cost,
        realtime_loop,
        study,
        calibration_and_report,
        session_size,
    ):
        bench.main()
