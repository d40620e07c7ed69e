"""Soak: 200 consecutive trials in one process, resident memory and trial wall time watched.

Trials on the lockstep simulated rig (the cup task shortened to 2 s over −35…−5° with a 0.5 s lead-in):
pd and pd-fes in turn, every tenth trial an MPC one (mpc and mpc-fes alternately), one rig and one
supervisor throughout as in `fesexo run`. Memory growth is a test (tests/reliability/test_soak.py);
the loop's timing drift is measured here, where wall-clock figures belong: the median wall time of
the last 40 pd/pd-fes trials over that of the first 40 (target ≤ 1.25), with the p99 of each.

    python bench/soak.py
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from fesexo.calibration.procedures import ArmedRig
from fesexo.protocol import Protocol, load_protocol
from fesexo.session.store import Session
from fesexo.trial.model import load_subject_model
from fesexo.trial.runner import run_trial
from fesexo.trial.trajectory import load_trajectory
from fesexo.workflow.operator import Unattended
from fesexo.workflow.rig import connected_rig
from fesexo.workflow.zeroing import check_session_zero

TRIALS = 200
TIMING_DRIFT_MAX = 1.25


@dataclass
class Soak:
    conditions: list[str] = field(default_factory=list)
    statuses: list[str] = field(default_factory=list)
    rms_error_deg: list[float] = field(default_factory=list)
    wall_s: list[float] = field(default_factory=list)
    rss_mib: list[float] = field(default_factory=list)


def rss_mib() -> float:
    with open("/proc/self/statm", encoding="ascii") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def short_protocol(protocol: Protocol) -> Protocol:
    """The soak's protocol: the cup task shortened to 2 s over −35…−5° with a 0.5 s lead-in."""
    return protocol.derive(
        {
            "trajectory.duration_s": 2.0,
            "trajectory.lead_in_s": 0.5,
            "trajectory.angle_min_deg": -35.0,
            "trajectory.angle_max_deg": -5.0,
        }
    )


def soak(protocol: Protocol, subject: str, session: Path, trials: int = TRIALS) -> Soak:
    """``trials`` consecutive trials of a calibrated subject in this process (see the module doc)."""
    model = load_subject_model(Session.open(session, subject), protocol)
    trajectory = load_trajectory(protocol.trajectory, protocol.safety, rest_angle_rad=model.theta_rest_rad)
    out = Soak()
    with connected_rig(protocol, subject) as (sim, devices, sup):
        assert sim is not None
        check_session_zero(Session.open(session, subject), protocol, devices, sup, sim, Unattended())
        sup.arm(protocol.stimulation.frequency_hz)
        rig = ArmedRig(protocol, sup, paced=False)
        rig.move(model.theta_rest_rad, 2.0)  # from the zero check's reference posture, as fesexo run
        for i in range(trials):
            rig.move(model.theta_rest_rad, 0.3)
            sim.body.start_trial(i)
            condition = ("mpc", "mpc-fes")[(i // 10) % 2] if i % 10 == 9 else ("pd", "pd-fes")[i % 2]
            data = run_trial(protocol, sup, rig.loop, condition, model, trajectory)
            out.conditions.append(condition)
            out.statuses.append(data.status)
            out.rms_error_deg.append(data.rms_error_deg)
            out.wall_s.append(data.wall_s)
            out.rss_mib.append(rss_mib())
            if i % 40 == 39:
                sim.rest(60.0)  # the subject rests now and then, as in the protocol
        sup.release()
    return out


def main() -> dict[str, object]:
    from bench.common import SUBJECT, calibrated, save, table

    base = load_protocol()
    result = soak(short_protocol(base), SUBJECT, calibrated(base))
    pd = [w for c, w in zip(result.conditions, result.wall_s, strict=True) if c in ("pd", "pd-fes")]
    first, last = np.array(pd[:40]), np.array(pd[-40:])
    drift = float(np.median(last) / np.median(first))
    growth = float(result.rss_mib[-1] - result.rss_mib[19])
    table(
        f"soak: {len(result.wall_s)} trials in one process",
        ["stretch", "median s", "p99 s"],
        [["first 40 pd/pd-fes", float(np.median(first)), float(np.percentile(first, 99))],
         ["last 40 pd/pd-fes", float(np.median(last)), float(np.percentile(last, 99))]],
    )  # fmt: skip
    out = {
        "trials": len(result.wall_s),
        "median_ratio_last_to_first": drift,
        "drift_target": TIMING_DRIFT_MAX,
        "drift_ok": drift <= TIMING_DRIFT_MAX,
        "rss_growth_mib_from_trial_20": growth,
        "all_complete": all(s == "complete" for s in result.statuses),
    }
    print(out)
    save("soak", out)
    return out


if __name__ == "__main__":
    main()
