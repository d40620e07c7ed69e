"""The virtual subject: hidden true physiology of one person in the simulated exoskeleton.

Parameters are drawn reproducibly from (cohort seed, subject id) within the ranges of
docs/method.md §3. Only the simulator reads them; calibration must recover them from
measurements, and tests compare the estimates with ``to_dict()``.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Collection
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from scipy.optimize import brentq

from fesexo.dynamics import PlantParams, arm_inertia_kgm2, force_velocity
from fesexo.hardware.sim import physics

MUSCLE_SIGN = {"biceps": 1.0, "triceps": -1.0}  # biceps flexes (+), triceps extends (−)
GRAVITY_MPS2 = 9.81


@dataclass(frozen=True)
class MuscleTruth:
    """One stimulated muscle: recruitment, activation dynamics, torque-angle curve and fatigue."""

    name: str
    sign: float
    # recruitment sigmoid in x = pw_eff − threshold (docs/method.md §3)
    pw_threshold_s: float
    pw_saturation_span_s: float  # x at which the curve is normalized to 1
    steepness_per_s: float  # b
    midpoint_s: float  # c
    nominal_current_a: float  # current at which the curve above holds
    comfort_pw_s: float  # largest pw the subject accepts at the nominal current
    # activation dynamics
    delay_s: float
    time_to_peak_s: float
    # torque-angle curve
    peak_torque_nm: float
    peak_angle_rad: float
    width_rad: float
    floor_fraction: float
    # fatigue (Riener-Veltink type)
    fatigue_min: float
    fatigue_time_s: float
    recovery_time_s: float

    def recruitment(self, pw_s: float, current_a: float | None = None) -> float:
        """Fraction of the muscle recruited by one pulse of width pw_s (1 at threshold + span)."""
        current = self.nominal_current_a if current_a is None else current_a
        return float(
            physics.recruitment(
                pw_s,
                current,
                self.pw_threshold_s,
                self.pw_saturation_span_s,
                self.steepness_per_s,
                self.midpoint_s,
                self.nominal_current_a,
            )
        )

    def max_torque_nm(self, theta_rad: float) -> float:
        """Fresh muscle's torque magnitude at full recruitment at this elbow angle (> 0)."""
        return float(
            physics.max_torque(
                theta_rad, self.peak_torque_nm, self.peak_angle_rad, self.width_rad, self.floor_fraction
            )
        )

    def comfort_pw_at(self, current_a: float) -> float:
        """Comfort limit in pulse width at a given current (the limit is one of charge)."""
        return self.comfort_pw_s * self.nominal_current_a / current_a


@dataclass(frozen=True)
class ExoTruth:
    """The simulated exoskeleton joint: reflected inertia, friction, encoder, sensor noise."""

    inertia_kgm2: float
    friction_kinetic_nm: float
    friction_viscous_nms: float
    encoder_resolution_rad: float
    velocity_noise_rad_s: float
    torque_noise_nm: float


@dataclass(frozen=True)
class InterfaceTruth:
    """The compliant coupling of the exo's link to the forearm (cuff, straps, soft tissue): a
    torsional spring-damper about the elbow, from the cuff's translational stiffness at its lever arm.

    Translational stiffness 2.1–4.5 N/mm: Schiebl et al., "Quantification of the mechanical properties
    in the human–exoskeleton upper arm interface", Sensors 25(15):4605 (2025), 21 subjects. The cuff
    sits at 55–75 % of the forearm's length and the damping ratio is 0.2–0.4 (assumed: no published
    measurement of the interface's damping was found)."""

    translational_stiffness_n_per_m: float
    lever_arm_m: float
    damping_ratio: float

    @property
    def stiffness_nm_per_rad(self) -> float:
        return self.translational_stiffness_n_per_m * self.lever_arm_m**2


