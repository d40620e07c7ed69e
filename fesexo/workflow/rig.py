"""The rig a protocol names, connected and supervised, for as long as a workflow needs it."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

from fesexo.hardware.connect import Wiring, open_devices
from fesexo.hardware.exo_can import ExoDrive
from fesexo.hardware.interfaces import Devices
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.hardware.trace import WireTrace
from fesexo.loop import freeze_interpreter, one_maths_thread
from fesexo.protocol import Protocol
from fesexo.safety import Supervisor, supervise


@contextmanager
def connected_rig(
    protocol: Protocol,
    subject: str,
    realtime: bool = False,
    ceilings: tuple[dict[str, float], dict[str, float]] | None = None,
    wiring: Wiring | None = None,
    trace: Path | None = None,
) -> Iterator[tuple[SimulatedRig | None, Devices, Supervisor]]:
    """The protocol's rig (the simulated one with this virtual subject on a sim rig), its drivers
    and their supervisor, with the subject's calibrated (pulse width, current) ceilings once known
    (a hardware rig's devices where ``wiring`` says, else where the protocol says), the wire traced
    into ``trace`` (.blf or .asc) if given;
    everything is released on the way out, and whatever goes wrong the rig is made safe first."""
    with ExitStack() as stack:
        stack.enter_context(one_maths_thread())  # no BLAS thread spinning beside the loop
        sim = None
        if protocol.rig.kind == "sim":
            sim = stack.enter_context(
                SimulatedRig(protocol, subject, clock="realtime" if realtime else "lockstep")
            )
        devices = open_devices(protocol, sim, wiring=wiring)
        stack.callback(devices.close)
        if sim is None or realtime:
            freeze_interpreter()  # the wall clock's loops collect no garbage: its long pass runs now
        pw_max_s, current_a = ceilings if ceilings is not None else (None, None)
        supervisor = supervise(protocol, devices, pw_max_s=pw_max_s, subject_current_a=current_a)
        if sim is None:
            supervisor.record("connected", (wiring or Wiring()).describe(protocol))
        if trace is not None:
            exo = devices.exo
            assert isinstance(exo, ExoDrive)
            stamp = sim.now if sim is not None else time.time  # the CAN bus's own time base
            wire = stack.enter_context(WireTrace(trace, exo.rig.interface, exo.rig.channel, stamp))
            devices.stimulator.tap(wire.stimulator_bytes)
            stack.callback(devices.stimulator.tap, None)
            supervisor.record("wire-trace", trace.name)
        try:
            yield sim, devices, supervisor
        except BaseException as exc:
            if supervisor.armed:  # whatever went wrong (a full disk, a bug), the rig is made safe first
                supervisor.record("safe-state", f"stopped by {type(exc).__name__}: {exc}")
                supervisor.safe_state()
            raise
