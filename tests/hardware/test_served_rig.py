"""A rig in another process, as on hardware: `fesexo rig serve` and the hardware path against it.

The served rig puts its drive on python-can's udp_multicast (which processes of one host share) and
its stimulator on a pty; `fesexo calibrate` and `fesexo run` reach it with `rig.kind = "hardware"`,
exactly as they would reach a real rig, the wiring given on their command line. python-can's own
logger on the same group records the traffic, as `rig serve` says to watch it.
"""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from fesexo.hardware.exo_can import bus_config
from fesexo.hardware.sim.subject import virtual_subject
from fesexo.protocol import Protocol
from fesexo.session.store import Session
from tests.conftest import fesexo_cli
from tests.quick import QUICK
from tests.rerun import Backoff

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

SUBJECT = "S41"


class Served:
    def __init__(self, proc: subprocess.Popen[str], group: str, port: str) -> None:
        self.proc, self.group, self.port = proc, group, port
        self.lines: list[str] = []  # what the served rig printed after its first line
        self.clock_stops: list[str] = []  # the error line of each attempt the wall clock stopped
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)

    def late_reports(self) -> int:
        """How many times the served drive has said it answered later than a host waits."""
        return sum(line.startswith("late: ") for line in self.lines)

    def why(self, done: subprocess.CompletedProcess[str]) -> str:
        """A failed command's output and what the served rig reported meanwhile (its late replies)."""
        reported = "".join(line for line in self.lines if line.startswith("late: ")) or "none\n"
        stops = "".join(f"{line}\n" for line in self.clock_stops) or "none\n"
        return (
            f"{done.stdout[-3000:]}{done.stderr[-3000:]}\nserved rig's late reports:\n{reported}"
            f"attempts the wall clock stopped (rerun):\n{stops}"
        )

    def stop(self) -> str:
        """Ctrl-C, as its operator stops it; what it printed."""
        self.proc.send_signal(signal.SIGINT)
        self.proc.wait(timeout=15)
        self._reader.join(timeout=5)
        return "".join(self.lines)

    @property
    def viewer_args(self) -> list[str]:
        """python-can's tools' arguments for the served channel (as `rig serve` prints them)."""
        bus = bus_config("udp_multicast", self.group)
        return ["-i", "udp_multicast", "-c", bus["channel"], "--bus-kwargs", f"port={bus['port']}"]

    def wiring(self) -> list[str]:
        return [
            *("--can-interface", "udp_multicast"),
            *("--can-channel", self.group),
            *("--stimulator-port", self.port),
        ]


@pytest.fixture
def served(protocol: Protocol, tmp_path: Path) -> Iterator[Served]:
    # a port of its own: no other rig's traffic on this host reaches it (see exo_can.bus_config)
    group = f"239.74.163.2:{random.randint(43200, 43999)}"
    sim = protocol.derive(QUICK).save(tmp_path / "served.toml")
    proc = subprocess.Popen(
        [sys.executable, "-m", "fesexo", "rig", "serve", "--protocol", str(sim), "--subject", SUBJECT,
         "--can-channel", group],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "COLUMNS": "400", "PYTHONUNBUFFERED": "1", "PYTHONFAULTHANDLER": "1"},
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        match = re.search(r"(/dev/pts/\d+)", first)
        assert match, first + (proc.stderr.read() if proc.stderr and proc.poll() is not None else "")
        rig = Served(proc, group, match.group(1))
        yield rig
        out = rig.stop()
        assert proc.returncode == 0 and "stopped (" in out, out
    finally:
        if proc.poll() is None:
            proc.kill()


LATE_REPORT_WAIT_S = 2.0  # the served rig prints what it sent late within 0.2 s
# reruns end this long after the test starts: past it, the last stop stands. The longest command
# (the calibration after the gravity step, ~90 s once its armed parts are kept) and the two short
# ones after it still end within pytest's 600 s timeout
RERUN_WINDOW_S = 420.0
LOWEST_PRIORITY = 19  # the nice value of the test's wire observers


