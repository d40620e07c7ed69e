"""Drivers against the simulated devices over the real wire protocols, and the supervisor's faults."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import can
import pytest

from fesexo.calibration.procedures import ArmedRig
from fesexo.devices import STIMULATOR_MODELS
from fesexo.errors import DeviceError, SafetyStop
from fesexo.hardware import cubemars
from fesexo.hardware import sciencemode2 as sm
from fesexo.hardware.connect import open_devices
from fesexo.hardware.cubemars import MotorFault
from fesexo.hardware.interfaces import Devices
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.hardware.sim.stimulator import WATCHDOG_S, SerialDevice, StimulationOutputs
from fesexo.hardware.stimulator import RehaStim2
from fesexo.protocol import Protocol
from fesexo.safety import Interrupted, Supervisor, supervise
from fesexo.signals import SIGNALS_RECEIVED


@dataclass
class Bench:
    rig: SimulatedRig
    devices: Devices
    supervisor: Supervisor


@pytest.fixture
def bench(protocol: Protocol) -> Iterator[Bench]:
    with SimulatedRig(protocol, "S01") as rig:
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        sup = supervise(protocol, devices)
        sup.arm(protocol.stimulation.frequency_hz)
        try:
            yield Bench(rig, devices, sup)
        finally:
            devices.close()


def _hold(bench: Bench, steps: int, angle_rad: float = -0.6, pw_bi: float = 0.0) -> None:
    st = bench.devices.exo.last
    assert st is not None
    for k in range(steps):
        if k % 25 == 0:
            bench.supervisor.set_pulse_widths({"biceps": pw_bi, "triceps": 0.0})
        tau = 30.0 * (angle_rad - st.theta_rad) - 2.0 * st.theta_dot_rad_s
        st = bench.supervisor.command_torque(max(-8.0, min(8.0, tau)))


def stops_within_its_latency(rig: SimulatedRig) -> bool:
    """The stimulator has been told to stop, and stops within its documented command latency (the
    RehaStim 2 executes a command 10–24 ms after it arrives, [SM2]): what it received executes by then,
    and it then delivers nothing."""
    latency = STIMULATOR_MODELS[rig.protocol.rig.stimulator.kind].command_latency_s
    assert rig.outputs.pending_until_s() <= rig.now() + (latency[1] if latency else 0.0) + 1e-9
    rig.outputs.settle()
    return not rig.outputs.delivering()


def _assert_safe(bench: Bench, kind: str) -> None:
    assert bench.supervisor.tripped
    assert any(e.kind == kind for e in bench.supervisor.events), bench.supervisor.events
    assert stops_within_its_latency(bench.rig)
    assert not bench.rig.motor.enabled
    assert bench.rig.motor.motor_torque_nm() == 0.0


def test_exo_driver_commands_torque_and_reads_the_joint(bench: Bench) -> None:
    _hold(bench, 1500)
    st = bench.devices.exo.last
    assert st is not None
    assert st.theta_rad == pytest.approx(bench.rig.body.encoder_theta_rad, abs=1e-3)  # the rotor side
    assert st.theta_rad == pytest.approx(-0.6, abs=0.03)
    assert bench.rig.body.time_s == pytest.approx(1.5, abs=1e-6)  # lockstep: one period per exchange


def test_a_plain_python_can_virtual_bus_on_the_rig_channel_drives_the_motor(protocol: Protocol) -> None:
    """Third-party tools reach the simulated drive with python-can's own virtual interface."""
    motor_id = protocol.rig.exo.motor_id
    with SimulatedRig(protocol, "S01") as rig:
        bus = can.Bus(interface="virtual", channel=rig.can_channel)
        try:
            bus.send(
                can.Message(arbitration_id=motor_id, data=cubemars.ENTER_MOTOR_MODE, is_extended_id=False)
            )
            reply = bus.recv(timeout=1.0)
            assert rig.motor.enabled
            assert reply is not None and reply.arbitration_id == 0 and reply.is_rx
            state = cubemars.decode_reply(bytes(reply.data), cubemars.model(protocol.rig.exo.motor_model))
            assert state.motor_id == motor_id
            # the drive reports its own shaft: the joint through the mount and its power-up origin
            assert state.position_rad == pytest.approx(
                rig.mount.drive_rad(rig.body.encoder_theta_rad), abs=1e-3
            )
        finally:
            bus.shutdown()


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_the_simulated_wire_is_a_python_can_interface_on_the_rigs_clock(
    protocol: Protocol, clock: str
) -> None:
    """Drivers open the simulated wire by name, as any CAN adapter: no special case for the simulator."""
    motor_id = protocol.rig.exo.motor_id
    with SimulatedRig(protocol, "S01", clock=clock) as rig:  # type: ignore[arg-type]
        bus = can.Bus(interface="fesexo-sim", channel=rig.can_channel, bitrate=1_000_000)
        try:
            assert type(bus).__name__ == "SimulatedCanBus"
            before = rig.now()
            bus.send(
                can.Message(arbitration_id=motor_id, data=cubemars.ENTER_MOTOR_MODE, is_extended_id=False)
            )
            reply = bus.recv(timeout=1.0)
            assert reply is not None and rig.motor.enabled
            assert before <= reply.timestamp <= rig.now() + 1e-9  # stamped on the rig's clock
        finally:
            bus.shutdown()