@dataclass(frozen=True)
class PassiveJointTruth:
    """The elbow's own passive torque (ligaments, capsule, stretched muscles): an elastic part that
    rises steeply toward each end of the range of motion, and a viscous part (effect passive_torque).

    The double-exponential form is that of the passive joint moments of Winters & Stark (IEEE TBME
    32:826, 1985) and Riener & Edrich (J Biomech 32:539, 1999); the elbow's passive moment was measured
    by Hayes & Hatze (Eur J Appl Physiol 37:265, 1977) and Engin & Chen (J Biomech Eng 109:318, 1987).
    The ranges drawn here (1–3 N·m at the ends, decaying over 8–15°, 0.05–0.15 N·m·s/rad) are assumed
    at the order of those measurements, not taken from one table (docs/virtual-arm.md). The mid-range
    stiffness (Wiegner & Watts 1986) is not added: the gravity model's ranges, fitted to real arms'
    holding torques, already hold it."""

    extension_torque_nm: float  # pushes toward flexion at full extension
    flexion_torque_nm: float  # pushes toward extension at full flexion
    decay_rad: float
    viscous_nms: float

    def torque_nm(self, theta_rad: float, theta_dot_rad_s: float) -> float:
        """Signed passive torque at this angle and velocity (flexion +)."""
        return float(
            physics.passive(
                theta_rad,
                theta_dot_rad_s,
                self.extension_torque_nm,
                self.flexion_torque_nm,
                self.decay_rad,
                self.viscous_nms,
            )
        )


@dataclass(frozen=True)
class TransmissionTruth:
    """The exo's gearbox beyond its Coulomb and viscous friction (effect transmission): static friction
    above the Coulomb level (the link sticks until the torque on it exceeds it), friction rising with
    the load it carries, and backlash between the rotor (where the encoder is) and the link.

    Load-dependent friction: Neurobionics Lab's identification of an AK80-9 against a torque cell
    (TMotorCANControl, derive_torque_constants.py: 0.071 N·m per A of q-axis current at a torque
    constant of 1.31 N·m/A, i.e. 5.4 % of the motor torque, beside 0.30 N·m Coulomb friction); 3–6 %
    here. The breakaway ratio (1.2–1.5 × Coulomb), the backlash (0.1–0.3°) and the rotor's reflected
    inertia (0.002–0.005 kg·m²) are assumed: no manufacturer figure for the AK80-6 was found."""

    breakaway_ratio: float  # static friction over the Coulomb friction
    load_friction_fraction: float  # friction per N·m of motor torque
    backlash_rad: float  # full play between the rotor side and the link
    rotor_inertia_kgm2: float  # the rotor and first gear stage, reflected to the output


@dataclass(frozen=True)
class DriveTruth:
    """What the drive reports and delivers (effect drive_estimates): its velocity is the difference
    of its encoder's readings averaged over a window, its torque the current times the datasheet's
    torque constant, while the motor delivers the true constant's torque with a ripple.

    Torque ratio (delivered over reported): Neurobionics Lab measured 0.63 on an AK80-9 against a
    torque cell (TMotorCANControl, mit_can.py, a_hat's torque-constant multiplier); 0.6–1.0 here. The
    ripple (1–3 % of the torque plus 0.005–0.02 N·m cogging, 126 periods a turn: 21 pole pairs × 6)
    and the velocity window (2–10 ms) are assumed: the AK manual documents neither."""

    torque_ratio: float
    ripple_fraction: float
    cogging_nm: float
    ripple_phase_rad: float
    velocity_window_steps: int  # control periods the velocity estimate averages over

    def delivered_nm(self, commanded_nm: float, rotor_theta_rad: float) -> float:
        """Torque the motor delivers for a commanded (reported) torque at this rotor angle."""
        return float(
            physics.delivered(
                commanded_nm,
                rotor_theta_rad,
                self.torque_ratio,
                self.ripple_fraction,
                self.cogging_nm,
                self.ripple_phase_rad,
            )
        )


@dataclass(frozen=True)
class FesVariabilityTruth:
    """How surface FES really behaves beyond the calibrated curve (effect fes_variability).

    Trial-to-trial variation of the evoked torque 5–10 % (coefficient of variation) and fast
    pulse-to-pulse variation 3–8 % (evoked-twitch test–retest ICC 0.80–0.95, Jenkins et al., Clin
    Physiol Funct Imaging 34:434, 2014; the CVs assumed at that level); a comfort limit at 60–90 % of
    full recruitment for about 30 % of subjects per muscle (assumed); current spread recruiting 0–10 %
    of the antagonist (assumed); Hill's force–velocity relation (Hill 1938; curvature a/F0 0.2–0.3,
    elbow maximum shortening velocity 10–15 rad/s, near Wilkie's elbow-flexor measurements, J Physiol
    110:249, 1950) with lengthening torque saturating at 1.5 × isometric (Katz 1939); post-activation
    potentiation up to 5–20 % (rising over 5–15 s of activity, decaying over 1–3 min; assumed at the
    level reviewed by Hodgson et al., Sports Med 35:585, 2005). The torque–angle curve and fatigue are
    in every body."""

    trial_cv: float
    pulse_cv: float
    pulse_noise_time_s: float
    comfort_fraction: dict[str, float]  # recruitment at the comfort limit (1: full recruitment)
    spread: dict[str, float]  # share of this muscle's channel's recruitment reaching the antagonist
    max_shortening_rad_s: float
    hill_curvature: float
    potentiation_max: float
    potentiation_rise_s: float
    potentiation_decay_s: float

    def force_velocity(self, shortening_rad_s: float) -> float:
        """Torque over isometric at this shortening velocity (negative: lengthening)."""
        return force_velocity(shortening_rad_s, self.max_shortening_rad_s, self.hill_curvature)


