"""Exoskeleton elbow drive over CAN (python-can), CubeMars AK-series MIT mode.

Works with any python-can interface and channel the protocol names (socketcan, pcan, kvaser,
… and ``virtual`` for the simulated rig). Every command waits for the drive's reply, so the
caller always gets a fresh joint state or a DeviceError.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import can

from fesexo.errors import DeviceError
from fesexo.hardware import cubemars
from fesexo.hardware.cubemars import MotorCommand, MotorFault, MotorReply
from fesexo.protocol import ExoRig


class JointState(NamedTuple):
    """The joint as the drive reports it (SI units); immutable, one per 1 kHz period."""

    theta_rad: float
    theta_dot_rad_s: float
    tau_exo_nm: float
    temperature_c: int
    fault: MotorFault


class MotorFaultError(DeviceError):
    """The drive reported an error code."""

    def __init__(self, fault: MotorFault) -> None:
        super().__init__(
            f"exoskeleton drive reports {fault.name.lower().replace('_', ' ')} (code {int(fault)})",
            hint="release the subject, let the drive cool or check its supply, then re-arm",
        )
        self.fault = fault


class ExoDrive:
    """Enable, command torque and read back the joint state, disable."""

    def __init__(self, rig: ExoRig, reply_timeout_s: float, bus: can.BusABC | None = None) -> None:
        self.rig = rig
        self.model = cubemars.model(rig.motor_model)
        self.codec = cubemars.codec(self.model)
        self.reply_timeout_s = reply_timeout_s
        self._bus = bus
        self.enabled = False
        self.last: JointState | None = None
        self.last_reply_s = 0.0  # the bus's receive timestamp of that reply (its interface's time base)

    def open(self) -> None:
        if self._bus is None:
            try:
                self._bus = can.Bus(
                    interface=self.rig.interface, channel=self.rig.channel, bitrate=self.rig.bitrate
                )
            except (can.CanError, OSError, ValueError, ImportError) as exc:
                raise DeviceError(
                    f"cannot open CAN {self.rig.interface}:{self.rig.channel}: {exc}",
                    hint="check rig.exo.interface and rig.exo.channel, and that the CAN adapter is up",
                ) from exc

    @property
    def bus(self) -> can.BusABC:
        if self._bus is None:
            raise DeviceError("exoskeleton drive is not open", hint="call open() first")
        return self._bus

    def _exchange(self, data: bytes) -> JointState:
        bus = self.bus
        try:
            bus.send(can.Message(arbitration_id=self.rig.motor_id, data=data, is_extended_id=False))
        except can.CanError as exc:
            raise DeviceError(f"CAN send failed: {exc}", hint="check the CAN wiring and termination") from exc
        deadline = time.perf_counter() + self.reply_timeout_s
        while True:
            remaining = deadline - time.perf_counter()
            msg = bus.recv(timeout=max(remaining, 0.0))
            if msg is None:
                raise DeviceError(
                    f"no reply from motor {self.rig.motor_id} within {self.reply_timeout_s * 1e3:.0f} ms",
                    hint="check the motor's power, id and CAN connection",
                )
            if msg.arbitration_id == self.rig.motor_id or not msg.data or msg.data[0] != self.rig.motor_id:
                continue  # our own frame or another node's traffic
            reply: MotorReply = self.codec.decode_reply(bytes(msg.data))
            state = JointState(
                reply.position_rad, reply.velocity_rad_s, reply.torque_nm, reply.temperature_c, reply.fault
            )
            self.last, self.last_reply_s = state, msg.timestamp
            if reply.fault is not MotorFault.NONE:
                raise MotorFaultError(reply.fault)
            return state

    def enable(self, set_zero: bool = False) -> JointState:
        """Enter motor mode (and set the current position as zero only when asked)."""
        state = self._exchange(cubemars.ENTER_MOTOR_MODE)
        self.enabled = True
        if set_zero:
            state = self._exchange(cubemars.SET_ZERO)
        return state

    def command(self, cmd: MotorCommand) -> JointState:
        return self._exchange(self.codec.encode_command(cmd))

    def command_torque(self, tau_nm: float) -> JointState:
        """Pure torque set-point (K_p = K_d = 0); returns the joint state the drive reports."""
        return self.command(MotorCommand(torque_nm=tau_nm))

    def disable(self) -> JointState:
        """Zero torque, then exit motor mode."""
        try:
            self.command_torque(0.0)
        finally:
            self.enabled = False
            state = self._exchange(cubemars.EXIT_MOTOR_MODE)
        return state

    def close(self) -> None:
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
