"""On the wall clock the arm stays held while the workflow works between measurements."""

from __future__ import annotations

import math
import time

import pytest

from fesexo.calibration.procedures import ArmedRig
from fesexo.errors import SafetyStop
from fesexo.hardware.connect import open_devices
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.loop import freeze_interpreter
from fesexo.protocol import Protocol
from fesexo.safety import supervise
from tests.rerun import Backoff

pytestmark = pytest.mark.realtime


def _drop(protocol: Protocol, held: bool) -> float:
    """_drop_while_busy, again after a pause (Backoff) if a deadline stop ended it before anything
    was measured (a loaded host can miss the 1 kHz loop's deadlines on the wall clock, or stall past
    the drive's command timeout; any other stop fails the test)."""
    backoff = Backoff(window_s=120.0)
    while True:
        try:
            return _drop_while_busy(protocol, held)
        except SafetyStop as exc:
            clock = "deadline misses" in str(exc) or "command timeout" in str(exc)
            if not clock or not backoff.another():
                raise


def _drop_while_busy(protocol: Protocol, held: bool, busy_s: float = 0.5) -> float:
    """Hold the arm at −20°, then do busy_s of other work (with or without held()); how far it fell.
    The operator holds the arm at −20° until the drive is armed, so no move on the wall clock comes
    first (1.3 s of moves and holds before: in a bad spell of this VM, 15–40 misses a second, every
    attempt's setup met the 20-miss budget for two minutes)."""
    with SimulatedRig(protocol, "S05", clock="realtime", theta0_rad=math.radians(-20.0)) as rig:
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        try:
            sup = supervise(protocol, devices)
            freeze_interpreter()  # before arming, as connected_rig does on the wall clock
            with rig.arm_held_at(math.radians(-20.0)):  # the operator holds it there until the drive has it
                sup.arm(protocol.stimulation.frequency_hz)
            arm = ArmedRig(protocol, sup, paced=True)
            arm.hold(0.3)  # (a short stretch on the wall clock: a loaded host's misses have less to hit)
            before = rig.body.theta_rad
            if held:
                with arm.held():
                    time.sleep(busy_s)  # a fit, a durable write, an operator thinking
                    sum(i * i for i in range(200_000))  # ... some of it holding the interpreter
            else:
                time.sleep(busy_s)
                sum(i * i for i in range(200_000))
            with rig.lock:
                rig.motor.catch_up()
            fell = abs(rig.body.theta_rad - before)
            assert not sup.tripped
            sup.release()
            return fell
        finally:
            devices.close()


def test_the_arm_stays_held_while_the_workflow_works(protocol: Protocol) -> None:
    assert _drop(protocol, held=True) < math.radians(1.0)


def test_without_it_the_drive_times_out_and_the_arm_falls(protocol: Protocol) -> None:
    assert _drop(protocol, held=False) > math.radians(5.0)
