"""One whole trial in the fast suite: the 1 kHz loop through the drivers, the supervisor and the
simulated devices, along the full cup task, with a model calibration could have produced.

The model is written down by hand (a typical arm, typical recruitment curves and torque maps), not
read from the virtual subject's truth: a controller must cope with a model that is only roughly right.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fesexo.calibration.procedures import ArmedRig
from fesexo.calibration.recruitment import RecruitmentCurve
from fesexo.calibration.torque_map import TorqueMap
from fesexo.dynamics import PlantParams, arm_inertia_kgm2
from fesexo.hardware.connect import open_devices
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.protocol import Protocol
from fesexo.safety import supervise
from fesexo.trial.runner import SubjectModel, TrialData, run_trial
from fesexo.trial.trajectory import Trajectory, load_trajectory


def rough_model(protocol: Protocol) -> SubjectModel:
    cm = protocol.control.model
    rest = math.radians(-40.0)
    inertia = cm.exo_inertia_kgm2 + arm_inertia_kgm2(cm.arm_mass_kg, 0.26, 0.30)
    plant = PlantParams(inertia, 2.5, rest, cm.friction_kinetic_nm, cm.friction_viscous_nms)
    pw = np.linspace(25e-6, 55e-6, 200)
    curves = {}
    for muscle in ("biceps", "triceps"):
        torque = 1.0 / (1.0 + np.exp(-0.3e6 * (pw - 38e-6)))
        curve = RecruitmentCurve(
            pw_min_s=25e-6, pw_max_s=55e-6, current_a=0.060, time_to_peak_s=0.09, delay_s=0.03
        )
        curves[muscle] = curve.fit(pw, torque - torque[0])
    theta = np.radians(np.tile(np.linspace(-65.0, 20.0, 8), 3))
    maps = {
        "biceps": TorqueMap(sign=1.0).fit(theta, 1.5 - 0.4 * (theta - 0.1) ** 2),
        "triceps": TorqueMap(sign=-1.0).fit(theta, -(1.0 - 0.3 * (theta + 0.6) ** 2)),
    }
    return SubjectModel(plant, curves, maps, rest)


def trial_on_rig(protocol: Protocol, condition: str, subject: str = "S09") -> tuple[TrialData, Trajectory]:
    """One trial of a condition on a fresh simulated rig, with the rough model."""
    model = rough_model(protocol)
    trajectory = load_trajectory(protocol.trajectory, protocol.safety, rest_angle_rad=model.theta_rest_rad)
    with SimulatedRig(protocol, subject) as rig:
        devices = open_devices(protocol, rig, zero=rig.exact_zero)
        try:
            sup = supervise(protocol, devices, pw_max_s={m: c.pw_max_s for m, c in model.curves.items()})
            sup.arm(protocol.stimulation.frequency_hz)
            cal = ArmedRig(protocol, sup, paced=False)
            cal.move(model.theta_rest_rad, 2.0)
            rig.body.start_trial(0)
            data = run_trial(protocol, sup, cal.loop, condition, model, trajectory)
            sup.release()
        finally:
            devices.close()
    return data, trajectory


@pytest.mark.parametrize("condition", ["pd-fes", "mpc-fes"])
def test_a_whole_trial_runs_through_the_rig_and_stays_in_the_envelope(
    protocol: Protocol, condition: str
) -> None:
    data, trajectory = trial_on_rig(protocol, condition)
    assert data.status == "complete"
    assert len(data.t) == round(trajectory.duration_s / protocol.control.loop_period_s) + 1  # both ends
    assert data.rms_error_deg < 3.0  # a rough model still tracks the cup task
    assert np.all(np.abs(data.tau_exo) <= protocol.safety.exo_torque_max_nm + 1e-9)
    for pw in (data.pw_biceps, data.pw_triceps):
        assert np.all((pw == 0.0) | ((pw >= 20e-6 - 1e-12) & (pw <= 55e-6 + 1e-12)))
    assert np.max(data.pw_biceps) > 0.0 or np.max(data.pw_triceps) > 0.0  # FES took part
