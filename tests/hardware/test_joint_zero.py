"""The joint from the drive: transmission ratio, direction, a power-up origin, the zero and its check."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from fesexo.errors import ConfigError, JointZeroError
from fesexo.hardware.connect import open_devices
from fesexo.hardware.joint import JointZero
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.protocol import Protocol, load_protocol
from fesexo.safety import supervise
from fesexo.workflow.operator import Unattended
from fesexo.workflow.zeroing import check_zero, take_zero
from tests.conftest import write_protocol

GEARED = {"rig.exo.transmission_ratio": 2.5, "rig.exo.direction": -1}
OFFSET_RAD = 2.0  # the drive's position at the joint's 0 after its power-up


@given(
    ratio=st.floats(0.1, 100.0),
    direction=st.sampled_from([1, -1]),
    reference=st.floats(-3.0, 3.0),
    at_reference=st.floats(-12.5, 12.5),
    joint=st.floats(-3.0, 3.0),
    torque=st.floats(-50.0, 50.0),
    speed=st.floats(-10.0, 10.0),
)
def test_the_mapping_inverts_and_passes_power_through_unchanged(
    ratio: float,
    direction: int,
    reference: float,
    at_reference: float,
    joint: float,
    torque: float,
    speed: float,
) -> None:
    z = JointZero(ratio, direction, reference, at_reference)
    assert z.joint_rad(z.drive_rad(joint)) == pytest.approx(joint, abs=1e-9)
    assert z.joint_rad(at_reference) == pytest.approx(reference)
    assert z.joint_torque_nm(z.drive_torque_nm(torque)) == pytest.approx(torque, abs=1e-9)
    assert z.joint_velocity_rad_s(z.drive_velocity_rad_s(speed)) == pytest.approx(speed, abs=1e-9)
    # a transmission changes torque and speed, not power
    drive_power = z.drive_torque_nm(torque) * z.drive_velocity_rad_s(speed)
    assert drive_power == pytest.approx(torque * speed, abs=1e-9)
    assert JointZero.from_dict(z.to_dict()) == z


@pytest.fixture
def geared(protocol: Protocol) -> Protocol:
    return protocol.derive(GEARED)


@pytest.fixture
def rig(geared: Protocol) -> Iterator[SimulatedRig]:
    with SimulatedRig(geared, "S01", power_up_offset_rad=OFFSET_RAD) as r:
        yield r


def test_zeroed_at_the_reference_the_drive_reports_the_joint_and_takes_joint_torque(
    geared: Protocol, rig: SimulatedRig
) -> None:
    devices = open_devices(geared, rig)
    try:
        zero, spread = take_zero(geared, devices, rig, Unattended())
        assert spread < math.radians(0.05)
        # the drive read its own shaft: the offset it powered up with, not the joint's 0
        assert zero.drive_rad_at_reference == pytest.approx(OFFSET_RAD, abs=1e-3)
        devices.exo.zero = zero
        sup = supervise(geared, devices)
        state = sup.arm(geared.stimulation.frequency_hz)
        assert state.theta_rad == pytest.approx(rig.body.encoder_theta_rad, abs=1e-3)
        for _ in range(200):  # flex the elbow with +3 N·m at the joint
            state = sup.command_torque(3.0)
            # what the drive was sent: 3 / 2.5 N·m, the other way
            assert rig.motor.setpoint.torque_nm == pytest.approx(-3.0 / 2.5, abs=0.01)
            assert rig.body.tau_exo_nm == pytest.approx(3.0, abs=0.03)  # at the joint
            assert state.theta_rad == pytest.approx(rig.body.encoder_theta_rad, abs=1e-3)
        assert state.theta_dot_rad_s > 0.1 and state.theta_rad > 0.02  # it flexed, and says so
        assert state.tau_exo_nm == pytest.approx(3.0, abs=0.05)
        sup.release()
    finally:
        devices.close()


@pytest.mark.realtime
def test_the_simulated_operator_holds_the_arm_still_however_long_the_readings_take(
    geared: Protocol, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On the wall clock a loaded host can spread the zeroing's readings over a fifth of a second;
    the relaxed arm must not fall meanwhile (a person holds it still at the reference posture)."""
    with SimulatedRig(geared, "S01", clock="realtime", power_up_offset_rad=OFFSET_RAD) as rig:
        devices = open_devices(geared, rig)
        try:
            one_at_a_time = devices.exo.read_positions_rad

            def slowly(readings: int = 20) -> list[float]:
                got = []
                for _ in range(readings):
                    got += one_at_a_time(1)
                    time.sleep(0.01)
                return got

            monkeypatch.setattr(devices.exo, "read_positions_rad", slowly)
            zero, spread = take_zero(geared, devices, rig, Unattended())
            assert spread < math.radians(0.05)
            assert zero.drive_rad_at_reference == pytest.approx(OFFSET_RAD, abs=1e-3)
        finally:
            devices.close()


