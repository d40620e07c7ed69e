"""Stimulator drivers over pyserial, behind one small interface the protocol file chooses.

RehaStim2: init handshake, channel-list mode at the protocol's frequency, per-channel pulse
width and current, keep-alive well inside the device's 1200 ms watchdog, acknowledgement
timeout, stop. UECU: channel setup, a schedule at the stimulation frequency with one event per
channel, change-event for pulse widths, sync to start, halt to stop. Acknowledgements of
pulse-width updates never hold up the update itself: the next update (or keep-alive) checks
them, without blocking on the wall clock; with ``wait_for_updates`` (the lockstep rig, whose
devices answer within a step) those asked before the rig moved on must have come by then,
waiting out the timeout if not.
Pulse widths arrive in seconds and currents in amperes; drivers convert to each device's integer
µs and mA steps.
"""

from __future__ import annotations

import math
import select
import termios
import time
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

import serial

from fesexo.devices import STIMULATOR_MODELS, StimulatorModel
from fesexo.errors import DeviceError, ProtocolError
from fesexo.hardware import sciencemode2 as sm
from fesexo.hardware import uecu

KEEPALIVE_S = 0.4  # host keep-alive period (device watchdog: 1.2 s; docs/method.md §8.2 asks ≤ 0.8 s)


class StimulationFault(DeviceError):
    """The stimulator reported a stimulation error (electrode, emergency switch, module)."""


def wire_pulse_width_us(device: StimulatorModel, pw_s: float) -> int:
    """The pulse width a frame carries (whole µs toward zero); one the device would not deliver as asked
    (between 0 and its minimum, above its maximum, not finite) is refused, never altered."""
    if not (pw_s == pw_s and abs(pw_s) != math.inf):
        raise DeviceError(f"refusing to send pulse width {pw_s}", hint="a controller produced a bad value")
    q = device.quantize_pulse_width_s(pw_s)
    if not device.pulse_width_allowed(q):
        raise DeviceError(
            f"refusing to send a {pw_s * 1e6:.1f} µs pulse: the {device.name} delivers 0 or "
            f"{device.pulse_width_min_s * 1e6:g}–{device.pulse_width_max_s * 1e6:g} µs",
            hint="the supervisor should have refused this request; report it as a bug",
        )
    return device.pulse_width_us_on_wire(pw_s)


class SerialLink:
    """A serial port opened by name or pyserial URL, with waiting reads that wake as soon as bytes
    arrive."""

    def __init__(
        self, port: str, baudrate: int, parity: str, serial_port: serial.Serial | None = None
    ) -> None:
        self.port_name = port
        self.baudrate = baudrate
        self.parity = parity
        self._port = serial_port
        self._fd: int | None = -1  # the port's file descriptor, None if it has none, -1 not known yet
        self.tap: Callable[[bytes, bool], None] | None = None  # a wire trace: (bytes, to the device)

    def open(self, what: str) -> None:
        if self._port is None:
            try:
                # a device path, or any URL pyserial knows (socket://, rfc2217://, a simulated line)
                self._port = serial.serial_for_url(
                    self.port_name,
                    self.baudrate,
                    bytesize=serial.EIGHTBITS,
                    parity=self.parity,
                    stopbits=serial.STOPBITS_ONE,
                    timeout=0,
                )
            except (serial.SerialException, OSError, ValueError, termios.error) as exc:
                raise DeviceError(
                    f"cannot open stimulator port {self.port_name}: {exc}",
                    hint=f"check rig.stimulator.port and that the {what} is on and connected",
                ) from exc

    @property
    def port(self) -> serial.Serial:
        if self._port is None:
            raise DeviceError("stimulator is not open", hint="call open() first")
        return self._port

    def write(self, frame: bytes) -> None:
        try:
            self.port.write(frame)
            if self.tap is not None:
                self.tap(frame, True)
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(f"stimulator write failed: {exc}", hint="check the stimulator's cable") from exc

    def read(self, timeout_s: float) -> bytes:
        """Bytes that have arrived, waiting up to timeout_s for the first one (no busy polling)."""
        port = self.port
        waiting = port.in_waiting
        data = b""
        if not waiting and timeout_s > 0.0:
            if self._fd == -1:
                try:
                    self._fd = port.fileno()
                except (OSError, AttributeError):  # a URL's port (io.UnsupportedOperation is an OSError)
                    self._fd = None
            if self._fd is not None:
                select.select([self._fd], [], [], timeout_s)
            else:  # a port without a descriptor waits in its own read
                port.timeout = timeout_s
                data = bytes(port.read(1))
                port.timeout = 0
            waiting = port.in_waiting
        if waiting:
            data += bytes(port.read(waiting))
        if data and self.tap is not None:
            self.tap(data, False)
        return data

    def close(self) -> None:
        if self._port is not None:
            self._port.close()
            self._port, self._fd = None, -1