def _observing(served: Served, log: Path) -> subprocess.Popen[str]:
    """python-can's own logger on the served channel, as `rig serve` says to watch it, at the lowest
    CPU priority: on two cores an observer at normal priority competes with the rig's two
    processes, and where SCHED_FIFO is not permitted it stopped most wall-clock trials (README)."""
    logger = subprocess.Popen(
        [sys.executable, "-m", "can.logger", *served.viewer_args, "-f", str(log)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    os.setpriority(os.PRIO_PROCESS, logger.pid, LOWEST_PRIORITY)  # while it still imports
    return logger


def _frames_logged(logger: subprocess.Popen[str], log: Path) -> list[can.Message]:
    """Ctrl-C the logger; the frames it wrote."""
    logger.send_signal(signal.SIGINT)
    out, _ = logger.communicate(timeout=15)
    assert log.exists(), out
    return list(can.ASCReader(str(log)))


def _stopped_by_the_clock(done: subprocess.CompletedProcess[str], served: Served, reports: int) -> bool:
    """Whether the wall clock stopped this attempt: a deadline stop (a loaded host missed the 1 kHz
    loop's deadlines, or stalled past the drive's command timeout, so the arm fell: it is not left to
    trip the velocity limit), or a 'no reply' the served drive itself reports it answered late for
    (its process was not run in time): a safety stop while the rig was armed, a device error (exit 4)
    while the motor was released (the zero's check reads the drive first). Any other stop is a
    failure."""
    if done.returncode == 3 and "safety stop (deadline)" in done.stderr:
        return True
    if done.returncode not in (3, 4) or "no reply from motor" not in done.stderr:
        return False
    waited = time.monotonic() + LATE_REPORT_WAIT_S
    while served.late_reports() == reports and time.monotonic() < waited:
        time.sleep(0.05)
    return served.late_reports() > reports  # else the drive answered in time and the reply was lost


def _resuming(
    served: Served, *args: str, answers: str = "", until: float
) -> subprocess.CompletedProcess[str]:
    """A wizard command, rerun as an operator would when the wall clock stopped it (the supervisor
    stopping the rig then is the envelope working): the rerun resumes where it stopped, after a
    pause (Backoff), until the monotonic time ``until`` (the test's one window for reruns, shared by
    its commands, so a long bad spell ends in this test's own failure, which lists the stops, not
    in pytest's timeout). What the test asserts of the command's result is unchanged."""
    backoff = Backoff(window_s=until - time.monotonic())
    while True:
        reports = served.late_reports()
        done = fesexo_cli(*args, answers=answers)
        if not _stopped_by_the_clock(done, served, reports):
            return done
        served.clock_stops.append(f"{args[0]}: {done.stderr.strip().splitlines()[-1]}")
        if not backoff.another():
            return done


def _comfort_answers(protocol: Protocol) -> str:
    """What the served virtual subject would answer to each comfort question of the pulse-width
    search (the hardware path cannot ask it: a person answers there): yes up to its comfort limit."""
    subject = virtual_subject(SUBJECT, protocol.rig.cohort_seed, protocol.rig.body.effects)
    r = protocol.derive(QUICK).calibration.recruitment
    answers = []
    for muscle in r.muscles:
        limit_s = subject.muscles[muscle].comfort_pw_at(protocol.rig.stimulator.current_a[muscle])
        pw, step = r.pw_search_start_s, r.pw_search_step_s
        while pw <= min(limit_s, protocol.safety.pulse_width_max_s) + 1e-12:
            answers.append("y")
            pw = round((pw + step) * 1e7) / 1e7
        answers.append("n")
    return "\n".join(answers) + "\n"


def test_a_served_rig_is_calibrated_and_run_through_the_hardware_path(
    served: Served, protocol: Protocol, tmp_path: Path
) -> None:
    # the client's protocol names a real rig; where its devices are today comes from the command line
    hardware = protocol.derive(
        {
            **QUICK,
            "rig.kind": "hardware",
            "rig.exo.interface": "socketcan",
            "rig.exo.channel": "can0",
            "rig.stimulator.port": "/dev/ttyUSB0",
        }
    ).save(tmp_path / "lab.toml")
    sessions = tmp_path / "sessions"
    common = ["--subject", SUBJECT, "--protocol", str(hardware), "--sessions", str(sessions), "--yes"]
    until = time.monotonic() + RERUN_WINDOW_S
    gravity_log = tmp_path / "gravity.asc"
    logger = _observing(served, gravity_log)  # what can.logger (or can.viewer) sees of the first step
    try:
        # a calibration step (the zero comes first), then the rest: a person answers the comfort
        # questions on a hardware rig, --yes or not (here: yes to each)
        gravity = _resuming(served, "calibrate", *common, "--step", "gravity", *served.wiring(), until=until)
        assert gravity.returncode == 0, served.why(gravity)
        assert "joint zeroed at 0°" in gravity.stdout or "done so far: zero" in gravity.stdout
    finally:
        heard = _frames_logged(logger, gravity_log)
    # 1 kHz command and reply through the gravity holds, to the drive and from it
    assert len(heard) > 5_000
    assert {0, protocol.rig.exo.motor_id} <= {m.arbitration_id for m in heard}
    # (no observer through the longest step: it would compete with the rig's loops for the CPU)
    answers = _comfort_answers(protocol)
    rest = _resuming(served, "calibrate", *common, *served.wiring(), answers=answers, until=until)
    assert rest.returncode == 0, served.why(rest)
    assert "calibration of S41 complete" in rest.stdout
    logged = tmp_path / "trial.asc"
    logger = _observing(served, logged)
    try:
        checked = _resuming(
            served, "rig", "check", "--protocol", str(hardware), "--yes", *served.wiring(), until=until
        )
        assert checked.returncode == 0, served.why(checked)
        assert "held" in checked.stdout and "acknowledged" in checked.stdout
        trial = _resuming(served, "run", *common, "--condition", "pd", *served.wiring(), until=until)
        assert trial.returncode == 0, served.why(trial)
    finally:
        logged_frames = _frames_logged(logger, logged)
    session = Session.open(sessions / f"{SUBJECT}.h5")
    info = session.trials()[-1]  # (an attempt a deadline stop aborted stays in the file, as aborted)
    assert info.condition == "pd" and info.status == "complete"
    # the session keeps the protocol as written: today's wiring is not part of the study
    assert 'port = "/dev/ttyUSB0"' in session.protocol_text()[0]
    # the trial tracked on the served body as it does in-process (pd on the cup task: ~1°)
    assert info.rms_error_deg < 3.0
    kinds = [kind for _, kind, _ in session.events()]
    assert "connected" in kinds and "joint-zero" in kinds
    connected = [d for _, k, d in session.events() if k == "connected"]
    assert all(f"udp_multicast:{served.group}" in d and served.port in d for d in connected)
    assert len(logged_frames) > 20_000  # the rig check and the trial, as can.logger saw them
    assert {0, protocol.rig.exo.motor_id} <= {m.arbitration_id for m in logged_frames}


def test_a_served_rig_keeps_its_start_up_out_of_garbage_collection(served: Served) -> None:
    """A full pass over what the imports built stalls the drive's replies for 0.1-0.3 s, longer than a
    host waits for one (10 ms): the served rig freezes it before any host connects."""
    deadline = time.monotonic() + 30
    while not (said := [line for line in served.lines if "kept out of garbage collection" in line]):
        assert time.monotonic() < deadline, "".join(served.lines)
        time.sleep(0.1)
    match = re.search(r"; (\d+) objects of its start-up kept out of garbage collection", said[0])
    assert match, said[0]
    assert int(match.group(1)) > 10_000  # the interpreter, numpy, casadi, python-can, fesexo ...


def test_a_wiring_override_on_a_simulated_rig_is_refused_in_one_line(tmp_path: Path) -> None:
    done = fesexo_cli("rig", "check", "--can-interface", "udp_multicast")
    assert done.returncode == 2
    assert "for a hardware rig" in done.stderr and "Traceback" not in done.stderr
