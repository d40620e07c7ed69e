"""The simulated AK drive's answer to a set-point frame in lockstep, compiled (numba): decode the
command, apply the drive's impedance law through its mount, run the body's period, read the sensors
and code the reply frame, in one call.

It compiles the same functions the drivers and the slower path use (fesexo.hardware.cubemars's
field and frame coding, fesexo.hardware.joint's mount, fesexo.hardware.sim.physics), so a frame
answered here is answered byte for byte as fesexo.hardware.sim.motor_node answers it otherwise (a
test holds the two equal). Special frames, fault injection and the wall clock take that other path.
"""

from __future__ import annotations

import numpy as np

from fesexo.hardware import cubemars, joint
from fesexo.hardware.cubemars import MitCodec
from fesexo.hardware.joint import JointZero
from fesexo.hardware.sim import physics as ph
from fesexo.hardware.sim.physics import jit

encode_field = jit(cubemars.encode_field)
decode_field = jit(cubemars.decode_field)
command_codes = jit(cubemars.command_codes)
reply_bytes = jit(cubemars.reply_bytes)
drive_rad_of = jit(joint.drive_rad_of)
drive_velocity_of = jit(joint.drive_velocity_of)
joint_torque_of = jit(joint.joint_torque_of)
drive_torque_of = jit(joint.drive_torque_of)

# the drive's constants: its mount, the origin it set, its torque limit
RATIO, DIRECTION, REFERENCE, DRIVE_AT_REFERENCE, ZERO_OFFSET, TORQUE_LIMIT = range(6)
NORMALS_PER_FRAME = ph.NORMALS_PER_PERIOD + ph.NORMALS_PER_READING

SetPoint = tuple[float, float, float, float, float]
Reading = tuple[float, float, float]
Answer = tuple[bool, ph.Observed, int, SetPoint, Reading]


def codec_constants(codec: MitCodec) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) of the five fields (p, v, K_p, K_d, τ) and their top codes, as the kernel takes them."""
    fields = (codec.position, codec.velocity, codec.kp, codec.kd, codec.torque)
    return (
        np.array([x for f in fields for x in (f.lo, f.hi)], dtype=float),
        np.array([f.top for f in fields], dtype=np.int64),
    )


def drive_constants(mount: JointZero, zero_offset_rad: float, torque_limit_nm: float) -> np.ndarray:
    return np.array(
        [
            mount.transmission_ratio,
            mount.direction,
            mount.reference_rad,
            mount.drive_rad_at_reference,
            zero_offset_rad,
            torque_limit_nm,
        ]
    )


@jit
def set_point(
    data: bytearray,
    out: bytearray,
    ranges: np.ndarray,
    tops: np.ndarray,
    drive: np.ndarray,
    motor_id: int,
    temperature_c: int,
    pw_biceps_s: float,
    pw_triceps_s: float,
    current_biceps_a: float,
    current_triceps_a: float,
    s: np.ndarray,
    k: np.ndarray,
    normals: np.ndarray,
    left: int,
) -> Answer:
    """Answer the 8-byte frame ``data`` (a set-point, the drive enabled, its command fresh) into
    ``out``: (whether it was a special frame instead, left unanswered; what the body's period
    returned; the normal draws left; the set-point decoded; the sensors' reading)."""
    special = data[7] >= 0xFC
    for i in range(7):
        special = special and data[i] == 0xFF
    if special:
        return True, ph.observe(s, k, left), left, (0.0, 0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    codes = command_codes(data)
    position = decode_field(codes[0], ranges[0], ranges[1], tops[0])
    velocity = decode_field(codes[1], ranges[2], ranges[3], tops[1])
    kp = decode_field(codes[2], ranges[4], ranges[5], tops[2])
    kd = decode_field(codes[3], ranges[6], ranges[7], tops[3])
    torque = decode_field(codes[4], ranges[8], ranges[9], tops[4])
    ratio, direction, reference, at_reference = (
        drive[RATIO],
        drive[DIRECTION],
        drive[REFERENCE],
        drive[DRIVE_AT_REFERENCE],
    )
    zero = drive[ZERO_OFFSET]
    before = ph.observe(s, k, left)
    theta = drive_rad_of(before[6], ratio, direction, reference, at_reference) - zero  # its own encoder
    tau = kp * (position - theta) + kd * (velocity - drive_velocity_of(before[8], ratio, direction)) + torque
    limit = drive[TORQUE_LIMIT]  # the motor delivers no more
    tau = min(max(tau, -limit), limit)
    seen = ph.period(
        s, k, joint_torque_of(tau, ratio, direction), pw_biceps_s, pw_triceps_s, current_biceps_a,
        current_triceps_a, normals, left,
    )  # fmt: skip
    left, theta_read, velocity_read, tau_read = ph.sense(s, k, normals, seen[0])
    position_read = drive_rad_of(theta_read, ratio, direction, reference, at_reference) - zero
    reply = reply_bytes(
        motor_id,
        encode_field(position_read, ranges[0], ranges[1], tops[0]),
        encode_field(drive_velocity_of(velocity_read, ratio, direction), ranges[2], ranges[3], tops[1]),
        encode_field(drive_torque_of(tau_read, ratio, direction), ranges[8], ranges[9], tops[4]),
        temperature_c,
        0,
    )
    for i in range(8):
        out[i] = reply[i]
    return False, seen, left, (position, velocity, kp, kd, torque), (theta_read, velocity_read, tau_read)
