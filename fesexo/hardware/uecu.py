"""Case Western UECU surface stimulator serial codec (9600 baud 8N1). No I/O.

Host frame: [04 (dest), 80 (src), type, len, payload…, checksum], checksum =
((s & FF) + (s >> 8)) XOR FF over the sum s of all preceding bytes; 16-bit fields big-endian.
Device reply: [02 34 AA, len, 80, 04, type, n, data…, crc_lo, crc_hi] with CRC-16/MODBUS over
everything before the CRC; ``len`` counts the bytes from 80 to the end of the data.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from fesexo.errors import ProtocolError

HOST_DEST, HOST_SRC = 0x04, 0x80
REPLY_PREFIX = bytes([0x02, 0x34, 0xAA])
STIM_EVENT = 0x03


class MessageType(enum.IntEnum):
    HALT = 0x04
    CREATE_SCHEDULE = 0x10
    CHANGE_SCHEDULE = 0x13
    CREATE_EVENT = 0x15
    CHANGE_EVENT_PARAMS = 0x19
    SYNC = 0x1B
    CHANNEL_SETUP = 0x47


@dataclass(frozen=True)
class Halt:
    code: int = 0


@dataclass(frozen=True)
class CreateSchedule:
    sync_signal: int
    duration_ms: int


@dataclass(frozen=True)
class ChangeSchedule:
    schedule_id: int
    sync_signal: int
    duration_ms: int


@dataclass(frozen=True)
class CreateEvent:
    schedule_id: int
    delay_ms: int
    priority: int
    channel: int
    pulse_width_us: int
    amplitude_ma: int
    zone: int = 0


@dataclass(frozen=True)
class ChangeEventParams:
    event_id: int
    pulse_width_us: int
    amplitude_ma: int


@dataclass(frozen=True)
class Sync:
    sync_signal: int


@dataclass(frozen=True)
class ChannelSetup:
    channel: int
    amplitude_limit_ma: int
    pulse_width_limit_us: int
    interphase_delay_us: int
    aspect: int = 0x11
    anode_cathode: int = 0x01


HostMessage = Halt | CreateSchedule | ChangeSchedule | CreateEvent | ChangeEventParams | Sync | ChannelSetup


@dataclass(frozen=True)
class Reply:
    """Device -> host: the message type answered and its data (status first; then an id if any)."""

    type: MessageType
    data: bytes

    @property
    def status(self) -> int:
        return self.data[0] if self.data else 0


def checksum(data: bytes) -> int:
    s = sum(data)
    return (((s & 0xFF) + (s >> 8)) ^ 0xFF) & 0xFF


def crc16_modbus(data: bytes) -> int:
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def _u8(x: int, what: str) -> int:
    if not 0 <= x <= 0xFF:
        raise ProtocolError(f"{what} = {x} does not fit one byte")
    return x


def _u16(x: int, what: str) -> bytes:
    if not 0 <= x <= 0xFFFF:
        raise ProtocolError(f"{what} = {x} does not fit two bytes")
    return bytes([x >> 8, x & 0xFF])


def _payload(msg: HostMessage) -> tuple[MessageType, bytes]:
    if isinstance(msg, Halt):
        return MessageType.HALT, bytes([_u8(msg.code, "halt code")])
    if isinstance(msg, CreateSchedule):
        return MessageType.CREATE_SCHEDULE, bytes([_u8(msg.sync_signal, "sync")]) + _u16(
            msg.duration_ms, "duration"
        )
    if isinstance(msg, ChangeSchedule):
        return MessageType.CHANGE_SCHEDULE, bytes(
            [_u8(msg.schedule_id, "schedule"), _u8(msg.sync_signal, "sync")]
        ) + _u16(msg.duration_ms, "duration")
    if isinstance(msg, CreateEvent):
        return MessageType.CREATE_EVENT, (
            bytes([_u8(msg.schedule_id, "schedule")]) + _u16(msg.delay_ms, "delay")
            + bytes([_u8(msg.priority, "priority"), STIM_EVENT, _u8(msg.channel, "channel"),
                     _u8(msg.pulse_width_us, "pulse width"), _u8(msg.amplitude_ma, "amplitude"),
                     _u8(msg.zone, "zone")])
        )  # fmt: skip
    if isinstance(msg, ChangeEventParams):
        return MessageType.CHANGE_EVENT_PARAMS, bytes([
            _u8(msg.event_id, "event"), _u8(msg.pulse_width_us, "pulse width"),
            _u8(msg.amplitude_ma, "amplitude"), 0,
        ])  # fmt: skip
    if isinstance(msg, Sync):
        return MessageType.SYNC, bytes([_u8(msg.sync_signal, "sync")])
    if isinstance(msg, ChannelSetup):
        return MessageType.CHANNEL_SETUP, (
            bytes([_u8(msg.channel, "channel"), _u8(msg.amplitude_limit_ma, "amplitude limit"),
                   _u8(msg.pulse_width_limit_us, "pulse-width limit")])
            + _u16(msg.interphase_delay_us, "interphase delay")
            + bytes([_u8(msg.aspect, "aspect"), _u8(msg.anode_cathode, "anode/cathode")])
        )  # fmt: skip
    raise ProtocolError(f"not a UECU host message: {msg!r}")


def encode_host(msg: HostMessage) -> bytes:
    kind, payload = _payload(msg)
    body = bytes([HOST_DEST, HOST_SRC, int(kind), len(payload)]) + payload
    return body + bytes([checksum(body)])


_LENGTHS = {
    MessageType.HALT: 1, MessageType.CREATE_SCHEDULE: 3, MessageType.CHANGE_SCHEDULE: 4,
    MessageType.CREATE_EVENT: 9, MessageType.CHANGE_EVENT_PARAMS: 4, MessageType.SYNC: 1,
    MessageType.CHANNEL_SETUP: 7,
}  # fmt: skip


def host_frame_length(header: bytes) -> int | None:
    """Total length of the host frame starting with these bytes (None until 4 bytes are known)."""
    return None if len(header) < 4 else 5 + header[3]


def decode_host(frame: bytes) -> HostMessage:
    raw = bytes(frame)
    if len(raw) < 5 or raw[0] != HOST_DEST or raw[1] != HOST_SRC:
        raise ProtocolError("not a UECU host frame (needs 04 80 type len … checksum)")
    if len(raw) != 5 + raw[3]:
        raise ProtocolError(f"UECU length byte says {raw[3]}, frame carries {len(raw) - 5}")
    if checksum(raw[:-1]) != raw[-1]:
        raise ProtocolError("UECU checksum mismatch")
    try:
        kind = MessageType(raw[2])
    except ValueError:
        raise ProtocolError(f"unknown UECU message type 0x{raw[2]:02X}") from None
    p = raw[4:-1]
    if len(p) != _LENGTHS[kind]:
        raise ProtocolError(f"UECU {kind.name} needs {_LENGTHS[kind]} payload bytes, got {len(p)}")
    if kind == MessageType.HALT:
        return Halt(p[0])
    if kind == MessageType.CREATE_SCHEDULE:
        return CreateSchedule(p[0], (p[1] << 8) | p[2])
    if kind == MessageType.CHANGE_SCHEDULE:
        return ChangeSchedule(p[0], p[1], (p[2] << 8) | p[3])
    if kind == MessageType.CREATE_EVENT:
        if p[4] != STIM_EVENT:
            raise ProtocolError(f"UECU CreateEvent type {p[4]} is not a stimulus event (03)")
        return CreateEvent(p[0], (p[1] << 8) | p[2], p[3], p[5], p[6], p[7], p[8])
    if kind == MessageType.CHANGE_EVENT_PARAMS:
        return ChangeEventParams(p[0], p[1], p[2])
    if kind == MessageType.SYNC:
        return Sync(p[0])
    return ChannelSetup(p[0], p[1], p[2], (p[3] << 8) | p[4], p[5], p[6])


def encode_reply(reply: Reply) -> bytes:
    inner = (
        bytes([HOST_SRC, HOST_DEST, int(reply.type), _u8(len(reply.data), "reply data length")]) + reply.data
    )
    body = REPLY_PREFIX + bytes([len(inner)]) + inner
    crc = crc16_modbus(body)
    return body + bytes([crc & 0xFF, crc >> 8])


def reply_frame_length(header: bytes) -> int | None:
    """Total length of the reply starting with these bytes (None until 4 bytes are known)."""
    return None if len(header) < 4 else 4 + header[3] + 2


def decode_reply(frame: bytes) -> Reply:
    raw = bytes(frame)
    if len(raw) < 10 or raw[:3] != REPLY_PREFIX:
        raise ProtocolError("not a UECU reply (needs 02 34 AA len 80 04 type n … crc)")
    if len(raw) != 4 + raw[3] + 2:
        raise ProtocolError(f"UECU reply length byte says {raw[3]}, frame carries {len(raw) - 6}")
    if crc16_modbus(raw[:-2]) != (raw[-2] | (raw[-1] << 8)):
        raise ProtocolError("UECU reply CRC mismatch")
    inner = raw[4:-2]
    if inner[0] != HOST_SRC or inner[1] != HOST_DEST or inner[3] != len(inner) - 4:
        raise ProtocolError("UECU reply header is inconsistent")
    try:
        kind = MessageType(inner[2])
    except ValueError:
        raise ProtocolError(f"unknown UECU reply type 0x{inner[2]:02X}") from None
    return Reply(kind, bytes(inner[4:]))
