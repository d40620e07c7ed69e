"""The host's end of an in-process serial line (`fesexo.hardware.sim.serial_line.InProcessLine`), as
pyserial's handler of ``fesexo://NAME`` URLs (pyserial looks a URL's scheme up as a module named
``protocol_<scheme>`` in its handler packages, as for its own ``loop://`` and ``socket://``).

``serial.serial_for_url("fesexo://NAME", ...)`` gives a port that reads, writes and waits like a
pyserial ``Serial`` without a file descriptor; the line settings are accepted and have no effect.
"""

from __future__ import annotations

import time
from urllib.parse import urlsplit

from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from fesexo.hardware.sim.serial_line import URL_SCHEME, InProcessLine, find_line


class Serial(SerialBase):  # type: ignore[misc]  # pyserial has no type hints
    """A pyserial port on an in-process line."""

    is_open: bool
    _port: str | None
    _timeout: float | None
    _line: InProcessLine | None = None

    def open(self) -> None:
        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        parts = urlsplit(self._port)
        line = find_line(parts.netloc) if parts.scheme == URL_SCHEME else None
        if line is None:
            raise SerialException(f"no simulated serial line {self._port!r} is open in this process")
        self._line = line
        self.is_open = True
        self.reset_input_buffer()  # as a serial port's open flushes what waited for no one

    def close(self) -> None:
        self.is_open = False
        self._line = None
        super().close()

    def _reconfigure_port(self) -> None:
        """Baud rate, parity and the rest: nothing to set on an in-process line."""

    def _open_line(self) -> InProcessLine:
        line = self._line
        if not self.is_open or line is None:
            raise PortNotOpenError()
        if line.closed:
            raise SerialException(f"the simulated serial line {self._port!r} has closed")
        return line

    @property
    def in_waiting(self) -> int:
        return len(self._open_line().to_host)

    def read(self, size: int = 1) -> bytes:
        """Up to size bytes; with a timeout (s) waits that long for them, with timeout 0 none, with
        None until they have come."""
        line = self._open_line()
        timeout = self._timeout
        deadline = None if timeout is None else time.monotonic() + timeout
        with line.changed:
            while len(line.to_host) < size and not line.closed:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0.0:
                    break
                line.changed.wait(left)
            data = bytes(line.to_host[:size])
            del line.to_host[:size]
        return data

    def write(self, data: bytes) -> int:
        line = self._open_line()
        with line.changed:
            line.to_device += data
            line.changed.notify_all()
        return len(data)

    def reset_input_buffer(self) -> None:
        line = self._open_line()
        with line.changed:
            line.to_host.clear()

    def reset_output_buffer(self) -> None:
        """Nothing waits to be sent: a write arrives at once."""
        self._open_line()

    @property
    def out_waiting(self) -> int:
        return 0

    def _update_rts_state(self) -> None:
        """No modem lines."""

    def _update_dtr_state(self) -> None:
        """No modem lines."""

    def _update_break_state(self) -> None:
        """No break condition."""
