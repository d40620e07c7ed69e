"""The simulated stimulator's serial line, device side: a raw pty, or a line inside the process.

A pty is the operating system's serial path: the host's driver opens its slave as it opens any
serial port. It serves a rig in another process and the wall clock. On a lockstep rig, whose CAN
wire is already inside the process, the pty's cost is the kernel's: every byte a host writes is
handed on by a kernel worker thread, and a device poll at a motor frame waits for it. On a shared
2-core VM that wait took 0.3-1 ms per stimulation update (a third of an mpc-fes trial's wall time),
varying from run to run. An `InProcessLine` carries the same bytes at once, with the same order of
events; the host's driver opens it through pyserial's URL handlers (``fesexo://NAME``, see
`fesexo.hardware.sim.protocol_fesexo`), the same driver code as for a device path.
"""

from __future__ import annotations

import array
import fcntl
import itertools
import os
import select
import termios
import threading
import time
import tty

import serial

URL_SCHEME = "fesexo"  # pyserial finds its handler as fesexo.hardware.sim.protocol_fesexo
LINE_RESET_S = 0.2  # how often a pty's line settings are restored (see PtyLine.maintain)
LINE_BUFFER_BYTES = 4096  # what an in-process line holds for a host that does not read (a pty's page)
_lines: dict[str, InProcessLine] = {}
_line_numbers = itertools.count(1)

HANDLER_PACKAGE = "fesexo.hardware.sim"
if HANDLER_PACKAGE not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append(HANDLER_PACKAGE)


def open_pty() -> tuple[int, str]:
    """A raw pty pair: (master fd for the device, slave path for the driver)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    tty.setraw(master)
    path = os.ttyname(slave)
    os.close(slave)
    return master, path


class PtyLine:
    """The device on the master side of a raw pty; ``port`` is the slave's path, for the host."""

    def __init__(self) -> None:
        self.master_fd, self.port = open_pty()
        os.set_blocking(self.master_fd, False)  # read only under the device's lock, by whoever serves
        self.closed = False  # the pty has gone (read() found it closed)
        self._arrived = array.array("i", [0])  # FIONREAD's answer
        self._readable = select.poll()
        self._readable.register(self.master_fd, select.POLLIN)
        self._slave_keepalive = os.open(self.port, os.O_RDWR | os.O_NOCTTY)  # keeps it up between hosts
        # A pty keeps the line settings its last client left, and Linux then refuses the next 8E1
        # client's tcsetattr (EINVAL: pyserial cannot open it a second time). The device puts its
        # own raw settings back every LINE_RESET_S; data through a pty does not depend on them.
        self._line_settings = termios.tcgetattr(self._slave_keepalive)
        self._line_reset_at = 0.0

    def write(self, frame: bytes) -> int:
        """To the host, without waiting: the bytes written (fewer when the line is full)."""
        try:
            return os.write(self.master_fd, frame)
        except BlockingIOError:
            return 0

    def read(self) -> bytes:
        """Every byte the host has written so far (b"" if none; sets ``closed`` if the pty has gone).

        poll(0) answers as a read would (it too waits for bytes in flight) and costs a third of a read
        that finds nothing."""
        data = b""
        while self._readable.poll(0):
            try:
                chunk = os.read(self.master_fd, 4096)
            except BlockingIOError:
                break
            except OSError:
                chunk = b""
            if not chunk:
                self.closed = True
                break
            data += chunk
        return data

    def readable(self) -> bool:
        """A read now would return bytes (waiting, as it would, for those in flight)."""
        return bool(self._readable.poll(0))

    def arrived(self) -> bool:
        """Bytes have reached the device already (a read now would not wait for any in flight)."""
        fcntl.ioctl(self.master_fd, termios.FIONREAD, self._arrived)
        return bool(self._arrived[0])

    def wait(self, timeout_s: float) -> None:
        """Until the host writes, or timeout_s."""
        select.select([self.master_fd], [], [], timeout_s)

    def maintain(self) -> None:
        """Housekeeping between reads: the pty's line settings put back (see __init__)."""
        if time.monotonic() - self._line_reset_at > LINE_RESET_S:
            self._line_reset_at = time.monotonic()
            if termios.tcgetattr(self._slave_keepalive) != self._line_settings:
                termios.tcsetattr(self._slave_keepalive, termios.TCSANOW, self._line_settings)

    def close(self) -> None:
        os.close(self._slave_keepalive)
        os.close(self.master_fd)


class InProcessLine:
    """A serial line between a device and a host of the same process: bytes written are there to read
    at once, in order. ``port`` (``fesexo://NAME``) is what the host's driver opens through pyserial."""

    def __init__(self, name: str | None = None) -> None:
        self.name = name or f"line-{os.getpid()}-{next(_line_numbers)}"
        self.port = f"{URL_SCHEME}://{self.name}"
        self.closed = False
        self.to_device = bytearray()
        self.to_host = bytearray()
        self.changed = threading.Condition()  # notified on every write either way, and on close
        _lines[self.name] = self

    # --- the device's side

    def write(self, frame: bytes) -> int:
        """To the host: the bytes written (fewer once LINE_BUFFER_BYTES wait unread, as on a pty)."""
        with self.changed:
            room = max(LINE_BUFFER_BYTES - len(self.to_host), 0)
            self.to_host += frame[:room]
            self.changed.notify_all()
        return min(room, len(frame))

    def read(self) -> bytes:
        """Every byte the host has written so far (b"" if none)."""
        if not self.to_device:  # the usual case at a motor frame, without the lock
            return b""
        with self.changed:
            data = bytes(self.to_device)
            self.to_device.clear()
        return data

    def readable(self) -> bool:
        return bool(self.to_device)

    arrived = readable  # inside a process a byte written has arrived: nothing is in flight

    def wait(self, timeout_s: float) -> None:
        with self.changed:
            if not self.to_device and not self.closed:
                self.changed.wait(timeout_s)

    def maintain(self) -> None:
        """Nothing to keep up."""

    def close(self) -> None:
        with self.changed:
            self.closed = True
            self.changed.notify_all()
        _lines.pop(self.name, None)


SerialLine = PtyLine | InProcessLine  # a simulated device's end of its serial line


def find_line(name: str) -> InProcessLine | None:
    """The open in-process line of that name, if there is one."""
    line = _lines.get(name)
    return None if line is None or line.closed else line
