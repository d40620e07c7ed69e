"""A simulated CubeMars AK drive on a python-can virtual bus, acting on the simulated Body.

It answers every frame like the real drive: motor mode on/off, set zero, MIT set-points with
the impedance law τ = K_p (p − θ) + K_d (v − θ̇) + τ_ff, replies with position, velocity,
torque, temperature and error code, and zeroes its torque by itself when commands stop for its
model's command timeout (fesexo.devices). The node answers inside the sender's ``send`` call
(fesexo.hardware.sim.wire), so no thread hand-off sits between command and reply. In lockstep each
set-point advances the body by one control period; in real time each frame first advances the body
to the rig's wall clock (``catch_up``), so the physics runs in the periods it really spans, on the
host's thread, with no GIL contention from a stepping thread.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import can
import numpy as np

from fesexo.errors import ProtocolError
from fesexo.hardware import cubemars
from fesexo.hardware.cubemars import MotorCommand, MotorFault, MotorReply, Special
from fesexo.hardware.joint import JointZero
from fesexo.hardware.sim import drive_frame
from fesexo.hardware.sim.body import Body, SensorReading
from fesexo.hardware.sim.stimulator import StimulationOutputs
from fesexo.hardware.sim.wire import SimulatedCanBus, data_frame

HOST_ID = 0
TEMPERATURE_C = 30  # the simulated drive's reported temperature
MAX_CATCH_UP_STEPS = 200  # a host stalled longer than this many periods: the gap is skipped, not replayed


@dataclass
class MotorFaults:
    """Fault-injection hook of the simulated drive (tests and fault drills only)."""

    drop_replies: int = 0  # swallow this many replies
    error_code: MotorFault = MotorFault.NONE  # report this error from now on
    freeze: bool = False  # the encoder reading stops changing
    jump_rad: float = 0.0  # the next reading is off by this much (an impossible jump)
    delay_s: float = 0.0  # answer this late (wall time), from another thread


@dataclass(frozen=True)
class LateReply:
    """A served drive's reply that left later after its frame arrived than a host waits for one."""

    arrived_s: float  # the frame's arrival, the kernel's receive time (wall clock, time.time())
    latency_s: float  # from that arrival to the reply's send


LATE_REPLIES_KEPT = 1000  # a rig nobody reads the late replies of keeps only the latest


