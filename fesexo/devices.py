"""Catalogue of the devices fesexo can drive: their names and hard limits, each with its source.

The protocol validator, the drivers, the simulated devices and the safety supervisor all read these
tables, so a device's limits are written down exactly once. Conversions from SI to a device's
integer steps live here too and always round toward zero: the value the supervisor checks is the
value the wire carries, and quantization can never raise a current or a pulse width.

Sources (docs/devices.md gives the full audit):

- [AK-MAN] CubeMars, *AK Series Actuator Driver Manual* V1.0.8, §5.3 "MIT power mode
  communication protocol", table of value ranges per module (p. 50).
- [AK-SPEC] CubeMars product specifications of each AK module (peak torque).
- [SM2] Hasomed/ScienceMode, *ScienceMode2* device table (README of the ScienceMode2
  repository): current 0–126 mA at 1 kΩ in 2 mA steps; pulse width 0 or 20–500 µs in 1 µs
  steps; up to 40 Hz on all 8 channels; 10–24 ms from command to stimulation.
- [SM2-PROT] Hasomed, *ScienceMode2 – Description and Protocol* v1.24 (2012-12-12): 460800
  baud 8E1 link settings; StartChannelListMode "if (pw < 20) then pw = 20"; watchdog 1200 ms;
  maximum response time 100 ms; main stimulation interval ≥ 8 ms.
- [UECU] Case Western Reserve University, *Stand-alone Operation of Surface Stim Board* and *How
  to Operate Serial Port Communication With The Stim Board* (M. Brodnik): 9600 baud; pulse width
  and amplitude are one byte each, in µs and mA; channel setup example amplitude limit 0x64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

_EPS_STEPS = 1e-9  # a value within 1e-9 of a step counts as on it (binary floats of 66e-3 etc.)


@dataclass(frozen=True)
class MotorModel:
    """A CubeMars AK-series drive: the MIT-mode field ranges [AK-MAN] and its peak torque [AK-SPEC].

    The field ranges are what the 16/12-bit fields of a command span (the codec needs them exactly);
    the peak torque is what the motor can physically deliver, which the protocol's torque limit must
    not exceed.
    """

    name: str
    position_max_rad: float  # [AK-MAN] ±12.5 rad for every module
    velocity_max_rad_s: float  # [AK-MAN]
    torque_max_nm: float  # [AK-MAN] the torque field's range
    peak_torque_nm: float  # [AK-SPEC]
    kp_max: float = 500.0  # [AK-MAN] 0–500
    kd_max: float = 5.0  # [AK-MAN] 0–5
    # how long the drive keeps its torque without a command before it drops it: *assumed*, AK-MAN does
    # not state the MIT-mode firmware's timeout (docs/devices.md, "The command timeout")
    command_timeout_s: float = 0.1

    @property
    def torque_limit_nm(self) -> float:
        """The most torque the drive can be asked for and deliver: its field range and its peak."""
        return min(self.torque_max_nm, self.peak_torque_nm)


MOTOR_MODELS: dict[str, MotorModel] = {
    m.name: m
    for m in (
        # name, position, velocity [AK-MAN], torque field [AK-MAN], peak torque [AK-SPEC]
        MotorModel("AK80-9", 12.5, 50.0, 18.0, 18.0),
        MotorModel("AK60-6", 12.5, 45.0, 15.0, 9.0),
        MotorModel("AK70-10", 12.5, 50.0, 25.0, 24.8),
        MotorModel("AK80-6", 12.5, 76.0, 12.0, 12.0),
        MotorModel("AK10-9", 12.5, 50.0, 65.0, 48.0),
    )
}


@dataclass(frozen=True)
class StimulatorModel:
    """Hard limits and link settings of a stimulator, and its SI ⇄ wire conversions."""

    name: str
    description: str
    pulse_width_min_s: float  # smallest non-zero pulse width the device delivers
    pulse_width_max_s: float
    pulse_width_step_s: float
    current_max_a: float
    current_step_a: float
    frequency_max_hz: float | None  # None: the documentation states no maximum
    baudrate: int
    channels: int
    # from a stimulation command's arrival to its execution, (shortest, longest); None: not documented
    command_latency_s: tuple[float, float] | None = None

    def current_steps(self, current_a: float) -> int:
        """The current as the device's integer steps, rounded toward zero (never up)."""
        return _steps_toward_zero(current_a, self.current_step_a)

    def quantize_current_a(self, current_a: float) -> float:
        """The current the device will deliver for this request (A)."""
        return self.current_steps(current_a) * self.current_step_a

    def current_ma_on_wire(self, current_a: float) -> int:
        """The whole mA the device's frame carries for this current (rounded toward zero)."""
        return round(self.current_steps(current_a) * self.current_step_a * 1e3)

    def pulse_width_steps(self, pw_s: float) -> int:
        """The pulse width as the device's integer steps, rounded toward zero (never up)."""
        return _steps_toward_zero(pw_s, self.pulse_width_step_s)

    def pulse_width_us_on_wire(self, pw_s: float) -> int:
        """The whole µs the device's frame carries for this pulse width (rounded toward zero)."""
        return round(self.pulse_width_steps(pw_s) * self.pulse_width_step_s * 1e6)

    def quantize_pulse_width_s(self, pw_s: float) -> float:
        """The pulse width the wire will carry for this request (s)."""
        return self.pulse_width_steps(pw_s) * self.pulse_width_step_s

    def pulse_width_allowed(self, pw_s: float) -> bool:
        """0 (off) or within [min, max]: what the device delivers as asked."""
        return pw_s == 0.0 or self.pulse_width_min_s - 1e-12 <= pw_s <= self.pulse_width_max_s + 1e-12