def test_stimulator_driver_sets_pulse_widths_on_the_body(bench: Bench, protocol: Protocol) -> None:
    _hold(bench, 200, pw_bi=40e-6)
    (pw, current), (pw_tri, _) = bench.rig.outputs.muscle_outputs(bench.rig.now())
    assert pw == pytest.approx(40e-6) and current == pytest.approx(0.060) and pw_tri == 0.0
    _hold(bench, 600, pw_bi=40e-6)
    assert bench.rig.body.fes_torque_nm() > 0.0


def test_pulse_widths_are_slew_limited_but_stimulation_off_is_immediate(bench: Bench) -> None:
    step = bench.supervisor.safety.pw_slew_max_s
    sent = [bench.supervisor.set_pulse_widths({"biceps": 300e-6})["biceps"] for _ in range(4)]
    assert sent == pytest.approx([step, 2 * step, 3 * step, 300e-6])
    assert bench.supervisor.set_pulse_widths({"biceps": 0.0})["biceps"] == pytest.approx(300e-6 - step)
    bench.supervisor.stimulation_off()
    bench.supervisor.command_torque(0.0)  # a motor frame: the device acts on what was sent before it
    assert not bench.rig.outputs.delivering()
    assert bench.supervisor.set_pulse_widths({"biceps": 300e-6})["biceps"] == pytest.approx(step)


def test_the_driver_refuses_a_pulse_width_the_device_would_not_deliver_as_asked(bench: Bench) -> None:
    stim = bench.devices.stimulator
    for pw_s in (1e-6, 19e-6, 501e-6, 600e-6, float("nan")):
        with pytest.raises(DeviceError, match="refusing"):
            stim.set_pulse_widths({"biceps": pw_s})
    assert not bench.rig.outputs.delivering()


def test_device_side_limits_refuse_what_the_driver_should_never_send(bench: Bench) -> None:
    stim = bench.devices.stimulator
    assert isinstance(stim, RehaStim2)
    bench.rig.stimulator.received = []
    # bytes no driver of ours sends: 600 µs, and 128 mA (the RehaStim 2 gives 0–126 mA)
    for pulse in (sm.ChannelPulse(0, 600, 40), sm.ChannelPulse(0, 100, 128)):
        stim.link.write(sm.encode(77, sm.StartChannelListMode((pulse, sm.ChannelPulse(0, 0, 0)))))
        bench.devices.exo.command_torque(0.0)  # one period: the device has answered
        reply = stim._receive(0.5)
        assert isinstance(reply, sm.Ack) and reply.result == sm.AckResult.PARAMETER_ERROR
        assert not bench.rig.outputs.delivering()
    assert len(bench.rig.stimulator.received) == 2
    # the motor node clamps to the AK80-9's own range whatever it is sent
    bench.devices.exo.command_torque(40.0)
    assert bench.rig.body.tau_exo_nm == pytest.approx(18.0)


