"""The joint's zero: taken at a reference posture the operator confirms, checked before every arming.

The drive loses its origin at a power-up, so the session keeps the drive's reading at the protocol's
reference posture (the zeroing step, first of calibration). Every later connection (a calibration
resumed, ``fesexo run``) has the operator put the arm back at that posture and compares: a drive that
reads off the stored zero by more than the protocol's tolerance was power-cycled or its transmission
slipped, and the rig refuses to arm until the joint is zeroed again.
"""

from __future__ import annotations

import math
import statistics

from fesexo.devices import MOTOR_MODELS
from fesexo.errors import CalibrationError, JointZeroError, OperatorStop
from fesexo.hardware.interfaces import Devices
from fesexo.hardware.joint import JointZero
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.protocol import Protocol
from fesexo.safety import Supervisor
from fesexo.session.store import Session
from fesexo.workflow.operator import Operator

READINGS = 20  # drive replies averaged at the reference posture
STILL_SPREAD_RAD = math.radians(0.5)  # readings spread wider than this: the arm was not held still


def _at_reference(
    protocol: Protocol, devices: Devices, sim: SimulatedRig | None, operator: Operator
) -> list[float]:
    """The operator puts the relaxed arm at the reference posture (the motor released); the drive's
    readings there, in its own terms."""
    ref_deg = math.degrees(protocol.rig.exo.reference_posture_rad)
    where = "a right angle" if ref_deg == 0 else f"{ref_deg:g}° from a right angle (flexion positive)"
    question = (
        f"motor released: hold the elbow still at the reference posture, {where} (set it with a "
        "goniometer or the exo's reference mark); ready?"
    )
    if sim is not None:  # the virtual subject's arm is put there by the simulated operator's hands
        with sim.arm_held_at(protocol.rig.exo.reference_posture_rad):
            operator.say(f"simulated rig: the arm is held at the reference posture, {where}")
            readings = devices.exo.read_positions_rad(READINGS)
    elif not operator.confirm(question, default=True):
        raise OperatorStop(
            "the joint was not put at the reference posture",
            hint="rerun the command when the arm can be held at the reference posture",
        )
    else:
        readings = devices.exo.read_positions_rad(READINGS)
    if max(readings) - min(readings) > STILL_SPREAD_RAD:
        raise CalibrationError(
            f"the drive's readings at the reference posture spread over "
            f"{math.degrees(max(readings) - min(readings)):.2f}°: the arm was moving",
            hint="hold the arm still at the reference posture and repeat",
        )
    return readings


def take_zero(
    protocol: Protocol, devices: Devices, sim: SimulatedRig | None, operator: Operator
) -> tuple[JointZero, float]:
    """The zeroing step: the drive's mean reading at the reference posture as the joint's zero (and
    the readings' spread), refused if the joint's range would not fit the drive's positions."""
    readings = _at_reference(protocol, devices, sim, operator)
    exo, safety = protocol.rig.exo, protocol.safety
    zero = JointZero.at_reference(exo, statistics.fmean(readings))
    model = MOTOR_MODELS[exo.motor_model]
    if not zero.joint_range_fits(safety.joint_min_rad, safety.joint_max_rad, model.position_max_rad):
        raise CalibrationError(
            f"from this zero the joint's range reaches past the {model.name}'s ±{model.position_max_rad:g} "
            "rad of position",
            hint="set the drive's own zero near the reference posture with the manufacturer's tool, "
            "then zero again",
        )
    return zero, max(readings) - min(readings)


def check_zero(
    protocol: Protocol,
    devices: Devices,
    supervisor: Supervisor,
    zero: JointZero,
    sim: SimulatedRig | None,
    operator: Operator,
    subject: str,
) -> float:
    """Before arming: the drive at the reference posture must read the stored zero within the
    protocol's tolerance; then the drive works on the joint. Returns the discrepancy (rad)."""
    exo = protocol.rig.exo
    rezero = (
        f"put the arm at the reference posture, then: fesexo calibrate --subject {subject} --step zero --redo"
    )
    if not zero.matches(exo):
        raise JointZeroError(
            "the session's joint zero was taken with another transmission or reference posture",
            hint=rezero,
        )
    readings = _at_reference(protocol, devices, sim, operator)
    off_rad = zero.joint_rad(statistics.fmean(readings)) - exo.reference_posture_rad
    detail = (
        f"at the reference posture the drive reads {math.degrees(off_rad):+.2f}° from the session's zero "
        f"(tolerance ±{math.degrees(exo.zero_tolerance_rad):g}°)"
    )
    if abs(off_rad) > exo.zero_tolerance_rad:
        supervisor.record("joint-zero", f"{detail}: refused to arm")
        raise JointZeroError(
            f"{detail}: the drive lost its zero (a power cycle) or the transmission slipped; refusing to arm",
            hint=rezero,
        )
    supervisor.record("joint-zero", detail)
    devices.exo.zero = zero
    return off_rad


def check_session_zero(
    session: Session,
    protocol: Protocol,
    devices: Devices,
    supervisor: Supervisor,
    sim: SimulatedRig | None,
    operator: Operator,
) -> float:
    """check_zero against the zero the session's zeroing step stored."""
    zero = JointZero.from_dict(session.joint_zero())
    return check_zero(protocol, devices, supervisor, zero, sim, operator, session.subject_id)
