"""The subject model a perfect calibration would give: built from the virtual subject's hidden truth.

Tests of estimators that run on top of calibration (the online FES gain) use it so the truth they are
held to is unambiguous: with this model the gain on R(θ) that FES delivers is exactly the muscle's
torque scale (fatigue × the trial's drift), which the simulator records.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from fesexo.calibration.procedures import ArmedRig
from fesexo.calibration.recruitment import RecruitmentCurve
from fesexo.calibration.torque_map import TorqueMap
from fesexo.devices import STIMULATOR_MODELS
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.hardware.sim.subject import MuscleTruth, VirtualSubject
from fesexo.protocol import Protocol
from fesexo.safety import Supervisor
from fesexo.trial.runner import SubjectModel, TrialData, run_trial
from fesexo.trial.trajectory import Trajectory, load_trajectory
from fesexo.workflow.rig import connected_rig

MAP_ANGLES_RAD = np.radians(np.linspace(-65.0, 20.0, 8))


def _curve(
    truth: MuscleTruth, current_a: float, pulse_wait_s: float, pw_device_min_s: float
) -> RecruitmentCurve:
    """truth.recruitment(pw, I) = σ(pw I/I₀ − p₀) / σ(span): in x = pw − p₀ I₀/I a sigmoid of steepness
    b I/I₀ and midpoint c I₀/I, normalized at the comfort limit as calibration normalizes it."""
    scale = current_a / truth.nominal_current_a
    threshold = truth.pw_threshold_s / scale
    return RecruitmentCurve(
        pw_min_s=max(threshold + 1e-7, pw_device_min_s),  # calibration's pw_min: the device's least
        pw_max_s=truth.comfort_pw_at(current_a),
        current_a=current_a,
        time_to_peak_s=truth.time_to_peak_s,
        delay_s=truth.delay_s + pulse_wait_s,
        a_nm=1.0,
        b_per_s=truth.steepness_per_s * scale,
        c_s=truth.midpoint_s / scale,
        threshold_s=threshold,
        fit_rms_nm=0.0,
    )


def exact_model(subject: VirtualSubject, protocol: Protocol, map_scale: float = 1.0) -> SubjectModel:
    """Plant, recruitment curves and torque maps as they truly are; the delay includes the mean wait
    for the stimulator's next pulse (calibration measures it from the command, so it includes it).
    ``map_scale``: a torque map that many times the truth (a calibration that was off)."""
    pulse_wait_s = 0.5 / protocol.stimulation.frequency_hz
    curves, maps = {}, {}
    for name, truth in subject.muscles.items():
        current = protocol.rig.stimulator.current_a[name]
        device_min = STIMULATOR_MODELS[protocol.rig.stimulator.kind].pulse_width_min_s
        curves[name] = _curve(truth, current, pulse_wait_s, device_min)
        full = truth.recruitment(curves[name].pw_max_s, current)
        torque = [map_scale * truth.sign * full * truth.max_torque_nm(float(t)) for t in MAP_ANGLES_RAD]
        maps[name] = TorqueMap(sign=truth.sign).fit(MAP_ANGLES_RAD, np.array(torque))
    return SubjectModel(subject.plant().inside_stops, curves, maps, subject.theta_rest_rad)


@dataclass
class ExactRig:
    """An armed simulated rig, zeroed exactly, with the model a perfect calibration would give."""

    sim: SimulatedRig
    supervisor: Supervisor
    rig: ArmedRig
    model: SubjectModel
    trajectory: Trajectory

    @property
    def start_rad(self) -> float:
        """Where the trajectory starts."""
        return float(self.trajectory.sample(1000.0)["theta_d"][0])


@contextmanager
def exact_rig(protocol: Protocol, subject: str, map_scale: float = 1.0) -> Iterator[ExactRig]:
    """The simulated rig of ``subject`` armed for trials on its exact model (``map_scale`` times the
    true torque map); released on the way out."""
    with connected_rig(protocol, subject) as (sim, devices, sup):
        assert sim is not None
        model = exact_model(sim.subject, protocol, map_scale=map_scale)
        devices.exo.zero = sim.exact_zero
        trajectory = load_trajectory(
            protocol.trajectory, protocol.safety, rest_angle_rad=model.theta_rest_rad
        )
        sup.arm(protocol.stimulation.frequency_hz)
        yield ExactRig(sim, sup, ArmedRig(protocol, sup, paced=False), model, trajectory)
        sup.release()


def exact_trial(
    protocol: Protocol, condition: str, subject: str = "S71", map_scale: float = 1.0
) -> TrialData:
    """One trial of ``condition`` on a virtual subject with the model a perfect calibration would give
    (``map_scale`` times the true torque map), the joint zeroed exactly; no session file."""
    with exact_rig(protocol, subject, map_scale) as r:
        r.rig.move(r.start_rad, 1.0)
        r.sim.body.start_trial(0)
        return run_trial(protocol, r.supervisor, r.rig.loop, condition, r.model, r.trajectory)
