"""The supervisor's checks one by one, against scripted devices: each limit trips on its own.

A scripted drive reports whatever joint state a test gives it and keeps every torque it was sent; a
scripted stimulator keeps every call. Each test breaks one limit and checks the trip, the event, the
safe state, and what reached the devices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import pytest

from fesexo.devices import MOTOR_MODELS
from fesexo.errors import SafetyStop
from fesexo.hardware.cubemars import MotorFault
from fesexo.hardware.exo_can import JointState
from fesexo.hardware.interfaces import Devices
from fesexo.protocol import Protocol
from fesexo.safety import Supervisor, supervise


def _state(theta_deg: float, theta_dot_deg_s: float = 0.0, tau_nm: float = 0.0) -> JointState:
    return JointState(math.radians(theta_deg), math.radians(theta_dot_deg_s), tau_nm, 30, MotorFault.NONE)


@dataclass
class ScriptedDrive:
    """Reports ``states`` in turn (the last one repeats); keeps every torque sent."""

    states: list[JointState]
    sent_nm: list[float] = field(default_factory=list)
    enabled: bool = False
    last_reply_s: float = 0.0
    last: JointState | None = None

    def _next(self) -> JointState:
        state = self.states.pop(0) if len(self.states) > 1 else self.states[0]
        self.last, self.last_reply_s = state, self.last_reply_s + 1e-3
        return state

    def enable(self, set_zero: bool = False) -> JointState:
        self.enabled = True
        return self._next()

    def command_torque(self, tau_nm: float) -> JointState:
        self.sent_nm.append(tau_nm)
        return self._next()

    def disable(self) -> JointState:
        self.enabled = False
        return self.states[0]


@dataclass
class ScriptedStimulator:
    calls: list[tuple[str, Any]] = field(default_factory=list)

    def configure(self, channels: dict[str, int], current_a: dict[str, float], frequency_hz: float) -> None:
        self.calls.append(("configure", dict(current_a)))

    def set_pulse_widths(self, pw_s: dict[str, float]) -> None:
        self.calls.append(("pulses", dict(pw_s)))

    def single_pulse(self, muscle: str, pw_s: float) -> None:
        self.calls.append(("single", (muscle, pw_s)))

    def keep_alive(self) -> None:
        pass

    def stop(self) -> None:
        self.calls.append(("stop", None))


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        self.t += 1e-3  # one control period per reading
        return self.t


def _supervisor(
    protocol: Protocol, *states: JointState, drive_command_timeout_s: float = math.inf
) -> tuple[Supervisor, ScriptedDrive, ScriptedStimulator]:
    drive, stim = ScriptedDrive(list(states)), ScriptedStimulator()
    st = protocol.rig.stimulator
    sup = Supervisor(
        protocol.safety,
        drive,
        stim,
        st.kind,
        Clock(),
        1e-3,
        st.channels,
        st.current_a,  # type: ignore[arg-type]
        drive_command_timeout_s=drive_command_timeout_s,
    )
    return sup, drive, stim


def _tripped(sup: Supervisor, drive: ScriptedDrive, stim: ScriptedStimulator, kind: str) -> None:
    assert sup.tripped and not sup.armed
    assert any(e.kind == kind for e in sup.events), sup.events
    assert not drive.enabled and ("stop", None) in stim.calls


@pytest.mark.parametrize("tau_nm", [9.0, -9.0, 8.0001, -8.0001])
def test_an_exo_torque_beyond_the_limit_either_way_trips_and_is_never_sent(
    protocol: Protocol, tau_nm: float
) -> None:
    sup, drive, stim = _supervisor(protocol, _state(-30.0))
    sup.arm(40.0)
    with pytest.raises(SafetyStop, match="torque-limit"):
        sup.command_torque(tau_nm)
    assert drive.sent_nm == []
    _tripped(sup, drive, stim, "torque-limit")


@pytest.mark.parametrize(("theta_deg", "sign"), [(25.6, -1.0), (-70.6, +1.0)])
def test_the_soft_limits_push_the_joint_back_inside(
    protocol: Protocol, theta_deg: float, sign: float
) -> None:
    """2° past the soft limits (5° inside the hard ones, −73.6°…+28.6°): the torque points inward."""
    sup, drive, _stim = _supervisor(protocol, _state(theta_deg))
    sup.arm(40.0)
    sup.command_torque(0.0)
    expected = protocol.safety.soft_limit_stiffness_nm_per_rad * math.radians(2.0)
    assert drive.sent_nm[0] == pytest.approx(sign * expected, rel=1e-6)
    # moving outward adds damping against the motion, moving inward none
    sup2, drive2, _ = _supervisor(protocol, _state(theta_deg, -sign * 20.0))
    sup2.arm(40.0)
    sup2.command_torque(0.0)
    assert sign * drive2.sent_nm[0] > sign * drive.sent_nm[0]


def test_no_soft_limit_torque_inside_the_soft_limits(protocol: Protocol) -> None:
    sup, drive, _stim = _supervisor(protocol, _state(0.0, 50.0))
    sup.arm(40.0)
    sup.command_torque(1.5)
    assert drive.sent_nm == [1.5]


@pytest.mark.parametrize("theta_deg", [-74.0, 29.0])
def test_the_rig_refuses_to_arm_outside_the_joint_limits(protocol: Protocol, theta_deg: float) -> None:
    sup, drive, stim = _supervisor(protocol, _state(theta_deg))
    with pytest.raises(SafetyStop, match="joint-limit"):
        sup.arm(40.0)
    _tripped(sup, drive, stim, "joint-limit")


def test_leaving_the_joint_limits_trips_on_its_own(protocol: Protocol) -> None:
    # slow enough for the encoder-jump and velocity checks: only the joint limit is broken
    states = [_state(28.0), _state(28.4), _state(28.8)]
    sup, drive, stim = _supervisor(protocol, *states)
    sup.arm(40.0)
    sup.command_torque(0.0)
    with pytest.raises(SafetyStop, match="joint-limit"):
        sup.command_torque(0.0)
    assert [e.kind for e in sup.events if e.kind not in ("armed",)] == ["joint-limit"]
    _tripped(sup, drive, stim, "joint-limit")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_joint_state_trips(protocol: Protocol, bad: float) -> None:
    sup, drive, stim = _supervisor(protocol, _state(0.0), JointState(bad, 0.0, 0.0, 30, MotorFault.NONE))
    sup.arm(40.0)
    with pytest.raises(SafetyStop, match="encoder"):
        sup.command_torque(0.0)
    _tripped(sup, drive, stim, "encoder")
    sup, drive, stim = _supervisor(protocol, _state(0.0), JointState(0.0, bad, 0.0, 30, MotorFault.NONE))
    sup.arm(40.0)
    with pytest.raises(SafetyStop, match="encoder"):
        sup.command_torque(0.0)


def test_the_deadline_budget_allows_its_misses_and_trips_on_the_next(protocol: Protocol) -> None:
    sup, drive, stim = _supervisor(protocol, _state(0.0))
    sup.arm(40.0)
    budget = protocol.safety.deadline_miss_budget
    for _ in range(budget):
        sup.deadline_missed(0.002)
    assert sup.armed
    with pytest.raises(SafetyStop, match="deadline"):
        sup.deadline_missed(0.002)
    _tripped(sup, drive, stim, "deadline")
    # a fresh budget for the next stretch
    sup.arm(40.0)
    sup.reset_deadline_budget()
    sup.deadline_missed(0.002)
    assert sup.armed


def test_a_period_as_late_as_the_drives_command_timeout_trips_at_once(protocol: Protocol) -> None:
    """The drive has gone without a command for as long as it keeps its torque: the arm is unsupported,
    and one miss of the budget must not let the loop carry on as if nothing had happened."""
    sup, drive, stim = _supervisor(protocol, _state(0.0), drive_command_timeout_s=0.1)
    sup.arm(40.0)
    sup.deadline_missed(0.099)  # late, but the drive still holds: one miss of the budget
    assert sup.armed and sup.deadline_misses == 1
    with pytest.raises(SafetyStop, match=r"deadline.*100 ms late.*100 ms command timeout"):
        sup.deadline_missed(0.1)
    _tripped(sup, drive, stim, "deadline")


def test_the_supervisor_knows_the_protocols_drive_command_timeout(protocol: Protocol) -> None:
    drive, stim = ScriptedDrive([_state(0.0)]), ScriptedStimulator()
    sup = supervise(protocol, Devices(drive, stim, Clock()))  # type: ignore[arg-type]
    timeout_s = MOTOR_MODELS[protocol.rig.exo.motor_model].command_timeout_s
    assert sup.drive_command_timeout_s == timeout_s == pytest.approx(0.1)


@pytest.mark.parametrize(
    ("pw_us", "ok"),
    [(0.0, True), (10.0, False), (20.0, True), (50.0, True), (50.5, True), (51.0, False), (600.0, False)],
)
def test_a_single_pulse_has_the_same_limits_as_a_train(protocol: Protocol, pw_us: float, ok: bool) -> None:
    sup, drive, stim = _supervisor(protocol, _state(0.0))
    sup.set_subject_limits({"biceps": 50e-6, "triceps": 50e-6}, {})
    sup.arm(40.0)
    if ok:
        sup.single_pulse("biceps", pw_us * 1e-6)
        sent = [c[1] for c in stim.calls if c[0] == "single"]
        assert sent == [("biceps", pytest.approx(math.floor(pw_us) * 1e-6, abs=1e-12))]
    else:
        with pytest.raises(SafetyStop, match="pw-limit"):
            sup.single_pulse("biceps", pw_us * 1e-6)
        assert not [c for c in stim.calls if c[0] == "single"]
        _tripped(sup, drive, stim, "pw-limit")


def test_a_current_above_any_ceiling_never_arms(protocol: Protocol) -> None:
    sup, drive, stim = _supervisor(protocol, _state(0.0))
    sup.set_subject_limits({}, {"biceps": 0.050, "triceps": 0.060})  # calibrated at 50 mA, protocol says 60
    with pytest.raises(SafetyStop, match="current-limit"):
        sup.arm(40.0)
    assert not [c for c in stim.calls if c[0] == "configure"]
    _tripped(sup, drive, stim, "current-limit")


def test_the_safety_layer_imports_the_device_interfaces_but_not_the_simulator() -> None:
    import subprocess
    import sys

    script = "import sys, fesexo.safety, fesexo.loop; print(sorted(m for m in sys.modules if 'fesexo' in m))"
    loaded = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout
    assert "fesexo.hardware.interfaces" in loaded
    assert "fesexo.hardware.sim" not in loaded and "fesexo.hardware.connect" not in loaded
