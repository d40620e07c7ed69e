"""Stimulator drivers over pyserial, behind one small interface the protocol file chooses.

RehaStim2: init handshake, channel-list mode at the protocol's frequency, per-channel pulse
width and current, keep-alive well inside the device's 1200 ms watchdog, acknowledgement
timeout, stop. Pulse widths arrive in seconds and currents in amperes; the driver converts to
the device's integer µs and its 2 mA current steps.
"""

from __future__ import annotations

import select
import time
from collections.abc import Callable
from typing import Protocol as Interface

import serial

from fesexo.devices import STIMULATOR_MODELS
from fesexo.errors import DeviceError, ProtocolError
from fesexo.hardware import sciencemode2 as sm

KEEPALIVE_S = 0.4  # host keep-alive period (device watchdog: 1.2 s; METHOD.md asks ≤ 0.8 s)


class StimulationFault(DeviceError):
    """The stimulator reported a stimulation error (electrode, emergency switch, module)."""


class Stimulator(Interface):
    """What every stimulator driver offers the supervisor."""

    def open(self) -> None: ...
    def configure(
        self, channels: dict[str, int], current_a: dict[str, float], frequency_hz: float
    ) -> None: ...
    def set_pulse_widths(self, pw_s: dict[str, float]) -> None: ...
    def single_pulse(self, muscle: str, pw_s: float) -> None: ...
    def keep_alive(self) -> None: ...
    def stop(self) -> None: ...
    def close(self) -> None: ...