def _steps_toward_zero(value: float, step: float) -> int:
    if value != value:
        raise ValueError("NaN has no device steps")
    return math.floor(value / step + _EPS_STEPS) if value >= 0 else -math.floor(-value / step + _EPS_STEPS)


STIMULATOR_MODELS: dict[str, StimulatorModel] = {
    s.name: s
    for s in (
        StimulatorModel(
            "rehastim2",
            "Hasomed RehaStim 2, ScienceMode 2",
            pulse_width_min_s=20e-6,  # [SM2] 0 or 20–500 µs ([SM2-PROT]: the device raises 1–19 µs to 20)
            pulse_width_max_s=500e-6,  # [SM2]
            pulse_width_step_s=1e-6,  # [SM2] 1 µs steps
            current_max_a=0.126,  # [SM2] 0–126 mA at 1 kΩ (the 130 mA of [SM2-PROT] is not reached)
            current_step_a=0.002,  # [SM2] 2 mA steps
            frequency_max_hz=50.0,  # [SM2-PROT] Table 1: 1–50 Hz for 8 channels
            baudrate=460800,  # [SM2-PROT] 460800 baud, 8E1
            channels=8,  # [SM2]
            command_latency_s=(0.010, 0.024),  # [SM2] "latency in the execution of stim. commands 10–24 ms"
        ),
        StimulatorModel(
            "uecu",
            "Case Western UECU surface stimulator",
            pulse_width_min_s=1e-6,  # [UECU] one byte in µs; no minimum documented
            pulse_width_max_s=255e-6,  # [UECU] one byte in µs
            pulse_width_step_s=1e-6,  # [UECU] whole µs
            current_max_a=0.100,  # [UECU] the documented channel setup's amplitude limit (0x64 mA)
            current_step_a=0.001,  # [UECU] whole mA
            frequency_max_hz=None,  # [UECU] no maximum documented (the protocol's own range applies)
            baudrate=9600,  # [UECU] 9600 baud 8N1
            channels=8,  # [UECU] eight surface channels
        ),
    )
}