@pytest.mark.parametrize(("pw_us", "delivered_us"), [(0, 0), (1, 20), (19, 20), (20, 20), (500, 500)])
def test_the_simulated_rehastim2_delivers_short_pulses_as_its_documentation_says(
    bench: Bench, pw_us: int, delivered_us: int
) -> None:
    """ScienceMode2 description v1.24: "if (pw < 20) then pw = 20"; 0 is off."""
    stim = bench.devices.stimulator
    assert isinstance(stim, RehaStim2)
    stim.link.write(
        sm.encode(78, sm.StartChannelListMode((sm.ChannelPulse(0, pw_us, 40), sm.ChannelPulse(0, 0, 0))))
    )
    bench.devices.exo.command_torque(0.0)
    reply = stim._receive(0.5)
    assert isinstance(reply, sm.Ack) and reply.result == sm.AckResult.OK
    bench.rig.outputs.settle()  # executed (after its command latency)
    channel = bench.rig.protocol.rig.stimulator.channels["biceps"]
    assert bench.rig.outputs.pulse_width_s(channel) == pytest.approx(delivered_us * 1e-6, abs=1e-12)


def test_out_of_range_pulse_width_is_never_sent(bench: Bench) -> None:
    with pytest.raises(SafetyStop, match="pw-limit"):
        bench.supervisor.set_pulse_widths({"biceps": 700e-6})
    _assert_safe(bench, "pw-limit")


def test_torque_request_above_limit_is_never_sent(bench: Bench) -> None:
    with pytest.raises(SafetyStop, match="torque-limit"):
        bench.supervisor.command_torque(9.0)
    _assert_safe(bench, "torque-limit")
    assert bench.rig.motor.setpoint.torque_nm == 0.0


def test_nan_command_trips(bench: Bench) -> None:
    with pytest.raises(SafetyStop, match="nan"):
        bench.supervisor.command_torque(float("nan"))
    _assert_safe(bench, "nan")


def test_current_above_limit_is_refused_at_arming(protocol: Protocol) -> None:
    with SimulatedRig(protocol, "S02") as rig:
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        sup = supervise(protocol, devices, current_a={"biceps": 0.090, "triceps": 0.060})
        with pytest.raises(SafetyStop, match="current-limit"):
            sup.arm(40.0)
        assert not rig.motor.enabled
        devices.close()


def test_stimulator_error_packet_trips(bench: Bench) -> None:
    _hold(bench, 100, pw_bi=30e-6)
    bench.rig.stimulator.report_error(sm.StimulationErrorCode.ELECTRODE)
    with pytest.raises(SafetyStop, match="electrode"):
        _hold(bench, 100, pw_bi=30e-6)
    _assert_safe(bench, "stimulator")


def test_missing_acknowledgement_trips(bench: Bench) -> None:
    bench.rig.stimulator.faults.drop_acks = 1
    with pytest.raises(SafetyStop, match="acknowledge"):
        _hold(bench, 30, pw_bi=30e-6)
    _assert_safe(bench, "stimulator")


def test_stimulator_watchdog_stops_stimulation_without_keep_alive(bench: Bench) -> None:
    _hold(bench, 100, pw_bi=30e-6)
    assert bench.rig.outputs.delivering()
    st = bench.devices.exo.last
    assert st is not None
    for _ in range(1300):  # 1.3 s without any stimulator packet
        st = bench.supervisor.command_torque(max(-8.0, min(8.0, 30.0 * (-0.6 - st.theta_rad))))
    bench.rig.stimulator.poll()
    assert bench.rig.stimulator.watchdog_expired == 1
    assert not bench.rig.outputs.delivering()


def test_the_watchdog_stops_stimulation_at_the_frame_it_expires_in_lockstep(bench: Bench) -> None:
    """A lockstep rig's frames skip the stimulator's housekeeping while it has nothing to do: the
    watchdog must still stop the pulses in the first period after it expires, with no poll from
    outside."""
    _hold(bench, 100, pw_bi=30e-6)
    rig = bench.rig
    last_valid_s = rig.stimulator.last_valid_s
    st = bench.devices.exo.last
    assert st is not None and rig.outputs.delivering()
    while rig.outputs.delivering():
        assert rig.now() - last_valid_s <= WATCHDOG_S + rig.body.dt_s, "the watchdog expired late"
        st = bench.supervisor.command_torque(max(-8.0, min(8.0, 30.0 * (-0.6 - st.theta_rad))))
    # the frame that stopped it came in the period after the watchdog's time ran out
    assert WATCHDOG_S < rig.now() - last_valid_s <= WATCHDOG_S + 2 * rig.body.dt_s
    assert rig.stimulator.watchdog_expired == 1


