"""Exoskeleton elbow drive over CAN (python-can), CubeMars AK-series MIT mode.

Works with any python-can interface and channel the protocol names (socketcan, pcan, kvaser,
… and ``virtual`` for the simulated rig). Every command waits for the drive's reply, so the
caller always gets a fresh joint state or a DeviceError.
"""

from __future__ import annotations

import socket
import time
from typing import Any, NamedTuple

import can

from fesexo.errors import DeviceError, JointZeroError
from fesexo.hardware import cubemars
from fesexo.hardware.cubemars import MotorCommand, MotorFault, MotorReply
from fesexo.hardware.joint import JointZero
from fesexo.protocol import ExoRig

UDP_MULTICAST = "udp_multicast"


def bus_config(interface: str, channel: str) -> dict[str, Any]:
    """python-can's Bus arguments for an interface and channel. udp_multicast's channel is a
    multicast group, ``GROUP`` or ``GROUP:PORT``: on Linux every group on one UDP port reaches every
    socket bound to that port, so two rigs on one host keep apart by port, not by group."""
    if interface == UDP_MULTICAST and channel.count(":") == 1:
        group, port = channel.split(":")
        if not port.isdigit() or not 0 < int(port) < 65536:
            raise DeviceError(
                f"udp_multicast channel {channel!r} has no valid port",
                hint="write GROUP or GROUP:PORT, e.g. 239.74.163.2:43113",
            )
        return {"interface": interface, "channel": group, "port": int(port)}
    return {"interface": interface, "channel": channel}


def open_bus(interface: str, channel: str, **kwargs: Any) -> can.BusABC:
    """python-can's Bus on an interface and channel (``kwargs`` passed on). A udp_multicast wire (an
    IPv4 group) is this host's: fesexo uses it between processes of one host (`fesexo rig serve` and
    its host), so its frames go out on the loopback interface, not the network's. There they are
    not sent onto the lab's network, and they do not wait on a network device (on a VM's virtual NIC
    a multicast round trip between two processes stalled for 2–100 ms every 100 ms; on loopback
    none did). python-can's tools on the group (can.viewer, can.logger) still see every frame:
    Linux hands a group's packets to every socket bound to its port (IP_MULTICAST_ALL)."""
    bus = can.Bus(**(config := bus_config(interface, channel)), **kwargs)
    if interface == UDP_MULTICAST and ":" not in config["channel"]:  # IPv4 (python-can checked the group)
        try:
            _on_loopback(bus, config["channel"])
        except OSError:
            bus.shutdown()
            raise
    return bus


def _on_loopback(bus: can.BusABC, group: str) -> None:
    """The bus's socket sends on the loopback interface and has joined the group there (through a
    duplicate of its descriptor: socket options belong to the socket, which python-can keeps)."""
    loopback = socket.inet_aton("127.0.0.1")
    with socket.fromfd(bus.fileno(), socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, loopback)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, socket.inet_aton(group) + loopback)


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


def _from_drive(msg: can.Message, motor_id: int) -> bool:
    """A reply of the drive: another node's frame (not our command's echo) whose first byte is its id."""
    return msg.arbitration_id != motor_id and bool(msg.data) and msg.data[0] == motor_id