@dataclass(frozen=True)
class VirtualSubject:
    """True parameters of one virtual subject and its exoskeleton (hidden from calibration)."""

    subject_id: str
    cohort_seed: int
    arm_mass_kg: float
    forearm_length_m: float
    forearm_circumference_m: float
    gravity_gain_nm: float
    theta_rest_rad: float
    exo: ExoTruth
    biceps: MuscleTruth
    triceps: MuscleTruth
    recruitment_drift: float  # std of the per-trial recruitment gain (fraction)
    torque_noise: float  # std of the slow multiplicative noise on muscle torque (fraction)
    torque_noise_time_s: float
    interface: InterfaceTruth  # cuff, straps and soft tissue between the exo's link and the forearm
    passive: PassiveJointTruth
    transmission: TransmissionTruth
    drive: DriveTruth
    fes: FesVariabilityTruth

    @property
    def muscles(self) -> dict[str, MuscleTruth]:
        return {"biceps": self.biceps, "triceps": self.triceps}

    @property
    def arm_inertia_kgm2(self) -> float:
        """The forearm and hand about the elbow (without the exo's link)."""
        return arm_inertia_kgm2(self.arm_mass_kg, self.forearm_circumference_m, self.forearm_length_m)

    @property
    def inertia_kgm2(self) -> float:
        return self.exo.inertia_kgm2 + self.arm_inertia_kgm2

    @property
    def interface_damping_nms(self) -> float:
        """c = 2 ζ √(k J_arm) of the coupling."""
        k = self.interface.stiffness_nm_per_rad
        return 2.0 * self.interface.damping_ratio * math.sqrt(k * self.arm_inertia_kgm2)

    def plant(self, stops: Any = None) -> PlantParams:
        """The true plant parameters for the dynamics model."""
        return PlantParams(
            inertia_kgm2=self.inertia_kgm2,
            gravity_gain_nm=self.gravity_gain_nm,
            theta_rest_rad=self.theta_rest_rad,
            friction_kinetic_nm=self.exo.friction_kinetic_nm,
            friction_viscous_nms=self.exo.friction_viscous_nms,
            stops=stops,
        )

    def to_dict(self) -> dict[str, Any]:
        """Every true parameter as plain numbers and strings (for evaluation only)."""
        out = asdict(self)
        out["inertia_kgm2"] = self.inertia_kgm2
        out["interface"]["stiffness_nm_per_rad"] = self.interface.stiffness_nm_per_rad
        out["interface"]["damping_nms"] = self.interface_damping_nms
        return out


def subject_seed(cohort_seed: int, subject_id: str) -> np.random.SeedSequence:
    """Seed sequence of one subject: the same (cohort, id) always gives the same subject."""
    digest = hashlib.sha256(subject_id.encode("utf-8")).digest()
    return np.random.SeedSequence([cohort_seed, *np.frombuffer(digest[:16], dtype=np.uint32).tolist()])


def _muscle(name: str, rng: np.random.Generator) -> MuscleTruth:
    u = rng.uniform
    threshold = u(11e-6, 26e-6)
    span = u(25e-6, 36e-6)
    biceps = name == "biceps"
    return MuscleTruth(
        name=name,
        sign=MUSCLE_SIGN[name],
        pw_threshold_s=threshold,
        pw_saturation_span_s=span,
        steepness_per_s=u(0.2, 0.8) * 1e6,
        midpoint_s=span * u(0.4, 0.6),
        nominal_current_a=u(0.055, 0.065),
        comfort_pw_s=threshold + span * u(0.95, 1.12),
        delay_s=u(0.020, 0.040),
        time_to_peak_s=u(0.060, 0.150),
        peak_torque_nm=u(0.5, 3.0) if biceps else u(0.3, 2.0),
        peak_angle_rad=math.radians(u(0.0, 15.0) if biceps else u(-75.0, -55.0)),
        width_rad=math.radians(u(40.0, 60.0)),
        floor_fraction=u(0.3, 0.5),
        fatigue_min=u(0.2, 0.5),
        fatigue_time_s=u(60.0, 300.0),
        recovery_time_s=u(50.0, 120.0),
    )


