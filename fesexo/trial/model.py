"""The controllers' model of a subject, rebuilt from a calibrated session file (numbers only)."""

from __future__ import annotations

from pathlib import Path

from fesexo.calibration.gravity import GravityModel
from fesexo.calibration.recruitment import RecruitmentCurve
from fesexo.calibration.torque_map import TorqueMap
from fesexo.dynamics import PlantParams, arm_inertia_kgm2
from fesexo.errors import ConfigError
from fesexo.protocol import Protocol
from fesexo.session.store import STEPS, open_session, read_tree, steps_done
from fesexo.trial.runner import SubjectModel


def load_subject_model(path: Path, subject_id: str, protocol: Protocol) -> SubjectModel:
    """Gravity, recruitment curves and torque maps from the session; refuses an incomplete calibration."""
    with open_session(path, subject_id) as f:
        done = steps_done(f)
        missing = [s for s in STEPS if s not in done]
        if missing:
            raise ConfigError(
                f"{subject_id} is not fully calibrated: missing {', '.join(missing)}",
                hint=f"run: fesexo calibrate --subject {subject_id} --step {missing[0]}",
            )
        subject = read_tree(f["subject"])
        gravity = GravityModel.from_dict(read_tree(f["calibration/gravity/fit"]))
        curves = {
            m: RecruitmentCurve.from_dict(read_tree(f[f"calibration/recruitment/{m}/fit"]))
            for m in ("biceps", "triceps")
        }
        maps = {}
        for m in ("biceps", "triceps"):
            g = f[f"calibration/torque_map/{m}"]
            maps[m] = TorqueMap.from_dict(
                {**read_tree(g["fit"]), "theta_rad": g["theta"][()], "max_torque_nm": g["max_torque"][()]}
            )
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
