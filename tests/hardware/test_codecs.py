"""Codecs: byte-exact test vectors, round trips of every message, garbage raises only ProtocolError."""

from __future__ import annotations

import random
import zlib

import pytest
from hypothesis import given
from hypothesis import strategies as st

from fesexo.devices import MOTOR_MODELS
from fesexo.errors import ProtocolError
from fesexo.hardware import cubemars as cm
from fesexo.hardware import sciencemode2 as sm
from fesexo.hardware import uecu

AK80_9 = MOTOR_MODELS["AK80-9"]
FUZZ_COUNT = 100_000

# ---------------------------------------------------------------- test vectors (METHOD.md 8)


def test_cubemars_zero_command_vector() -> None:
    assert cm.encode_command(cm.MotorCommand(), AK80_9) == bytes.fromhex("7FFF7FF0000007FF")


def test_cubemars_special_frames() -> None:
    assert bytes.fromhex("FFFFFFFFFFFFFFFC") == cm.ENTER_MOTOR_MODE
    assert bytes.fromhex("FFFFFFFFFFFFFFFD") == cm.EXIT_MOTOR_MODE
    assert bytes.fromhex("FFFFFFFFFFFFFFFE") == cm.SET_ZERO
    assert cm.decode_command(cm.ENTER_MOTOR_MODE, AK80_9) is cm.Special.ENTER


def test_sciencemode_watchdog_vector() -> None:
    frame = bytes.fromhex("F081498157 00040F".replace(" ", ""))
    assert sm.encode(0, sm.Watchdog()) == frame
    assert sm.decode(frame) == (0, sm.Watchdog())


def test_sciencemode_init_ack_vector() -> None:
    frame = bytes.fromhex("F081BF815605020 00F".replace(" ", ""))
    ack = sm.Ack(sm.Command.INIT_ACK, sm.AckResult.OK)
    assert sm.encode(5, ack) == frame
    assert sm.decode(frame) == (5, ack)


UECU_VECTORS = [
    ("04 80 10 03 AA 00 64 59", uecu.CreateSchedule(0xAA, 100)),
    ("04 80 1B 01 AA B4", uecu.Sync(0xAA)),
    ("04 80 04 01 00 76", uecu.Halt(0)),
    ("04 80 19 04 01 10 10 00 3D", uecu.ChangeEventParams(1, 0x10, 0x10)),
    ("04 80 13 04 01 AA 00 32 86", uecu.ChangeSchedule(1, 0xAA, 0x32)),
    ("04 80 47 07 00 64 FF 00 0A 11 01 AC", uecu.ChannelSetup(0, 100, 255, 10, 0x11, 0x01)),
    ("04 80 15 09 01 00 00 00 03 00 20 20 00 19", uecu.CreateEvent(1, 0, 0, 0, 0x20, 0x20, 0)),
]


@pytest.mark.parametrize(("hex_frame", "message"), UECU_VECTORS, ids=[v[0] for v in UECU_VECTORS])
def test_uecu_vectors(hex_frame: str, message: uecu.HostMessage) -> None:
    frame = bytes.fromhex(hex_frame.replace(" ", ""))
    assert uecu.encode_host(message) == frame
    assert uecu.decode_host(frame) == message


def test_sciencemode_stuffing_of_special_bytes_and_the_variant() -> None:
    msg = sm.SinglePulse(channel=1, pulse_width_us=0x0F81, current_ma=0xF0 & 0x7F)
    frame = sm.encode(0x81, msg)
    assert frame.count(sm.START) == 1 and frame.count(sm.STOP) == 1
    assert sm.decode(frame) == (0x81, msg)
    variant = sm.encode(
        0x55, sm.SinglePulse(channel=0x0A, pulse_width_us=0x5555, current_ma=10), escape_variant=True
    )
    assert (
        bytes([sm.STUFF, 0x55 ^ sm.STUFF_KEY]) in variant
        and bytes([sm.STUFF, 0x0A ^ sm.STUFF_KEY]) in variant
    )
    assert sm.decode(variant) == (0x55, sm.SinglePulse(channel=0x0A, pulse_width_us=0x5555, current_ma=10))
    assert len(variant) > len(
        sm.encode(0x55, sm.SinglePulse(channel=0x0A, pulse_width_us=0x5555, current_ma=10))
    )


def test_sciencemode_crc8_has_the_standard_check_value() -> None:
    assert sm.crc8(b"123456789") == 0xF4  # CRC-8, polynomial 0x07, init 0 ("CRC-8/SMBUS")


@given(st.binary(max_size=80))
def test_sciencemode_crc8_equals_the_bitwise_definition(data: bytes) -> None:
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    assert sm.crc8(data) == crc


def test_sciencemode_bad_crc_and_length_are_rejected() -> None:
    frame = bytearray(sm.encode(3, sm.Watchdog()))
    frame[2] ^= 0x01
    with pytest.raises(ProtocolError, match="CRC"):
        sm.decode(bytes(frame))
    frame = bytearray(sm.encode(3, sm.Watchdog()))
    frame[4] ^= 0x02
    with pytest.raises(ProtocolError, match="length"):
        sm.decode(bytes(frame))


