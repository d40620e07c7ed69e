"""The 1 kHz rig loop: one torque command per period, pulse widths every FES period, recorded.

Used by calibration procedures and trials alike. Lockstep rigs run it as fast as the machine
allows; wall-clock rigs are paced to the period, and lateness beyond the protocol's threshold
counts as a deadline miss for the supervisor. A paced loop runs its thread under SCHED_FIFO
where the system allows it (Linux, root or CAP_SYS_NICE), so other processes cannot preempt it
mid-period, and holds a CPU wake-up latency request of 0 µs (Linux PM QoS), so no CPU sleeps
deeper than it can wake within a period. Samples go to preallocated arrays: no disk I/O.
"""

from __future__ import annotations

import gc
import os
import struct
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from fesexo.hardware.exo_can import JointState
from fesexo.safety import Supervisor

TorqueLaw = Callable[[float, JointState], float]
PulseLaw = Callable[[float, JointState], dict[str, float]]
IdleWork = Callable[[float, JointState], None]

# SCHED_FIFO priority of a paced loop's thread: above every normal process, below the kernel's
# interrupt threads (50 on a PREEMPT_RT kernel), which the drivers' I/O depends on
REALTIME_PRIORITY = 40
REALTIME_SWITCH_INTERVAL_S = 0.0002  # the GIL switch interval while a paced loop runs
# Linux PM QoS CPU latency: while a process holds this device open with a value written, no CPU
# enters an idle state whose exit latency exceeds it (kernel Documentation/power/pm_qos_interface.rst,
# "From user space"; cyclictest holds 0 µs the same way while it measures)
PM_QOS_CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
CPU_WAKEUP_LATENCY_US = 0  # the request: idle CPUs poll, a wake-up costs no exit from a halt


@contextmanager
def realtime_scheduling(priority: int = REALTIME_PRIORITY) -> Iterator[str]:
    """The calling thread under SCHED_FIFO while inside, where allowed; yields what it runs under.
    Also the interpreter's GIL switch interval at 0.2 ms: another Python thread of the process (a
    progress bar's refresh, a driver's or a device's thread) hands the GIL back within 0.2 ms, not
    CPython's default 5 ms (on the hardware path a progress bar alone made the loop miss deadlines).

    On a shared 2-core VM this halved the deadline misses of real-time trials and took their p99
    lateness to zero (bench/README.md). And the CPU wake-up latency request (_cpu_latency): on a VM
    an idle vCPU halts, and waking it (the loop's timer, a device's reply) waits for the hypervisor
    (bench/README.md: a bare loop's misses fell from 65–110 to 6–26 per 5 s). Without a permission
    the loop runs without that part, and the description says how to grant it."""
    switch = sys.getswitchinterval()
    sys.setswitchinterval(min(switch, REALTIME_SWITCH_INTERVAL_S))
    try:
        with _fifo(priority) as scheduling, _cpu_latency(CPU_WAKEUP_LATENCY_US) as latency:
            yield f"{scheduling}; {latency}"
    finally:
        sys.setswitchinterval(switch)


@contextmanager
def _cpu_latency(request_us: int) -> Iterator[str]:
    """A PM QoS CPU latency request held while inside, where the system allows it; yields what holds.
    (It yields outside its except clauses: an exception of the loop's must not carry this one.)"""
    try:
        fd = os.open(PM_QOS_CPU_LATENCY_DEVICE, os.O_WRONLY)
    except FileNotFoundError:  # not Linux, or a kernel without PM QoS
        fd, refused = -1, False
    except PermissionError:
        fd, refused = -1, True
    if fd < 0:
        yield (
            f"CPU idle states as the system sets them (a CPU latency request not permitted: run as "
            f"root, or let the operator's group write {PM_QOS_CPU_LATENCY_DEVICE} with a udev rule)"
            if refused
            else "CPU idle states as the system sets them (no PM QoS on this system)"
        )
        return
    try:
        os.write(fd, struct.pack("=i", request_us))  # the device takes a native s32
        yield f"CPU wake-up latency held at {request_us} µs"
    finally:
        os.close(fd)  # closing the device drops the request


@contextmanager
def _no_collection() -> Iterator[None]:
    """No garbage collection inside a paced run: a full pass walks the hundreds of thousands of
    objects the imports built (0.1–0.3 s, which a 1 kHz loop and a drive's command timeout cannot
    wait). Those are frozen out of every collection once, at the first paced run; the young
    generations are collected between runs."""
    freeze_interpreter()
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


@contextmanager
def one_maths_thread() -> Iterator[None]:
    """The process's BLAS and OpenMP pools held to one thread while a rig is connected (threadpoolctl).

    OpenBLAS hands a call to its pool's worker thread, which then spins waiting for the next one;
    calibration's fits and filters call it often enough that the worker spun a core at 100 % through
    the torque map: 4 s of CPU in a 12 s virtual calibration, taken from the other subject's process
    in a study (two subjects side by side each ran 14 % slower) and from the MPC's worker process
    and the loop on the wall clock. A rig's maths is small matrices, faster on one thread anyway."""
    from threadpoolctl import threadpool_limits  # here: the command line starts without it

    with threadpool_limits(limits=1):
        yield


_FROZEN: list[bool] = []  # whether freeze_interpreter has run in this process


