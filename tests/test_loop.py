"""The paced loop's scheduling: real-time priority and a CPU wake-up latency request while it runs where
allowed, normal otherwise."""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from pathlib import Path

import pytest

import fesexo.loop
from fesexo.hardware.connect import open_devices
from fesexo.hardware.exo_can import JointState
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.loop import REALTIME_PRIORITY, ControlLoop
from fesexo.protocol import Protocol
from fesexo.safety import supervise

pytestmark = [
    pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux scheduling API"),
    pytest.mark.realtime,  # a paced loop on the wall clock
]


@pytest.fixture
def paced_loop(protocol: Protocol) -> Iterator[ControlLoop]:
    with SimulatedRig(protocol, "S01", clock="realtime") as rig:
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        sup = supervise(protocol, devices)
        sup.arm(protocol.stimulation.frequency_hz)
        try:
            c = protocol.control
            yield ControlLoop(
                sup, c.loop_period_s, c.fes_update_period_s, True, protocol.safety.deadline_miss_threshold_s
            )
        finally:
            sup.release()
            devices.close()


def test_a_paced_loop_runs_under_sched_fifo_and_restores_the_thread_afterwards(
    paced_loop: ControlLoop, monkeypatch: pytest.MonkeyPatch
) -> None:
    policy = {"now": os.SCHED_OTHER, "priority": 0}

    def set_scheduler(pid: int, new: int, param: os.sched_param) -> None:
        assert pid == 0  # the loop's own thread, nothing else
        policy["now"], policy["priority"] = new, param.sched_priority

    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: policy["now"])
    monkeypatch.setattr(os, "sched_getparam", lambda pid: os.sched_param(policy["priority"]))
    monkeypatch.setattr(os, "sched_setscheduler", set_scheduler)
    seen: set[tuple[int, int]] = set()

    def torque(_t: float, _st: JointState) -> float:
        seen.add((policy["now"], policy["priority"]))
        return 0.0

    paced_loop.run(0.03, torque)
    assert seen == {(os.SCHED_FIFO, REALTIME_PRIORITY)}
    assert (policy["now"], policy["priority"]) == (os.SCHED_OTHER, 0)
    assert paced_loop.scheduling.startswith(f"SCHED_FIFO priority {REALTIME_PRIORITY};")


def test_without_permission_the_loop_runs_normally_and_says_how_to_grant_it(
    paced_loop: ControlLoop, monkeypatch: pytest.MonkeyPatch
) -> None:
    def refuse(pid: int, new: int, param: os.sched_param) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    rec = paced_loop.run(0.03, lambda _t, _st: 0.0)
    assert len(rec.t) == 30
    assert "CAP_SYS_NICE" in paced_loop.scheduling and paced_loop.scheduling.startswith("normal")


def _open_by_this_process(path: Path) -> bool:
    fds = Path("/proc/self/fd")
    return any(os.path.realpath(fds / fd) == str(path.resolve()) for fd in os.listdir(fds))


def test_a_paced_loop_holds_a_zero_cpu_wakeup_latency_request_while_it_runs_and_drops_it_after(
    paced_loop: ControlLoop, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    device = tmp_path / "cpu_dma_latency"  # stands in for the PM QoS device: a request is its write
    device.write_bytes(b"")
    monkeypatch.setattr(fesexo.loop, "PM_QOS_CPU_LATENCY_DEVICE", str(device))
    held: list[tuple[bytes, bool]] = []

    def torque(t: float, _st: JointState) -> float:
        if round(t * 1e3) in (0, 20):  # (a look costs periods: at the first and well inside the run)
            held.append((device.read_bytes(), _open_by_this_process(device)))
        return 0.0

    paced_loop.run(0.03, torque)
    assert held == [(struct.pack("=i", 0), True)] * 2  # 0 µs, held open through every period
    assert not _open_by_this_process(device)  # closing it is what drops the request
    assert "CPU wake-up latency held at 0 µs" in paced_loop.scheduling


def test_without_permission_for_a_cpu_latency_request_the_loop_runs_and_says_how_to_grant_it(
    paced_loop: ControlLoop, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_open = os.open

    def refuse_the_device(path: str, flags: int, *args: int) -> int:
        if path == fesexo.loop.PM_QOS_CPU_LATENCY_DEVICE:
            raise PermissionError(13, "Permission denied", path)
        return real_open(path, flags, *args)

    monkeypatch.setattr(os, "open", refuse_the_device)
    rec = paced_loop.run(0.03, lambda _t, _st: 0.0)
    assert len(rec.t) == 30
    assert "udev rule" in paced_loop.scheduling and "not permitted" in paced_loop.scheduling


def test_on_a_system_without_pm_qos_the_loop_runs_and_says_so(
    paced_loop: ControlLoop, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(fesexo.loop, "PM_QOS_CPU_LATENCY_DEVICE", str(tmp_path / "absent"))
    rec = paced_loop.run(0.03, lambda _t, _st: 0.0)
    assert len(rec.t) == 30
    assert "no PM QoS on this system" in paced_loop.scheduling
