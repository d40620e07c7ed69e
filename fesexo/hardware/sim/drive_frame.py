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

# the frame's float constants: the five fields' (lo, hi) from 0, then the drive's mount, the origin it
# set and its torque limit
RATIO, DIRECTION, REFERENCE, DRIVE_AT_REFERENCE, ZERO_OFFSET, TORQUE_LIMIT = range(10, 16)
# ... and its integer ones: the five fields' top codes from 0, the drive's id and the temperature it reports
MOTOR_ID, TEMPERATURE = 5, 6
# what it writes into the drive's registers: the set-point it decoded, the sensors' reading it sent
P, V, KP, KD, TAU, THETA_READ, VELOCITY_READ, TAU_READ = range(8)
REGISTERS = 8
# the stimulator's levels it reads (StimulationOutputs.levels): per muscle its pulse width, current and
# the time its output ends
PW_BICEPS, CURRENT_BICEPS, UNTIL_BICEPS, PW_TRICEPS, CURRENT_TRICEPS, UNTIL_TRICEPS = range(6)
NORMALS_PER_FRAME = ph.NORMALS_PER_PERIOD + ph.NORMALS_PER_READING
SPECIAL = -1  # set_point's answer to a special frame, left unanswered


def frame_constants(
    codec: MitCodec, mount: JointZero, zero_offset_rad: float, torque_limit_nm: float, motor_id: int,
    temperature_c: int,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The float and integer constants ``set_point`` takes for this drive (see the indices above)."""
    fields = (codec.position, codec.velocity, codec.kp, codec.kd, codec.torque)
    floats = [x for f in fields for x in (f.lo, f.hi)] + [
        mount.transmission_ratio,
        mount.direction,
        mount.reference_rad,
        mount.drive_rad_at_reference,
        zero_offset_rad,
        torque_limit_nm,
    ]
    ints = [f.top for f in fields] + [motor_id, temperature_c]
    return np.array(floats, dtype=float), np.array(ints, dtype=np.int64)


@jit
def set_point(
    data: bytearray,
    out: bytearray,
    floats: np.ndarray,
    ints: np.ndarray,
    levels: np.ndarray,
    now_s: float,
    s: np.ndarray,
    k: np.ndarray,
    normals: np.ndarray,
    left: int,
    registers: np.ndarray,
) -> int:
    """Answer the 8-byte frame ``data`` (a set-point, the drive enabled, its command fresh) into
    ``out``, the stimulator's ``levels`` held over the period from ``now_s``: the normal draws left
    after it, the set-point and the reading in ``registers``; SPECIAL, nothing touched, if it was a
    special frame instead. (Few arguments and one number back: the call's dispatch and its return
    cost more than its arithmetic.)"""
    special = data[7] >= 0xFC
    for i in range(7):
        special = special and data[i] == 0xFF
    if special:
        return SPECIAL
    codes = command_codes(data)
    position = decode_field(codes[0], floats[0], floats[1], ints[0])
    velocity = decode_field(codes[1], floats[2], floats[3], ints[1])
    kp = decode_field(codes[2], floats[4], floats[5], ints[2])
    kd = decode_field(codes[3], floats[6], floats[7], ints[3])
    torque = decode_field(codes[4], floats[8], floats[9], ints[4])
    ratio, direction, reference, at_reference = (
        floats[RATIO],
        floats[DIRECTION],
        floats[REFERENCE],
        floats[DRIVE_AT_REFERENCE],
    )
    zero = floats[ZERO_OFFSET]
    before = ph.observe(s, k, left)
    theta = drive_rad_of(before[6], ratio, direction, reference, at_reference) - zero  # its own encoder
    tau = kp * (position - theta) + kd * (velocity - drive_velocity_of(before[8], ratio, direction)) + torque
    limit = floats[TORQUE_LIMIT]  # the motor delivers no more
    tau = min(max(tau, -limit), limit)
    # each muscle's output, none once its single pulse has ended (as StimulationOutputs.muscle_outputs)
    pw_biceps_s, current_biceps_a = levels[PW_BICEPS], levels[CURRENT_BICEPS]
    if levels[UNTIL_BICEPS] < now_s:
        pw_biceps_s, current_biceps_a = 0.0, 0.0
    pw_triceps_s, current_triceps_a = levels[PW_TRICEPS], levels[CURRENT_TRICEPS]
    if levels[UNTIL_TRICEPS] < now_s:
        pw_triceps_s, current_triceps_a = 0.0, 0.0
    seen = ph.period(
        s, k, joint_torque_of(tau, ratio, direction), pw_biceps_s, pw_triceps_s, current_biceps_a,
        current_triceps_a, normals, left,
    )  # fmt: skip
    left, theta_read, velocity_read, tau_read = ph.sense(s, k, normals, seen[0])
    position_read = drive_rad_of(theta_read, ratio, direction, reference, at_reference) - zero
    reply = reply_bytes(
        ints[MOTOR_ID],
        encode_field(position_read, floats[0], floats[1], ints[0]),
        encode_field(drive_velocity_of(velocity_read, ratio, direction), floats[2], floats[3], ints[1]),
        encode_field(drive_torque_of(tau_read, ratio, direction), floats[8], floats[9], ints[4]),
        ints[TEMPERATURE],
        0,
    )
    for i in range(8):
        out[i] = reply[i]
    registers[P], registers[V], registers[KP], registers[KD] = position, velocity, kp, kd
    registers[TAU] = torque
    registers[THETA_READ], registers[VELOCITY_READ] = theta_read, velocity_read
    registers[TAU_READ] = tau_read
    return left
