"""The elbow joint as its drive sees it: transmission ratio, direction, and the zero of one power-up.

A drive reports its own output shaft: behind a transmission (a belt, a cable, a second gear) the
joint turns ``1 / ratio`` as far, possibly the other way, and the drive's position origin is wherever
it powered up (an AK's encoder sits on the rotor, behind its planetary gear: the turn count is lost
at power-up). A ``JointZero`` pairs the drive's reading at a reference posture the operator
confirmed with that posture's joint angle; from it every reading maps onto the joint and every joint
torque onto the drive. Everything above the drive (the supervisor's limits, the controllers, the
session's data) works on the joint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from fesexo.protocol import ExoRig


def drive_rad_of(
    joint_rad: float, ratio: float, direction: float, reference_rad: float, drive_rad_at_reference: float
) -> float:
    """The drive's position at this joint angle (JointZero.drive_rad, on plain numbers: the simulated
    drive's compiled frame computes it too)."""
    return drive_rad_at_reference + direction * ratio * (joint_rad - reference_rad)


def drive_velocity_of(joint_rad_s: float, ratio: float, direction: float) -> float:
    return direction * ratio * joint_rad_s


def joint_torque_of(drive_torque_nm: float, ratio: float, direction: float) -> float:
    return direction * ratio * drive_torque_nm


def drive_torque_of(joint_torque_nm: float, ratio: float, direction: float) -> float:
    return direction * joint_torque_nm / ratio


@dataclass(frozen=True)
class JointZero:
    """The drive-to-joint mapping of one power-up of the drive (SI units)."""

    transmission_ratio: float  # drive output radians per joint radian
    direction: int  # +1: the drive's positive rotation flexes the elbow
    reference_rad: float  # the joint angle of the reference posture
    drive_rad_at_reference: float  # the drive's position reading at that posture

    @classmethod
    def at_reference(cls, exo: ExoRig, drive_rad: float) -> JointZero:
        """The zero from a drive reading taken at the protocol's reference posture."""
        return cls(exo.transmission_ratio, exo.direction, exo.reference_posture_rad, drive_rad)

    def joint_rad(self, drive_rad: float) -> float:
        return self.reference_rad + self.direction * (drive_rad - self.drive_rad_at_reference) / (
            self.transmission_ratio
        )

    def drive_rad(self, joint_rad: float) -> float:
        return drive_rad_of(
            joint_rad,
            self.transmission_ratio,
            self.direction,
            self.reference_rad,
            self.drive_rad_at_reference,
        )

    def joint_velocity_rad_s(self, drive_rad_s: float) -> float:
        return self.direction * drive_rad_s / self.transmission_ratio

    def drive_velocity_rad_s(self, joint_rad_s: float) -> float:
        return drive_velocity_of(joint_rad_s, self.transmission_ratio, self.direction)

    def joint_torque_nm(self, drive_torque_nm: float) -> float:
        return joint_torque_of(drive_torque_nm, self.transmission_ratio, self.direction)

    def drive_torque_nm(self, joint_torque_nm: float) -> float:
        return drive_torque_of(joint_torque_nm, self.transmission_ratio, self.direction)

    def matches(self, exo: ExoRig) -> bool:
        """Whether the zero was taken with this protocol's transmission and reference posture."""
        return (self.transmission_ratio, self.direction, self.reference_rad) == (
            exo.transmission_ratio,
            exo.direction,
            exo.reference_posture_rad,
        )

    def joint_range_fits(self, joint_min_rad: float, joint_max_rad: float, position_max_rad: float) -> bool:
        """Whether the whole joint range maps inside the drive's reportable positions (±position_max)."""
        ends = (self.drive_rad(joint_min_rad), self.drive_rad(joint_max_rad))
        return all(math.isfinite(p) and abs(p) <= position_max_rad for p in ends)

    def to_dict(self) -> dict[str, Any]:
        return {
            "transmission_ratio": self.transmission_ratio,
            "direction": self.direction,
            "reference_rad": self.reference_rad,
            "drive_rad_at_reference": self.drive_rad_at_reference,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> JointZero:
        return cls(
            float(d["transmission_ratio"]),
            int(d["direction"]),
            float(d["reference_rad"]),
            float(d["drive_rad_at_reference"]),
        )
