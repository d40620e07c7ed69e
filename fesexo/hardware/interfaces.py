"""The device interfaces every driver offers the safety supervisor, in one place.

The supervisor and the loop import only these (and the joint-state record), never a driver's or the
simulator's module: any exoskeleton drive and any stimulator that offer these methods can sit behind
the supervisor, a real one, the simulated rig's, or a test's scripted stand-in.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol as Interface

from fesexo.hardware.exo_can import JointState
from fesexo.hardware.joint import JointZero


class JointDrive(Interface):
    """An exoskeleton joint drive: read its own position released, enable once it has the joint's
    zero, command a joint torque, report the joint, release."""

    last: JointState | None  # the last joint state it reported
    last_reply_s: float  # when that reply arrived, on the bus's time base
    zero: JointZero | None  # drive -> joint for this power-up (the session's zeroing step)

    def read_positions_rad(self, readings: int = 20) -> list[float]: ...
    def enable(self) -> JointState: ...
    def command_torque(self, tau_nm: float) -> JointState: ...
    def disable(self) -> JointState | None: ...
    def close(self) -> None: ...


class Stimulator(Interface):
    """A stimulator: configure channels and currents, set pulse widths, keep alive, stop."""

    def open(self) -> None: ...
    def configure(
        self, channels: dict[str, int], current_a: dict[str, float], frequency_hz: float
    ) -> None: ...
    def set_pulse_widths(self, pw_s: dict[str, float]) -> None: ...
    def single_pulse(self, muscle: str, pw_s: float) -> None: ...
    def keep_alive(self) -> None: ...
    def stop(self) -> None: ...
    def close(self) -> None: ...
    def tap(self, listener: Callable[[bytes, bool], None] | None) -> None: ...


@dataclass
class Devices:
    """A rig's open drivers and the clock they run on (wall time, or a lockstep rig's simulated time)."""

    exo: JointDrive
    stimulator: Stimulator
    clock: Callable[[], float]

    def close(self) -> None:
        self.exo.close()
        self.stimulator.close()
