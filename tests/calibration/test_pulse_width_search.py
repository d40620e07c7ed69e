"""The guided pulse-width search on a scripted arm: what it finds, and where it must stop."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import cast

import numpy as np
import pytest

from fesexo.calibration.procedures import ArmedRig, search_pulse_widths
from fesexo.errors import CalibrationError
from fesexo.hardware.cubemars import MotorFault
from fesexo.hardware.exo_can import JointState
from fesexo.loop import Recording
from fesexo.protocol import load_protocol
from fesexo.workflow.calibrate import _pulse_width_range
from fesexo.workflow.operator import Unattended

PERIOD_S = 1e-3


class ScriptedArm:
    """Stands for an ArmedRig: the exo's holding torque answers a pulse train with the muscle's torque
    at that pulse width (flexion +, so the exo holds against it with −)."""

    def __init__(self, torque_at_pw: Callable[[float], float]) -> None:
        self.torque_at_pw = torque_at_pw

    def hold(self, duration_s: float, pulses: Callable[[float, JointState], dict[str, float]] | None = None):  # type: ignore[no-untyped-def]
        n = round(duration_s / PERIOD_S)
        rec = Recording.empty(n)
        rec.t[:] = np.arange(n) * PERIOD_S
        if pulses is not None:
            state = JointState(0.0, 0.0, 0.0, 30, MotorFault.NONE)
            pw = np.array([pulses(float(t), state).get("biceps", 0.0) for t in rec.t])
            rec.tau_exo[:] = [-self.torque_at_pw(p) for p in pw]
        return rec

    def new_measurement(self) -> None:
        return None

    def rest(self, _duration_s: float) -> None:
        return None


def _search(arm: ScriptedArm, comfort_s: float) -> tuple[float, float]:
    s = load_protocol().calibration.recruitment
    return search_pulse_widths(
        arm,  # type: ignore[arg-type]
        "biceps",
        1.0,
        s,
        10e-6,
        500e-6,
        lambda _m, pw: pw <= comfort_s + 1e-12,
    )


def test_the_search_finds_the_first_measurable_pulse_width_and_the_comfort_limit() -> None:
    arm = ScriptedArm(lambda pw: 0.0 if pw < 23e-6 else 1.0)
    pw_min, pw_max = _search(arm, 40e-6)
    assert pw_min == pytest.approx(23e-6) and pw_max == pytest.approx(40e-6)


def test_torque_only_at_the_comfort_limit_is_one_clear_error_not_an_empty_range() -> None:
    # nothing to ramp over from 40 µs to 40 µs: the recruitment fit and the map would divide by zero
    arm = ScriptedArm(lambda pw: 0.0 if pw < 40e-6 else 1.0)
    with pytest.raises(CalibrationError) as raised:
        _search(arm, 40e-6)
    message = str(raised.value)
    assert (
        "only at the comfort limit 40 µs" in message
        and "rig.stimulator.current_ma.biceps" in raised.value.hint
    )


class Typing(Unattended):
    """An operator who types the pulse-width range: pw_min, then pw_max (µs)."""

    def __init__(self, *typed_us: float) -> None:
        super().__init__()
        self.typed = list(typed_us)

    def choose(self, question: str, options: Sequence[str], default: str) -> str:
        return "type"

    def number(self, question: str, default: float, lo: float, hi: float, unit: str) -> float:
        return self.typed.pop(0)


@pytest.mark.parametrize(
    ("pw_min_us", "pw_max_us", "warned"), [(43, 44, True), (43, 45, True), (43, 46, False), (20, 60, False)]
)
def test_a_range_of_too_few_pulse_widths_for_the_recruitment_curve_is_said_as_a_warning(
    pw_min_us: float, pw_max_us: float, warned: bool
) -> None:
    """The curve has four parameters: a ramp over fewer whole-µs pulse widths leaves its shape a guess
    (a subject whose comfort limit lies just above the first torque the exo can feel)."""
    operator = Typing(pw_min_us, pw_max_us)
    got = _pulse_width_range(load_protocol(), "biceps", cast(ArmedRig, None), None, operator, "S01")
    assert got == pytest.approx((pw_min_us * 1e-6, pw_max_us * 1e-6))
    warnings = [text for level, text in operator.said if level == "warning"]
    assert bool(warnings) == warned
    if warned:
        assert f"only {pw_max_us - pw_min_us + 1} pulse widths" in warnings[0]
        assert "fesexo calibrate --subject S01 --step recruitment --redo" in warnings[0]
