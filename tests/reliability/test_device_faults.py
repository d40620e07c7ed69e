"""Device faults injected at random moments of a trial, through the simulated devices' hooks.

For each fault: a safety stop soon after the fault (stimulation off, zero torque, motor
released), the event recorded, the partial trial kept as aborted, and the rig usable again
after the fault is cleared and the operator re-arms.
"""

from __future__ import annotations

import functools
import re
import shutil
import time
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from fesexo.calibration.procedures import ArmedRig
from fesexo.cli import app
from fesexo.control import pd as pd_module
from fesexo.errors import SafetyStop
from fesexo.hardware import sciencemode2 as sm
from fesexo.hardware.cubemars import MotorFault
from fesexo.hardware.sim.motor_node import MotorFaults
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.hardware.sim.stimulator import StimulatorFaults
from fesexo.protocol import Protocol
from fesexo.session.store import Session
from fesexo.trial.model import load_subject_model
from fesexo.trial.runner import run_trial
from fesexo.trial.trajectory import load_trajectory
from fesexo.workflow import trials as trials_workflow
from fesexo.workflow.rig import connected_rig
from tests.conftest import SUBJECTS
from tests.hardware.test_rig import stops_within_its_latency
from tests.rerun import Backoff

pytestmark = pytest.mark.slow

Inject = Callable[[SimulatedRig], None]


def _set(target: str, name: str, value: Any) -> Inject:
    def inject(rig: SimulatedRig) -> None:
        setattr(rig.motor.faults if target == "motor" else rig.stimulator.faults, name, value)

    return inject


def _jump_inwards(rig: SimulatedRig) -> None:
    """An impossible 0.2 rad jump of the reading, toward the middle of the joint range (a jump out
    of the range would be caught as a joint-limit stop first)."""
    s = rig.protocol.safety
    middle = 0.5 * (s.joint_min_rad + s.joint_max_rad)
    rig.motor.faults.jump_rad = 0.2 if rig.body.theta_rad < middle else -0.2


# fault -> (injection, condition to run, event kind expected, periods allowed from fault to stop)
FAULTS: dict[str, tuple[Inject, str, str, int]] = {
    "dropped CAN reply": (_set("motor", "drop_replies", 1), "pd", "device", 1),
    "CAN silence longer than the motor timeout": (_set("motor", "drop_replies", 500), "pd-fes", "device", 1),
    "CAN reply later than the reply timeout": (_set("motor", "delay_s", 0.8), "pd", "device", 1),
    "motor error code": (_set("motor", "error_code", MotorFault.OVER_TEMPERATURE), "pd-fes", "device", 1),
    "impossible encoder jump": (_jump_inwards, "pd", "encoder-jump", 1),
    "frozen encoder": (_set("motor", "freeze", True), "pd", "stale-encoder", 40),
    "CRC-bad serial frame": (_set("stim", "garble_next", 1), "pd-fes", "stimulator", 60),
    "missing acknowledgement": (_set("stim", "drop_acks", 1), "pd-fes", "stimulator", 60),
    "stimulator falls silent": (_set("stim", "silent", True), "pd-fes", "stimulator", 60),
    "electrode error packet": (
        lambda rig: rig.stimulator.report_error(sm.StimulationErrorCode.ELECTRODE),  # type: ignore[attr-defined]
        "pd-fes",
        "stimulator",
        30,
    ),
}


def _run_with_fault(
    protocol: Protocol, path: Path, subject: str, condition: str, inject: Inject, at_k: int
) -> tuple[SafetyStop, Any, SimulatedRig, Any, ArmedRig]:
    model = load_subject_model(Session.open(path, subject), protocol)
    trajectory = load_trajectory(protocol.trajectory, protocol.safety, rest_angle_rad=model.theta_rest_rad)
    cm = connected_rig(protocol, subject)
    sim, devices, sup = cm.__enter__()
    assert sim is not None
    devices.exo.zero = sim.exact_zero
    sup.arm(protocol.stimulation.frequency_hz)
    rig = ArmedRig(protocol, sup, paced=False)
    rig.move(model.theta_rest_rad, 1.0)
    done = [False]

    def on_sample(k: int, _data: Any, _rec: Any) -> None:
        if k >= at_k and not done[0]:
            done[0] = True
            inject(sim)

    with pytest.raises(SafetyStop) as caught:
        run_trial(protocol, sup, rig.loop, condition, model, trajectory, on_sample)
    return caught.value, cm, sim, sup, rig


