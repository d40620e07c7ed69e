"""Simulated stimulators on serial lines, stimulating the simulated body: RehaStim 2 and UECU.

The driver opens the line's port like any serial port (a pty's slave path, or on a lockstep rig an
in-process line's URL: fesexo.hardware.sim.serial_line). The device sends Init every 500 ms
until acknowledged, runs channel-list mode, enforces the real device's limits (pw 0 or
20–500 µs, a pulse width of 1–19 µs delivered as 20 µs as ScienceMode2's protocol description
says; current 0–126 mA in 2 mA steps), acknowledges every command, reports stimulation errors,
and stops stimulating when no valid packet has arrived for 1200 ms. The UECU sets up
channels with amplitude and pulse-width limits, runs one schedule of stimulus events, refuses
changes beyond the channel limits, and halts on command.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fesexo.devices import STIMULATOR_MODELS
from fesexo.errors import ProtocolError
from fesexo.hardware import sciencemode2 as sm
from fesexo.hardware import uecu
from fesexo.hardware.sim.serial_line import PtyLine, SerialLine

WATCHDOG_S = 1.2
INIT_PERIOD_S = 0.5
# Wall time a host may stay silent before the device greets the next one with Init again (assumed:
# the description has the watchdog stop stimulation, and a device that never greeted again would need
# a power cycle between two host processes; on the wall clock only, a lockstep host is never gone).
HOST_GONE_S = 2.0
SERVE_PERIOD_S = 0.005  # the device thread's housekeeping period
LOCKSTEP_IDLE_S = 0.1  # ... and its idle period while a lockstep rig's frames serve the device
REHASTIM2 = STIMULATOR_MODELS["rehastim2"]
QUIET_MARGIN_S = 1e-3  # see SimulatedRehaStim2.quiet_until_s
NO_LEVELS = (0.0, 0.0, -1.0, 0.0, 0.0, -1.0)  # StimulationOutputs.levels with nothing set


class StimulationOutputs:
    """What the stimulator currently delivers on each electrode, read by the body each period, and
    the commands it has received but not yet executed (a device's command latency)."""

    def __init__(self, channel_of: dict[str, int]) -> None:
        self.channel_of = dict(channel_of)
        self._biceps, self._triceps = channel_of["biceps"], channel_of["triceps"]
        self._pw_s: dict[int, float] = {}  # every channel's pulse width
        self._pending: deque[tuple[float, Callable[[float], None]]] = deque()  # (execute at, change)
        # executed settings waiting for the pulse they take effect at: (pulse time, channel, pw, current)
        self._at_pulse: list[tuple[float, int, float, float]] = []
        # what the biceps' and triceps' electrodes get, read by the body (muscle_outputs, and the
        # simulated drive's compiled frame, fesexo.hardware.sim.drive_frame): per muscle its pulse
        # width, its current and the time its single pulse ends (inf: a train)
        self.levels = np.array(NO_LEVELS)

    def later(self, at_s: float, change: Callable[[float], None]) -> None:
        """Execute ``change(at_s)`` once the clock reaches ``at_s`` (commands execute in order)."""
        if self._pending and at_s < self._pending[-1][0]:
            at_s = self._pending[-1][0]  # one command queue: a later command never overtakes
        self._pending.append((at_s, change))

    def execute_due(self, now_s: float) -> None:
        """Execute the received commands whose time has come, then the settings whose pulse has."""
        pending = self._pending
        while pending and pending[0][0] <= now_s:
            at_s, change = pending.popleft()
            change(at_s)
        while self._at_pulse and self._at_pulse[0][0] <= now_s:
            _, channel, pw_s, current_a = self._at_pulse.pop(0)
            self.set(channel, pw_s, current_a)

    def set_at_pulse(self, pulse_s: float, channel: int, pw_s: float, current_a: float) -> None:
        """A setting that takes effect at the pulse at ``pulse_s`` (the device's next one)."""
        self._at_pulse.append((pulse_s, channel, pw_s, current_a))

    def pending_until_s(self) -> float:
        """When the last command received executes (−inf: none waits)."""
        return self._pending[-1][0] if self._pending else -math.inf

    def settle(self) -> None:
        """Execute every received command now, and apply what waits for a pulse (before a rest,
        whose time jump covers them)."""
        while self._pending:
            at_s, change = self._pending.popleft()
            change(at_s)
        self.execute_due(math.inf)

    def set(self, channel: int, pw_s: float, current_a: float, until_s: float = float("inf")) -> None:
        self._pw_s[channel] = pw_s
        if channel == self._biceps:
            self.levels[0:3] = pw_s, current_a, until_s
        elif channel == self._triceps:
            self.levels[3:6] = pw_s, current_a, until_s

    def stop_all(self) -> None:
        self._at_pulse.clear()  # stopping: what waited for a pulse never gets one
        self._pw_s.clear()
        self.levels[:] = NO_LEVELS

    def halt(self) -> None:
        """The device stops by itself (a fault, its watchdog): at once, and what it had received but not
        executed is dropped."""
        self._pending.clear()
        self.stop_all()

    def pulse_width_s(self, channel: int) -> float:
        return self._pw_s.get(channel, 0.0)

    def delivering(self) -> bool:
        return any(pw > 0 for pw in self._pw_s.values())

    def levels_at(self, now_s: float) -> np.ndarray:
        """``levels`` once the commands due by this time have executed."""
        if self._pending or self._at_pulse:
            self.execute_due(now_s)
        return self.levels

    def muscle_outputs(self, now_s: float) -> tuple[tuple[float, float], tuple[float, float]]:
        """((pw_s, current_a) of the biceps, (pw_s, current_a) of the triceps) at this time: none once
        a single pulse has ended (as the compiled frame reads ``levels``)."""
        pw_bi, current_bi, until_bi, pw_tri, current_tri, until_tri = self.levels_at(now_s).tolist()
        return (
            (0.0, 0.0) if until_bi < now_s else (pw_bi, current_bi),
            (0.0, 0.0) if until_tri < now_s else (pw_tri, current_tri),
        )


@dataclass
class StimulatorFaults:
    """Fault-injection hook of the simulated stimulator (tests and fault drills only)."""

    silent: bool = False  # stop answering altogether
    drop_acks: int = 0
    garble_next: int = 0  # corrupt the CRC of this many outgoing frames


class SerialDevice:
    """A simulated serial device on its end of a line (a pty by default; see serial_line), served by its
    own thread while the host waits for it, and by the rig at each motor frame while the host commands
    the rig. ``port`` is what the host's driver opens."""

    name = "device"

    def __init__(
        self,
        outputs: StimulationOutputs,
        clock: Callable[[], float],
        lock: threading.Lock,
        line: SerialLine | None = None,
    ) -> None:
        self.outputs = outputs
        self.clock = clock
        self.lock = lock
        self.faults = StimulatorFaults()
        self.line = line if line is not None else PtyLine()
        self.port = self.line.port
        self.frames_rejected = 0
        self.frames_overrun = 0
        self.received: list[object] | None = None  # a wire tap: set to a list to keep every host message
        self._stepped_at = -1e9  # wall time of the rig's last serve_step
        self._quiet_until_s = -math.inf  # see quiet_until_s
        self.lockstep = False  # set by a lockstep rig
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name=f"sim-{self.name}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.ident is not None:  # started
            self._thread.join(timeout=2.0)
        self.line.close()

    def write(self, frame: bytes) -> None:
        """To the host; a host that has stopped reading loses what its line cannot hold (an overrun)."""
        if self.line.write(frame) < len(frame):
            self.frames_overrun += 1

    def host_kept_alive(self) -> None:
        """The host sent valid keep-alive traffic up to now (used when simulated time jumps)."""

    def poll(self) -> None:
        """Housekeeping on the device clock (called often, under the lock)."""

    def quiet_until_s(self) -> float:
        """The device clock's time up to which ``poll`` has nothing to do while the host sends nothing,
        from the device's state now (a lockstep rig's frames skip it until then; −inf: poll at every
        frame). A device whose poll does something must say when it can next."""
        return -math.inf

    def on_bytes(self, data: bytes) -> None:
        """Bytes from the host (called under the lock)."""
        raise NotImplementedError

    def serve(self) -> bool:
        """Housekeeping, then every byte the host has written so far (caller holds the lock); False
        once the port is closed.

        The device's thread calls this when bytes arrive and every few milliseconds; the rig calls it
        at each motor frame. The line's read has every byte the host wrote before (a pty's waits for
        those still in the kernel's hands), so an update the host wrote before its motor command acts
        from that command's period on, every run alike."""
        self.poll()
        data = self.line.read()
        if data:
            self.on_bytes(data)
        self._quiet_until_s = self.quiet_until_s()
        return not self.line.closed

    def serve_step(self) -> None:
        """The rig's call at each motor frame (caller holds the lock): serve, and note the time.

        In lockstep a frame with nothing to read and nothing for ``poll`` to do (quiet_until_s) is
        skipped: most frames. On the wall clock only what has already reached the device is read:
        a read when nothing has would wait for the kernel to pass on bytes still in flight, inside
        the host's 1 kHz period (misses gathered at FES updates); they are served at a later frame
        instead."""
        self._stepped_at = time.monotonic()
        if self.lockstep:
            if self.line.readable() or self.clock() > self._quiet_until_s:
                self.serve()
            return
        if not self.line.arrived():
            self.poll()
            return
        self.serve()

    def connected(self) -> bool:
        """A host is talking to the device (it needs no housekeeping on the wall clock to be found)."""
        return True

    def _serve(self) -> None:
        while not self._stop.is_set():
            if self.lockstep and self.connected() and time.monotonic() - self._stepped_at < SERVE_PERIOD_S:
                # A lockstep host is stepping the rig, whose frames serve the device: stay out of its
                # way. Each wake-up of this thread slows the host's loop for a while (GIL and futex
                # hand-offs on its system calls): waking every 5 ms made lockstep 20 % slower. The
                # frames stop when the host waits for a reply, and the thread answers within
                # LOCKSTEP_IDLE_S, well inside a lockstep rig's 0.5 s reply timeout. On the wall clock
                # the host sleeps most of each period, and a waiting host needs its answer within the
                # protocol's ack timeout (0.1 s): the thread keeps its 5 ms round there.
                self._stop.wait(LOCKSTEP_IDLE_S)
                continue
            self.line.wait(SERVE_PERIOD_S)
            with self.lock:
                if not self.serve():
                    return
            self.line.maintain()


class SimulatedRehaStim2(SerialDevice):
    """The far side of the serial line: a RehaStim 2 in ScienceMode 2."""

    name = "rehastim2"

    def __init__(
        self,
        outputs: StimulationOutputs,
        clock: Callable[[], float],
        lock: threading.Lock,
        pulse_period_s: float = 0.025,
        command_latency: Callable[[], float] | None = None,
        line: SerialLine | None = None,
    ) -> None:
        super().__init__(outputs, clock, lock, line)
        self.pulse_period_s = pulse_period_s
        # from a stimulation command's arrival to its execution (None: at once, the ideal device)
        self.command_latency = command_latency
        self.initialised = False
        self.active_channels: tuple[int, ...] = ()
        self.mode_ready = False
        self.train_period_s = pulse_period_s  # the channel list's main interval (InitChannelListMode)
        self.train_start_s: float | None = None  # when the running pulse train's first pulse was
        self.last_valid_s = clock()
        self.watchdog_expired = 0
        self._packet = 0
        self._last_init_s = -1e9
        self._last_host_wall_s = time.monotonic()
        self._reader = sm.FrameReader()

    def host_kept_alive(self) -> None:
        self.last_valid_s = self.clock()
        self._last_host_wall_s = time.monotonic()
        self._quiet_until_s = self.quiet_until_s()

    def quiet_until_s(self) -> float:
        """Initialised, its only housekeeping in lockstep is the watchdog, which cannot expire before
        WATCHDOG_S after the last valid frame (polled from QUIET_MARGIN_S before: the margin keeps
        the skip exact despite rounding); not yet, Init repeats in wall time."""
        return self.last_valid_s + WATCHDOG_S - QUIET_MARGIN_S if self.initialised else -math.inf

    def connected(self) -> bool:
        return self.initialised  # until then, Init goes out every 500 ms of wall time

    def _send(self, msg: sm.Message) -> None:
        frame = bytearray(sm.encode(self._packet, msg))
        self._packet = (self._packet + 1) & 0xFF
        if self.faults.garble_next > 0:
            self.faults.garble_next -= 1
            frame[2] ^= 0x01
        self.write(bytes(frame))

    def _ack(self, command: sm.Command, result: sm.AckResult) -> None:
        if self.faults.drop_acks > 0:
            self.faults.drop_acks -= 1
            return
        self._send(sm.Ack(command, result))

    def report_error(self, code: sm.StimulationErrorCode) -> None:
        """The device detected a fault (electrode off, emergency switch, module): stop and report."""
        with self.lock:
            self.outputs.halt()
            self.mode_ready = False
            self._send(sm.StimulationError(code))

    @staticmethod
    def _valid_pulse(pw_us: int, current_ma: int) -> bool:
        pw_ok = 0 <= pw_us <= round(REHASTIM2.pulse_width_max_s * 1e6)
        current_ok = 0 <= current_ma <= round(REHASTIM2.current_max_a * 1e3) and current_ma % 2 == 0
        return pw_ok and current_ok

    @staticmethod
    def delivered_pw_s(pw_us: int) -> float:
        """What the device delivers for a valid pulse width: 1–19 µs become 20 µs (ScienceMode2
        description v1.24, StartChannelListMode: "if (pw < 20) then pw = 20")."""
        return max(pw_us * 1e-6, REHASTIM2.pulse_width_min_s) if pw_us > 0 else 0.0

    def _handle(self, msg: sm.Message) -> None:
        now = self.clock()
        if isinstance(msg, sm.Ack) and msg.command == sm.Command.INIT_ACK:
            self.initialised = True
        elif isinstance(msg, sm.Watchdog):
            pass
        elif not self.initialised:
            return  # the real device ignores commands before the handshake
        elif isinstance(msg, sm.InitChannelListMode):
            ok = msg.mode in (0, 1, 2) and msg.active_mask != 0 and msg.main_interval_ms >= 1.0
            self.active_channels = tuple(ch + 1 for ch in range(8) if msg.active_mask >> ch & 1)
            self.mode_ready = ok
            if ok:  # a new channel list: its train starts with its first StartChannelListMode
                self.train_period_s, self.train_start_s = msg.main_interval_ms * 1e-3, None
            self._ack(
                sm.Command.INIT_CHANNEL_LIST_MODE_ACK, sm.AckResult.OK if ok else sm.AckResult.PARAMETER_ERROR
            )
        elif isinstance(msg, sm.StartChannelListMode):
            if not self.mode_ready:
                self._ack(sm.Command.START_CHANNEL_LIST_MODE_ACK, sm.AckResult.WRONG_MODE)
            elif len(msg.pulses) != len(self.active_channels) or not all(
                self._valid_pulse(p.pulse_width_us, p.current_ma) for p in msg.pulses
            ):
                self._ack(sm.Command.START_CHANNEL_LIST_MODE_ACK, sm.AckResult.PARAMETER_ERROR)
            else:
                settings = [
                    (ch, self.delivered_pw_s(p.pulse_width_us), p.current_ma * 1e-3)
                    for ch, p in zip(self.active_channels, msg.pulses, strict=True)
                ]

                def start(at_s: float) -> None:
                    # the first StartChannelListMode starts the train (its first pulse now); each later
                    # one updates it, and the device applies an update at its next pulse
                    pulse_s = self._next_pulse_s(at_s)
                    for ch, pw_s, current_a in settings:
                        if pulse_s <= at_s:
                            self.outputs.set(ch, pw_s, current_a)
                        else:
                            self.outputs.set_at_pulse(pulse_s, ch, pw_s, current_a)

                self._execute(now, start)
                self._ack(sm.Command.START_CHANNEL_LIST_MODE_ACK, sm.AckResult.OK)
        elif isinstance(msg, sm.StopChannelListMode):
            self._execute(now, self._stop_train)
            self.mode_ready = False
            self._ack(sm.Command.STOP_CHANNEL_LIST_MODE_ACK, sm.AckResult.OK)
        elif isinstance(msg, sm.SinglePulse):
            if not 1 <= msg.channel <= 8 or not self._valid_pulse(msg.pulse_width_us, msg.current_ma):
                self._ack(sm.Command.SINGLE_PULSE_ACK, sm.AckResult.PARAMETER_ERROR)
            else:
                channel, pw_s, current_a = (
                    msg.channel,
                    self.delivered_pw_s(msg.pulse_width_us),
                    msg.current_ma * 1e-3,
                )

                def pulse(at_s: float) -> None:
                    self.outputs.set(channel, pw_s, current_a, until_s=at_s + self.pulse_period_s)

                self._execute(now, pulse)
                self._ack(sm.Command.SINGLE_PULSE_ACK, sm.AckResult.OK)

    def _next_pulse_s(self, at_s: float) -> float:
        """The pulse a setting executed at ``at_s`` takes effect at: the running train's next pulse,
        or at once if no train runs (it starts now)."""
        t0, period = self.train_start_s, self.train_period_s
        if t0 is None:
            self.train_start_s = at_s
            return at_s
        k = math.ceil((at_s - t0) / period - 1e-9)
        return t0 + k * period

    def _stop_train(self, _at_s: float) -> None:
        self.outputs.stop_all()
        self.train_start_s = None

    def _execute(self, now_s: float, change: Callable[[float], None]) -> None:
        """A stimulation command, executed after the device's command latency (at once without)."""
        if self.command_latency is None:
            change(now_s)
        else:
            self.outputs.later(now_s + self.command_latency(), change)

    def poll(self) -> None:
        """Housekeeping on the device clock: Init until acknowledged, the 1200 ms watchdog."""
        if not self.initialised:
            wall = time.monotonic()  # Init repeats in wall time: lockstep time stands still until steps
            if wall - self._last_init_s >= INIT_PERIOD_S and not self.faults.silent:
                self._last_init_s = wall
                self._send(sm.Init(version=1))
        if self.clock() - self.last_valid_s > WATCHDOG_S and (self.outputs.delivering() or self.mode_ready):
            self.outputs.halt()
            self.mode_ready = False
            self.watchdog_expired += 1
        if self.initialised and not self.lockstep and time.monotonic() - self._last_host_wall_s > HOST_GONE_S:
            self.initialised = False  # the host has gone: wait for the next one

    def on_bytes(self, data: bytes) -> None:
        for frame in self._reader.feed(data):
            try:
                _, msg = sm.decode(frame)
            except ProtocolError:
                self.frames_rejected += 1
                continue
            if self.faults.silent:
                continue  # a hung device: it hears nothing, and only its own watchdog stops stimulation
            self.last_valid_s = self.clock()
            self._last_host_wall_s = time.monotonic()
            if self.received is not None:
                self.received.append(msg)
            self._handle(msg)


UECU = STIMULATOR_MODELS["uecu"]
UECU_OK, UECU_REFUSED, UECU_UNKNOWN = 0, 1, 2


class SimulatedUECU(SerialDevice):
    """The far side of the serial line: a Case Western UECU running one schedule of events."""

    name = "uecu"

    def __init__(
        self,
        outputs: StimulationOutputs,
        clock: Callable[[], float],
        lock: threading.Lock,
        line: SerialLine | None = None,
    ) -> None:
        super().__init__(outputs, clock, lock, line)
        self._buf = bytearray()
        self.channel_limits: dict[int, tuple[int, int]] = {}  # wire channel -> (amp mA, pw µs)
        self.schedules: dict[int, int] = {}  # id -> period ms
        self.events: dict[int, list[int]] = {}  # id -> [schedule, channel, pw µs, amp mA]
        self._pulse_started: dict[int, float] = {}
        self.running = False

    def quiet_until_s(self) -> float:
        """It keeps no time of its own: it only answers the host."""
        return math.inf

    def _reply(self, kind: uecu.MessageType, *data: int) -> None:
        if not self.faults.silent:
            frame = bytearray(uecu.encode_reply(uecu.Reply(kind, bytes(data))))
            if self.faults.garble_next > 0:
                self.faults.garble_next -= 1
                frame[-1] ^= 0xFF
            self.write(bytes(frame))

    def _deliver(self, event: list[int]) -> None:
        schedule, channel, pw_us, amp_ma = event
        period_s = self.schedules.get(schedule, 25) * 1e-3
        now = self.clock()
        if pw_us > 0:
            self._pulse_started[channel] = now
            self.outputs.set(channel + 1, pw_us * 1e-6, amp_ma * 1e-3)
        elif now - self._pulse_started.get(channel, -1e9) < period_s:
            # a change is latched at the schedule's next tick: the pulse already started is delivered
            self.outputs.set(channel + 1, self.outputs.pulse_width_s(channel + 1), amp_ma * 1e-3,
                             until_s=self._pulse_started[channel] + period_s)  # fmt: skip
        else:
            self.outputs.set(channel + 1, 0.0, 0.0)

    def _handle(self, msg: uecu.HostMessage) -> None:
        if isinstance(msg, uecu.Halt):
            self.running = False
            self.outputs.stop_all()
            self.schedules.clear()
            self.events.clear()
            self._reply(uecu.MessageType.HALT, UECU_OK)
        elif isinstance(msg, uecu.ChannelSetup):
            ok = msg.amplitude_limit_ma <= UECU.current_max_a * 1e3 and msg.channel < UECU.channels
            if ok:
                self.channel_limits[msg.channel] = (msg.amplitude_limit_ma, msg.pulse_width_limit_us)
            self._reply(uecu.MessageType.CHANNEL_SETUP, UECU_OK if ok else UECU_REFUSED)
        elif isinstance(msg, uecu.CreateSchedule):
            sid = len(self.schedules) + 1
            self.schedules[sid] = max(msg.duration_ms, 1)
            self._reply(uecu.MessageType.CREATE_SCHEDULE, UECU_OK, sid)
        elif isinstance(msg, uecu.ChangeSchedule):
            ok = msg.schedule_id in self.schedules
            if ok:
                self.schedules[msg.schedule_id] = max(msg.duration_ms, 1)
            self._reply(uecu.MessageType.CHANGE_SCHEDULE, UECU_OK if ok else UECU_UNKNOWN)
        elif isinstance(msg, uecu.CreateEvent):
            if msg.schedule_id not in self.schedules or msg.channel not in self.channel_limits:
                self._reply(uecu.MessageType.CREATE_EVENT, UECU_UNKNOWN)
            elif not self._within(msg.channel, msg.pulse_width_us, msg.amplitude_ma):
                self._reply(uecu.MessageType.CREATE_EVENT, UECU_REFUSED)
            else:
                eid = len(self.events) + 1
                self.events[eid] = [msg.schedule_id, msg.channel, msg.pulse_width_us, msg.amplitude_ma]
                self._reply(uecu.MessageType.CREATE_EVENT, UECU_OK, eid)
        elif isinstance(msg, uecu.ChangeEventParams):
            event = self.events.get(msg.event_id)
            if event is None:
                self._reply(uecu.MessageType.CHANGE_EVENT_PARAMS, UECU_UNKNOWN)
            elif not self._within(event[1], msg.pulse_width_us, msg.amplitude_ma):
                self._reply(uecu.MessageType.CHANGE_EVENT_PARAMS, UECU_REFUSED)
            else:
                event[2], event[3] = msg.pulse_width_us, msg.amplitude_ma
                if self.running:
                    self._deliver(event)
                self._reply(uecu.MessageType.CHANGE_EVENT_PARAMS, UECU_OK)
        elif isinstance(msg, uecu.Sync):
            self.running = True
            for event in self.events.values():
                self._deliver(event)
            self._reply(uecu.MessageType.SYNC, UECU_OK)

    def _within(self, channel: int, pw_us: int, amp_ma: int) -> bool:
        amp_limit, pw_limit = self.channel_limits[channel]
        return pw_us <= pw_limit and amp_ma <= amp_limit

    def on_bytes(self, data: bytes) -> None:
        self._buf += data
        while len(self._buf) >= 5:
            if self._buf[0] != uecu.HOST_DEST or self._buf[1] != uecu.HOST_SRC:
                del self._buf[:1]
                continue
            length = uecu.host_frame_length(bytes(self._buf[:4]))
            if length is None or len(self._buf) < length:
                return
            frame = bytes(self._buf[:length])
            try:
                msg = uecu.decode_host(frame)
            except ProtocolError:
                self.frames_rejected += 1
                del self._buf[:1]
                continue
            del self._buf[:length]
            if self.received is not None:
                self.received.append(msg)
            self._handle(msg)
