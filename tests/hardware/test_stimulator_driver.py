"""The RehaStim 2 driver against a scripted serial line: what arrives together is each handled."""

from __future__ import annotations

import pytest

from fesexo.hardware import sciencemode2 as sm
from fesexo.hardware.stimulator import RehaStim2, StimulationFault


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
