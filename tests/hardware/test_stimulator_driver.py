"""Stimulator driver logic against scripted lines and clocks: replies kept, matched and waited for."""

from __future__ import annotations

import time

import pytest

from fesexo.errors import DeviceError
from fesexo.hardware import sciencemode2 as sm
from fesexo.hardware.stimulator import OwedReplies, RehaStim2, StimulationFault


class _ScriptedPort:
    """A serial port on which the device has already sent ``data``; what the host writes is kept."""

    def __init__(self, data: bytes) -> None:
        self._incoming = bytearray(data)
        self.written = bytearray()

    @property
    def in_waiting(self) -> int:
        return len(self._incoming)

    def read(self, n: int) -> bytes:
        out = bytes(self._incoming[:n])
        del self._incoming[:n]
        return out

    def write(self, data: bytes) -> int:
        self.written += data
        return len(data)

    def fileno(self) -> int:
        raise AssertionError("the driver waited although bytes were waiting")

    def close(self) -> None:
        pass


def _frames(*messages: sm.Message) -> bytes:
    return b"".join(sm.encode(i, m) for i, m in enumerate(messages))


def test_replies_read_in_one_chunk_are_each_handled_and_an_error_among_them_is_not_lost() -> None:
    ok = sm.AckResult.OK
    port = _ScriptedPort(
        _frames(
            sm.Init(version=1),
            sm.Ack(sm.Command.INIT_CHANNEL_LIST_MODE_ACK, ok),
            sm.Ack(sm.Command.START_CHANNEL_LIST_MODE_ACK, ok),
            sm.StimulationError(sm.StimulationErrorCode.ELECTRODE),
        )
    )
    driver = RehaStim2("scripted", 460800, ack_timeout_s=0.05, serial_port=port)  # type: ignore[arg-type]
    driver.open()  # reads all four frames at once, handles the Init
    driver.configure({"biceps": 1, "triceps": 2}, {"biceps": 0.03, "triceps": 0.03}, 40.0)
    driver.set_pulse_widths({"biceps": 100e-6, "triceps": 0.0})
    with pytest.raises(StimulationFault, match="electrode"):
        driver.keep_alive()  # the update's ack, then the error report that came with it
    assert not driver.running


def test_a_lockstep_driver_waits_only_for_replies_asked_before_the_rig_moved_on() -> None:
    rig_time_s = [0.0]
    arrived: list[str] = []

    def receive(timeout_s: float) -> str | None:
        if arrived:
            return arrived.pop(0)
        time.sleep(timeout_s)
        return None

    owed: OwedReplies[str] = OwedReplies(
        0.05,
        receive,
        lambda reply, key: reply == key,
        lambda reply, what: None,
        lambda what: DeviceError(f"{what} never answered"),
        clock=lambda: rig_time_s[0],
    )
    owed.expect("update 1", "update 1")
    assert owed.settle(block=True, only_earlier=True) is None  # asked at this rig time: not waited for
    assert owed  # ... and still owed
    rig_time_s[0] = 0.001  # one step later a lockstep device has answered, or never will
    with pytest.raises(DeviceError, match="update 1 never answered"):
        owed.settle(block=True, only_earlier=True)
    owed.expect("update 2", "update 2")
    rig_time_s[0] = 0.002
    arrived.append("update 2")
    assert owed.settle(block=True, only_earlier=True) == "update 2"
    assert not owed
