"""The UECU driver against the simulated UECU on a pty, through the supervisor."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fesexo.cli import app
from fesexo.errors import DeviceError, SafetyStop
from fesexo.hardware.connect import open_devices
from fesexo.hardware.interfaces import Devices
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.hardware.stimulator import UECU
from fesexo.protocol import Protocol, load_protocol
from fesexo.safety import Supervisor, supervise
from tests.conftest import write_protocol


def uecu_text(default_text: str) -> str:
    return (
        default_text.replace('kind = "rehastim2"', 'kind = "uecu"')
        .replace("baudrate = 460800", "baudrate = 9600")
        .replace("pulse_width_max_us = 500", "pulse_width_max_us = 255")
    )


@pytest.fixture
def uecu_protocol(default_text: str, tmp_path: Path) -> Protocol:
    return load_protocol(write_protocol(tmp_path, uecu_text(default_text)))


@pytest.fixture
def uecu_bench(uecu_protocol: Protocol) -> Iterator[tuple[SimulatedRig, Devices, Supervisor]]:
    with SimulatedRig(uecu_protocol, "S05") as rig:
        devices = open_devices(uecu_protocol, rig, zero=rig.exact_zero)
        assert isinstance(devices.stimulator, UECU)
        sup = supervise(uecu_protocol, devices)
        sup.arm(uecu_protocol.stimulation.frequency_hz)
        try:
            yield rig, devices, sup
        finally:
            devices.close()


def test_uecu_protocol_refuses_pulse_width_ceiling_above_the_device(
    default_text: str, tmp_path: Path
) -> None:
    text = uecu_text(default_text).replace("pulse_width_max_us = 255", "pulse_width_max_us = 300")
    result = CliRunner().invoke(app, ["protocol", "check", str(write_protocol(tmp_path, text))])
    assert result.exit_code == 2
    assert "safety.pulse_width_max_us" in result.output and "uecu" in result.output


def test_uecu_schedule_delivers_pulse_widths_to_the_body(
    uecu_bench: tuple[SimulatedRig, Devices, Supervisor],
) -> None:
    rig, devices, sup = uecu_bench
    assert rig.stimulator.schedules == {1: 25}  # type: ignore[attr-defined]
    st = devices.exo.last
    assert st is not None
    for k in range(400):
        if k % 25 == 0:
            sup.set_pulse_widths({"biceps": 40e-6, "triceps": 0.0})
        st = sup.command_torque(max(-8.0, min(8.0, 30.0 * (-0.6 - st.theta_rad) - 2.0 * st.theta_dot_rad_s)))
    (pw, current), (pw_tri, _) = rig.outputs.muscle_outputs(rig.now())
    assert pw == pytest.approx(40e-6) and current == pytest.approx(0.060) and pw_tri == 0.0
    assert rig.body.fes_torque_nm() > 0.0
    sup.release()
    assert not rig.outputs.delivering()


def test_uecu_refuses_changes_beyond_its_channel_limits(
    uecu_bench: tuple[SimulatedRig, Devices, Supervisor],
) -> None:
    rig, devices, _ = uecu_bench
    stim = devices.stimulator
    assert isinstance(stim, UECU)
    stim.current_a["biceps"] = 0.080  # more than the 60 mA the channel was set up with
    stim.set_pulse_widths({"biceps": 30e-6})
    devices.exo.command_torque(0.0)  # one period: the device has answered
    with pytest.raises(DeviceError, match="refused"):
        stim.keep_alive()  # an update's replies are checked by the driver's next call
    assert not rig.outputs.delivering()


def test_uecu_single_pulse_reaches_the_body_for_one_period(
    uecu_bench: tuple[SimulatedRig, Devices, Supervisor],
) -> None:
    rig, _, sup = uecu_bench
    sup.single_pulse("triceps", 30e-6)
    (_, _), (pw, _) = rig.outputs.muscle_outputs(rig.now())
    assert pw == pytest.approx(30e-6)
    for _ in range(30):
        sup.command_torque(0.0)
    (_, _), (pw, _) = rig.outputs.muscle_outputs(rig.now())
    assert pw == 0.0


def test_silent_uecu_trips_to_the_safe_state(uecu_bench: tuple[SimulatedRig, Devices, Supervisor]) -> None:
    rig, _, sup = uecu_bench
    rig.stimulator.faults.silent = True
    sup.set_pulse_widths({"biceps": 30e-6, "triceps": 0.0})
    sup.command_torque(0.0)  # one period: a live device would have answered
    with pytest.raises(SafetyStop, match="did not answer"):
        sup.set_pulse_widths({"biceps": 30e-6, "triceps": 0.0})  # finds the last update unanswered
    assert sup.tripped and not rig.motor.enabled


def test_rig_check_with_the_uecu(default_text: str, tmp_path: Path) -> None:
    path = write_protocol(tmp_path, uecu_text(default_text))
    result = CliRunner().invoke(app, ["rig", "check", "--protocol", str(path)])
    assert result.exit_code == 0, result.output
    assert result.output.count("acknowledged") == 2
