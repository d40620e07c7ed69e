"""The simulated drive answers a set-point in lockstep with one compiled call
(fesexo.hardware.sim.drive_frame); it must answer exactly as its Python path does, reply bytes and
body alike, through every kind of frame and fault between them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fesexo.hardware.connect import open_devices
from fesexo.hardware.cubemars import ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, MotorCommand, MotorFault
from fesexo.hardware.exo_can import MotorFaultError
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.protocol import Protocol
from fesexo.safety import supervise


def _drive(protocol: Protocol, compiled: bool) -> list[tuple[object, ...]]:
    """One scripted session of frames, faults and stimulation; what the host and the body saw."""
    seen: list[tuple[object, ...]] = []
    with SimulatedRig(protocol, "S07") as rig:
        rig.motor._compiled = rig.motor._compiled and compiled
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        try:
            exo = devices.exo
            supervisor = supervise(protocol, devices)
            supervisor.arm(protocol.stimulation.frequency_hz)  # the drive enabled, the stimulator set up
            rng = np.random.default_rng(7)
            for k in range(1500):
                if k % 100 == 0:
                    supervisor.set_pulse_widths({"biceps": float(rng.uniform(20e-6, 300e-6)), "triceps": 0.0})
                if k % 100 == 50:  # a single pulse: the drive's frame ends it after its pulse period
                    supervisor.single_pulse("triceps", float(rng.uniform(20e-6, 300e-6)))
                if k == 400:
                    rig.motor.faults.freeze = True
                if k == 450:
                    rig.motor.faults.freeze = False
                if k == 700:
                    exo.disable()
                    exo.enable()
                if k == 900:
                    rig.motor.faults.error_code = MotorFault.OVER_TEMPERATURE
                    with pytest.raises(MotorFaultError):
                        exo.command_torque(0.0)
                    rig.motor.faults.error_code = MotorFault.NONE
                if k % 3 == 0:  # an impedance set-point in the drive's own terms
                    theta = float(rng.uniform(-1.0, 0.3))
                    exo.command(
                        MotorCommand(theta, 0.0, float(rng.uniform(0, 40)), float(rng.uniform(0, 2)), 0.1)
                    )
                else:
                    exo.command_torque(float(rng.uniform(-3.0, 3.0)) + math.sin(k / 30.0))
                body = rig.body
                state = (body.theta_rad, body.link_theta_rad, body.time_s, body.fes_torque_nm(),
                         rig.outputs.muscle_outputs(body.time_s))  # fmt: skip
                seen.append((exo.last_reply, exo.last_reply_s, rig.motor.setpoint, *state))
        finally:
            devices.close()
    return seen


@pytest.mark.parametrize("geared", [False, True])
def test_the_compiled_set_point_answers_exactly_as_the_python_path(protocol: Protocol, geared: bool) -> None:
    if geared:  # a transmission that turns the other way: the mount's every mapping
        protocol = protocol.derive({"rig.exo.transmission_ratio": 2.5, "rig.exo.direction": -1})
    compiled, python = _drive(protocol, compiled=True), _drive(protocol, compiled=False)
    assert len(compiled) == len(python) == 1500
    for frame, (a, b) in enumerate(zip(compiled, python, strict=True)):
        assert a == b, f"frame {frame} differs"


def test_the_compiled_path_answers_the_set_points_in_lockstep(protocol: Protocol) -> None:
    """The compiled frame is the one that answers (else the test above compares the slow path
    with itself): the Python path's set-point handling is never reached for plain set-points."""
    with SimulatedRig(protocol, "S07") as rig:
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        calls = []
        answer = rig.motor._answer
        rig.motor._answer = lambda data: (calls.append(bytes(data)), answer(data))[1]  # type: ignore[method-assign]
        try:
            supervise(protocol, devices).arm(protocol.stimulation.frequency_hz)
            for _ in range(50):
                devices.exo.command_torque(0.2)
            devices.exo.disable()  # a zero-torque set-point, then motor mode off
        finally:
            devices.close()
    assert calls == [ENTER_MOTOR_MODE, EXIT_MOTOR_MODE]  # only the special frames took the Python path
