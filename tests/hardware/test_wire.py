"""The simulated CAN wire behaves as python-can's virtual bus does for the nodes on it."""

from __future__ import annotations

import time
from collections.abc import Iterator

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fesexo.hardware.sim.wire import SimulatedCanBus, data_frame


@pytest.fixture
def pair() -> Iterator[tuple[SimulatedCanBus, SimulatedCanBus]]:
    a, b = SimulatedCanBus("wire-test"), SimulatedCanBus("wire-test", clock=lambda: 42.0)
    try:
        yield a, b
    finally:
        a.shutdown()
        b.shutdown()


def _frame(arbitration_id: int, payload: bytes = b"\x01\x02") -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=payload, is_extended_id=False)


def test_frames_arrive_in_order_as_received_copies_on_the_senders_clock(
    pair: tuple[SimulatedCanBus, SimulatedCanBus],
) -> None:
    a, b = pair
    sent = [_frame(i, bytes([i])) for i in range(1, 4)]
    for msg in sent:
        b.send(msg)
    got = [a.recv(timeout=0.1) for _ in sent]
    assert [(m.arbitration_id, bytes(m.data)) for m in got if m] == [(i, bytes([i])) for i in range(1, 4)]
    assert all(m is not None and m.is_rx and m.timestamp == 42.0 for m in got)
    assert all(m is not s for m, s in zip(got, sent, strict=True))
    assert b.recv(timeout=0.0) is None  # a node does not hear itself


def test_recv_waits_up_to_its_timeout_then_gives_none(pair: tuple[SimulatedCanBus, SimulatedCanBus]) -> None:
    a, _ = pair
    start = time.perf_counter()
    assert a.recv(timeout=0.05) is None
    assert time.perf_counter() - start >= 0.045
    assert a.recv(timeout=0.0) is None


def test_recv_honours_filters(pair: tuple[SimulatedCanBus, SimulatedCanBus]) -> None:
    a, b = pair
    a.set_filters([{"can_id": 0x10, "can_mask": 0x7FF, "extended": False}])
    b.send(_frame(0x11))
    b.send(_frame(0x10))
    msg = a.recv(timeout=0.1)
    assert msg is not None and msg.arbitration_id == 0x10
    assert a.recv(timeout=0.01) is None


def test_a_shut_down_node_refuses_to_receive(pair: tuple[SimulatedCanBus, SimulatedCanBus]) -> None:
    a, _ = pair
    a.shutdown()
    with pytest.raises(can.CanOperationError):
        a.recv(timeout=0.0)


@given(
    st.integers(0, 0x7FF), st.binary(max_size=8), st.booleans(), st.booleans(), st.booleans(), st.booleans()
)
def test_a_received_frame_is_the_sent_frame_in_every_field_but_its_stamp(
    arbitration_id: int, payload: bytes, extended: bool, remote: bool, brs: bool, esi: bool
) -> None:
    a, b = SimulatedCanBus("wire-copy"), SimulatedCanBus("wire-copy", clock=lambda: 7.0)
    try:
        sent = can.Message(
            arbitration_id=arbitration_id, data=payload, is_extended_id=extended, is_remote_frame=remote,
            is_rx=False, bitrate_switch=brs, error_state_indicator=esi, dlc=len(payload),
        )  # fmt: skip
        b.send(sent)
        got = a.recv(timeout=0.1)
        assert got is not None and got is not sent and got.data is not sent.data
        assert got.equals(sent, timestamp_delta=None, check_channel=False, check_direction=False)
        assert (got.timestamp, got.is_rx, got.channel) == (7.0, True, "wire-copy")
    finally:
        a.shutdown()
        b.shutdown()


@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_a_frame_sent_as_its_id_and_bytes_arrives_as_the_same_frame_sent_whole(
    arbitration_id: int, payload: bytes
) -> None:
    """send_data (a simulated drive's reply, built once) delivers what send(data_frame(...)) does, to a
    queue and to a handler, and neither keeps the sender's buffer (the drive reuses it)."""
    handled: list[can.Message] = []
    queue_node = SimulatedCanBus("wire-data")
    handler_node = SimulatedCanBus("wire-data", handler=handled.append)
    sender = SimulatedCanBus("wire-data", clock=lambda: 3.0)
    try:
        buffer = bytearray(payload)
        sender.send_data(arbitration_id, buffer)
        sender.send(data_frame(arbitration_id, bytes(payload)))
        by_data, whole = queue_node.recv(timeout=0.1), queue_node.recv(timeout=0.1)
        assert by_data is not None and whole is not None
        assert by_data.equals(whole) and by_data.is_rx and by_data.timestamp == 3.0
        assert handled[0].equals(handled[1])
        buffer[:] = bytes(len(buffer))  # the sender's next reply, in the same buffer
        assert bytes(by_data.data) == bytes(handled[0].data) == payload
    finally:
        for node in (queue_node, handler_node, sender):
            node.shutdown()