class SimulatedMotorNode:
    """The far side of the CAN wire: one AK drive moving the simulated elbow."""

    def __init__(
        self,
        body: Body,
        outputs: StimulationOutputs,
        channel: str,
        motor_id: int,
        model_name: str,
        lock: threading.Lock,
        clock: Callable[[], float] | None = None,
        stamp: Callable[[], float] = time.time,
        mount: JointZero | None = None,
        bus: can.BusABC | None = None,
        reply_budget_s: float | None = None,
    ) -> None:
        """clock: the rig's wall clock (seconds since the rig started) in real time; None in lockstep.
        stamp: the clock its replies are timestamped on (the rig's). mount: how the drive sits on the
        elbow, its transmission and the origin it powered up with (its position at the joint's 0);
        none: on the joint's axis, powered up at 0. bus: a python-can bus other processes share (a
        served rig's udp_multicast), whose frames a notifier thread answers; none: the in-process
        simulated wire, answered inside the sender's send. reply_budget_s: on a shared bus, a reply
        that leaves later than this after its frame arrived is kept in ``late_replies`` (its
        process was not run in time: a real drive's firmware would have answered)."""
        self.body = body
        self.outputs = outputs
        self.channel = channel
        self.motor_id = motor_id
        self.model = cubemars.model(model_name)
        self.codec = cubemars.codec(self.model)
        self.lock = lock
        self.clock = clock
        self.lockstep = clock is None
        self.mount = mount if mount is not None else JointZero(1.0, 1, 0.0, 0.0)
        self.faults = MotorFaults()
        self.serve_stimulator: Callable[[], None] | None = None  # served at each frame (see the rig)
        self.enabled = False
        # the drive's registers, as the compiled frame (drive_frame) writes them: the set-point it acts
        # on, and the last reading it sent
        self._registers = np.zeros(drive_frame.REGISTERS)
        self._has_sent = False  # a reading is in the registers
        # the compiled answer to a set-point in lockstep (drive_frame), and what it needs
        self._reply_data = bytearray(8)
        self._compiled = self.lockstep and 0 <= motor_id <= 0xFF
        self.zero_offset_rad = 0.0
        self.last_command_s = 0.0
        self.frames_rejected = 0
        self.held_at_rad: float | None = None  # while released, the operator holds the arm here
        self._notifier: can.Notifier | None = None
        self.reply_budget_s = reply_budget_s if bus is not None else None
        self.late_replies: deque[LateReply] = deque(maxlen=LATE_REPLIES_KEPT)  # appended by the wire's thread
        if bus is None:
            self._bus: can.BusABC = SimulatedCanBus(channel, handler=self._on_frame, clock=stamp)
        else:
            self._bus = bus
            self._notifier = can.Notifier(bus, [self._on_frame], timeout=0.05)
        wire = self._bus
        # how the compiled frame's reply leaves: built once on the simulated wire
        self._send_reply: Callable[[int, bytearray], None] = (
            wire.send_data
            if isinstance(wire, SimulatedCanBus)
            else lambda arbitration_id, data: wire.send(data_frame(arbitration_id, bytes(data)))
        )

    @property
    def setpoint(self) -> MotorCommand:
        """The set-point the drive acts on now."""
        return MotorCommand(*self._registers[drive_frame.P : drive_frame.TAU + 1].tolist())

    @setpoint.setter
    def setpoint(self, value: MotorCommand) -> None:
        self._registers[drive_frame.P : drive_frame.TAU + 1] = (
            value.position_rad, value.velocity_rad_s, value.kp, value.kd, value.torque_nm,
        )  # fmt: skip

    @property
    def _frozen(self) -> SensorReading | None:
        """The last reading the drive sent (a frozen encoder repeats it); None before its first."""
        if not self._has_sent:
            return None
        return SensorReading(*self._registers[drive_frame.THETA_READ : drive_frame.TAU_READ + 1].tolist())

    @_frozen.setter
    def _frozen(self, reading: SensorReading) -> None:
        self._registers[drive_frame.THETA_READ : drive_frame.TAU_READ + 1] = reading
        self._has_sent = True

    @property
    def zero_offset_rad(self) -> float:
        """The drive's own origin: its encoder's position where its last Set Zero was taken."""
        return self._zero_offset_rad

    @zero_offset_rad.setter
    def zero_offset_rad(self, value: float) -> None:
        self._zero_offset_rad = value
        self._floats, self._ints = drive_frame.frame_constants(
            self.codec, self.mount, value, self.model.torque_limit_nm, self.motor_id, TEMPERATURE_C
        )

    def stop(self) -> None:
        if self._notifier is not None:
            self._notifier.stop()
        self._bus.shutdown()

    def catch_up(self) -> None:
        """Real time: advance the body period by period up to the rig's clock (caller holds the lock)."""
        if self.clock is None:
            return
        b = self.body
        due = int((self.clock() - b.time_s) / b.dt_s)
        if due > MAX_CATCH_UP_STEPS:
            b.time_s += (due - MAX_CATCH_UP_STEPS) * b.dt_s
            due = MAX_CATCH_UP_STEPS
        for _ in range(due):
            self.advance()

    def motor_torque_nm(self) -> float:
        """Torque the drive applies now for its set-point (zero when disabled or timed out)."""
        b = self.body
        if not self.enabled or b.time_s - self.last_command_s > self.model.command_timeout_s:
            return 0.0
        position, velocity, kp, kd, torque = self._registers[drive_frame.P : drive_frame.TAU + 1].tolist()
        mount = self.mount
        theta = mount.drive_rad(b.encoder_theta_rad) - self.zero_offset_rad  # its own encoder, estimate
        velocity_error = velocity - mount.drive_velocity_rad_s(b.drive_velocity_rad_s())
        tau = kp * (position - theta) + kd * velocity_error + torque
        limit = self.model.torque_limit_nm  # the motor delivers no more
        return min(max(tau, -limit), limit)

    def advance(self) -> None:
        """One control period of the body with the drive's torque and the stimulator's outputs (or,
        released with an operator holding the arm, a period of the arm held still)."""
        if self.held_at_rad is not None and not self.enabled:
            self.body.place(self.held_at_rad)
            self.body.time_s += self.body.dt_s
            return
        bi, tri = self.outputs.muscle_outputs(self.body.time_s)
        self.body.step(self.mount.joint_torque_nm(self.motor_torque_nm()), bi[0], tri[0], bi[1], tri[1])

    def _answered(self, data: bytearray) -> bool:
        """A set-point in lockstep, the drive enabled and no fault injected: answered by the compiled
        frame (drive_frame), byte for byte as ``_answer`` would; False, untouched, for anything else."""
        faults = self.faults
        if (
            faults.drop_replies > 0
            or faults.error_code is not MotorFault.NONE
            or faults.freeze
            or faults.jump_rad
            or faults.delay_s > 0.0
        ):
            return False
        b = self.body
        s, k, normals, left = b.period_inputs(drive_frame.NORMALS_PER_FRAME)
        now_s = b.time_s
        left = drive_frame.set_point(
            data, self._reply_data, self._floats, self._ints, self.outputs.levels_at(now_s), now_s, s, k,
            normals, left, self._registers,
        )  # fmt: skip
        if left == drive_frame.SPECIAL:
            return False
        self.last_command_s = now_s
        self._has_sent = True
        b.period_done(None, left)
        self._send_reply(HOST_ID, self._reply_data)
        return True

    def _answer(self, data: bytearray) -> None:
        """Any frame, as the drive answers it (the compiled frame's reference)."""
        try:
            frame = self.codec.decode_command(data)
        except ProtocolError:
            self.frames_rejected += 1
            return
        if frame is Special.ENTER:
            self.enabled = True
            self.last_command_s = self.body.time_s
            self.setpoint = MotorCommand()
        elif frame is Special.EXIT:
            self.enabled = False
            self.setpoint = MotorCommand()
        elif frame is Special.ZERO:
            self.zero_offset_rad = self.mount.drive_rad(self.body.encoder_theta_rad)
        elif isinstance(frame, MotorCommand):
            self.setpoint = frame
            self.last_command_s = self.body.time_s
            if self.lockstep:
                self.advance()
        self._reply()

    def _reply(self) -> None:
        faults = self.faults
        if faults.drop_replies > 0:
            faults.drop_replies -= 1
            return
        reading = self.body.sense()
        if faults.freeze and self._frozen is not None:
            reading = SensorReading(*self._frozen)
        self._frozen = reading
        if faults.jump_rad:
            reading = SensorReading(
                reading.theta_rad + faults.jump_rad, reading.theta_dot_rad_s, reading.tau_exo_nm
            )
            faults.jump_rad = 0.0
        mount = self.mount  # the body's joint readings, as the drive's shaft sees them
        reply = MotorReply(
            self.motor_id,
            mount.drive_rad(reading.theta_rad) - self.zero_offset_rad,
            mount.drive_velocity_rad_s(reading.theta_dot_rad_s),
            mount.drive_torque_nm(reading.tau_exo_nm),
            TEMPERATURE_C,
            faults.error_code,
        )
        msg = data_frame(HOST_ID, self.codec.encode_reply(reply))
        if faults.delay_s > 0.0:
            threading.Timer(faults.delay_s, self._send_late, (msg,)).start()
        else:
            self._bus.send(msg)

    def _send_late(self, msg: can.Message) -> None:
        """A reply held back by the delay fault; lost if the rig has closed the wire meanwhile."""
        with contextlib.suppress(can.CanOperationError):  # the wire is gone: nobody is there to hear it
            self._bus.send(msg)

    def _on_frame(self, msg: can.Message) -> None:
        if msg.arbitration_id != self.motor_id:
            return
        with self.lock:
            if self.clock is not None:  # (tested here too: in lockstep a frame comes every period)
                self.catch_up()
            if self.serve_stimulator is not None:
                self.serve_stimulator()  # what the host sent it before this command acts from now on
            if not (self._compiled and self.enabled and len(msg.data) == 8 and self._answered(msg.data)):
                self._answer(msg.data)
        if self.reply_budget_s is not None:
            # a shared bus stamps a frame with the kernel's receive time, on the wall clock
            latency_s = time.time() - msg.timestamp
            if latency_s > self.reply_budget_s:
                self.late_replies.append(LateReply(msg.timestamp, latency_s))
