"""Hasomed RehaStim 2 "ScienceMode 2" serial codec: framing, byte stuffing, CRC-8. No I/O.

Frame: F0, 81, CRC^55, 81, length^55, packet#, command, data…, 0F. CRC-8 (poly 0x07, init 0)
and length are both taken over the stuffed packet#+command+data. A payload byte equal to F0,
0F or 81 is sent as 81 followed by byte XOR 55; decoders also accept the variant that escapes
55 and 0A too. Message fields are in wire units (µs, mA, ms).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from fesexo.errors import ProtocolError

START, STOP, STUFF, STUFF_KEY = 0xF0, 0x0F, 0x81, 0x55
_STUFFED = frozenset({START, STOP, STUFF})
_STUFFED_VARIANT = frozenset({START, STOP, STUFF, 0x55, 0x0A})


class Command(enum.IntEnum):
    INIT = 1
    INIT_ACK = 2
    WATCHDOG = 4
    INIT_CHANNEL_LIST_MODE = 30
    INIT_CHANNEL_LIST_MODE_ACK = 31
    START_CHANNEL_LIST_MODE = 32
    START_CHANNEL_LIST_MODE_ACK = 33
    STOP_CHANNEL_LIST_MODE = 34
    STOP_CHANNEL_LIST_MODE_ACK = 35
    SINGLE_PULSE = 36
    SINGLE_PULSE_ACK = 37
    STIMULATION_ERROR = 38


class AckResult(enum.IntEnum):
    OK = 0
    TRANSFER_ERROR = -1
    PARAMETER_ERROR = -2
    WRONG_MODE = -3
    BUSY = -8


class StimulationErrorCode(enum.IntEnum):
    EMERGENCY_SWITCH = -1
    ELECTRODE = -2
    MODULE = -3


@dataclass(frozen=True)
class Init:
    """Device -> host, every 500 ms until acknowledged."""

    version: int = 1


@dataclass(frozen=True)
class Watchdog:
    """Host keep-alive; the device stops stimulating without a valid packet for 1200 ms."""


@dataclass(frozen=True)
class InitChannelListMode:
    low_frequency_factor: int  # 0–7
    active_mask: int  # bit k = channel k+1
    low_frequency_mask: int
    inter_pulse_interval_ms: float  # 1.5 ms + 0.5 ms steps
    main_interval_ms: float  # 1 ms + 0.5 ms steps (25 ms = 40 Hz)
    mode: int  # 0 single, 1 doublet, 2 triplet


@dataclass(frozen=True)
class ChannelPulse:
    mode: int  # 0 single, 1 doublet, 2 triplet
    pulse_width_us: int
    current_ma: int


@dataclass(frozen=True)
class StartChannelListMode:
    """Pulse settings for each active channel, lowest channel first."""

    pulses: tuple[ChannelPulse, ...]


@dataclass(frozen=True)
class StopChannelListMode:
    pass


@dataclass(frozen=True)
class SinglePulse:
    channel: int  # 1–8
    pulse_width_us: int
    current_ma: int


@dataclass(frozen=True)
class Ack:
    """Acknowledgement (InitAck and the *Ack commands): which command, and the result."""

    command: Command
    result: AckResult


@dataclass(frozen=True)
class StimulationError:
    code: StimulationErrorCode


Message = (
    Init | Watchdog | InitChannelListMode | StartChannelListMode | StopChannelListMode | SinglePulse | Ack
    | StimulationError
)  # fmt: skip
ACK_COMMANDS = {
    Command.INIT_ACK,
    Command.INIT_CHANNEL_LIST_MODE_ACK,
    Command.START_CHANNEL_LIST_MODE_ACK,
    Command.STOP_CHANNEL_LIST_MODE_ACK,
    Command.SINGLE_PULSE_ACK,
}


def _crc8_of_byte(byte: int) -> int:
    """CRC-8 (polynomial 0x07) of one byte, bit by bit."""
    crc = byte
    for _ in range(8):
        crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


_CRC8_TABLE = bytes(_crc8_of_byte(b) for b in range(256))


def crc8(data: bytes) -> int:
    """CRC-8, polynomial 0x07, initial value 0, no reflection (one table lookup per byte)."""
    crc = 0
    table = _CRC8_TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc


def stuff(payload: bytes, escape: frozenset[int] = _STUFFED) -> bytes:
    out = bytearray()
    for b in payload:
        if b in escape:
            out += bytes([STUFF, b ^ STUFF_KEY])
        else:
            out.append(b)
    return bytes(out)


def unstuff(stuffed: bytes) -> bytes:
    out = bytearray()
    it = iter(stuffed)
    for b in it:
        if b == STUFF:
            nxt = next(it, None)
            if nxt is None:
                raise ProtocolError("ScienceMode frame ends inside an escape sequence")
            out.append(nxt ^ STUFF_KEY)
        elif b in (START, STOP):
            raise ProtocolError(f"ScienceMode payload holds an unescaped 0x{b:02X}")
        else:
            out.append(b)
    return bytes(out)


def _u8(x: int, what: str) -> int:
    if not 0 <= x <= 0xFF:
        raise ProtocolError(f"{what} = {x} does not fit one byte")
    return x


def _s8(x: int) -> int:
    return x & 0xFF


def _signed(b: int) -> int:
    return b - 256 if b > 127 else b


def _code(value_ms: float, offset_ms: float, what: str) -> int:
    code = round((value_ms - offset_ms) / 0.5)
    if abs(code * 0.5 + offset_ms - value_ms) > 1e-9:
        raise ProtocolError(f"{what} = {value_ms} ms is not {offset_ms} ms plus a multiple of 0.5 ms")
    return code


def _data(msg: Message) -> tuple[Command, bytes]:
    if isinstance(msg, Init):
        return Command.INIT, bytes([_u8(msg.version, "version")])
    if isinstance(msg, Watchdog):
        return Command.WATCHDOG, b""
    if isinstance(msg, InitChannelListMode):
        if not 0 <= msg.low_frequency_factor <= 7:
            raise ProtocolError(f"low-frequency factor {msg.low_frequency_factor} is not 0–7")
        interval = _code(msg.main_interval_ms, 1.0, "main interval")
        if not 0 <= interval <= 0xFFFF:
            raise ProtocolError(f"main interval {msg.main_interval_ms} ms out of range")
        return Command.INIT_CHANNEL_LIST_MODE, bytes([
            msg.low_frequency_factor, _u8(msg.active_mask, "active mask"),
            _u8(msg.low_frequency_mask, "low-frequency mask"),
            _u8(_code(msg.inter_pulse_interval_ms, 1.5, "inter-pulse interval"), "inter-pulse code"),
            interval >> 8, interval & 0xFF, _u8(msg.mode, "mode"),
        ])  # fmt: skip
    if isinstance(msg, StartChannelListMode):
        out = bytearray()
        for p in msg.pulses:
            if not 0 <= p.pulse_width_us <= 0xFFFF:
                raise ProtocolError(f"pulse width {p.pulse_width_us} µs does not fit two bytes")
            out += bytes(
                [
                    _u8(p.mode, "pulse mode"),
                    p.pulse_width_us >> 8,
                    p.pulse_width_us & 0xFF,
                    _u8(p.current_ma, "current"),
                ]
            )
        return Command.START_CHANNEL_LIST_MODE, bytes(out)
    if isinstance(msg, StopChannelListMode):
        return Command.STOP_CHANNEL_LIST_MODE, b""
    if isinstance(msg, SinglePulse):
        if not 0 <= msg.pulse_width_us <= 0xFFFF:
            raise ProtocolError(f"pulse width {msg.pulse_width_us} µs does not fit two bytes")
        return Command.SINGLE_PULSE, bytes([
            _u8(msg.channel, "channel"), msg.pulse_width_us >> 8, msg.pulse_width_us & 0xFF,
            _u8(msg.current_ma, "current"),
        ])  # fmt: skip
    if isinstance(msg, Ack):
        if msg.command not in ACK_COMMANDS:
            raise ProtocolError(f"{msg.command.name} is not an acknowledgement")
        return msg.command, bytes([_s8(int(msg.result))])
    if isinstance(msg, StimulationError):
        return Command.STIMULATION_ERROR, bytes([_s8(int(msg.code))])
    raise ProtocolError(f"not a ScienceMode 2 message: {msg!r}")


def encode(packet_number: int, msg: Message, escape_variant: bool = False) -> bytes:
    """One complete frame for this message; ``escape_variant`` also escapes 55 and 0A."""
    command, data = _data(msg)
    payload = stuff(bytes([_u8(packet_number, "packet number"), int(command)]) + data,
                    _STUFFED_VARIANT if escape_variant else _STUFFED)  # fmt: skip
    if len(payload) > 0xFF:
        raise ProtocolError("ScienceMode payload too long")
    return (
        bytes([START, STUFF, crc8(payload) ^ STUFF_KEY, STUFF, len(payload) ^ STUFF_KEY])
        + payload
        + bytes([STOP])
    )


def _expect(data: bytes, n: int, command: Command) -> None:
    if len(data) != n:
        raise ProtocolError(f"{command.name} needs {n} data bytes, got {len(data)}")


def _message(command: Command, data: bytes) -> Message:
    if command == Command.INIT:
        _expect(data, 1, command)
        return Init(version=data[0])
    if command == Command.WATCHDOG:
        _expect(data, 0, command)
        return Watchdog()
    if command == Command.INIT_CHANNEL_LIST_MODE:
        _expect(data, 7, command)
        if data[0] > 7:
            raise ProtocolError(f"low-frequency factor {data[0]} is not 0–7")
        return InitChannelListMode(
            low_frequency_factor=data[0], active_mask=data[1], low_frequency_mask=data[2],
            inter_pulse_interval_ms=1.5 + 0.5 * data[3],
            main_interval_ms=1.0 + 0.5 * ((data[4] << 8) | data[5]),
            mode=data[6],
        )  # fmt: skip
    if command == Command.START_CHANNEL_LIST_MODE:
        if len(data) % 4:
            raise ProtocolError(f"StartChannelListMode data is {len(data)} bytes, not 4 per channel")
        return StartChannelListMode(tuple(
            ChannelPulse(data[i], (data[i + 1] << 8) | data[i + 2], data[i + 3])
            for i in range(0, len(data), 4)
        ))  # fmt: skip
    if command == Command.STOP_CHANNEL_LIST_MODE:
        _expect(data, 0, command)
        return StopChannelListMode()
    if command == Command.SINGLE_PULSE:
        _expect(data, 4, command)
        return SinglePulse(channel=data[0], pulse_width_us=(data[1] << 8) | data[2], current_ma=data[3])
    if command in ACK_COMMANDS:
        _expect(data, 1, command)
        try:
            return Ack(command, AckResult(_signed(data[0])))
        except ValueError:
            raise ProtocolError(f"unknown acknowledgement result {_signed(data[0])}") from None
    if command == Command.STIMULATION_ERROR:
        _expect(data, 1, command)
        try:
            return StimulationError(StimulationErrorCode(_signed(data[0])))
        except ValueError:
            raise ProtocolError(f"unknown stimulation error code {_signed(data[0])}") from None
    raise ProtocolError(f"unhandled command {command}")  # pragma: no cover


def decode(frame: bytes) -> tuple[int, Message]:
    """(packet number, message) of one complete frame; ProtocolError if it is not valid."""
    raw = bytes(frame)
    if len(raw) < 8 or raw[0] != START or raw[-1] != STOP:
        raise ProtocolError("not a ScienceMode frame (needs F0 … 0F and at least 8 bytes)")
    if raw[1] != STUFF or raw[3] != STUFF:
        raise ProtocolError("ScienceMode header must escape its CRC and length bytes")
    crc, length = raw[2] ^ STUFF_KEY, raw[4] ^ STUFF_KEY
    payload = raw[5:-1]
    if len(payload) != length:
        raise ProtocolError(f"ScienceMode length byte says {length}, payload has {len(payload)}")
    if crc8(payload) != crc:
        raise ProtocolError("ScienceMode CRC mismatch")
    plain = unstuff(payload)
    if len(plain) < 2:
        raise ProtocolError("ScienceMode payload lacks packet number and command")
    try:
        command = Command(plain[1])
    except ValueError:
        raise ProtocolError(f"unknown ScienceMode command {plain[1]}") from None
    return plain[0], _message(command, plain[2:])


class FrameReader:
    """Splits a serial byte stream into frames, skipping garbage between them.

    The frame's length byte, not a search for 0F, says where a frame ends: the always-escaped
    CRC and length bytes may themselves look like F0 or 0F.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.discarded = 0

    def _drop(self, n: int) -> None:
        self.discarded += n
        del self._buf[:n]

    def feed(self, data: bytes) -> list[bytes]:
        self._buf += data
        frames: list[bytes] = []
        while True:
            start = self._buf.find(START)
            if start < 0:
                self._drop(len(self._buf))
                return frames
            self._drop(start)
            if len(self._buf) < 5:
                return frames
            if self._buf[1] != STUFF or self._buf[3] != STUFF:
                self._drop(1)
                continue
            end = 5 + (self._buf[4] ^ STUFF_KEY) + 1
            if len(self._buf) < end:
                return frames
            if self._buf[end - 1] != STOP:
                self._drop(1)
                continue
            frames.append(bytes(self._buf[:end]))
            del self._buf[:end]
