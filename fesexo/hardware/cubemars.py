"""CubeMars AK-series "MIT mode" CAN codec: bytes in, typed messages out, and back. No I/O.

Command frame (8 bytes, big-endian bit packing): p (16 bit), v (12), K_p (12), K_d (12), τ (12).
Reply frame: [motor id, p (16), v (12), τ (12), temperature, error]. Values map linearly onto
each model's ranges (fesexo.devices.MOTOR_MODELS); encoding truncates toward the lower code, as
the drive firmware does (all-zero command -> 7F FF 7F F0 00 00 07 FF).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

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


@dataclass(frozen=True)
class MotorCommand:
    """An MIT-mode set-point: τ = K_p (p − θ) + K_d (v − θ̇) + τ_ff, in SI units."""

    position_rad: float = 0.0
    velocity_rad_s: float = 0.0
    kp: float = 0.0
    kd: float = 0.0
    torque_nm: float = 0.0


@dataclass(frozen=True)
class MotorReply:
    """A drive's state report."""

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


def float_to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    """Map x (clamped to [lo, hi]) onto an unsigned code of ``bits`` bits, truncating."""
    if x != x:  # NaN never reaches the wire
        raise ProtocolError("cannot encode NaN")
    x = min(max(x, lo), hi)
    # the tiny offset keeps decode -> encode exact despite floating-point rounding
    code = int((x - lo) * ((1 << bits) - 1) / (hi - lo) + 1e-6)
    return min(code, (1 << bits) - 1)


def uint_to_float(code: int, lo: float, hi: float, bits: int) -> float:
    return code * (hi - lo) / ((1 << bits) - 1) + lo


def encode_command(cmd: MotorCommand, m: MotorModel) -> bytes:
    """The 8 data bytes of a command frame."""
    p = float_to_uint(cmd.position_rad, -m.position_max_rad, m.position_max_rad, 16)
    v = float_to_uint(cmd.velocity_rad_s, -m.velocity_max_rad_s, m.velocity_max_rad_s, 12)
    kp = float_to_uint(cmd.kp, 0.0, m.kp_max, 12)
    kd = float_to_uint(cmd.kd, 0.0, m.kd_max, 12)
    t = float_to_uint(cmd.torque_nm, -m.torque_max_nm, m.torque_max_nm, 12)
    return bytes([
        p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (kp >> 8), kp & 0xFF,
        kd >> 4, ((kd & 0xF) << 4) | (t >> 8), t & 0xFF,
    ])  # fmt: skip


def decode_command(data: bytes, m: MotorModel) -> MotorCommand | Special:
    """A frame the drive receives: a special frame or a set-point."""
    if len(data) != 8:
        raise ProtocolError(f"MIT command frame must have 8 data bytes, got {len(data)}")
    raw = bytes(data)
    for special in Special:
        if raw == special.value:
            return special
    p = (raw[0] << 8) | raw[1]
    v = (raw[2] << 4) | (raw[3] >> 4)
    kp = ((raw[3] & 0xF) << 8) | raw[4]
    kd = (raw[5] << 4) | (raw[6] >> 4)
    t = ((raw[6] & 0xF) << 8) | raw[7]
    return MotorCommand(
        position_rad=uint_to_float(p, -m.position_max_rad, m.position_max_rad, 16),
        velocity_rad_s=uint_to_float(v, -m.velocity_max_rad_s, m.velocity_max_rad_s, 12),
        kp=uint_to_float(kp, 0.0, m.kp_max, 12),
        kd=uint_to_float(kd, 0.0, m.kd_max, 12),
        torque_nm=uint_to_float(t, -m.torque_max_nm, m.torque_max_nm, 12),
    )


def encode_reply(reply: MotorReply, m: MotorModel) -> bytes:
    """The 8 data bytes of a drive's reply."""
    if not 0 <= reply.motor_id <= 0xFF:
        raise ProtocolError(f"motor id {reply.motor_id} does not fit the reply's id byte")
    p = float_to_uint(reply.position_rad, -m.position_max_rad, m.position_max_rad, 16)
    v = float_to_uint(reply.velocity_rad_s, -m.velocity_max_rad_s, m.velocity_max_rad_s, 12)
    t = float_to_uint(reply.torque_nm, -m.torque_max_nm, m.torque_max_nm, 12)
    temperature = min(max(int(reply.temperature_c), 0), 0xFF)
    return bytes([
        reply.motor_id, p >> 8, p & 0xFF, v >> 4, ((v & 0xF) << 4) | (t >> 8), t & 0xFF,
        temperature, int(reply.fault),
    ])  # fmt: skip


def decode_reply(data: bytes, m: MotorModel) -> MotorReply:
    """A drive's reply; 6 bytes at least (temperature and error byte optional)."""
    if not 6 <= len(data) <= 8:
        raise ProtocolError(f"MIT reply must have 6 to 8 data bytes, got {len(data)}")
    raw = bytes(data)
    p = (raw[1] << 8) | raw[2]
    v = (raw[3] << 4) | (raw[4] >> 4)
    t = ((raw[4] & 0xF) << 8) | raw[5]
    temperature = raw[6] if len(raw) > 6 else 0
    code = raw[7] if len(raw) > 7 else 0
    try:
        fault = MotorFault(code)
    except ValueError:
        raise ProtocolError(f"MIT reply has unknown error code {code}") from None
    return MotorReply(
        motor_id=raw[0],
        position_rad=uint_to_float(p, -m.position_max_rad, m.position_max_rad, 16),
        velocity_rad_s=uint_to_float(v, -m.velocity_max_rad_s, m.velocity_max_rad_s, 12),
        torque_nm=uint_to_float(t, -m.torque_max_nm, m.torque_max_nm, 12),
        temperature_c=temperature,
        fault=fault,
    )