def freeze_interpreter() -> None:
    """Collect once and freeze what the process holds out of every later collection (idempotent). It
    takes up to a second in a large process: a workflow does it before it arms a wall-clock rig, when
    no drive waits for a command."""
    if not _FROZEN:
        gc.collect()
        gc.freeze()
        _FROZEN.append(True)


@contextmanager
def _fifo(priority: int) -> Iterator[str]:
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except AttributeError:  # no sched_setscheduler on this system (macOS, Windows)
        refused = False
    except OSError:
        refused = True
    else:
        try:
            yield f"SCHED_FIFO priority {priority}"
        finally:
            os.sched_setscheduler(0, policy, param)
        return
    yield (
        "normal scheduling (real-time priority not permitted: run as root, or grant CAP_SYS_NICE "
        "or an rtprio limit)"
        if refused
        else "normal scheduling (this system has no SCHED_FIFO)"
    )


@dataclass
class Recording:
    """Samples of one loop run (t from the run's start; SI units)."""

    t: np.ndarray
    theta: np.ndarray
    theta_dot: np.ndarray
    tau_exo: np.ndarray  # as the drive reports it
    tau_cmd: np.ndarray
    pw_biceps: np.ndarray
    pw_triceps: np.ndarray
    late_s: np.ndarray

    @staticmethod
    def empty(n: int) -> Recording:
        return Recording(*(np.zeros(n) for _ in range(8)))

    def head(self, n: int) -> Recording:
        """The first n samples."""
        return Recording(**{name: getattr(self, name)[:n] for name in Recording.__dataclass_fields__})

    @staticmethod
    def concatenate(parts: list[Recording], period_s: float) -> Recording:
        fields = {
            name: np.concatenate([getattr(p, name) for p in parts]) for name in Recording.__dataclass_fields__
        }
        fields["t"] = np.arange(len(fields["t"])) * period_s
        return Recording(**fields)


class ControlLoop:
    """Runs torque (and pulse-width) laws through the supervisor for a given duration."""

    def __init__(
        self,
        supervisor: Supervisor,
        period_s: float,
        fes_period_s: float,
        paced: bool,
        miss_threshold_s: float,
    ) -> None:
        self.supervisor = supervisor
        self.period_s = period_s
        self.fes_every = max(1, round(fes_period_s / period_s))
        self.keepalive_every = max(1, round(0.1 / period_s))
        self.paced = paced
        self.miss_threshold_s = miss_threshold_s
        self.samples_done = 0  # of the last run, also when it was stopped by an exception
        self.scheduling = "unpaced (lockstep)" if not paced else "not run yet"

    def run(self, duration_s: float, torque: TorqueLaw, pulses: PulseLaw | None = None,
            into: Recording | None = None, after: IdleWork | None = None) -> Recording:  # fmt: skip
        """Run for duration_s; samples go to ``into`` if given (kept by the caller if a stop interrupts).

        ``after`` runs once the sample's torque is commanded: work that may start in the rest of the
        period (handing the MPC its request, so the solver's process wakes while the loop sleeps).
        """
        n = max(1, round(duration_s / self.period_s))
        rec = into if into is not None else Recording.empty(n)
        state = self.supervisor.exo.last
        if state is None:
            raise RuntimeError("the rig must be armed before the loop runs")
        if not self.paced:
            return self._run(n, rec, state, torque, pulses, after)
        with realtime_scheduling() as self.scheduling, _no_collection():
            return self._run(n, rec, state, torque, pulses, after)

    def _run(self, n: int, rec: Recording, state: JointState, torque: TorqueLaw, pulses: PulseLaw | None,
             after: IdleWork | None) -> Recording:  # fmt: skip
        # the loop's names, bound once (a sample costs about 25 µs in lockstep: lookups show)
        sup, period_s = self.supervisor, self.period_s
        fes_every, keepalive_every = self.fes_every, self.keepalive_every
        command_torque = sup.command_torque
        times, thetas, theta_dots = rec.t, rec.theta, rec.theta_dot
        tau_exos, tau_cmds = rec.tau_exo, rec.tau_cmd
        pws_biceps, pws_triceps = rec.pw_biceps, rec.pw_triceps
        pw = {"biceps": 0.0, "triceps": 0.0}
        next_tick = time.perf_counter()
        self.samples_done = 0
        for k in range(n):
            t = k * period_s
            if pulses is not None and k % fes_every == 0:
                pw = sup.set_pulse_widths(pulses(t, state))
            elif pulses is None and k % keepalive_every == 0:
                sup.keep_alive()
            tau = torque(t, state)
            state = command_torque(tau)
            times[k], thetas[k], theta_dots[k] = t, state.theta_rad, state.theta_dot_rad_s
            tau_exos[k], tau_cmds[k] = state.tau_exo_nm, tau
            pws_biceps[k], pws_triceps[k] = pw.get("biceps", 0.0), pw.get("triceps", 0.0)
            if after is not None:
                after(t, state)
            if self.paced:
                next_tick += period_s
                late = time.perf_counter() - next_tick
                if late < 0.0:
                    time.sleep(-late)
                    late = 0.0
                rec.late_s[k] = late
                if late > self.miss_threshold_s:
                    sup.deadline_missed(late)
                    next_tick = time.perf_counter()
            self.samples_done = k + 1
        return rec