def test_keep_alive_holds_the_stimulator_watchdog_off(bench: Bench) -> None:
    _hold(bench, 100, pw_bi=30e-6)
    st = bench.devices.exo.last
    assert st is not None
    for _ in range(2000):
        bench.supervisor.keep_alive()
        st = bench.supervisor.command_torque(max(-8.0, min(8.0, 30.0 * (-0.6 - st.theta_rad))))
    bench.rig.stimulator.poll()
    assert bench.rig.stimulator.watchdog_expired == 0
    assert bench.rig.outputs.delivering()


def test_lost_can_replies_trip(bench: Bench) -> None:
    bench.rig.motor.faults.drop_replies = 1
    with pytest.raises(SafetyStop, match="no reply"):
        _hold(bench, 10)
    _assert_safe(bench, "device")


@pytest.mark.parametrize("wait_s", [0.6, 0.0], ids=["arrived before re-arming", "still on their way"])
def test_replies_that_came_too_late_are_not_taken_for_later_exchanges_replies(
    bench: Bench, wait_s: float
) -> None:
    """Replies later than the timeout arrive after their exchanges failed (MIT replies carry no
    sequence number): once the rig is re-armed, every exchange reads its own reply, not the one
    before it, whether the late replies came before the operator re-armed or come while arming."""
    exo, rig = bench.devices.exo, bench.rig
    _hold(bench, 20)
    rig.motor.faults.delay_s = 0.9  # later than the lockstep reply timeout (0.5 s)
    with pytest.raises(SafetyStop, match="no reply"):
        _hold(bench, 5)
    assert not rig.motor.enabled  # the safe state's release reached the drive (its replies late too)
    rig.motor.faults.delay_s = 0.0
    time.sleep(wait_s)  # the late replies (the set-point's and the release's) arrive, or are coming
    bench.supervisor.arm(bench.rig.protocol.stimulation.frequency_hz)
    time.sleep(0.6)  # a late reply still owed has come by now (lockstep time stands still meanwhile)
    for _ in range(5):
        bench.supervisor.command_torque(0.0)
        assert exo.last_reply_s == rig.now()  # stamped as the drive sent it, this period
    assert exo.unanswered == 0


def test_motor_error_code_trips(bench: Bench) -> None:
    bench.rig.motor.faults.error_code = MotorFault.OVER_TEMPERATURE
    with pytest.raises(SafetyStop, match="over temperature"):
        _hold(bench, 10)
    assert bench.supervisor.tripped and not bench.rig.outputs.delivering()


def test_velocity_violation_trips(bench: Bench) -> None:
    with pytest.raises(SafetyStop, match=r"velocity-limit|joint-limit"):
        for _ in range(2000):
            bench.supervisor.command_torque(8.0)
    kinds = {e.kind for e in bench.supervisor.events}
    _assert_safe(bench, "velocity-limit" if "velocity-limit" in kinds else "joint-limit")


def test_frozen_encoder_trips(bench: Bench) -> None:
    _hold(bench, 50)
    bench.rig.motor.faults.freeze = True
    with pytest.raises(SafetyStop, match="stale-encoder"):
        _hold(bench, 50)
    _assert_safe(bench, "stale-encoder")


def test_impossible_encoder_jump_trips(bench: Bench) -> None:
    _hold(bench, 50)
    bench.rig.motor.faults.jump_rad = 0.2
    with pytest.raises(SafetyStop, match="encoder-jump"):
        _hold(bench, 5)
    _assert_safe(bench, "encoder-jump")


