"""The simulated rig's CAN wire: python-can's virtual bus, made cheap enough for a 1 kHz exchange.

`SimulatedCanBus` is a `can.interfaces.virtual.VirtualBus` on the rig's channel (any other
virtual bus on that channel still hears and is heard), with two changes that matter at one
command-and-reply per millisecond: a frame is copied by building a new `can.Message` instead of
`copy.deepcopy` (a fifth of the cost), and frames wait in a lock-free `queue.SimpleQueue`. A node
given a ``handler`` (the simulated drive) handles each frame inside the sender's ``send``, so no
thread hand-off sits between command and reply (and, as it keeps nothing, without a copy).
Frames are timestamped on the rig's clock (simulated time in lockstep), as a real interface
stamps them on its own.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable

import can
from can.bus import LOG
from can.interfaces.virtual import VirtualBus, channels_lock

INTERFACE = "fesexo-sim"  # the python-can interface name (entry point group can.interface)
_CLOCKS: dict[str, Callable[[], float]] = {}  # channel -> the clock of the simulated rig on it


def register_channel(channel: str, clock: Callable[[], float]) -> None:
    """A simulated rig's channel and clock, so a bus opened by name (`can.Bus(interface="fesexo-sim",
    channel=...)`) stamps its frames on the rig's clock."""
    _CLOCKS[channel] = clock


def unregister_channel(channel: str) -> None:
    _CLOCKS.pop(channel, None)


class SimulatedCanBus(VirtualBus):
    """One node on the simulated rig's CAN channel; also python-can's ``fesexo-sim`` interface, so the
    drivers open the simulated wire as they open any other (``can.Bus(interface=..., channel=...)``)."""

    def __init__(
        self,
        channel: str,
        handler: Callable[[can.Message], None] | None = None,
        clock: Callable[[], float] | None = None,
        **_config: object,  # what can.Bus passes for any interface (bitrate, ...): the wire ignores it
    ) -> None:
        super().__init__(channel=channel, receive_own_messages=False)
        self.clock = clock or _CLOCKS.get(channel, time.time)
        inbox: queue.SimpleQueue[can.Message] | _SynchronousInbox = (
            queue.SimpleQueue() if handler is None else _SynchronousInbox(handler)
        )
        with channels_lock:
            self.channel[self.channel.index(self.queue)] = inbox  # type: ignore[call-overload]
        self.queue = inbox  # type: ignore[assignment]

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """python-can's recv without its per-frame detours when no filters are set (a host reads
        one reply a millisecond): the next frame, or None after timeout seconds."""
        if self.filters:
            return super().recv(timeout)
        self._check_if_open()
        try:
            msg = self.queue.get(timeout=timeout)
        except queue.Empty:
            return None
        LOG.log(self.RECV_LOGGING_LEVEL, "Received: %s", msg)
        return msg

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """To every other node on the channel: a handler reads the frame itself before send returns,
        a queue gets its own copy (timestamped now, marked received)."""
        self._check_if_open()
        self._to_others(msg, 0, b"", timeout)

    def send_data(self, arbitration_id: int, data: bytes | bytearray) -> None:
        """``send(data_frame(arbitration_id, data))`` for a frame this node builds itself (a simulated
        drive's reply, one a millisecond): a queue gets it built once, stamped and marked received,
        instead of built and then copied."""
        self._check_if_open()
        self._to_others(None, arbitration_id, data, None)

    def _to_others(
        self, msg: can.Message | None, arbitration_id: int, data: bytes | bytearray, timeout: float | None
    ) -> None:
        """The frame ``msg``, or (if None) the standard-id data frame ``arbitration_id``/``data``, to
        every node on the channel but this one."""
        timestamp = self.clock()
        for inbox in self.channel:
            if inbox is self.queue:
                continue
            if isinstance(inbox, _SynchronousInbox):
                inbox.handle(msg if msg is not None else data_frame(arbitration_id, bytes(data)))
            elif msg is not None:
                inbox.put(_received_copy(msg, timestamp, self.channel_id), block=True, timeout=timeout)
            else:
                inbox.put(_received_frame(timestamp, arbitration_id, data, self.channel_id))


def data_frame(arbitration_id: int, data: bytes) -> can.Message:
    """A standard-id data frame (positional arguments: 0.5 µs against 0.9 with keywords)."""
    return can.Message(0.0, arbitration_id, False, False, False, None, None, data)


def _received_copy(msg: can.Message, timestamp: float, channel: can.typechecking.Channel) -> can.Message:
    """The frame as a receiving node gets it: its own copy, stamped and marked received (positional
    arguments and one copy of the data: 1.1 µs against 3.0 with keywords and a second copy)."""
    return can.Message(
        timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame,
        channel, msg.dlc, bytearray(msg.data), msg.is_fd, True, msg.bitrate_switch,
        msg.error_state_indicator,
    )  # fmt: skip


def _received_frame(
    timestamp: float, arbitration_id: int, data: bytes | bytearray, channel: can.typechecking.Channel
) -> can.Message:
    """A standard-id data frame as a receiving node gets it (what _received_copy makes of a
    data_frame), built once."""
    return can.Message(timestamp, arbitration_id, False, False, False, channel, None, bytearray(data),
                       False, True)  # fmt: skip


class _SynchronousInbox:
    """Stands in for a node's receive queue: handles each frame as it is put. The handler reads
    the frame while the sender waits and keeps nothing of it, so it is given the sender's frame."""

    def __init__(self, handler: Callable[[can.Message], None]) -> None:
        self.handle = handler

    def put(self, msg: can.Message, block: bool = True, timeout: float | None = None) -> None:
        """What another python-can VirtualBus on the channel calls (it has already copied msg)."""
        self.handle(msg)
