"""A trace of the wire: every CAN frame on the drive's bus and every stimulator byte, in a BLF or ASC
log python-can writes (readable by the usual CAN tools: CANalyzer, asammdf, python-can's readers).

CAN frames are heard by a bus of the trace's own on the drive's channel (python-can's Notifier
thread); stimulator bytes are handed over by the serial driver as they cross the line, as CAN FD
frames on channel 2 (id 0x7F0 host to device, 0x7F1 device to host, up to 64 bytes each). The
control loop's thread never formats or writes anything: it only puts the bytes it already has on a
queue, and the trace's thread writes them.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from types import TracebackType

import can

from fesexo.errors import ConfigError, DeviceError
from fesexo.hardware.exo_can import open_bus

TRACE_FORMATS = ("blf", "asc")
STIMULATOR_CHANNEL = 2  # the drive's frames are channel 1 in the log
HOST_TO_DEVICE_ID, DEVICE_TO_HOST_ID = 0x7F0, 0x7F1
CAN_FD_MAX_BYTES = 64
_STOP = object()


class WireTrace:
    """Context manager: records the drive's CAN channel and the stimulator's bytes into ``path``."""

    def __init__(self, path: Path, can_interface: str, can_channel: str, stamp: Callable[[], float]) -> None:
        """stamp: the time base the stimulator's bytes are stamped on (the CAN bus's: a lockstep
        rig's simulated time, else the wall clock)."""
        if path.suffix.lstrip(".") not in TRACE_FORMATS:
            raise ConfigError(
                f"a wire trace is written as {' or '.join(TRACE_FORMATS)}, not {path.suffix!r}",
                hint="name the trace file .blf or .asc",
            )
        self.path = path
        self.stamp = stamp
        self.frames = 0
        self._queue: queue.SimpleQueue[object] = queue.SimpleQueue()
        try:
            self._writer = can.Logger(str(path))
            self._bus = open_bus(can_interface, can_channel, receive_own_messages=False)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DeviceError(
                f"cannot trace CAN {can_interface}:{can_channel} into {path}: {exc}",
                hint="check that the folder is writable and the CAN channel is up",
            ) from exc
        self._notifier = can.Notifier(self._bus, [self._queue.put], timeout=0.05)
        self._thread = threading.Thread(target=self._write, name="fesexo-wire-trace", daemon=True)
        self._thread.start()

    def stimulator_bytes(self, data: bytes, to_device: bool) -> None:
        """The serial driver's tap: bytes as they crossed the line (called on the loop's thread)."""
        self._queue.put((self.stamp(), data, to_device))

    def _write(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            if isinstance(item, can.Message):
                item.channel = 1
                self._writer.on_message_received(item)
            else:
                assert isinstance(item, tuple)
                stamp, data, to_device = item
                for i in range(0, len(data), CAN_FD_MAX_BYTES):
                    self._writer.on_message_received(
                        can.Message(
                            timestamp=stamp,
                            arbitration_id=HOST_TO_DEVICE_ID if to_device else DEVICE_TO_HOST_ID,
                            is_extended_id=False,
                            is_fd=True,
                            channel=STIMULATOR_CHANNEL,
                            data=data[i : i + CAN_FD_MAX_BYTES],
                        )
                    )
            self.frames += 1

    def close(self) -> None:
        """Stop listening, write what is queued, close the file."""
        self._notifier.stop()
        while (late := self._bus.recv(0.0)) is not None:  # what arrived as the notifier stopped
            self._queue.put(late)
        self._bus.shutdown()
        self._queue.put(_STOP)
        self._thread.join(timeout=10.0)
        self._writer.stop()

    def __enter__(self) -> WireTrace:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def trace_path(session_path: Path, started_s: float | None = None, fmt: str = "blf") -> Path:
    """Where a run's trace goes: beside the session file, named for the subject and the start."""
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(time.time() if started_s is None else started_s))
    return session_path.with_name(f"{session_path.stem}-wire-{stamp}.{fmt}")
