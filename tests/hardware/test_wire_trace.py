"""A trace of the wire: every CAN frame and stimulator byte, in logs the usual CAN tools read."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import can
import pytest
from typer.testing import CliRunner

from fesexo.cli import app
from fesexo.errors import ConfigError
from fesexo.hardware import sciencemode2 as sm
from fesexo.hardware.connect import open_devices
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.hardware.trace import DEVICE_TO_HOST_ID, HOST_TO_DEVICE_ID, STIMULATOR_CHANNEL, WireTrace
from fesexo.protocol import Protocol
from fesexo.safety import supervise
from fesexo.session.store import Session
from tests.conftest import SUBJECTS

READERS = {"blf": can.BLFReader, "asc": can.ASCReader}


@pytest.mark.parametrize("fmt", sorted(READERS))
def test_every_frame_and_stimulator_byte_is_in_the_trace(
    protocol: Protocol, tmp_path: Path, fmt: str
) -> None:
    path = tmp_path / f"trace.{fmt}"
    with SimulatedRig(protocol, "S01") as rig:
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        try:
            with WireTrace(path, rig.can_interface, rig.can_channel, rig.now) as trace:
                devices.stimulator.tap(trace.stimulator_bytes)
                sup = supervise(protocol, devices)
                sup.arm(protocol.stimulation.frequency_hz)
                for k in range(200):
                    if k % 25 == 0:
                        sup.set_pulse_widths({"biceps": 100e-6 if k else 0.0, "triceps": 0.0})
                    sup.command_torque(0.5)
                sup.release()
                devices.stimulator.tap(None)
        finally:
            devices.close()
    frames = list(READERS[fmt](str(path)))
    drive = [m for m in frames if m.arbitration_id in (0, protocol.rig.exo.motor_id)]
    # enter, 200 set-points and the release's zero torque and exit, each answered
    assert len(drive) >= 2 * 203
    assert all(len(m.data) == 8 for m in drive)
    sent = b"".join(bytes(m.data) for m in frames if m.arbitration_id == HOST_TO_DEVICE_ID)
    heard = b"".join(bytes(m.data) for m in frames if m.arbitration_id == DEVICE_TO_HOST_ID)
    stim = [m for m in frames if m.arbitration_id in (HOST_TO_DEVICE_ID, DEVICE_TO_HOST_ID)]
    assert stim and all(m.channel in (STIMULATOR_CHANNEL, STIMULATOR_CHANNEL - 1) for m in stim)
    host = [sm.decode(f)[1] for f in sm.FrameReader().feed(sent)]
    device = [sm.decode(f)[1] for f in sm.FrameReader().feed(heard)]
    assert any(isinstance(m, sm.StartChannelListMode) for m in host)  # the pulse widths sent
    assert any(isinstance(m, sm.StopChannelListMode) for m in host)  # the release
    assert any(isinstance(m, sm.Ack) for m in device)
    # on the rig's clock: the 200 set-points span 0.2 s of lockstep time
    times = [m.timestamp for m in drive]
    assert 0.19 <= max(times) - min(times) <= 0.5


def test_a_trace_file_of_another_kind_is_refused(protocol: Protocol, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="blf or asc"):
        WireTrace(tmp_path / "trace.csv", "virtual", "x", float)


@pytest.mark.slow
def test_a_traced_run_names_its_trace_in_each_trial(
    calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path
) -> None:
    subject = SUBJECTS[4]
    shutil.copy(calibrated[subject][1], tmp_path / f"{subject}.h5")
    args = [
        "run",
        "--subject",
        subject,
        "--sessions",
        str(tmp_path),
        "--condition",
        "pd",
        "--wire-trace",
        "blf",
    ]
    done = CliRunner().invoke(app, args)
    assert done.exit_code == 0, done.output[-3000:]
    session = Session.open(tmp_path / f"{subject}.h5")
    (trial,) = session.trials()
    trace = tmp_path / trial.wire_trace
    assert trace.suffix == ".blf" and trace.exists()
    assert any(k == "wire-trace" and d == trace.name for _, k, d in session.events())
    samples = len(session.trial_arrays(("t",))[trial.number]["t"])
    frames = sum(1 for m in can.BLFReader(str(trace)) if m.arbitration_id in (0, 1))
    assert frames >= 2 * samples  # every command of the trial and its reply (and the moves around it)
