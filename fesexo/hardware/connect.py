"""Open the drivers for the rig a protocol names: the same drivers for real and simulated rigs."""

from __future__ import annotations

import time
from dataclasses import dataclass

from fesexo.errors import ConfigError
from fesexo.hardware.exo_can import ExoDrive
from fesexo.hardware.interfaces import Devices, Stimulator
from fesexo.hardware.joint import JointZero
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.hardware.sim.wire import INTERFACE as SIM_INTERFACE
from fesexo.hardware.stimulator import UECU, RehaStim2
from fesexo.protocol import Protocol

LOCKSTEP_TIMEOUT_S = 0.5


@dataclass(frozen=True)
class Wiring:
    """Where a hardware rig's devices are today: each given value replaces the protocol's
    (rig.exo.interface, rig.exo.channel, rig.stimulator.port) for this connection only. The protocol
    and its hash stay as the session recorded them: a replugged adapter does not make a new study."""

    can_interface: str | None = None
    can_channel: str | None = None
    stimulator_port: str | None = None

    def given(self) -> bool:
        return any(v is not None for v in (self.can_interface, self.can_channel, self.stimulator_port))

    def describe(self, protocol: Protocol) -> str:
        exo, port = protocol.rig.exo, self.stimulator_port or protocol.rig.stimulator.port
        return (
            f"CAN {self.can_interface or exo.interface}:{self.can_channel or exo.channel}, stimulator {port}"
        )


def open_devices(
    protocol: Protocol,
    sim: SimulatedRig | None = None,
    zero: JointZero | None = None,
    wiring: Wiring | None = None,
) -> Devices:
    """Drivers for the protocol's rig; with a SimulatedRig, its CAN channel, pty and clock; on a
    hardware rig, where ``wiring`` says the devices are. The drive arms only once it has the joint's
    zero (``zero`` here, or set later from the zeroing step)."""
    rig = protocol.rig
    exo_rig, port, clock = rig.exo, rig.stimulator.port, time.monotonic
    if wiring is not None and wiring.given():
        if rig.kind == "sim":
            raise ConfigError(
                "--can-interface, --can-channel and --stimulator-port are for a hardware rig",
                hint='the simulated rig wires itself; set [rig] kind = "hardware" to connect to devices',
            )
        exo_rig = rig.exo.model_copy(
            update={
                "interface": wiring.can_interface or rig.exo.interface,
                "channel": wiring.can_channel or rig.exo.channel,
            }
        )
        port = wiring.stimulator_port or port
    wait_for_updates = False  # on the wall clock, pulse-width acks are checked without blocking the loop
    reply_timeout_s = protocol.safety.can_reply_timeout_s
    ack_timeout_s = protocol.safety.stimulator_ack_timeout_s
    if rig.kind == "sim":
        if sim is None:
            raise ConfigError(
                "rig.kind is sim but no simulated rig is running",
                hint="start a SimulatedRig (fesexo does this for you on the sim rig)",
            )
        exo_rig = rig.exo.model_copy(update={"interface": SIM_INTERFACE, "channel": sim.can_channel})
        port = sim.stimulator_port
        clock = sim.now
        if sim.clock_mode == "lockstep":
            # Lockstep time is simulated: a wall-clock deadline says nothing about the rig there, and
            # thread hand-offs on a loaded machine can take longer than a real drive's reply. A reply
            # that never comes is still caught, after LOCKSTEP_TIMEOUT_S of wall time.
            reply_timeout_s = max(reply_timeout_s, LOCKSTEP_TIMEOUT_S)
            ack_timeout_s = max(ack_timeout_s, LOCKSTEP_TIMEOUT_S)
            # ... and a device answers within a step: an update's ack must have come once the rig has
            # moved on (the simulated rig serves the stimulator's input at every motor frame)
            wait_for_updates = True
    # the simulated rig's wire is a python-can interface of its own ("fesexo-sim"): opened by name, as
    # any CAN adapter is (python-can's virtual bus with a cheaper frame copy and the rig's timestamps)
    exo = ExoDrive(exo_rig, reply_timeout_s, zero=zero)
    stim: Stimulator
    if rig.stimulator.kind == "uecu":
        stim = UECU(
            port, rig.stimulator.baudrate, ack_timeout_s, clock=clock, wait_for_updates=wait_for_updates
        )
    else:
        stim = RehaStim2(
            port, rig.stimulator.baudrate, ack_timeout_s, clock=clock, wait_for_updates=wait_for_updates
        )
    exo.open()
    try:
        stim.open()
    except Exception:
        exo.close()
        raise
    return Devices(exo, stim, clock)
