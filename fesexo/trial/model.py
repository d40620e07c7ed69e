"""The controllers' model of a subject, rebuilt from a calibrated session file (numbers only)."""

from __future__ import annotations

from fesexo.calibration.gravity import GravityModel
from fesexo.calibration.recruitment import RecruitmentCurve
from fesexo.calibration.torque_map import TorqueMap
from fesexo.dynamics import PlantParams, arm_inertia_kgm2
from fesexo.errors import ConfigError
from fesexo.protocol import Protocol
from fesexo.session.store import Session
from fesexo.trial.runner import SubjectModel


def load_subject_model(session: Session, protocol: Protocol) -> SubjectModel:
    """Gravity, recruitment curves and torque maps from the session; refuses an incomplete calibration."""
    missing = session.steps_missing()
    if missing:
        raise ConfigError(
            f"{session.subject_id} is not fully calibrated: missing {', '.join(missing)}",
            hint=f"run: fesexo calibrate --subject {session.subject_id} --step {missing[0]}",
        )
    subject = session.subject()
    gravity = GravityModel.from_dict(session.gravity_fit())
    fits = session.recruitment_fits()
    curves = {m: RecruitmentCurve.from_dict(fits[m]) for m in ("biceps", "triceps")}
    records = session.torque_maps()
    maps = {
        m: TorqueMap.from_dict(
            {**records[m].fit, "theta_rad": records[m].theta_rad, "max_torque_nm": records[m].max_torque_nm}
        )
        for m in ("biceps", "triceps")
    }
    cm = protocol.control.model
    inertia = cm.exo_inertia_kgm2 + arm_inertia_kgm2(
        cm.arm_mass_kg, float(subject["forearm_circumference_m"]), float(subject["forearm_length_m"])
    )
    plant = PlantParams(
        inertia,
        gravity.gravity_gain_nm,
        gravity.theta_rest_rad,
        cm.friction_kinetic_nm,
        cm.friction_viscous_nms,
    )
    return SubjectModel(plant, curves, maps, gravity.theta_rest_rad)
