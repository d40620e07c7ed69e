"""The lockstep rig's in-process serial line: what the host's driver writes through pyserial reaches
the simulated device in order and at once, and back; a missing line is one clear error."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
import serial
from hypothesis import given
from hypothesis import strategies as st

from fesexo.errors import DeviceError
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.hardware.sim.serial_line import LINE_BUFFER_BYTES, InProcessLine
from fesexo.hardware.sim.stimulator import SerialDevice, StimulationOutputs
from fesexo.hardware.stimulator import SerialLink
from fesexo.protocol import Protocol


class _Recorder(SerialDevice):
    """A simulated serial device that keeps what it hears."""

    def __init__(self, line: InProcessLine) -> None:
        outputs = StimulationOutputs({"biceps": 1, "triceps": 2})
        super().__init__(outputs, time.monotonic, threading.Lock(), line)
        self.heard = bytearray()

    def on_bytes(self, data: bytes) -> None:
        self.heard += data


chunks = st.lists(st.binary(min_size=1, max_size=64), max_size=40)


@given(to_device=chunks, to_host=chunks)
def test_bytes_cross_an_in_process_line_whole_and_in_order_both_ways(
    to_device: list[bytes], to_host: list[bytes]
) -> None:
    line = InProcessLine()
    device = _Recorder(line)
    host = serial.serial_for_url(line.port, 460800, parity=serial.PARITY_EVEN, timeout=0)
    try:
        for chunk in to_device:
            host.write(chunk)
        with device.lock:
            device.serve_step()
        assert bytes(device.heard) == b"".join(to_device)
        for chunk in to_host:
            device.write(chunk)
        assert host.in_waiting == len(b"".join(to_host))
        assert host.read(host.in_waiting) == b"".join(to_host)
        assert device.frames_overrun == 0
    finally:
        host.close()
        line.close()


@contextmanager
def _driver_on_a_line(lockstep: bool) -> Iterator[tuple[_Recorder, SerialLink]]:
    """A recording device on an in-process line (its thread started on a lockstep rig) and a host's
    serial link opened on it by URL, as the stimulator drivers open theirs."""
    device = _Recorder(InProcessLine())
    device.lockstep = lockstep
    if lockstep:
        device.start()
    link = SerialLink(device.port, 460800, serial.PARITY_EVEN)
    link.open("test device")
    try:
        yield device, link
    finally:
        link.close()
        device.stop()


def test_a_lockstep_device_on_an_in_process_line_hears_every_byte_written_before_a_motor_frame() -> None:
    with _driver_on_a_line(lockstep=True) as (device, link):
        for i in range(300):
            link.write(bytes([i % 251]) * 3)
            with device.lock:
                device.serve_step()
            assert len(device.heard) == 3 * (i + 1), i


def test_a_waiting_read_wakes_when_the_device_answers_and_gives_up_at_its_timeout() -> None:
    with _driver_on_a_line(lockstep=False) as (device, link):
        start = time.monotonic()
        assert link.read(0.05) == b""
        assert time.monotonic() - start >= 0.045
        threading.Timer(0.02, device.write, (b"\x01\x02\x03",)).start()
        start = time.monotonic()
        assert link.read(2.0) == b"\x01\x02\x03"
        assert time.monotonic() - start < 1.0


def test_a_host_that_stops_reading_loses_what_the_line_cannot_hold_and_the_device_counts_it() -> None:
    line = InProcessLine()
    device = _Recorder(line)
    host = serial.serial_for_url(line.port, timeout=0)
    try:
        frame = bytes(100)
        for _ in range(LINE_BUFFER_BYTES // len(frame) + 5):
            device.write(frame)
        assert host.in_waiting == LINE_BUFFER_BYTES
        assert device.frames_overrun == 5
    finally:
        host.close()
        device.stop()


def test_a_simulated_line_that_is_not_open_is_one_error_saying_where_to_look() -> None:
    link = SerialLink("fesexo://no-such-line", 460800, serial.PARITY_EVEN)
    with pytest.raises(DeviceError) as caught:
        link.open("RehaStim 2")
    assert "fesexo://no-such-line" in str(caught.value) and "rig.stimulator.port" in (caught.value.hint or "")


def test_a_lockstep_rig_puts_its_stimulator_on_an_in_process_line_and_a_wall_clock_rig_on_a_pty(
    protocol: Protocol,
) -> None:
    with SimulatedRig(protocol, "S01") as lockstep:
        assert lockstep.stimulator_port.startswith("fesexo://")
    with SimulatedRig(protocol, "S01", clock="realtime") as wall_clock:
        assert wall_clock.stimulator_port.startswith("/dev/")