class ExoDrive:
    """Enable, command torque and read back the joint state, disable.

    The drive speaks its own shaft; ``zero`` (a JointZero, from the session's zeroing step) maps it
    onto the joint, so the joint states it returns and the torques it takes are the elbow's. Without
    a zero it only reads its raw position (the motor released) and refuses to enable."""

    def __init__(
        self,
        rig: ExoRig,
        reply_timeout_s: float,
        bus: can.BusABC | None = None,
        zero: JointZero | None = None,
    ) -> None:
        self.rig = rig
        self.model = cubemars.model(rig.motor_model)
        self.codec = cubemars.codec(self.model)
        self.reply_timeout_s = reply_timeout_s
        self.zero = zero
        self._bus = bus
        self.enabled = False
        self.last: JointState | None = None  # the last reply on the joint (None before a zero)
        self.last_reply: MotorReply | None = None  # ... and as the drive sent it
        self.last_reply_s = 0.0  # the bus's receive timestamp of that reply (its interface's time base)
        # exchanges that timed out: their replies may still come, and an MIT reply carries no sequence
        # number, so each later exchange would read the reply before its own (see _drop_stale_replies)
        self.unanswered = 0

    def open(self) -> None:
        if self._bus is None:
            try:
                self._bus = open_bus(self.rig.interface, self.rig.channel, bitrate=self.rig.bitrate)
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

    def _exchange(self, data: bytes) -> MotorReply:
        bus, motor_id = self.bus, self.rig.motor_id
        try:
            # a standard-id data frame (python-can's positional arguments: 0.5 µs against 0.9 by keyword)
            bus.send(can.Message(0.0, motor_id, False, False, False, None, None, data))
        except can.CanError as exc:
            raise DeviceError(f"CAN send failed: {exc}", hint="check the CAN wiring and termination") from exc
        timeout_s = self.reply_timeout_s
        deadline = time.perf_counter() + timeout_s
        while True:
            msg = bus.recv(timeout=timeout_s)
            if msg is None:
                self.unanswered += 1
                raise DeviceError(
                    f"no reply from motor {motor_id} within {self.reply_timeout_s * 1e3:.0f} ms",
                    hint="check the motor's power, id and CAN connection",
                )
            if not _from_drive(msg, motor_id):
                timeout_s = max(deadline - time.perf_counter(), 0.0)
                continue  # our own frame or another node's traffic
            reply: MotorReply = self.codec.decode_reply(msg.data)  # it copies the bytes it reads
            self.last_reply, self.last_reply_s = reply, msg.timestamp
            if self.zero is not None:
                self.last = self._on_joint(reply)
            if reply.fault is not MotorFault.NONE:
                raise MotorFaultError(reply.fault)
            return reply

    def _drop_stale_replies(self) -> None:
        """Before the motor is armed or its position read: discard the replies still queued (those
        of exchanges that timed out, and any left unread), waiting while late ones are owed (a reply
        timeout at most), so every exchange from here on reads its own reply. Not on the way to the
        safe state: a release must not wait."""
        bus, motor_id = self.bus, self.rig.motor_id
        deadline = time.perf_counter() + self.reply_timeout_s
        while (left_s := deadline - time.perf_counter()) > 0.0:
            msg = bus.recv(timeout=left_s if self.unanswered else 0.0)
            if msg is None:
                break
            if _from_drive(msg, motor_id):
                self.unanswered = max(self.unanswered - 1, 0)
        self.unanswered = 0  # what has not come by now is taken as lost

    def _on_joint(self, reply: MotorReply) -> JointState:
        z = self.zero
        assert z is not None
        return JointState(
            z.joint_rad(reply.position_rad),
            z.joint_velocity_rad_s(reply.velocity_rad_s),
            z.joint_torque_nm(reply.torque_nm),
            reply.temperature_c,
            reply.fault,
        )

    def _joint_exchange(self, data: bytes) -> JointState:
        self._exchange(data)
        assert self.last is not None
        return self.last

    def read_positions_rad(self, readings: int = 20) -> list[float]:
        """The drive's own position (its shaft, its power-up origin) in ``readings`` replies to
        motor-mode-off frames: the motor stays released (zeroing and its check)."""
        if self.enabled:
            raise DeviceError(
                "the drive's raw position is read with the motor released", hint="disable the drive first"
            )
        self._drop_stale_replies()
        return [self._exchange(cubemars.EXIT_MOTOR_MODE).position_rad for _ in range(readings)]

    def enable(self) -> JointState:
        """Enter motor mode; refused without the joint's zero, since no joint angle or limit could be
        checked. (The drive's own Set Zero is never sent: it would move the origin the session's zero
        was taken from.)"""
        if self.zero is None:
            raise JointZeroError(
                "the exoskeleton joint has no zero for this drive: refusing to arm",
                hint="run the zeroing step (fesexo calibrate --step zero) at the reference posture",
            )
        self._drop_stale_replies()
        state = self._joint_exchange(cubemars.ENTER_MOTOR_MODE)
        self.enabled = True
        return state

    def command(self, cmd: MotorCommand) -> JointState:
        """A set-point in the drive's own terms (its shaft); the reply on the joint."""
        return self._joint_exchange(self.codec.encode_command(cmd))

    def command_torque(self, tau_nm: float) -> JointState:
        """Pure joint torque set-point (K_p = K_d = 0), sent as the drive's torque through the
        transmission; returns the joint state the drive reports."""
        z = self.zero
        if z is None:
            raise JointZeroError("the joint has no zero", hint="run the zeroing step first")
        return self._joint_exchange(self.codec.encode_torque_command(z.drive_torque_nm(tau_nm)))

    def disable(self) -> JointState | None:
        """Zero torque, then exit motor mode (with or without a zero: releasing always works)."""
        try:
            self._exchange(self.codec.encode_command(MotorCommand()))
        finally:
            self.enabled = False
            self._exchange(cubemars.EXIT_MOTOR_MODE)
        return self.last

    def close(self) -> None:
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