class SerialDriver:
    """What every stimulator driver does with its serial line alone: close it, tap it."""

    link: SerialLink

    def close(self) -> None:
        self.link.close()

    def tap(self, listener: Callable[[bytes, bool], None] | None) -> None:
        """Hand every byte this driver sends and receives to ``listener`` (a wire trace), or stop."""
        self.link.tap = listener


Reply = TypeVar("Reply")


class OwedReplies(Generic[Reply]):
    """The replies a driver is owed, in the order it asked, each with its deadline and rig time.

    ``settle`` matches arriving replies to the oldest one owed; without blocking it returns as soon
    as nothing more has arrived, so a 1 kHz loop can check acknowledgements without waiting. A reply
    overdue raises (and nothing more is owed: after a lost reply the link's state is unknown); a
    refusal raises through ``check``.
    """

    def __init__(
        self,
        timeout_s: float,
        receive: Callable[[float], Reply | None],
        answers: Callable[[Reply, object], bool],
        check: Callable[[Reply, str], None],
        late: Callable[[str], DeviceError],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.timeout_s = timeout_s
        self._receive, self._answers, self._check, self._late = receive, answers, check, late
        self._clock = clock  # the rig's clock (simulated time on a lockstep rig)
        self._due: deque[tuple[object, str, float, float]] = deque()

    def __bool__(self) -> bool:
        return bool(self._due)

    def expect(self, key: object, what: str) -> None:
        self._due.append((key, what, time.monotonic() + self.timeout_s, self._clock()))

    def clear(self) -> None:
        self._due.clear()

    def settle(self, block: bool, only_earlier: bool = False) -> Reply | None:
        """The last reply matched (None if none was); with block, waits until nothing is owed, or
        with only_earlier, nothing asked at an earlier rig time (what was asked just now, before the
        rig moved on, is checked without waiting)."""
        last = None
        while self._due:
            key, what, deadline, asked_s = self._due[0]
            wait = block and (not only_earlier or asked_s < self._clock())
            reply = self._receive(max(deadline - time.monotonic(), 0.0) if wait else 0.0)
            if reply is None:
                if time.monotonic() < deadline and not wait:
                    return last
                self._due.clear()
                raise self._late(what)
            if self._answers(reply, key):
                self._due.popleft()
                self._check(reply, what)
                last = reply
        return last


class RehaStim2(SerialDriver):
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
        wait_for_updates: bool = False,
    ) -> None:
        self.link = SerialLink(port, baudrate, serial.PARITY_EVEN, serial_port)
        self.clock = clock  # the rig's clock: wall time, or simulated time in lockstep
        self.ack_timeout_s = ack_timeout_s
        self.handshake_timeout_s = handshake_timeout_s
        self.wait_for_updates = wait_for_updates
        self._owed: OwedReplies[sm.Message] = OwedReplies(
            ack_timeout_s,
            self._receive,
            lambda msg, command: isinstance(msg, sm.Ack) and msg.command == command,
            self._check_ack,
            lambda what: DeviceError(
                f"stimulator did not acknowledge {what} within {self.ack_timeout_s * 1e3:.0f} ms",
                hint="check the stimulator link",
            ),
            clock,
        )
        self._reader = sm.FrameReader()
        self._frames: deque[bytes] = deque()  # complete frames read but not yet handled
        self._packet = 0
        self._last_sent = 0.0
        self.channels: dict[str, int] = {}
        self.current_a: dict[str, float] = {}
        self.running = False

    def open(self) -> None:
        self.link.open("RehaStim 2")
        self._handshake()

    def _send(self, msg: sm.Message) -> None:
        frame = sm.encode(self._packet, msg)
        self._packet = (self._packet + 1) & 0xFF
        self.link.write(frame)
        self._last_sent = self.clock()

    def _receive(self, timeout_s: float) -> sm.Message | None:
        """The next message from the device, waiting up to timeout_s; frames that arrived together
        are kept and returned one by one (an ack read with an error report must not hide it)."""
        deadline = time.monotonic() + timeout_s
        while True:
            while self._frames:
                try:
                    _, msg = sm.decode(self._frames.popleft())
                except ProtocolError:
                    continue  # a corrupted frame counts as no frame: the ack timeout decides
                if isinstance(msg, sm.StimulationError):
                    self.running = False
                    raise StimulationFault(
                        f"stimulator reports {msg.code.name.lower().replace('_', ' ')} error",
                        hint="check the electrodes and the emergency switch, then re-arm",
                    )
                return msg
            self._frames.extend(self._reader.feed(self.link.read(max(deadline - time.monotonic(), 0.0))))
            if not self._frames and time.monotonic() >= deadline:
                return None

    @staticmethod
    def _check_ack(msg: sm.Message, what: str) -> None:
        if isinstance(msg, sm.Ack) and msg.result != sm.AckResult.OK:
            raise DeviceError(
                f"stimulator refused {what}: {msg.result.name.lower()}",
                hint="check pulse width, current and mode against the device limits",
            )

    def _await_ack(self, command: sm.Command) -> None:
        self._owed.expect(command, command.name)
        self._owed.settle(block=True)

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
        return self.device.current_ma_on_wire(self.current_a[muscle])

    def _pw_us(self, pw_s: float) -> int:
        return wire_pulse_width_us(self.device, pw_s)

    def set_pulse_widths(self, pw_s: dict[str, float]) -> None:
        pulses = []
        for muscle, _ch in sorted(self.channels.items(), key=lambda kv: kv[1]):
            pw = self._pw_us(pw_s.get(muscle, 0.0))
            pulses.append(sm.ChannelPulse(0, pw, self._current_ma(muscle) if pw else 0))
        # the previous update's ack: on the wall clock if it has come (late ones raise); in lockstep it
        # must be there once the rig has moved on (the device answers within a step), waiting if not
        self._owed.settle(block=self.wait_for_updates, only_earlier=True)
        self._send(sm.StartChannelListMode(tuple(pulses)))
        ack = sm.Command.START_CHANNEL_LIST_MODE_ACK
        self._owed.expect(ack, ack.name)
        self.running = True

    def single_pulse(self, muscle: str, pw_s: float) -> None:
        self._send(sm.SinglePulse(self.channels[muscle], self._pw_us(pw_s), self._current_ma(muscle)))
        self._await_ack(sm.Command.SINGLE_PULSE_ACK)

    def keep_alive(self) -> None:
        """Send a Watchdog packet if nothing went out recently; check for unsolicited errors."""
        if self.clock() - self._last_sent >= KEEPALIVE_S:
            self._send(sm.Watchdog())
        if self._owed:
            self._owed.settle(block=self.wait_for_updates, only_earlier=True)
        if not self._owed:
            self._receive(0.0)  # an unsolicited error report raises here

    def stop(self) -> None:
        self.running = False
        self._owed.clear()  # stopping: only the stop's own ack matters now
        self._send(sm.StopChannelListMode())
        self._await_ack(sm.Command.STOP_CHANNEL_LIST_MODE_ACK)  # also settles any update still due


