"""The stimulation envelope holds on the wire: what the simulated devices receive is what was checked.

Every ceiling of METHOD.md §9 (the subject's calibrated pulse width and current, the protocol's
ceilings, the device's documented limits) is checked on the bytes the simulated stimulators decode,
not on what the host meant to send.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from fesexo.cli import app
from fesexo.devices import MOTOR_MODELS, STIMULATOR_MODELS
from fesexo.errors import ConfigError, SafetyStop
from fesexo.hardware import sciencemode2 as sm
from fesexo.hardware import uecu
from fesexo.hardware.connect import open_devices
from fesexo.hardware.interfaces import Devices
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.protocol import Protocol, load_protocol
from fesexo.safety import Supervisor, supervise
from tests.conftest import write_protocol
from tests.hardware.test_uecu_rig import uecu_text

runner = CliRunner()
REHASTIM2 = STIMULATOR_MODELS["rehastim2"]


def _with_current(text: str, current_ma: float, ceiling_ma: float) -> str:
    return (
        text.replace("current_max_ma = 70.0", f"current_max_ma = {ceiling_ma}")
        .replace("biceps = 60.0", f"biceps = {current_ma}")
        .replace("triceps = 60.0", f"triceps = {current_ma}")
    )


def test_the_rehastim2_limits_are_its_documented_ones() -> None:
    """ScienceMode2 device table: 0–126 mA at 1 kΩ in 2 mA steps; 0 or 20–500 µs in 1 µs steps."""
    assert REHASTIM2.current_max_a == pytest.approx(0.126)
    assert REHASTIM2.current_step_a == pytest.approx(0.002)
    assert (REHASTIM2.pulse_width_min_s, REHASTIM2.pulse_width_max_s) == pytest.approx((20e-6, 500e-6))
    assert REHASTIM2.pulse_width_step_s == pytest.approx(1e-6)


def test_a_protocol_torque_limit_above_the_motors_peak_torque_is_refused(
    default_text: str, tmp_path: Path
) -> None:
    # the AK60-6's torque field spans ±15 N·m, but the motor's peak torque is 9 N·m
    text = default_text.replace('motor_model = "AK80-9"', 'motor_model = "AK60-6"').replace(
        "exo_torque_max_nm = 8.0", "exo_torque_max_nm = 12.0"
    )
    text = text.replace("tau_exo_max_nm = 8.0", "tau_exo_max_nm = 8.0")
    with pytest.raises(ConfigError, match="peak torque"):
        load_protocol(write_protocol(tmp_path, text))
    assert MOTOR_MODELS["AK60-6"].peak_torque_nm < MOTOR_MODELS["AK60-6"].torque_max_nm


def test_a_current_above_126_ma_is_refused_for_the_rehastim2(default_text: str, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="current_max_ma"):
        load_protocol(write_protocol(tmp_path, _with_current(default_text, 128.0, 130.0)))


def test_a_current_off_the_device_steps_is_used_rounded_down_and_the_check_says_so(
    default_text: str, tmp_path: Path
) -> None:
    path = write_protocol(tmp_path, _with_current(default_text, 67.0, 67.0))
    protocol = load_protocol(path)
    assert protocol.rig.stimulator.current_a["biceps"] == pytest.approx(0.066)
    assert protocol.rig.stimulator.current_requested_a["biceps"] == pytest.approx(0.067)
    result = runner.invoke(app, ["protocol", "check", str(path)], env={"COLUMNS": "300"})
    assert result.exit_code == 0, result.output
    assert "66 mA used" in result.output and "67 mA is not on the rehastim2's 2 mA steps" in result.output


@pytest.fixture
def bench_67(default_text: str, tmp_path: Path) -> Iterator[tuple[SimulatedRig, Supervisor]]:
    protocol = load_protocol(write_protocol(tmp_path, _with_current(default_text, 67.0, 67.0)))
    with SimulatedRig(protocol, "S02") as rig:
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        try:
            # the supervisor is given the unrounded 67 mA, as a caller that bypasses the protocol might
            sup = supervise(protocol, devices, current_a={"biceps": 0.067, "triceps": 0.067})
            yield rig, sup
        finally:
            devices.close()


def test_a_67_ma_request_under_a_67_ma_ceiling_reaches_the_wire_as_66_ma(
    bench_67: tuple[SimulatedRig, Supervisor],
) -> None:
    rig, sup = bench_67
    rig.stimulator.received = []
    sup.arm(40.0)
    sup.set_pulse_widths({"biceps": 50e-6, "triceps": 0.0})
    sup.command_torque(0.0)  # one period: the device has read the update
    pulses = [p for m in rig.stimulator.received if isinstance(m, sm.StartChannelListMode) for p in m.pulses]
    assert pulses and all(p.current_ma <= 66 for p in pulses)
    assert pulses[0].current_ma == 66 and pulses[0].pulse_width_us == 50
    assert sup.current_a["biceps"] == pytest.approx(0.066)


@pytest.fixture(scope="module")
def rehastim_rig(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[Protocol, SimulatedRig, Devices]]:
    protocol = load_protocol()
    with SimulatedRig(protocol, "S03") as rig:
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        try:
            yield protocol, rig, devices
        finally:
            devices.close()


def _armed(protocol: Protocol, devices: Devices, pw_max_s: dict[str, float] | None = None) -> Supervisor:
    sup = supervise(protocol, devices, pw_max_s=pw_max_s)
    sup.arm(protocol.stimulation.frequency_hz)
    return sup


@pytest.mark.parametrize(
    ("pw_us", "accepted"), [(0, True), (1, False), (19, False), (19.9, False), (20, True), (500, True)]
)
def test_the_supervisor_sends_zero_or_the_device_range_and_refuses_the_dead_band(
    rehastim_rig: tuple[Protocol, SimulatedRig, Devices], pw_us: float, accepted: bool
) -> None:
    protocol, rig, devices = rehastim_rig
    sup = _armed(protocol, devices)
    rig.stimulator.received = []
    try:
        target = pw_us * 1e-6
        if accepted:
            sent = 0.0
            while sent < target - 1e-12:  # up the slew limit to the target
                sent = sup.set_pulse_widths({"biceps": target, "triceps": 0.0})["biceps"]
            assert sent == pytest.approx(target, abs=1e-12)
        else:
            with pytest.raises(SafetyStop, match="pw-limit"):
                sup.set_pulse_widths({"biceps": target, "triceps": 0.0})
            assert sup.tripped
        with rig.lock:
            rig.stimulator.serve()  # the device reads everything written
        widths = [p.pulse_width_us for m in rig.stimulator.received if isinstance(m, sm.StartChannelListMode)
                  for p in m.pulses]  # fmt: skip
        assert all(w == 0 or 20 <= w <= 500 for w in widths), widths
    finally:
        sup.release()


def test_stepping_down_into_the_dead_band_turns_the_muscle_off(
    rehastim_rig: tuple[Protocol, SimulatedRig, Devices],
) -> None:
    protocol, _rig, devices = rehastim_rig
    sup = _armed(protocol, devices)
    try:
        sup.set_pulse_widths({"biceps": 100e-6, "triceps": 0.0})
        assert sup.set_pulse_widths({"biceps": 110e-6, "triceps": 0.0})["biceps"] == pytest.approx(110e-6)
        # 110 µs − the 100 µs slew step = 10 µs, which the device would raise to 20 µs: off instead
        assert sup.set_pulse_widths({"biceps": 0.0, "triceps": 0.0})["biceps"] == 0.0
    finally:
        sup.release()


def test_the_subjects_calibrated_pulse_width_is_a_ceiling_of_the_supervisor(
    rehastim_rig: tuple[Protocol, SimulatedRig, Devices],
) -> None:
    protocol, _rig, devices = rehastim_rig
    sup = _armed(protocol, devices, pw_max_s={"biceps": 50e-6, "triceps": 45e-6})
    try:
        assert sup.set_pulse_widths({"biceps": 50e-6, "triceps": 45e-6}) == pytest.approx(
            {"biceps": 50e-6, "triceps": 45e-6}
        )
        with pytest.raises(SafetyStop, match="limit 50 µs"):
            sup.set_pulse_widths({"biceps": 54.7e-6, "triceps": 0.0})
    finally:
        sup.release()


# --------------------------------------------------------------------------------------------
# Random requests around every limit, checked on the bytes the simulated devices decode
# --------------------------------------------------------------------------------------------

_PW_NEAR_LIMITS_US = [0, 0.4, 1, 10, 19, 19.6, 19.999999, 20, 20.4, 44.6, 45, 45.4, 50, 99.5, 255, 255.5,
                      256, 499.6, 500, 500.4, 501, 700]  # fmt: skip
pulse_width_s = st.one_of(
    st.sampled_from(_PW_NEAR_LIMITS_US).map(lambda us: us * 1e-6),
    st.floats(0.0, 800e-6, allow_nan=False),
    st.sampled_from([float("nan"), float("inf"), -1e-6]),
)
requests = st.lists(
    st.tuples(st.sampled_from(["pulses", "single"]), pulse_width_s, pulse_width_s), min_size=1, max_size=12
)
current_ma = st.one_of(st.sampled_from([0.5, 1, 2, 59, 59.9, 60, 61, 66.9, 67, 69.99, 70, 70.1]),
                       st.floats(0.1, 80.0))  # fmt: skip
subject_limits = st.fixed_dictionaries(
    {"biceps": st.floats(20e-6, 600e-6), "triceps": st.floats(20e-6, 600e-6)}
)


def _envelope_holds(
    device_kind: str, received: list[object], sup: Supervisor, channels: dict[str, int]
) -> None:
    """Every pulse width and current the device decoded lies inside the supervisor's ceilings."""
    device = STIMULATOR_MODELS[device_kind]
    by_channel = {ch: m for m, ch in channels.items()}
    pw_ceiling_us = {ch: sup.pw_max_s[m] * 1e6 + 1e-6 for ch, m in by_channel.items()}
    cur_ceiling_ma = {ch: sup.current_max_a[m] * 1e3 + 1e-6 for ch, m in by_channel.items()}
    lo_us, step_ma = device.pulse_width_min_s * 1e6, round(device.current_step_a * 1e3)
    ordered = sorted(by_channel)
    for msg in received:
        items: list[tuple[int, int, int]] = []  # (channel, pw µs, current mA)
        if isinstance(msg, sm.StartChannelListMode):
            items = [(ordered[i], p.pulse_width_us, p.current_ma) for i, p in enumerate(msg.pulses)]
        elif isinstance(msg, sm.SinglePulse):
            items = [(msg.channel, msg.pulse_width_us, msg.current_ma)]
        elif isinstance(msg, uecu.ChangeEventParams | uecu.CreateEvent):
            ch = msg.channel + 1 if isinstance(msg, uecu.CreateEvent) else ordered[msg.event_id - 1]
            items = [(ch, msg.pulse_width_us, msg.amplitude_ma)]
        elif isinstance(msg, uecu.ChannelSetup):
            assert msg.amplitude_limit_ma <= cur_ceiling_ma[msg.channel + 1], msg
        for ch, pw_us, cur in items:
            assert pw_us == 0 or lo_us <= pw_us <= pw_ceiling_us[ch], (msg, sup.pw_max_s)
            assert cur <= cur_ceiling_ma[ch] and cur % step_ma == 0, (msg, sup.current_max_a)