def _subject_and_moment(fault: str) -> tuple[str, int]:
    """The subject a fault is tried on and the sample it strikes at: a random moment of the
    functional task (on a 0.1 s grid), the same in every run."""
    rng = np.random.default_rng(zlib.crc32(fault.encode()))
    return SUBJECTS[list(FAULTS).index(fault) % len(SUBJECTS)], int(rng.integers(25, 110)) * 100


@pytest.mark.parametrize("fault", list(FAULTS))
def test_each_device_fault_reaches_the_safe_state_and_the_rig_can_be_rearmed(
    fault: str, calibrated: dict[str, tuple[dict[str, Any], Path]], protocol: Protocol
) -> None:
    inject, condition, kind, allowed_periods = FAULTS[fault]
    subject, at_k = _subject_and_moment(fault)
    stop, cm, sim, sup, rig = _run_with_fault(
        protocol, calibrated[subject][1], subject, condition, inject, at_k
    )
    try:
        # the safe state: stimulation off, zero torque, motor released
        assert not sim.motor.enabled and sim.motor.motor_torque_nm() == 0.0
        if fault == "stimulator falls silent":
            # a hung stimulator cannot be told to stop: the host records that, and the device's own
            # 1200 ms watchdog ends stimulation (lockstep time moves only with frames: send some)
            assert any(e.kind == "safe-state" and "stimulator" in e.detail for e in sup.events)
            for _ in range(1300):
                sup.exo.command_torque(0.0)  # the driver itself, below the tripped supervisor
            sim.stimulator.poll()
        assert stops_within_its_latency(sim)
        assert sup.tripped and not sup.armed
        assert any(e.kind == kind for e in sup.events), [(e.kind, e.detail) for e in sup.events]
        # the partial trial is kept, marked aborted, and ends soon after the fault
        trial = stop.trial  # type: ignore[attr-defined]
        assert trial.status == "aborted" and trial.detail
        assert at_k <= len(trial.t) <= at_k + allowed_periods + 1
        # a clear message for the operator
        assert stop.message and stop.hint
        # the operator clears the cause and re-arms: the rig works again
        sim.motor.faults = MotorFaults()
        sim.stimulator.faults = StimulatorFaults()
        time.sleep(0.9 if "later" in fault else 0.0)  # let a late reply arrive before re-arming
        sup.arm(protocol.stimulation.frequency_hz)
        rig.move(-0.6, 1.5)  # from wherever the released arm came to rest, as `fesexo run` does
        sup.set_pulse_widths({"biceps": 40e-6, "triceps": 0.0})
        rig.hold(0.2)
        assert sup.armed and not sup.tripped
        sup.release()
    finally:
        cm.__exit__(None, None, None)


def _capturing(rigs: list[SimulatedRig]) -> Callable[..., Any]:
    """fesexo run's connected_rig, noting each simulated rig it opens."""

    @contextmanager
    def capturing_rig(*args: Any, **kwargs: Any) -> Iterator[Any]:
        with connected_rig(*args, **kwargs) as triple:
            assert triple[0] is not None  # the simulated rig
            rigs.append(triple[0])
            yield triple

    return capturing_rig


