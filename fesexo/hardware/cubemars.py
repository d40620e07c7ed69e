"""CubeMars AK-series "MIT mode" CAN codec: bytes in, typed messages out, and back. No I/O.

Command frame (8 bytes, big-endian bit packing): p (16 bit), v (12), K_p (12), K_d (12), τ (12).
Reply frame: [motor id, p (16), v (12), τ (12), temperature, error]. Values map linearly onto
each model's ranges (fesexo.devices.MOTOR_MODELS); encoding truncates toward the lower code, as
the drive firmware does (all-zero command -> 7F FF 7F F0 00 00 07 FF).
"""

from __future__ import annotations

import enum
from typing import NamedTuple

from fesexo.devices import MOTOR_MODELS, MotorModel
from fesexo.errors import ProtocolError

ENTER_MOTOR_MODE = bytes([0xFF] * 7 + [0xFC])
EXIT_MOTOR_MODE = bytes([0xFF] * 7 + [0xFD])
SET_ZERO = bytes([0xFF] * 7 + [0xFE])


class Special(enum.Enum):
    """The special frames of MIT mode."""

    ENTER = ENTER_MOTOR_MODE
    EXIT = EXIT_MOTOR_MODE
    ZERO = SET_ZERO


class MotorFault(enum.IntEnum):
    """Error codes a drive reports in its reply."""

    NONE = 0
    OVER_TEMPERATURE = 1
    OVER_CURRENT = 2
    OVER_VOLTAGE = 3
    UNDER_VOLTAGE = 4
    ENCODER = 5
    MOSFET_OVER_TEMPERATURE = 6
    ROTOR_LOCK = 7


class MotorCommand(NamedTuple):
    """An MIT-mode set-point: τ = K_p (p − θ) + K_d (v − θ̇) + τ_ff, in SI units.

    Immutable; a named tuple rather than a frozen dataclass because one is built per frame at 1 kHz
    on both ends of the wire (a tenth of the construction cost)."""

    position_rad: float = 0.0
    velocity_rad_s: float = 0.0
    kp: float = 0.0
    kd: float = 0.0
    torque_nm: float = 0.0


class MotorReply(NamedTuple):
    """A drive's state report (immutable, like MotorCommand)."""

    motor_id: int
    position_rad: float
    velocity_rad_s: float
    torque_nm: float
    temperature_c: int = 0
    fault: MotorFault = MotorFault.NONE


def model(name: str) -> MotorModel:
    try:
        return MOTOR_MODELS[name]
    except KeyError:
        raise ProtocolError(f"unknown motor model {name!r}; known: {', '.join(MOTOR_MODELS)}") from None


def encode_field(x: float, lo: float, hi: float, top: int) -> int:
    """x in [lo, hi] onto an unsigned code in [0, top] (clamped, truncating toward the lower code)."""
    if x != x:  # NaN never reaches the wire
        raise ProtocolError("cannot encode NaN")
    x = lo if x < lo else hi if x > hi else x
    # the tiny offset keeps decode -> encode exact despite floating-point rounding
    code = int((x - lo) * top / (hi - lo) + 1e-6)
    return code if code < top else top


def decode_field(code: int, lo: float, hi: float, top: int) -> float:
    return code * (hi - lo) / top + lo


def command_codes(data: bytes | bytearray) -> tuple[int, int, int, int, int]:
    """The five codes (p, v, K_p, K_d, τ) packed in a command frame's 8 bytes."""
    return (
        (data[0] << 8) | data[1],
        (data[2] << 4) | (data[3] >> 4),
        ((data[3] & 0xF) << 8) | data[4],
        (data[5] << 4) | (data[6] >> 4),
        ((data[6] & 0xF) << 8) | data[7],
    )


def reply_bytes(
    motor_id: int, p: int, v: int, t: int, temperature_c: int, fault: int
) -> tuple[int, int, int, int, int, int, int, int]:
    """A reply frame's 8 bytes from its codes (the temperature clamped to a byte)."""
    temperature = min(max(int(temperature_c), 0), 0xFF)
    return (motor_id, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF, temperature, fault)


class _Field:
    """One linearly mapped field of a frame: x in [lo, hi] onto an unsigned code of ``bits`` bits
    (clamped, truncating toward the lower code), and back."""

    __slots__ = ("hi", "lo", "top")

    def __init__(self, lo: float, hi: float, bits: int) -> None:
        self.lo, self.hi, self.top = lo, hi, (1 << bits) - 1

    def encode(self, x: float) -> int:
        return encode_field(x, self.lo, self.hi, self.top)

    def decode(self, code: int) -> float:
        return decode_field(code, self.lo, self.hi, self.top)


_SPECIAL_FRAMES = {special.value: special for special in Special}
_FAULTS = {int(fault): fault for fault in MotorFault}