def test_the_drive_refuses_to_arm_without_a_zero(geared: Protocol, rig: SimulatedRig) -> None:
    devices = open_devices(geared, rig)
    try:
        sup = supervise(geared, devices)
        with pytest.raises(JointZeroError, match="no zero") as caught:
            sup.arm(geared.stimulation.frequency_hz)
        assert "--step zero" in caught.value.hint
        assert not sup.armed and not rig.motor.enabled
        assert [e.kind for e in sup.events] == ["joint-zero"]
    finally:
        devices.close()


def _zero_on(protocol: Protocol, offset_rad: float) -> JointZero:
    with SimulatedRig(protocol, "S01", power_up_offset_rad=offset_rad) as r:
        devices = open_devices(protocol, r)
        try:
            return take_zero(protocol, devices, r, Unattended())[0]
        finally:
            devices.close()


@pytest.mark.parametrize(
    ("offset_rad", "accepted"),
    [(OFFSET_RAD, True), (OFFSET_RAD + 0.01, True), (OFFSET_RAD + 2 * math.pi / 9, False), (0.0, False)],
    ids=["same power-up", "0.2° at the joint", "a lost rotor turn", "another power-up"],
)
def test_a_drive_that_lost_its_zero_refuses_to_arm(
    geared: Protocol, offset_rad: float, accepted: bool
) -> None:
    """The stored zero is checked at the reference posture before arming: the same power-up (or a
    reading within the tolerance) arms; a power cycle (a rotor turn of an AK80-9, 40° / 2.5 at the
    joint, or any other origin) refuses with the re-zeroing command."""
    stored = _zero_on(geared, OFFSET_RAD)
    with SimulatedRig(geared, "S01", power_up_offset_rad=offset_rad) as r:
        devices = open_devices(geared, r)
        try:
            sup = supervise(geared, devices)
            if accepted:
                off = check_zero(geared, devices, sup, stored, r, Unattended(), "S01")
                assert abs(off) <= geared.rig.exo.zero_tolerance_rad
                sup.arm(geared.stimulation.frequency_hz)
                sup.release()
            else:
                with pytest.raises(JointZeroError, match="refusing to arm") as caught:
                    check_zero(geared, devices, sup, stored, r, Unattended(), "S01")
                assert "--subject S01 --step zero --redo" in caught.value.hint
                assert devices.exo.zero is None and not r.motor.enabled
            assert sup.events[0].kind == "joint-zero"
        finally:
            devices.close()


def test_a_zero_taken_with_another_transmission_is_refused(protocol: Protocol, geared: Protocol) -> None:
    stored = _zero_on(protocol, OFFSET_RAD)  # ratio 1
    with SimulatedRig(geared, "S01", power_up_offset_rad=OFFSET_RAD) as r:
        devices = open_devices(geared, r)
        try:
            with pytest.raises(JointZeroError, match="another transmission"):
                check_zero(geared, devices, supervise(geared, devices), stored, r, Unattended(), "S01")
        finally:
            devices.close()


@pytest.mark.parametrize(
    ("change", "key"),
    [
        ({"rig.exo.direction": 0}, "rig.exo.direction"),
        ({"rig.exo.transmission_ratio": 0.4}, "safety.exo_torque_max_nm"),  # 18 N·m × 0.4 < 8 N·m
        (
            {"rig.exo.transmission_ratio": 5.0, "safety.velocity_max_deg_s": 720.0},
            "safety.velocity_max_deg_s",
        ),
        ({"rig.exo.transmission_ratio": 15.0}, "rig.exo.transmission_ratio"),  # 102° × 15 > ±12.5 rad
        ({"rig.exo.reference_posture_deg": 40.0}, "rig.exo.reference_posture_deg"),  # past joint_max
    ],
)
def test_the_protocol_checks_the_joint_through_the_transmission_against_the_datasheet(
    protocol: Protocol, change: dict[str, Any], key: str
) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        protocol.derive(change)


def test_a_protocol_without_the_transmission_keys_means_a_drive_on_the_axis(
    protocol: Protocol, tmp_path: Path
) -> None:
    kept = [
        line
        for line in protocol.text.splitlines()
        if not line.startswith(
            ("transmission_ratio", "direction", "reference_posture_deg", "zero_tolerance_deg")
        )
    ]
    exo = load_protocol(write_protocol(tmp_path, "\n".join(kept))).rig.exo
    assert (exo.transmission_ratio, exo.direction, exo.reference_posture_rad) == (1.0, 1, 0.0)
    assert exo.zero_tolerance_rad == pytest.approx(math.radians(3.0))