@pytest.mark.parametrize("fault", list(FAULTS))
def test_each_device_fault_during_fesexo_run_is_recorded_in_the_session_file_and_the_trial_is_run_again(
    fault: str,
    calibrated: dict[str, tuple[dict[str, Any], Path]],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    inject, condition, kind, _ = FAULTS[fault]
    subject, at_k = _subject_and_moment(fault)
    path = tmp_path / f"{subject}.h5"
    shutil.copy(calibrated[subject][1], path)
    rigs: list[SimulatedRig] = []
    real_run_trial = run_trial  # what fesexo.workflow.trials calls

    def run_trial_with_fault(*args: Any) -> Any:
        live_view, done = args[6], [False]

        def on_sample(k: int, data: Any, rec: Any) -> None:
            if k >= at_k and not done[0]:
                done[0] = True
                inject(rigs[-1])
            live_view(k, data, rec)

        return real_run_trial(*args[:6], on_sample)  # type: ignore[call-arg]

    monkeypatch.setattr(trials_workflow, "connected_rig", _capturing(rigs))
    monkeypatch.setattr(trials_workflow, "run_trial", run_trial_with_fault)
    command = ["run", "--subject", subject, "--sessions", str(tmp_path), "--condition", condition, "--yes"]
    failed = CliRunner().invoke(app, command)
    assert failed.exit_code == 3, failed.output  # a safety stop
    lines = [line for line in failed.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "fix:" in lines[0], failed.stderr
    assert not rigs[-1].motor.enabled
    hung = fault == "stimulator falls silent"  # only its own watchdog can stop it (tested above)
    assert hung or stops_within_its_latency(rigs[-1])
    with h5py.File(path, "r") as f:  # plain h5py: what any reader sees
        trial = f["trials/01"]
        assert trial.attrs["status"] == "aborted" and trial.attrs["condition"] == condition
        assert at_k <= trial["t"].shape[0] < 13_001  # the partial data, up to the stop
        events = [
            (k.decode(), d.decode()) for k, d in zip(f["events/kind"][:], f["events/detail"][:], strict=True)
        ]
        assert kind in {k for k, _ in events}, events
        assert not hung or any(k == "safe-state" and "stimulator" in d for k, d in events), events
        slot = int(trial.attrs["schedule_index"])
    monkeypatch.undo()  # the operator clears the cause and runs again: the aborted trial is repeated
    again = CliRunner().invoke(app, command)
    assert again.exit_code == 0, again.output
    with h5py.File(path, "r") as f:
        assert f["trials/02"].attrs["status"] == "complete"
        assert int(f["trials/02"].attrs["schedule_index"]) == slot
        assert f["trials/01"].attrs["status"] == "aborted"  # kept


def _break_pd_after(
    monkeypatch: pytest.MonkeyPatch, good_calls: int, broken: Callable[[Callable[[], float]], float]
) -> list[int]:
    """The PD law misbehaves after ``good_calls`` calls: ``broken`` gets the real law to call or not.
    Returns the count of calls (set it to 0 to start again)."""
    calls, original = [0], pd_module.PDController.__call__

    def law(self: Any, *args: Any) -> float:
        calls[0] += 1
        real = functools.partial(original, self, *args)
        return real() if calls[0] <= good_calls else broken(real)

    monkeypatch.setattr(pd_module.PDController, "__call__", law)
    return calls


def test_a_controller_returning_nan_stops_the_rig(
    calibrated: dict[str, tuple[dict[str, Any], Path]], protocol: Protocol, monkeypatch: pytest.MonkeyPatch
) -> None:
    _break_pd_after(monkeypatch, 4321, lambda _law: float("nan"))
    stop, cm, sim, sup, _ = _run_with_fault(
        protocol, calibrated[SUBJECTS[0]][1], SUBJECTS[0], "pd", lambda _rig: None, 10**9
    )
    try:
        assert any(e.kind == "nan" for e in sup.events)
        assert not sim.motor.enabled and stops_within_its_latency(sim)
        assert len(stop.trial.t) == 4321  # type: ignore[attr-defined]  # stopped at the first NaN
    finally:
        cm.__exit__(None, None, None)


def _pd_stopped_on_the_wall_clock(
    calibrated: dict[str, tuple[dict[str, Any], Path]], protocol: Protocol, calls: list[int], good_calls: int
) -> SafetyStop:
    """A pd trial on a wall-clock rig whose law _break_pd_after broke, which a deadline stop must end in
    the safe state; that stop. A trial a loaded host stopped before the law broke (the budget's misses
    or a stall of its own) is run again after a pause (Backoff)."""
    subject = SUBJECTS[1]
    model = load_subject_model(Session.open(calibrated[subject][1], subject), protocol)
    trajectory = load_trajectory(protocol.trajectory, protocol.safety, rest_angle_rad=model.theta_rest_rad)
    backoff = Backoff(window_s=120.0)
    while True:
        calls[0] = 0
        with connected_rig(protocol, subject, realtime=True) as (sim, devices, sup):
            assert sim is not None
            devices.exo.zero = sim.exact_zero
            sup.arm(protocol.stimulation.frequency_hz)
            rig = ArmedRig(protocol, sup, paced=True)
            with pytest.raises(SafetyStop, match="deadline") as caught:
                run_trial(protocol, sup, rig.loop, "pd", model, trajectory)
            assert not sim.motor.enabled and stops_within_its_latency(sim)
        if calls[0] > good_calls or not backoff.another():
            return caught.value


@pytest.mark.realtime
def test_a_controller_overrunning_its_deadline_stops_the_rig_on_the_wall_clock(
    calibrated: dict[str, tuple[dict[str, Any], Path]], protocol: Protocol, monkeypatch: pytest.MonkeyPatch
) -> None:
    def four_periods_late(law: Callable[[], float]) -> float:
        time.sleep(0.004)  # four periods of computation in a 1 ms loop
        return law()

    calls = _break_pd_after(monkeypatch, 800, four_periods_late)
    trial = _pd_stopped_on_the_wall_clock(calibrated, protocol, calls, 800).trial  # type: ignore[attr-defined]
    budget = protocol.safety.deadline_miss_budget
    assert trial.status == "aborted" and 800 < len(trial.t) <= 800 + budget + 2


@pytest.mark.realtime
def test_a_host_stall_past_the_drives_command_timeout_stops_the_rig_at_once(
    calibrated: dict[str, tuple[dict[str, Any], Path]], protocol: Protocol, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The host stalls 150 ms once (a VM paused, a swap-in): the drive, 100 ms without a command, has
    dropped its torque and the arm has begun to fall. The next period stops the rig, naming why,
    instead of going on with the trial spoiled (or until the falling arm trips the velocity limit)."""
    stalled = [False]

    def stall_once(law: Callable[[], float]) -> float:
        if not stalled[0]:
            stalled[0] = True
            time.sleep(0.15)
        return law()

    calls = _break_pd_after(monkeypatch, 800, stall_once)
    stop = _pd_stopped_on_the_wall_clock(calibrated, protocol, calls, 800)
    late = re.search(r"a period (\d+) ms late: .* 100 ms command timeout", str(stop))
    # late from the period's deadline, which the stall began up to one period before: 149–150 ms
    period_ms = 1e3 * protocol.control.loop_period_s
    assert late and 150 - period_ms <= int(late.group(1)) < 1000, str(stop)
    # stopped in the period the stall ended (the 801st), the 800 before it kept as an aborted trial
    trial = stop.trial  # type: ignore[attr-defined]
    assert trial.status == "aborted" and len(trial.t) == 800


def test_a_stop_between_trials_is_recorded_in_the_session_file(
    calibrated: dict[str, tuple[dict[str, Any], Path]], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A drive fault while the arm is moved to the start of a trial: no trial to keep, but the stop's
    events are in the file (they were lost before: only a trial's write carried them)."""
    subject = SUBJECTS[0]
    path = tmp_path / f"{subject}.h5"
    shutil.copy(calibrated[subject][1], path)
    rigs: list[SimulatedRig] = []

    class DriveFailsOnTheWay(ArmedRig):
        def move(self, target_rad: float, duration_s: float) -> Any:
            rigs[-1].motor.faults.error_code = MotorFault.OVER_TEMPERATURE
            return super().move(target_rad, duration_s)

    monkeypatch.setattr(trials_workflow, "connected_rig", _capturing(rigs))
    monkeypatch.setattr(trials_workflow, "ArmedRig", DriveFailsOnTheWay)
    command = ["run", "--subject", subject, "--sessions", str(tmp_path), "--trials", "1", "--yes"]
    failed = CliRunner().invoke(app, command)
    assert failed.exit_code == 3, failed.output
    assert not rigs[-1].motor.enabled and stops_within_its_latency(rigs[-1])
    with h5py.File(path, "r") as f:
        assert len(f.get("trials", {})) == 0
        events = {
            (k.decode(), d.decode()) for k, d in zip(f["events/kind"][:], f["events/detail"][:], strict=True)
        }
    assert ("device", "exoskeleton drive reports over temperature (code 1)") in events, events