def draw_subject(subject_id: str, cohort_seed: int = 2026) -> VirtualSubject:
    """Draw the virtual subject of this id from the cohort."""
    rng = np.random.default_rng(subject_seed(cohort_seed, subject_id))
    u = rng.uniform
    exo = ExoTruth(
        inertia_kgm2=u(0.035, 0.065),
        friction_kinetic_nm=0.18 * u(0.9, 1.1),
        friction_viscous_nms=0.039 * u(0.9, 1.1),
        encoder_resolution_rad=2.0 * math.pi / (2**14 * 9),  # 14-bit rotor encoder, 9:1 gear
        velocity_noise_rad_s=0.005,
        torque_noise_nm=0.02,
    )
    arm_mass_kg, forearm_length_m = u(1.2, 2.3), u(0.25, 0.35)
    forearm_circumference_m, gravity_gain_nm = u(0.22, 0.30), u(1.5, 3.5)
    theta_rest_rad = math.radians(-40.0 + u(-8.0, 8.0))
    biceps, triceps = _muscle("biceps", rng), _muscle("triceps", rng)
    # drawn after everything else, so the parameters above stay those earlier versions drew
    interface = InterfaceTruth(u(2.1e3, 4.5e3), forearm_length_m * u(0.55, 0.75), u(0.2, 0.4))
    passive = PassiveJointTruth(u(1.0, 3.0), u(1.0, 3.0), math.radians(u(8.0, 15.0)), u(0.05, 0.15))
    transmission = TransmissionTruth(u(1.2, 1.5), u(0.03, 0.06), math.radians(u(0.1, 0.3)), u(0.002, 0.005))
    drive = DriveTruth(
        u(0.6, 1.0), u(0.01, 0.03), u(0.005, 0.02), u(0.0, 2.0 * math.pi), int(rng.integers(2, 11))
    )
    comfort = {m: (u(0.6, 0.9) if u() < 0.3 else 1.0) for m in MUSCLE_SIGN}
    fes = FesVariabilityTruth(
        trial_cv=u(0.05, 0.10),
        pulse_cv=u(0.03, 0.08),
        pulse_noise_time_s=0.025,  # about one pulse period at 40 Hz
        comfort_fraction=comfort,
        spread={m: u(0.0, 0.10) for m in MUSCLE_SIGN},
        max_shortening_rad_s=u(10.0, 15.0),
        hill_curvature=u(0.2, 0.3),
        potentiation_max=u(0.05, 0.20),
        potentiation_rise_s=u(5.0, 15.0),
        potentiation_decay_s=u(60.0, 180.0),
    )
    return VirtualSubject(
        subject_id=subject_id,
        cohort_seed=cohort_seed,
        arm_mass_kg=arm_mass_kg,
        forearm_length_m=forearm_length_m,
        forearm_circumference_m=forearm_circumference_m,
        gravity_gain_nm=gravity_gain_nm,
        theta_rest_rad=theta_rest_rad,
        exo=exo,
        biceps=biceps,
        triceps=triceps,
        recruitment_drift=0.03,
        torque_noise=0.02,
        torque_noise_time_s=0.3,
        interface=interface,
        passive=passive,
        transmission=transmission,
        drive=drive,
        fes=fes,
    )


def virtual_subject(subject_id: str, cohort_seed: int, effects: Collection[str] = ()) -> VirtualSubject:
    """The subject as the simulated body with these effects presents it: with fes_variability a
    subject whose comfort limit lies below full recruitment has it there (what calibration must find)."""
    subject = draw_subject(subject_id, cohort_seed)
    if "fes_variability" not in effects:
        return subject
    muscles = {}
    for name, m in subject.muscles.items():
        fraction = subject.fes.comfort_fraction[name]
        if fraction < 1.0:
            full_s = m.pw_threshold_s + m.pw_saturation_span_s
            limit_s = float(
                brentq(lambda pw, m=m, f=fraction: m.recruitment(pw) - f, m.pw_threshold_s, full_s)
            )
            m = replace(m, comfort_pw_s=min(m.comfort_pw_s, limit_s))
        muscles[name] = m
    return replace(subject, biceps=muscles["biceps"], triceps=muscles["triceps"])
