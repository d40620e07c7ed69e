"""Where a lockstep sample's wall time goes, and the most a faster simulated rig could give.

Issue #19 asks for pd ≥ 25× real time, mpc-fes ≥ 12× and a virtual calibration ≤ 10 s, every sample
through the drivers a real rig uses. This bench splits each sample's wall time, in the same runs users
make, into:

- the simulated rig: the drive's frame handling (in lockstep a set-point is one compiled call, its
  decode, the body's period, its sensors and reply; the rest is its Python around it and the wire)
  and the stimulator's input it serves at each frame;
- the controller: the torque law, the pulse-width law and the work after the command (the MPC's
  solves in lockstep);
- the rest of the host: the loop, the supervisor, the drivers, the codecs, python-can.

A simulated rig that cost nothing would leave the controller and the rest of the host: their sum
bounds the speed any faster simulator (compiled, flattened, vectorized) could reach behind the same
drivers. Each timed call adds two clock reads (about 0.1 µs), counted where it is made.

    python bench/sample_cost.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.before_after import CALIBRATED, CALIBRATION_TARGET_S
from bench.before_after import TARGETS as TRIAL_TARGETS
from bench.common import run_one_trial, save, table
from fesexo.hardware.sim import drive_frame
from fesexo.hardware.sim.body import Body
from fesexo.hardware.sim.motor_node import SimulatedMotorNode
from fesexo.hardware.sim.stimulator import SerialDevice
from fesexo.loop import ControlLoop
from fesexo.protocol import load_protocol
from fesexo.session.store import session_path
from fesexo.workflow.calibrate import calibrate
from fesexo.workflow.operator import Unattended


@dataclass
class Split:
    """Wall seconds of one run, by where they were spent."""

    samples: int = 0
    loop_s: float = 0.0  # inside the control loop
    rig_s: float = 0.0  # of which in the simulated rig
    body_s: float = 0.0  # of which (in the rig) the body's step, outside the compiled frame
    frame_s: float = 0.0  # of which (in the rig) the compiled set-point frame (the body's period inside)
    stimulator_s: float = 0.0  # of which (in the rig) the stimulator's input served at each frame
    controller_s: float = 0.0  # of which in the controller's laws

    def per_sample_us(self) -> dict[str, float]:
        n = max(self.samples, 1)
        host = self.loop_s - self.rig_s - self.controller_s
        return {
            "sample_us": self.loop_s / n * 1e6,
            "rig_us": self.rig_s / n * 1e6,
            "body_us": self.body_s / n * 1e6,
            "frame_us": self.frame_s / n * 1e6,
            "stimulator_us": self.stimulator_s / n * 1e6,
            "drive_us": (self.rig_s - self.body_s - self.frame_s - self.stimulator_s) / n * 1e6,
            "controller_us": self.controller_s / n * 1e6,
            "host_us": host / n * 1e6,
        }


def _timed(call: Callable[..., Any], split: Split, field: str) -> Callable[..., Any]:
    def timed(*args: Any) -> Any:
        start = time.perf_counter()
        try:
            return call(*args)
        finally:
            setattr(split, field, getattr(split, field) + time.perf_counter() - start)

    return timed


@contextmanager
def timing(split: Split) -> Iterator[None]:
    """Time the simulated rig's parts and the loop's laws of every rig built inside."""
    run = ControlLoop._run
    parts = [(SimulatedMotorNode, "_on_frame", "rig_s"), (Body, "step", "body_s"),
             (drive_frame, "set_point", "frame_s"), (SerialDevice, "serve_step", "stimulator_s")]  # fmt: skip
    originals = [getattr(cls, name) for cls, name, _ in parts]

    def timed_run(
        loop: ControlLoop, n: int, rec: Any, state: Any, torque: Any, pulses: Any, after: Any
    ) -> Any:
        laws: list[Any] = [
            None if law is None else _timed(law, split, "controller_s") for law in (torque, pulses, after)
        ]
        start = time.perf_counter()
        try:
            return run(loop, n, rec, state, *laws)
        finally:
            split.loop_s += time.perf_counter() - start
            split.samples += loop.samples_done

    for (cls, name, field), original in zip(parts, originals, strict=True):
        setattr(cls, name, _timed(original, split, field))
    setattr(ControlLoop, "_run", timed_run)  # noqa: B010 (a method replaced while timing)
    try:
        yield
    finally:
        for (cls, name, _), original in zip(parts, originals, strict=True):
            setattr(cls, name, original)
        setattr(ControlLoop, "_run", run)  # noqa: B010


def trial_split(condition: str) -> Split:
    protocol = load_protocol()
    run_one_trial(protocol, condition)  # the calibrated subject exists and the code is warm
    split = Split()
    with timing(split):
        run_one_trial(protocol, condition)
    return split


def calibration_split() -> tuple[Split, float]:
    protocol = load_protocol()
    split = Split()
    with tempfile.TemporaryDirectory() as tmp, timing(split):
        start = time.perf_counter()
        calibrate(session_path(Path(tmp), CALIBRATED), CALIBRATED, protocol, Unattended())
        wall_s = time.perf_counter() - start
    return split, wall_s


def _median(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: statistics.median(r[k] for r in rows) for k in rows[0]}


def main() -> dict[str, object]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs of each trial condition (medians)")
    args = parser.parse_args()
    period_s = load_protocol().control.loop_period_s
    trials: dict[str, dict[str, float]] = {}
    for condition, target in TRIAL_TARGETS.items():
        row = _median([trial_split(condition).per_sample_us() for _ in range(args.repeats)])
        row["x_real_time"] = period_s * 1e6 / row["sample_us"]
        row["x_real_time_free_rig"] = period_s * 1e6 / (row["sample_us"] - row["rig_us"])
        row["target_x_real_time"] = target
        trials[condition] = row
    split, wall_s = calibration_split()
    cal = split.per_sample_us()
    calibration = {
        **cal,
        "samples": split.samples,
        "wall_s": wall_s,
        "outside_loop_s": wall_s - split.loop_s,
        "wall_s_free_rig": wall_s - split.rig_s,
        "target_s": CALIBRATION_TARGET_S,
    }
    runs = {**trials, "calibration": calibration}
    rows = [
        ("µs a sample", "sample_us"),
        ("  simulated rig", "rig_us"),
        ("    its compiled set-point frame (the body inside)", "frame_us"),
        ("    its body's step, outside that frame", "body_us"),
        ("    its stimulator's input", "stimulator_us"),
        ("    the rest of its drive (Python, the wire)", "drive_us"),
        ("  controller", "controller_us"),
        ("  rest of the host", "host_us"),
    ]
    table(
        "where a lockstep sample's wall time goes (medians)",
        ["", *runs],
        [[label, *(r[key] for r in runs.values())] for label, key in rows]
        + [
            ["× real time", *(r["x_real_time"] for r in trials.values()), "–"],
            [
                "× real time, a simulated rig that cost nothing",
                *(r["x_real_time_free_rig"] for r in trials.values()),
                "–",
            ],
            ["target × real time", *(r["target_x_real_time"] for r in trials.values()), "–"],
            [
                "wall s (outside the loop)",
                *("–" for _ in trials),
                f"{wall_s:.3g} ({calibration['outside_loop_s']:.2g})",
            ],
            [
                "wall s, a simulated rig that cost nothing",
                *("–" for _ in trials),
                calibration["wall_s_free_rig"],
            ],
            ["target wall s", *("–" for _ in trials), CALIBRATION_TARGET_S],
        ],
    )
    out = {"repeats": args.repeats, "trials": trials, "calibration": calibration}
    save("sample_cost", out)
    return out


if __name__ == "__main__":
    main()