def test_the_encoder_jump_bound_follows_the_rig_clock(bench: Bench) -> None:
    """A move of 0.9° is impossible in one 1 ms period (bound 0.54° at 180°/s × 3) but plausible
    over a period that ran 10 ms late on a wall clock: only the first may trip."""
    _hold(bench, 50)
    sup, sim_clock, late_s = bench.supervisor, bench.supervisor.clock, [0.0]
    sup.clock = lambda: sim_clock() + late_s[0]
    late_s[0] = 0.010  # the next reading comes 10 ms late …
    bench.rig.motor.faults.jump_rad = 0.0157  # … 0.9° away (the sensor moves it back next time)
    _hold(bench, 1)
    late_s[0] = 0.020  # and the one after it 10 ms late again
    _hold(bench, 1)
    assert not sup.tripped
    _hold(bench, 20)  # on time again
    bench.rig.motor.faults.jump_rad = 0.0157
    with pytest.raises(SafetyStop, match=r"encoder-jump.*in 1\.0 ms"):
        _hold(bench, 1)
    _assert_safe(bench, "encoder-jump")


def test_a_host_stalled_between_a_reply_and_its_check_does_not_trip_the_jump_check(bench: Bench) -> None:
    """On the wall clock a host can stall after a reply arrives, before the supervisor reads the
    clock: the next reading then spans 11 ms of motion while the clock readings differ by 1 ms.
    The replies' own timestamps tell the real span (this tripped a real-time mpc trial)."""
    _hold(bench, 50)
    sup, sim_clock, late_s = bench.supervisor, bench.supervisor.clock, [0.0]
    sup.clock = lambda: sim_clock() + late_s[0]
    late_s[0] = 0.010  # this reading is checked 10 ms after its reply arrived
    _hold(bench, 1)
    bench.rig.body.time_s += 0.010  # meanwhile the rig's clock runs on and the arm moves 0.9°,
    bench.rig.body.theta_rad += 0.0157  # impossible in 1 ms, plausible in 11 ms
    late_s[0] = 0.0  # the next reading is checked on time
    _hold(bench, 1)
    assert not sup.tripped
    _hold(bench, 20)
    bench.rig.motor.faults.jump_rad = 0.0157
    with pytest.raises(SafetyStop, match=r"encoder-jump.*in 1\.0 ms"):
        _hold(bench, 1)


def test_motor_zeroes_its_torque_when_commands_stop(bench: Bench) -> None:
    bench.devices.exo.command_torque(2.0)
    assert bench.rig.motor.motor_torque_nm() == pytest.approx(2.0, abs=0.01)
    bench.rig.body.time_s += 0.15  # 150 ms without a command
    assert bench.rig.motor.motor_torque_nm() == 0.0


def _trace(protocol: Protocol) -> list[float]:
    with SimulatedRig(protocol, "S03") as rig:
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        sup = supervise(protocol, devices)
        st = sup.arm(40.0)
        out = []
        for k in range(800):
            if k % 25 == 0:
                sup.set_pulse_widths({"biceps": 35e-6 if k > 200 else 0.0, "triceps": 0.0})
            st = sup.command_torque(
                max(-8.0, min(8.0, 25.0 * (-0.5 - st.theta_rad) - 1.5 * st.theta_dot_rad_s))
            )
            out += [st.theta_rad, st.theta_dot_rad_s, st.tau_exo_nm, rig.body.theta_rad]
        sup.release()
        devices.close()
        return out


class _Recorder(SerialDevice):
    """A simulated serial device that keeps what it hears."""

    def __init__(self) -> None:
        super().__init__(StimulationOutputs({"biceps": 1, "triceps": 2}), time.monotonic, threading.Lock())
        self.heard = bytearray()

    def on_bytes(self, data: bytes) -> None:
        self.heard += data


def test_a_lockstep_device_hears_every_byte_written_before_a_motor_frame() -> None:
    """Lockstep determinism rests on this: the kernel hands a pty's bytes on in a worker thread,
    and the device's poll at a motor frame waits for it, as a read would."""
    device = _Recorder()
    device.lockstep = True
    device.start()
    host = os.open(device.port, os.O_RDWR | os.O_NOCTTY)
    try:
        with device.lock:
            device.serve_step()
        time.sleep(0.05)  # the device's thread sees a stepping rig and stays out of the way
        for i in range(300):
            os.write(host, bytes([i % 251]) * 3)
            with device.lock:
                device.serve_step()
            assert len(device.heard) == 3 * (i + 1), i
    finally:
        os.close(host)
        device.stop()