class MitCodec:
    """The MIT-mode frames of one motor model, its five fields' mappings computed once (a driver
    and a simulated drive each hold one: a frame is coded every period)."""

    __slots__ = ("_torque_only_head", "kd", "kp", "model", "position", "torque", "velocity")

    def __init__(self, m: MotorModel) -> None:
        self.model = m
        self.position = _Field(-m.position_max_rad, m.position_max_rad, 16)
        self.velocity = _Field(-m.velocity_max_rad_s, m.velocity_max_rad_s, 12)
        self.kp = _Field(0.0, m.kp_max, 12)
        self.kd = _Field(0.0, m.kd_max, 12)
        self.torque = _Field(-m.torque_max_nm, m.torque_max_nm, 12)
        # a pure torque set-point's first six bytes and the top of the seventh (p = v = K_p = K_d = 0)
        zero = self.encode_command(MotorCommand())
        self._torque_only_head = (zero[:6], zero[6] & 0xF0)

    def encode_command(self, cmd: MotorCommand) -> bytes:
        """The 8 data bytes of a command frame."""
        p = self.position.encode(cmd.position_rad)
        v = self.velocity.encode(cmd.velocity_rad_s)
        kp = self.kp.encode(cmd.kp)
        kd = self.kd.encode(cmd.kd)
        t = self.torque.encode(cmd.torque_nm)
        return bytes((
            p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (kp >> 8), kp & 0xFF,
            kd >> 4, ((kd & 0xF) << 4) | (t >> 8), t & 0xFF,
        ))  # fmt: skip

    def encode_torque_command(self, torque_nm: float) -> bytes:
        """``encode_command(MotorCommand(torque_nm=torque_nm))``, its four zero fields coded once (the
        host sends one every period)."""
        t = self.torque.encode(torque_nm)
        head, kd_low = self._torque_only_head
        return head + bytes((kd_low | (t >> 8), t & 0xFF))

    def decode_command(self, data: bytes | bytearray) -> MotorCommand | Special:
        """A frame the drive receives: a special frame or a set-point."""
        if len(data) != 8:
            raise ProtocolError(f"MIT command frame must have 8 data bytes, got {len(data)}")
        raw = bytes(data)
        special = _SPECIAL_FRAMES.get(raw)
        if special is not None:
            return special
        p, v, kp, kd, t = command_codes(raw)
        return MotorCommand(
            self.position.decode(p),
            self.velocity.decode(v),
            self.kp.decode(kp),
            self.kd.decode(kd),
            self.torque.decode(t),
        )

    def encode_reply(self, reply: MotorReply) -> bytes:
        """The 8 data bytes of a drive's reply."""
        if not 0 <= reply.motor_id <= 0xFF:
            raise ProtocolError(f"motor id {reply.motor_id} does not fit the reply's id byte")
        p = self.position.encode(reply.position_rad)
        v = self.velocity.encode(reply.velocity_rad_s)
        t = self.torque.encode(reply.torque_nm)
        return bytes(reply_bytes(reply.motor_id, p, v, t, reply.temperature_c, int(reply.fault)))

    def decode_reply(self, data: bytes | bytearray) -> MotorReply:
        """A drive's reply; 6 bytes at least (temperature and error byte optional)."""
        n = len(data)
        if not 6 <= n <= 8:
            raise ProtocolError(f"MIT reply must have 6 to 8 data bytes, got {n}")
        raw = bytes(data)
        code = raw[7] if n > 7 else 0
        fault = _FAULTS.get(code)
        if fault is None:
            raise ProtocolError(f"MIT reply has unknown error code {code}")
        p, v, t = self.position, self.velocity, self.torque  # decode_field, inlined: a reply a period
        return MotorReply(
            raw[0],
            ((raw[1] << 8) | raw[2]) * (p.hi - p.lo) / p.top + p.lo,
            ((raw[3] << 4) | (raw[4] >> 4)) * (v.hi - v.lo) / v.top + v.lo,
            (((raw[4] & 0xF) << 8) | raw[5]) * (t.hi - t.lo) / t.top + t.lo,
            raw[6] if n > 6 else 0,
            fault,
        )


_CODECS: dict[int, MitCodec] = {}


def codec(m: MotorModel) -> MitCodec:
    """The codec of a model, built once per model object."""
    known = _CODECS.get(id(m))
    if known is not None and known.model is m:
        return known
    made = _CODECS[id(m)] = MitCodec(m)  # it keeps the model alive: the id is never reused meanwhile
    return made


def encode_command(cmd: MotorCommand, m: MotorModel) -> bytes:
    """The 8 data bytes of a command frame."""
    return codec(m).encode_command(cmd)


def decode_command(data: bytes, m: MotorModel) -> MotorCommand | Special:
    """A frame the drive receives: a special frame or a set-point."""
    return codec(m).decode_command(data)


def encode_reply(reply: MotorReply, m: MotorModel) -> bytes:
    """The 8 data bytes of a drive's reply."""
    return codec(m).encode_reply(reply)


def decode_reply(data: bytes | bytearray, m: MotorModel) -> MotorReply:
    """A drive's reply; 6 bytes at least (temperature and error byte optional)."""
    return codec(m).decode_reply(data)