def test_frame_reader_splits_a_stream_and_skips_garbage() -> None:
    a = sm.encode(1, sm.Watchdog())
    b = sm.encode(2, sm.Ack(sm.Command.SINGLE_PULSE_ACK, sm.AckResult.PARAMETER_ERROR))
    reader = sm.FrameReader()
    frames = reader.feed(b"\x01\x02" + a + b"\x33" + b[:4])
    frames += reader.feed(b[4:])
    assert frames == [a, b]
    assert reader.discarded == 3


def test_cubemars_ranges_of_every_model_round_trip() -> None:
    for m in MOTOR_MODELS.values():
        cmd = cm.MotorCommand(1.0, -3.0, 50.0, 1.0, 0.5 * m.torque_max_nm)
        back = cm.decode_command(cm.encode_command(cmd, m), m)
        assert isinstance(back, cm.MotorCommand)
        assert back.torque_nm == pytest.approx(cmd.torque_nm, abs=2 * m.torque_max_nm / 4095)
        assert back.position_rad == pytest.approx(1.0, abs=25 / 65535 + 1e-12)


def test_cubemars_reply_with_error_code() -> None:
    reply = cm.MotorReply(1, 0.5, -1.0, 2.0, 41, cm.MotorFault.OVER_CURRENT)
    back = cm.decode_reply(cm.encode_reply(reply, AK80_9), AK80_9)
    assert back.fault is cm.MotorFault.OVER_CURRENT and back.temperature_c == 41
    with pytest.raises(ProtocolError, match="error code"):
        cm.decode_reply(cm.encode_reply(reply, AK80_9)[:7] + b"\x09", AK80_9)


def test_cubemars_refuses_nan() -> None:
    with pytest.raises(ProtocolError):
        cm.encode_command(cm.MotorCommand(torque_nm=float("nan")), AK80_9)


# ---------------------------------------------------------------- round trips (hypothesis)

models = st.sampled_from(sorted(MOTOR_MODELS))


@given(models, st.floats(allow_nan=True, allow_infinity=True))
def test_a_pure_torque_set_point_codes_as_the_full_command_does(name: str, torque_nm: float) -> None:
    codec = cm.codec(MOTOR_MODELS[name])
    try:
        full = codec.encode_command(cm.MotorCommand(torque_nm=torque_nm))
    except ProtocolError:
        with pytest.raises(ProtocolError):
            codec.encode_torque_command(torque_nm)
        return
    assert codec.encode_torque_command(torque_nm) == full


@given(
    models, st.floats(-20, 20), st.floats(-100, 100), st.floats(0, 600), st.floats(0, 6), st.floats(-80, 80)
)
def test_cubemars_command_round_trip_within_one_code(
    name: str, p: float, v: float, kp: float, kd: float, t: float
) -> None:
    m = MOTOR_MODELS[name]
    cmd = cm.MotorCommand(p, v, kp, kd, t)
    back = cm.decode_command(cm.encode_command(cmd, m), m)
    assert isinstance(back, cm.MotorCommand)

    def clamp(x: float, lo: float, hi: float) -> float:
        return min(max(x, lo), hi)

    assert abs(back.position_rad - clamp(p, -m.position_max_rad, m.position_max_rad)) <= 25 / 65535 + 1e-9
    assert abs(back.velocity_rad_s - clamp(v, -m.velocity_max_rad_s, m.velocity_max_rad_s)) <= (
        2 * m.velocity_max_rad_s / 4095 + 1e-9
    )
    assert abs(back.kp - clamp(kp, 0, m.kp_max)) <= m.kp_max / 4095 + 1e-9
    assert abs(back.kd - clamp(kd, 0, m.kd_max)) <= m.kd_max / 4095 + 1e-9
    assert (
        abs(back.torque_nm - clamp(t, -m.torque_max_nm, m.torque_max_nm)) <= 2 * m.torque_max_nm / 4095 + 1e-9
    )
    # re-encoding the decoded command is exact
    assert cm.encode_command(back, m) == cm.encode_command(cmd, m)


@given(models, st.integers(0, 255), st.floats(-12.5, 12.5), st.floats(-45, 45), st.floats(-12, 12),
       st.integers(0, 255), st.sampled_from(list(cm.MotorFault)))  # fmt: skip
def test_cubemars_reply_round_trip(
    name: str, motor_id: int, p: float, v: float, t: float, temp: int, fault: cm.MotorFault
) -> None:
    m = MOTOR_MODELS[name]
    frame = cm.encode_reply(cm.MotorReply(motor_id, p, v, t, temp, fault), m)
    back = cm.decode_reply(frame, m)
    assert back.motor_id == motor_id and back.fault is fault and back.temperature_c == temp
    assert cm.encode_reply(back, m) == frame