def test_two_lockstep_runs_are_bit_identical(protocol: Protocol) -> None:
    assert _trace(protocol) == _trace(protocol)


SIGNAL_SCRIPT = textwrap.dedent("""
    import json, os, signal, sys
    from fesexo.protocol import load_protocol
    from fesexo.hardware.sim.rig import SimulatedRig
    from fesexo.hardware.connect import open_devices
    from fesexo.safety import Interrupted, supervise
    p = load_protocol()
    with SimulatedRig(p, "S04") as rig:
        d = open_devices(p, rig, zero=rig.exact_zero)
        sup = supervise(p, d)
        st = sup.arm(40.0)
        with sup.signals():
            try:
                for k in range(5000):
                    if k % 25 == 0:
                        sup.set_pulse_widths({"biceps": 30e-6, "triceps": 0.0})
                    if k == 300:
                        os.kill(os.getpid(), getattr(signal, sys.argv[1]))
                    st = sup.command_torque(max(-8.0, min(8.0, 30.0 * (-0.6 - st.theta_rad))))
            except Interrupted as exc:
                stop_in_s = rig.outputs.pending_until_s() - rig.now()  # the device's command latency
                rig.outputs.settle()
                print(json.dumps({"delivering": rig.outputs.delivering(), "motor_enabled": rig.motor.enabled,
                                  "kinds": [e.kind for e in sup.events], "step": k, "stop_in_s": stop_in_s}))
                sys.exit(exc.exit_code)
    sys.exit(0)
""")


@pytest.mark.parametrize(("name", "code"), [("SIGINT", 130), ("SIGTERM", 143)])
def test_signal_during_stimulation_reaches_the_safe_state(name: str, code: int) -> None:
    done = subprocess.run(
        [sys.executable, "-c", SIGNAL_SCRIPT, name], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == code, done.stderr
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["delivering"] is False and report["motor_enabled"] is False
    assert report["stop_in_s"] <= 0.024  # the stop reaches the device at once and executes within 24 ms
    assert "signal" in report["kinds"]
    assert report["step"] <= 301  # within one control period of the signal


def test_a_ctrl_c_whose_exception_was_lost_trips_the_rig_when_the_supervisor_takes_over(
    bench: Bench,
) -> None:
    """A Ctrl-C that landed where Python could not raise it (a weakref callback while a module
    imported) is still heard: driving the rig afterwards trips to the safe state with exit code 130."""
    _hold(bench, 50, pw_bi=30e-6)
    SIGNALS_RECEIVED.add(signal.SIGINT)
    try:
        with bench.supervisor.signals(), pytest.raises(Interrupted) as stop:
            _hold(bench, 50, pw_bi=30e-6)
    finally:
        SIGNALS_RECEIVED.clear()
    assert stop.value.exit_code == 130
    _assert_safe(bench, "signal")


def test_the_bodys_truth_is_taken_whole_while_a_wall_clock_rig_holds_the_arm(protocol: Protocol) -> None:
    """On the wall clock the drive's frames step the body from the holding thread while the workflow
    takes the trial's truth: each period's time and state come together (before, a period stepped
    in the middle of the taking left them of different lengths, and the finished trial was lost)."""
    with SimulatedRig(protocol, "S01", clock="realtime") as sim:
        devices = open_devices(protocol, sim, zero=sim.exact_zero)
        sup = supervise(protocol, devices)
        try:
            sup.arm(protocol.stimulation.frequency_hz)
            rig = ArmedRig(protocol, sup, paced=True)
            # the arm held by a thread, as the workflow holds it while it writes: its paced loop hands
            # the GIL over every 0.2 ms, within the taking of a second's truth
            with rig.held():
                for _ in range(8):
                    sim.start_recording()
                    time.sleep(1.0)
                    truth = sim.stop_recording()
                    lengths = {name: len(v) for name, v in truth.items()}
                    assert len(set(lengths.values())) == 1 and lengths["t"] > 500, lengths
        finally:
            sup.release()
            devices.close()
