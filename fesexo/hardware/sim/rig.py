"""`SimulatedRig`: the virtual subject in the virtual exoskeleton, behind real-protocol devices.

It builds the Body from a protocol and a subject id, puts a simulated AK drive on a python-can
virtual bus and a simulated RehaStim 2 on a pty, and exposes the CAN channel and the serial
port path so any client (fesexo's drivers or a third party's tools) can connect.

Clocks: ``lockstep`` advances simulated time by one control period per motor set-point
(deterministic, as fast as the machine allows); ``realtime`` advances the body on the wall clock.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from types import TracebackType

import can
import numpy as np

from fesexo.devices import MOTOR_MODELS, STIMULATOR_MODELS
from fesexo.dynamics import JointStops
from fesexo.errors import ConfigError, DeviceError
from fesexo.hardware.exo_can import UDP_MULTICAST, open_bus
from fesexo.hardware.joint import JointZero
from fesexo.hardware.sim.body import Body
from fesexo.hardware.sim.motor_node import SimulatedMotorNode
from fesexo.hardware.sim.serial_line import InProcessLine, PtyLine
from fesexo.hardware.sim.stimulator import SerialDevice, SimulatedRehaStim2, SimulatedUECU, StimulationOutputs
from fesexo.hardware.sim.subject import VirtualSubject, subject_seed, virtual_subject
from fesexo.hardware.sim.wire import INTERFACE as SIM_INTERFACE
from fesexo.hardware.sim.wire import register_channel, unregister_channel
from fesexo.protocol import Protocol

CLOCKS = ("lockstep", "realtime")
SHARED_INTERFACE = UDP_MULTICAST  # python-can's interface that processes of one host share
SWITCH_INTERVAL_S = 0.0002
KEEPER_PERIOD_S = 0.02  # real time: how often the body is brought up to date when no frame arrives
_rig_numbers = itertools.count(1)


class SimulatedRig:
    """Context manager owning the simulated body and devices of one subject."""

    def __init__(
        self,
        protocol: Protocol,
        subject_id: str,
        clock: str = "lockstep",
        noise: bool = True,
        theta0_rad: float | None = None,
        power_up_offset_rad: float | None = None,
        shared_can: str | None = None,
        hold_released_at_reference: bool = False,
    ) -> None:
        """power_up_offset_rad: where the drive's position origin is at the joint's 0, as it powered
        up (default: drawn for the subject, the same at every start, as a drive left powered on).
        shared_can: a udp_multicast group to put the drive on, which other processes can join
        (default: the in-process simulated wire). hold_released_at_reference: while the drive is
        released the simulated operator holds the arm at the protocol's reference posture (a rig
        served to another process, where no one else can put it there for the zeroing step)."""
        if clock not in CLOCKS:
            raise ConfigError(f"unknown clock {clock!r}", hint=f"use one of {', '.join(CLOCKS)}")
        self.protocol = protocol
        self.clock_mode = clock
        effects = protocol.rig.body.effects
        self.subject: VirtualSubject = virtual_subject(subject_id, protocol.rig.cohort_seed, effects)
        s, exo = protocol.safety, protocol.rig.exo
        if power_up_offset_rad is None:
            power_up_offset_rad = self._power_up_offset_rad(protocol, subject_id)
        # the exo the protocol describes: its transmission, and the drive's origin from its power-up
        self.mount = JointZero(exo.transmission_ratio, exo.direction, 0.0, power_up_offset_rad)
        self.body = Body(
            self.subject,
            dt_s=protocol.control.loop_period_s,
            stops=JointStops(s.joint_min_rad, s.joint_max_rad),
            torque_limit_nm=MOTOR_MODELS[exo.motor_model].torque_limit_nm * exo.transmission_ratio,
            noise=noise,
            theta0_rad=theta0_rad,
            effects=[e for e in effects if e != "stimulator_latency"],  # that one is the stimulator's
        )
        shared_bus: can.BusABC | None = None
        if shared_can is None:
            # a channel of its own, so several rigs in one process never hear each other
            self.can_interface = SIM_INTERFACE
            self.can_channel = f"{protocol.rig.exo.channel}-{os.getpid()}-{next(_rig_numbers)}"
            register_channel(self.can_channel, self.now)  # a bus opened on it stamps the rig's time
        else:
            self.can_interface, self.can_channel = SHARED_INTERFACE, shared_can
            try:
                shared_bus = open_bus(SHARED_INTERFACE, shared_can)
            except (can.CanError, OSError, ValueError, ImportError, DeviceError) as exc:
                raise ConfigError(
                    f"cannot open {SHARED_INTERFACE} group {shared_can}: {exc}",
                    hint="give an IPv4 multicast group (224.0.0.0–239.255.255.255) and optionally a "
                    "port, e.g. 239.74.163.2 or 239.74.163.2:43114",
                ) from exc
        self.lock = threading.Lock()
        self.outputs = StimulationOutputs(protocol.rig.stimulator.channels)
        self._t0 = time.monotonic()
        self.motor = SimulatedMotorNode(
            self.body,
            self.outputs,
            self.can_channel,
            protocol.rig.exo.motor_id,
            protocol.rig.exo.motor_model,
            self.lock,
            clock=None if clock == "lockstep" else self.now,
            stamp=self.now,
            mount=self.mount,
            bus=shared_bus,
            reply_budget_s=s.can_reply_timeout_s,  # what a host of this protocol waits for a reply
        )
        if hold_released_at_reference:
            self.motor.held_at_rad = exo.reference_posture_rad
        # lockstep in one process: the stimulator's line inside the process, as the drive's CAN wire is
        # (a pty's kernel hand-offs cost a lockstep trial up to a third of its wall time); else a pty,
        # which another process can open and which carries bytes as a serial port on the wall clock
        line = InProcessLine() if clock == "lockstep" and shared_can is None else PtyLine()
        self.stimulator: SerialDevice
        if protocol.rig.stimulator.kind == "uecu":
            self.stimulator = SimulatedUECU(self.outputs, self.now, self.lock, line)
        else:
            self.stimulator = SimulatedRehaStim2(
                self.outputs,
                self.now,
                self.lock,
                pulse_period_s=1.0 / protocol.stimulation.frequency_hz,
                command_latency=self._command_latency(protocol, subject_id),
                line=line,
            )
        # The drive's frames also serve the stimulator's input (the host sends its updates just before
        # a motor command): an update acts from that command's period on, in lockstep every run alike,
        # and the device thread need not wake while the host commands the rig.
        self.motor.serve_stimulator = self.stimulator.serve_step
        self.stimulator.lockstep = clock == "lockstep"
        self._stop = threading.Event()
        self._keeper: threading.Thread | None = None
        self._switch_interval_s = sys.getswitchinterval()

    def _command_latency(self, protocol: Protocol, subject_id: str) -> Callable[[], float] | None:
        """The stimulator's documented command latency, drawn for each command (uniformly over the
        documented range: no distribution is published), seeded by the subject (effect
        stimulator_latency; None without it or for a device without a documented latency)."""
        device = STIMULATOR_MODELS[protocol.rig.stimulator.kind]
        if "stimulator_latency" not in protocol.rig.body.effects or device.command_latency_s is None:
            return None
        lo, hi = device.command_latency_s
        rng = np.random.default_rng(subject_seed(protocol.rig.cohort_seed, subject_id).spawn(2)[1])
        return lambda: float(rng.uniform(lo, hi))

    @staticmethod
    def _power_up_offset_rad(protocol: Protocol, subject_id: str) -> float:
        """The drive's position at the joint's 0 after its power-up: anywhere in one turn of its shaft
        (a rotor encoder loses the turn count), seeded by the subject."""
        rng = np.random.default_rng(subject_seed(protocol.rig.cohort_seed, subject_id).spawn(3)[2])
        return float(rng.uniform(-math.pi, math.pi))

    @property
    def exact_zero(self) -> JointZero:
        """The joint zero a perfect zeroing would take on this rig (for tests and tools whose subject
        is not the zeroing step; a session takes its own)."""
        return self.mount

    @contextlib.contextmanager
    def arm_held_at(self, theta_rad: float) -> Iterator[None]:
        """The operator moves the relaxed arm to this angle and holds it still while the drive is
        released (the zeroing posture), however long the readings take on the wall clock."""
        with self.lock:
            self.body.place(theta_rad)
            before, self.motor.held_at_rad = self.motor.held_at_rad, theta_rad
        try:
            yield
        finally:
            with self.lock:
                self.motor.held_at_rad = before

    @property
    def stimulator_port(self) -> str:
        return self.stimulator.port

    def now(self) -> float:
        """The rig's clock: simulated time in lockstep, wall time since start in real time."""
        return self.body.time_s if self.clock_mode == "lockstep" else time.monotonic() - self._t0

    def start_recording(self) -> float:
        """The body keeps its truth after every period from now on (Body.start_recording), under the
        rig's lock: on the wall clock the drive's frames step the body from the host's threads (a
        holding thread too) while the workflow starts and stops the recording."""
        with self.lock:
            return self.body.start_recording()

    def stop_recording(self) -> dict[str, np.ndarray]:
        """The body's truth since start_recording, taken whole under the rig's lock (a period stepped
        in the middle would leave its times and its states of different lengths)."""
        with self.lock:
            return self.body.stop_recording()

    def rest(self, duration_s: float) -> None:
        """The subject rests (fatigue recovers); in lockstep simulated time jumps ahead.

        A host keeps its stimulator alive through a rest; the jump skips those keep-alive packets,
        so the device is told it heard them (its watchdog still guards every other silence)."""
        with self.lock:
            self.stimulator.serve()  # what the host sent before the rest (stimulation off) acts first
            self.outputs.settle()  # ... once the device has executed it: the rest is longer
            if self.outputs.delivering():
                raise RuntimeError("a rest needs stimulation off first (set the pulse widths to zero)")
            if self.clock_mode == "lockstep":
                self.body.rest(duration_s)
            else:  # on the wall clock the rest takes its real time; only the subject's recovery is modelled
                self.body.rest(duration_s, advance_time=False)
            self.stimulator.host_kept_alive()

    def __enter__(self) -> SimulatedRig:
        self.stimulator.start()
        # The simulated devices are threads of the host's process. With CPython's default 5 ms GIL
        # switch interval a device thread that wakes holds up the control loop for milliseconds on
        # the wall clock, and in lockstep, until it gets the GIL, makes each of the loop's system
        # calls wake it in vain (lockstep ran 20 % slower); 0.2 ms bounds both.
        self._switch_interval_s = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        if self.clock_mode == "realtime":
            self.body.warm_up()  # the physics loaded before the clock starts, not in a host's period
            self._t0 = time.monotonic()
            self._keeper = threading.Thread(target=self._keep_time, name="sim-body", daemon=True)
            self._keeper.start()
        return self

    def _keep_time(self) -> None:
        """Real time: the body moves on when no frame arrives too (the drive times out, the arm falls);
        while a host commands the drive, each frame has already brought the body up to date."""
        while not self._stop.wait(KEEPER_PERIOD_S):
            with self.lock:
                self.motor.catch_up()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._stop.set()
        if self._keeper is not None:
            self._keeper.join(timeout=2.0)
        sys.setswitchinterval(self._switch_interval_s)
        self.motor.stop()
        self.stimulator.stop()
        if self.can_interface == SIM_INTERFACE:
            unregister_channel(self.can_channel)

    def describe(self) -> dict[str, str]:
        return {
            "subject": self.subject.subject_id,
            "clock": self.clock_mode,
            "can_interface": self.can_interface,
            "can_channel": self.can_channel,
            "stimulator": self.stimulator_port,
            "theta_deg": f"{math.degrees(self.body.theta_rad):.1f}",
        }
