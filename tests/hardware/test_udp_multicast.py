"""fesexo's udp_multicast wire (a served rig and its host): it stays on this host's loopback
interface, and the served drive reports the replies its process could not send in time."""

from __future__ import annotations

import random
import socket
import time

import can
import pytest

from fesexo.cli.rig import late_replies_line
from fesexo.hardware.cubemars import EXIT_MOTOR_MODE
from fesexo.hardware.exo_can import bus_config, open_bus
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.protocol import Protocol

pytestmark = pytest.mark.skipif(not hasattr(socket, "SO_REUSEPORT"), reason="python-can's udp_multicast")


def _channel() -> str:
    return f"239.74.163.2:{random.randint(44000, 44999)}"  # a port of its own (see bus_config)


def test_a_udp_multicast_wire_sends_on_loopback_and_python_can_tools_still_hear_it() -> None:
    channel = _channel()
    rig, host = open_bus("udp_multicast", channel), open_bus("udp_multicast", channel)
    viewer = can.Bus(**bus_config("udp_multicast", channel))  # as python -m can.viewer opens it
    try:
        for bus in (rig, host):
            with socket.fromfd(bus.fileno(), socket.AF_INET, socket.SOCK_DGRAM) as sock:
                sent_on = sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)
            assert socket.inet_ntoa(sent_on) == "127.0.0.1"  # not the network's interface
        host.send(can.Message(arbitration_id=1, data=b"\x01\x02", is_extended_id=False))
        rig.send(can.Message(arbitration_id=0, data=b"\x01\x03", is_extended_id=False))
        heard_by_rig = rig.recv(1.0)
        assert heard_by_rig is not None and heard_by_rig.arbitration_id == 1
        heard = [viewer.recv(1.0), viewer.recv(1.0)]
        assert [m.arbitration_id for m in heard if m is not None] == [1, 0]
    finally:
        for bus in (rig, host, viewer):
            bus.shutdown()


def _send_exit(host: can.BusABC, motor_id: int) -> None:
    host.send(can.Message(arbitration_id=motor_id, data=EXIT_MOTOR_MODE, is_extended_id=False))


def _reply(host: can.BusABC) -> can.Message:
    """The drive's next reply (skipping the host's own frame on the group)."""
    while True:
        msg = host.recv(2.0)
        assert msg is not None, "the served drive did not answer"
        if msg.arbitration_id == 0:
            return msg


def test_a_served_drive_records_each_reply_it_sent_later_than_a_host_waits(protocol: Protocol) -> None:
    channel = _channel()
    with SimulatedRig(protocol, "S41", clock="realtime", shared_can=channel) as rig:
        host = open_bus("udp_multicast", channel)
        try:
            motor_id = protocol.rig.exo.motor_id
            for _ in range(20):
                _send_exit(host, motor_id)
                _reply(host)
            time.sleep(0.1)
            # answered at once, as a drive does: not reported (a loaded host may delay a few)
            assert len(rig.motor.late_replies) < 10
            rig.motor.late_replies.clear()
            held_s = 3 * protocol.safety.can_reply_timeout_s
            with rig.lock:  # the drive's thread cannot run (as when its process is not scheduled)
                _send_exit(host, motor_id)
                sent_s = time.time()
                time.sleep(held_s)
            _reply(host)
            recorded = time.monotonic() + 1.0  # (recorded once the reply is sent: the host may hear it first)
            while not rig.motor.late_replies and time.monotonic() < recorded:
                time.sleep(0.01)
            late = list(rig.motor.late_replies)
        finally:
            host.shutdown()
    held = max(late, key=lambda r: r.latency_s)
    assert held_s <= held.latency_s < held_s + 0.5
    assert abs(held.arrived_s - sent_s) < 0.05  # the frame's arrival, not the handling's start
    line = late_replies_line([held] * 3, protocol.safety.can_reply_timeout_s)
    assert line.startswith("late: ") and "3 replies" in line and "10 ms" in line and "'no reply'" in line
    assert f"the longest {held.latency_s * 1e3:.1f} ms" in line
