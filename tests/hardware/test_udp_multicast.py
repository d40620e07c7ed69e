"""fesexo's udp_multicast wire (a served rig and its host) stays on this host's loopback interface."""

from __future__ import annotations

import random
import socket

import can
import pytest

from fesexo.hardware.exo_can import bus_config, open_bus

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
