"""Catalogue of the devices fesexo can drive: their names and hard limits.

The protocol validator, the codecs and the safety supervisor all read these tables, so a
device's limits are written down exactly once.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class MotorModel:
    """Value ranges of a CubeMars AK-series drive in MIT mode (what the 16/12-bit fields span)."""

    name: str
    position_max_rad: float
    velocity_max_rad_s: float
    torque_max_nm: float
    kp_max: float = 500.0
    kd_max: float = 5.0


MOTOR_MODELS: dict[str, MotorModel] = {
    m.name: m
    for m in (
        MotorModel("AK80-9", 12.5, 50.0, 18.0),
        MotorModel("AK60-6", 12.5, 45.0, 15.0),
        MotorModel("AK70-10", 12.5, 50.0, 25.0),
        MotorModel("AK80-6", 12.5, 76.0, 12.0),
        MotorModel("AK10-9", 12.5, 50.0, 65.0),
    )
}


@dataclass(frozen=True)
class StimulatorModel:
    """Hard limits and link settings of a stimulator."""

    name: str
    description: str
    pulse_width_min_s: float  # smallest non-zero pulse width the device accepts
    pulse_width_max_s: float
    current_max_a: float
    current_step_a: float
    baudrate: int
    channels: int


STIMULATOR_MODELS: dict[str, StimulatorModel] = {
    s.name: s
    for s in (
        StimulatorModel(
            "rehastim2", "Hasomed RehaStim 2, ScienceMode 2", 20e-6, 500e-6, 0.130, 0.002, 460800, 8
        ),
        StimulatorModel("uecu", "Case Western UECU surface stimulator", 1e-6, 255e-6, 0.100, 0.001, 9600, 8),
    )
}