byte = st.integers(0, 255)
sm_messages = st.one_of(
    st.builds(sm.Init, byte),
    st.just(sm.Watchdog()),
    st.builds(sm.InitChannelListMode, st.integers(0, 7), byte, byte,
              st.integers(0, 255).map(lambda c: 1.5 + 0.5 * c),
              st.integers(0, 0xFFFF).map(lambda c: 1.0 + 0.5 * c),
              byte),
    st.builds(sm.StartChannelListMode,
              st.lists(st.builds(sm.ChannelPulse, byte, st.integers(0, 0xFFFF), byte),
                                                max_size=8).map(tuple)),
    st.just(sm.StopChannelListMode()),
    st.builds(sm.SinglePulse, byte, st.integers(0, 0xFFFF), byte),
    st.builds(sm.Ack, st.sampled_from(sorted(sm.ACK_COMMANDS)), st.sampled_from(list(sm.AckResult))),
    st.builds(sm.StimulationError, st.sampled_from(list(sm.StimulationErrorCode))),
)  # fmt: skip


@given(byte, sm_messages, st.booleans())
def test_sciencemode_round_trip_every_message(packet: int, msg: sm.Message, variant: bool) -> None:
    frame = sm.encode(packet, msg, escape_variant=variant)
    assert sm.decode(frame) == (packet, msg)
    assert sm.FrameReader().feed(frame) == [frame]


uecu_messages = st.one_of(
    st.builds(uecu.Halt, byte),
    st.builds(uecu.CreateSchedule, byte, st.integers(0, 0xFFFF)),
    st.builds(uecu.ChangeSchedule, byte, byte, st.integers(0, 0xFFFF)),
    st.builds(uecu.CreateEvent, byte, st.integers(0, 0xFFFF), byte, byte, byte, byte, byte),
    st.builds(uecu.ChangeEventParams, byte, byte, byte),
    st.builds(uecu.Sync, byte),
    st.builds(uecu.ChannelSetup, byte, byte, byte, st.integers(0, 0xFFFF), byte, byte),
)


@given(uecu_messages)
def test_uecu_host_round_trip_every_message(msg: uecu.HostMessage) -> None:
    frame = uecu.encode_host(msg)
    assert uecu.host_frame_length(frame[:4]) == len(frame)
    assert uecu.decode_host(frame) == msg


@given(st.sampled_from(list(uecu.MessageType)), st.binary(max_size=20))
def test_uecu_reply_round_trip(kind: uecu.MessageType, data: bytes) -> None:
    frame = uecu.encode_reply(uecu.Reply(kind, data))
    assert uecu.reply_frame_length(frame[:4]) == len(frame)
    assert uecu.decode_reply(frame) == uecu.Reply(kind, data)


# ---------------------------------------------------------------- garbage in


def _garbage(seed: int) -> list[bytes]:
    rng = random.Random(seed)
    return [rng.randbytes(rng.randint(0, 24)) for _ in range(FUZZ_COUNT)]


def _frame_like(seed: int, valid: list[bytes]) -> list[bytes]:
    """Valid frames with random bytes flipped, cut or added: the garbage that gets furthest."""
    rng = random.Random(seed)
    out = []
    for _ in range(FUZZ_COUNT):
        frame = bytearray(rng.choice(valid))
        for _ in range(rng.randint(1, 3)):
            op = rng.random()
            if op < 0.5 and frame:
                frame[rng.randrange(len(frame))] = rng.randrange(256)
            elif op < 0.75 and frame:
                del frame[rng.randrange(len(frame))]
            else:
                frame.insert(rng.randrange(len(frame) + 1), rng.randrange(256))
        out.append(bytes(frame))
    return out


DECODERS = {
    "cubemars command": lambda b: cm.decode_command(b, AK80_9),
    "cubemars reply": lambda b: cm.decode_reply(b, AK80_9),
    "sciencemode2": sm.decode,
    "sciencemode2 stream": lambda b: [sm.decode(f) for f in sm.FrameReader().feed(b)],
    "uecu host": uecu.decode_host,
    "uecu reply": uecu.decode_reply,
}
VALID = {
    "cubemars command": [cm.encode_command(cm.MotorCommand(1, 2, 3, 1, 4), AK80_9), cm.SET_ZERO],
    "cubemars reply": [cm.encode_reply(cm.MotorReply(1, 1, 2, 3, 30, cm.MotorFault.NONE), AK80_9)],
    "sciencemode2": [sm.encode(9, sm.SinglePulse(1, 200, 20)), sm.encode(1, sm.Watchdog()),
                     sm.encode(4, sm.StartChannelListMode((sm.ChannelPulse(0, 300, 40),)))],
    "sciencemode2 stream": [sm.encode(9, sm.SinglePulse(1, 200, 20)) * 2],
    "uecu host": [uecu.encode_host(m) for _, m in UECU_VECTORS],
    "uecu reply": [uecu.encode_reply(uecu.Reply(uecu.MessageType.CREATE_EVENT, b"\x00\x01"))],
}  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(DECODERS))
def test_random_bytes_raise_nothing_but_protocol_error(name: str) -> None:
    decode = DECODERS[name]
    rejected = 0
    for data in _garbage(zlib.crc32(name.encode()) & 0xFFFF) + _frame_like(
        7, VALID[name]
    ):  # same seed every run
        try:
            decode(data)
        except ProtocolError:
            rejected += 1
    assert rejected > 0