UECU_SYNC = 0xAA
UECU_INTERPHASE_DELAY_US = 10


class UECU(SerialDriver):
    """Case Western UECU surface stimulator (9600 baud, 8N1): one schedule, one event per channel."""

    device = STIMULATOR_MODELS["uecu"]

    def __init__(
        self,
        port: str,
        baudrate: int,
        ack_timeout_s: float,
        serial_port: serial.Serial | None = None,
        clock: Callable[[], float] = time.monotonic,
        wait_for_updates: bool = False,
    ) -> None:
        self.link = SerialLink(port, baudrate, serial.PARITY_NONE, serial_port)
        self.clock = clock
        self.ack_timeout_s = ack_timeout_s
        self.wait_for_updates = wait_for_updates
        self._owed: OwedReplies[uecu.Reply] = OwedReplies(
            ack_timeout_s,
            self._replies,
            lambda reply, kind: int(reply.type) == kind,
            self._check_reply,
            lambda what: DeviceError(
                f"UECU did not answer {what} within {self.ack_timeout_s * 1e3:.0f} ms",
                hint="check the UECU's serial link and power",
            ),
            clock,
        )
        self._buf = bytearray()
        self._last_sent = 0.0
        self.channels: dict[str, int] = {}
        self.current_a: dict[str, float] = {}
        self.events: dict[str, int] = {}
        self.schedule_id: int | None = None
        self.running = False

    def open(self) -> None:
        self.link.open("UECU")
        self._request(uecu.Halt(0))  # a known state: nothing scheduled, nothing stimulating

    def _replies(self, timeout_s: float) -> uecu.Reply | None:
        deadline = time.monotonic() + timeout_s
        while True:
            self._buf += self.link.read(max(deadline - time.monotonic(), 0.0))
            start = self._buf.find(uecu.REPLY_PREFIX)
            if start > 0:
                del self._buf[:start]
            if start >= 0:
                length = uecu.reply_frame_length(bytes(self._buf[:4]))
                if length is not None and len(self._buf) >= length:
                    frame = bytes(self._buf[:length])
                    del self._buf[:length]
                    try:
                        return uecu.decode_reply(frame)
                    except ProtocolError:
                        del self._buf[:1]  # resynchronise on the next prefix
                        continue
            elif len(self._buf) > 2:
                del self._buf[:-2]  # keep a possible partial prefix
            if time.monotonic() >= deadline:
                return None

    def _post(self, msg: uecu.HostMessage) -> None:
        """Send a request and note the reply it is owed."""
        frame = uecu.encode_host(msg)
        self.link.write(frame)
        self._last_sent = self.clock()
        self._owed.expect(frame[2], type(msg).__name__)

    @staticmethod
    def _check_reply(reply: uecu.Reply, what: str) -> None:
        if reply.status != 0:
            raise DeviceError(
                f"UECU refused {what} (status {reply.status})",
                hint="check pulse width and amplitude against the channel limits",
            )

    def _request(self, msg: uecu.HostMessage) -> uecu.Reply:
        self._post(msg)
        reply = self._owed.settle(block=True)
        assert reply is not None  # settle(block=True) returns only once this request is answered
        return reply

    def _amplitude_ma(self, muscle: str) -> int:
        return self.device.current_ma_on_wire(self.current_a[muscle])

    def _pw_us(self, pw_s: float) -> int:
        return wire_pulse_width_us(self.device, pw_s)

    def configure(self, channels: dict[str, int], current_a: dict[str, float], frequency_hz: float) -> None:
        self.channels, self.current_a = dict(channels), dict(current_a)
        pw_limit = round(self.device.pulse_width_max_s * 1e6)
        for muscle, ch in channels.items():
            self._request(
                uecu.ChannelSetup(ch - 1, self._amplitude_ma(muscle), pw_limit, UECU_INTERPHASE_DELAY_US)
            )
        reply = self._request(uecu.CreateSchedule(UECU_SYNC, round(1000.0 / frequency_hz)))
        self.schedule_id = reply.data[1] if len(reply.data) > 1 else 1
        for i, (muscle, ch) in enumerate(sorted(channels.items(), key=lambda kv: kv[1])):
            reply = self._request(
                uecu.CreateEvent(self.schedule_id, 2 * i, 0, ch - 1, 0, self._amplitude_ma(muscle))
            )
            self.events[muscle] = reply.data[1] if len(reply.data) > 1 else i + 1
        self._request(uecu.Sync(UECU_SYNC))

    def set_pulse_widths(self, pw_s: dict[str, float]) -> None:
        # the previous update's replies, as RehaStim2 checks its acks
        self._owed.settle(block=self.wait_for_updates, only_earlier=True)
        for muscle, event in self.events.items():
            self._post(
                uecu.ChangeEventParams(event, self._pw_us(pw_s.get(muscle, 0.0)), self._amplitude_ma(muscle))
            )
        self.running = True

    def single_pulse(self, muscle: str, pw_s: float) -> None:
        """The schedule latches a change at its next tick: set, then clear, gives one pulse."""
        event = self.events[muscle]
        self._request(uecu.ChangeEventParams(event, self._pw_us(pw_s), self._amplitude_ma(muscle)))
        self._request(uecu.ChangeEventParams(event, 0, self._amplitude_ma(muscle)))

    def keep_alive(self) -> None:
        """The UECU has no host watchdog; re-sending the sync keeps the link checked."""
        if self.clock() - self._last_sent >= KEEPALIVE_S:
            self._post(uecu.Sync(UECU_SYNC))
        self._owed.settle(block=self.wait_for_updates, only_earlier=True)

    def stop(self) -> None:
        self.running = False
        self._owed.clear()  # stopping: only the halt's own reply matters now
        self._request(uecu.Halt(0))