def _drive(device_kind: str, protocol: Protocol, rig: SimulatedRig, devices: Devices) -> None:
    @settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(requests, current_ma, subject_limits)
    def run(reqs: list[tuple[str, float, float]], cur_ma: float, limits: dict[str, float]) -> None:
        rig.stimulator.received = []
        sup = supervise(
            protocol, devices, current_a=dict.fromkeys(("biceps", "triceps"), cur_ma * 1e-3), pw_max_s=limits
        )
        try:
            sup.arm(protocol.stimulation.frequency_hz)
        except SafetyStop:
            assert sup.tripped  # a current outside the ceilings never arms the rig
        for kind, pw_bi, pw_tri in reqs:
            if not sup.armed:
                break
            try:
                if kind == "pulses":
                    sup.set_pulse_widths({"biceps": pw_bi, "triceps": pw_tri})
                else:
                    sup.single_pulse("biceps", pw_bi)
                sup.command_torque(0.0)  # the device reads what was written
            except SafetyStop:
                assert sup.tripped
        sup.release()
        with rig.lock:
            rig.stimulator.serve()
        _envelope_holds(device_kind, rig.stimulator.received, sup, protocol.rig.stimulator.channels)

    run()


@pytest.mark.slow
def test_random_requests_around_every_limit_never_put_a_value_outside_the_envelope_on_the_wire(
    rehastim_rig: tuple[Protocol, SimulatedRig, Devices],
) -> None:
    _drive("rehastim2", *rehastim_rig)


@pytest.mark.slow
def test_random_requests_never_put_a_value_outside_the_envelope_on_the_uecu_wire(
    default_text: str, tmp_path: Path
) -> None:
    protocol = load_protocol(write_protocol(tmp_path, uecu_text(default_text)))
    with SimulatedRig(protocol, "S04") as rig:
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        try:
            _drive("uecu", protocol, rig, devices)
        finally:
            devices.close()