class RehaStim2:
    """Hasomed RehaStim 2 in ScienceMode 2 (460800 baud, 8E1)."""

    device = STIMULATOR_MODELS["rehastim2"]

    def __init__(
        self,
        port: str,
        baudrate: int,
        ack_timeout_s: float,
        serial_port: serial.Serial | None = None,
        handshake_timeout_s: float = 1.5,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.port_name = port
        self.clock = clock  # the rig's clock: wall time, or simulated time in lockstep
        self.baudrate = baudrate
        self.ack_timeout_s = ack_timeout_s
        self.handshake_timeout_s = handshake_timeout_s
        self._port = serial_port
        self._reader = sm.FrameReader()
        self._packet = 0
        self._last_sent = 0.0
        self.channels: dict[str, int] = {}
        self.current_a: dict[str, float] = {}
        self.running = False

    # ------------------------------------------------------------------ wire
    def open(self) -> None:
        if self._port is None:
            try:
                self._port = serial.Serial(
                    self.port_name,
                    self.baudrate,
                    bytesize=serial.EIGHTBITS,
                    parity=serial.PARITY_EVEN,
                    stopbits=serial.STOPBITS_ONE,
                    timeout=0,
                )
            except (serial.SerialException, OSError, ValueError) as exc:
                raise DeviceError(
                    f"cannot open stimulator port {self.port_name}: {exc}",
                    hint="check rig.stimulator.port and that the RehaStim 2 is on and connected",
                ) from exc
        self._handshake()

    @property
    def port(self) -> serial.Serial:
        if self._port is None:
            raise DeviceError("stimulator is not open", hint="call open() first")
        return self._port

    def _send(self, msg: sm.Message) -> None:
        frame = sm.encode(self._packet, msg)
        self._packet = (self._packet + 1) & 0xFF
        try:
            self.port.write(frame)
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(
                f"stimulator write failed: {exc}", hint="check the stimulator's USB cable"
            ) from exc
        self._last_sent = self.clock()

    def _read(self, timeout_s: float) -> bytes:
        """Bytes that have arrived, waiting up to timeout_s for the first one (no busy polling)."""
        port = self.port
        waiting = port.in_waiting
        if waiting or timeout_s <= 0.0:
            return bytes(port.read(waiting)) if waiting else b""
        select.select([port.fileno()], [], [], timeout_s)  # wakes as soon as a byte arrives
        waiting = port.in_waiting
        return bytes(port.read(waiting)) if waiting else b""

    def _receive(self, timeout_s: float) -> sm.Message | None:
        deadline = time.monotonic() + timeout_s
        while True:
            for frame in self._reader.feed(self._read(max(deadline - time.monotonic(), 0.0))):
                try:
                    _, msg = sm.decode(frame)
                except ProtocolError:
                    continue  # a corrupted frame counts as no frame: the ack timeout decides
                if isinstance(msg, sm.StimulationError):
                    self.running = False
                    raise StimulationFault(
                        f"stimulator reports {msg.code.name.lower().replace('_', ' ')} error",
                        hint="check the electrodes and the emergency switch, then re-arm",
                    )
                return msg
            if time.monotonic() >= deadline:
                return None

    def _await_ack(self, command: sm.Command) -> None:
        deadline = time.monotonic() + self.ack_timeout_s
        while True:
            msg = self._receive(max(deadline - time.monotonic(), 0.0))
            if msg is None:
                raise DeviceError(
                    f"stimulator did not acknowledge {command.name} within {self.ack_timeout_s * 1e3:.0f} ms",
                    hint="check the stimulator link",
                )
            if isinstance(msg, sm.Ack) and msg.command == command:
                if msg.result != sm.AckResult.OK:
                    raise DeviceError(
                        f"stimulator refused {command.name}: {msg.result.name.lower()}",
                        hint="check pulse width, current and mode against the device limits",
                    )
                return

    def _handshake(self) -> None:
        deadline = time.monotonic() + self.handshake_timeout_s
        while time.monotonic() < deadline:
            msg = self._receive(max(deadline - time.monotonic(), 0.0))
            if isinstance(msg, sm.Init):
                self._send(sm.Ack(sm.Command.INIT_ACK, sm.AckResult.OK))
                return
        raise DeviceError(
            f"stimulator sent no Init within {self.handshake_timeout_s:.1f} s",
            hint="power-cycle the RehaStim 2 and check the port",
        )

    # ------------------------------------------------------------------ interface
    def configure(self, channels: dict[str, int], current_a: dict[str, float], frequency_hz: float) -> None:
        self.channels = dict(channels)
        self.current_a = dict(current_a)
        mask = 0
        for ch in channels.values():
            mask |= 1 << (ch - 1)
        period_ms = round(2.0 * 1000.0 / frequency_hz) / 2.0
        self._send(sm.InitChannelListMode(0, mask, 0, 1.5, period_ms, 0))
        self._await_ack(sm.Command.INIT_CHANNEL_LIST_MODE_ACK)

    def _current_ma(self, muscle: str) -> int:
        return round(self.current_a[muscle] * 1e3 / 2.0) * 2

    def _pw_us(self, pw_s: float) -> int:
        pw_us = round(pw_s * 1e6)
        lo = round(self.device.pulse_width_min_s * 1e6)
        return 0 if pw_us < lo else pw_us

    def set_pulse_widths(self, pw_s: dict[str, float]) -> None:
        pulses = []
        for muscle, _ch in sorted(self.channels.items(), key=lambda kv: kv[1]):
            pw = self._pw_us(pw_s.get(muscle, 0.0))
            pulses.append(sm.ChannelPulse(0, pw, self._current_ma(muscle) if pw else 0))
        self._send(sm.StartChannelListMode(tuple(pulses)))
        self._await_ack(sm.Command.START_CHANNEL_LIST_MODE_ACK)
        self.running = True

    def single_pulse(self, muscle: str, pw_s: float) -> None:
        self._send(sm.SinglePulse(self.channels[muscle], self._pw_us(pw_s), self._current_ma(muscle)))
        self._await_ack(sm.Command.SINGLE_PULSE_ACK)

    def keep_alive(self) -> None:
        """Send a Watchdog packet if nothing went out recently; check for unsolicited errors."""
        if self.clock() - self._last_sent >= KEEPALIVE_S:
            self._send(sm.Watchdog())
        self._receive(0.0)

    def stop(self) -> None:
        self.running = False
        self._send(sm.StopChannelListMode())
        self._await_ack(sm.Command.STOP_CHANNEL_LIST_MODE_ACK)

    def close(self) -> None:
        if self._port is not None:
            self._port.close()
            self._port = None
