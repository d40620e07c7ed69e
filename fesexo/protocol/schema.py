"""The declaration of a protocol file: every section and field, once (docs/design.md, principle 5).

Each field states its key in the file, type, unit, allowed range and a one-line doc (``setting``);
attributes hold SI values (a file's ``joint_min_deg`` is ``Safety.joint_min_rad``). Loading,
error messages, ``fesexo protocol show``, the JSON Schema editors check files against
(``protocols/fesexo-protocol.schema.json``) and ``Protocol.derive`` all read this module. Checks
that relate fields of different sections, or a field to a device's limits, are in
``ProtocolFile.check`` at the end.
"""

from __future__ import annotations

import difflib
import math
import re
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeAlias

from pydantic import BaseModel, ConfigDict, PrivateAttr, ValidationInfo, field_validator, model_validator

from fesexo.devices import MOTOR_MODELS, STIMULATOR_MODELS
from fesexo.errors import ConfigError
from fesexo.protocol.fields import (
    Degrees,
    DegreesPerSecond,
    Flag,
    Microseconds,
    Milliamperes,
    Milliseconds,
    NewtonMetresPerDegree,
    Number,
    Text,
    Whole,
    choice,
    distinct,
    setting,
)
from fesexo.protocol.files import builtin_protocols_dir
from fesexo.units import deg_to_rad

FORMAT_VERSION = 2
MUSCLES = ("biceps", "triceps")
MPC_SOLVERS = ("daqp", "qrqp", "osqp", "ipopt", "sqp")
RIG_KINDS = ("sim", "hardware")
PULSE_MODES = ("single", "doublet", "triplet")
MAPPINGS = ("scale", "none")
LATENCY_MODELS = ("fixed", "lognormal", "measured")
# the physics of a real rig the simulated body can add to the controllers' model (docs/virtual-arm.md)
BODY_EFFECTS = (
    "stimulator_latency",
    "compliance",
    "passive_torque",
    "transmission",
    "drive_estimates",
    "fes_variability",
)

if TYPE_CHECKING:  # what a loaded value is
    Angles: TypeAlias = tuple[float, ...]
    MuscleNames: TypeAlias = tuple[str, ...]
    Names: TypeAlias = tuple[str, ...]
    Solver: TypeAlias = str
    PulseMode: TypeAlias = str
    Mapping: TypeAlias = str
    MotorModel: TypeAlias = str
    StimulatorKind: TypeAlias = str
    RigKind: TypeAlias = str
    LatencyKind: TypeAlias = str
    Effects: TypeAlias = tuple[str, ...]
else:
    Angles = distinct(Degrees)
    MuscleNames = distinct(choice(MUSCLES))
    Names = distinct(Text)
    Solver, PulseMode, Mapping = choice(MPC_SOLVERS), choice(PULSE_MODES), choice(MAPPINGS)
    MotorModel, StimulatorKind, RigKind = (
        choice(list(MOTOR_MODELS)),
        choice(list(STIMULATOR_MODELS)),
        choice(RIG_KINDS),
    )
    LatencyKind = choice(LATENCY_MODELS)
    Effects = distinct(choice(BODY_EFFECTS))
CONDITION_NAME = r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,39}$"
_DEVICE_PW_MAX_US = max(m.pulse_width_max_s for m in STIMULATOR_MODELS.values()) * 1e6
_DEVICE_CURRENT_MAX_MA = max(m.current_max_a for m in STIMULATOR_MODELS.values()) * 1e3


class Problem(Exception):
    """A value the declaration's cross-checks refuse: key (dotted, as the file writes it), value, and
    what is allowed. Not a ValueError, so it passes through pydantic to the loader as it is."""

    def __init__(self, key: str, value: Any, allowed: str) -> None:
        super().__init__(f"{key} = {value!r}: must be {allowed}")
        self.key, self.value, self.allowed = key, value, allowed


class Section(BaseModel):
    """A table of a protocol file: unknown keys refused, values frozen once loaded."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_by_alias=True, validate_by_name=False)


# --------------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------------


class HoldGains(Section):
    """The PID the exo holds postures with during calibration (its torque is the measurement)."""

    kp: Number = setting("proportional gain of the posture hold", "N·m/rad", gt=0, le=500)
    ki: Number = setting("integral gain of the posture hold", "N·m/(rad·s)", ge=0, le=1e5)
    kd: Number = setting("derivative gain of the posture hold", "N·m·s/rad", ge=0, le=5)


class GravityCalibration(Section):
    """The relaxed arm held at each angle; the steady holding torque gives M and θ_rest."""

    angles_rad: Angles = setting(
        "elbow angles the arm is held at (within the soft limits)", key="angles_deg", min_length=3
    )
    move_s: Number = setting("minimum-jerk move between hold angles", "s", gt=0, le=60)
    settle_s: Number = setting("wait at each angle before averaging", "s", ge=0, le=60)
    hold_s: Number = setting("averaging window at each angle", "s", gt=0, le=60)
    r2_min: Number = setting("a fit below this R² is rejected", ge=0, le=1)


class MuscleAngles(Section):
    """An angle per muscle."""

    biceps: Degrees = setting("for the biceps", ge=-180, le=180)
    triceps: Degrees = setting("for the triceps", ge=-180, le=180)


class RecruitmentCalibration(Section):
    """The deconvolved-ramp recruitment curve of each muscle (docs/method.md §4)."""

    muscles: MuscleNames = setting("muscles to calibrate", min_length=1)
    hold_angle_of: MuscleAngles = setting(
        "posture the exo holds during each muscle's sequence (where it is strong)", key="hold_angle_deg"
    )
    pw_search_start_s: Microseconds = setting(
        "the guided pw_min / pw_max search starts here", key="pw_search_start_us", ge=0, le=500
    )
    pw_search_step_s: Microseconds = setting(
        "... and climbs in steps this small", key="pw_search_step_us", gt=0, le=20
    )
    pw_search_train_s: Number = setting("each search step is a train this long", "s", gt=0, le=10)
    pw_search_rest_s: Number = setting("rest between search trains", "s", ge=0, le=60)
    measurable_torque_nm: Number = setting("torque that counts as a response (pw_min)", "N·m", gt=0, le=2)
    conditioning_s: Number = setting("conditioning train at pw_max", "s", ge=0, le=10)
    conditioning_rest_s: Number = setting("rest after the conditioning train", "s", ge=0, le=60)
    impulse_count: Whole = setting("short trains at pw_max (time to peak, delay)", ge=1, le=20)
    impulse_s: Number = setting("length of each short train", "s", gt=0, le=2)
    impulse_interval_s: Number = setting("from one short train to the next", "s", gt=0, le=30)
    ramp_count: Whole = setting("triangular ramps pw_min → pw_max → pw_min", ge=1, le=20)
    ramp_up_s: Number = setting("rise of each ramp", "s", gt=0, le=30)
    ramp_down_s: Number = setting("fall of each ramp", "s", gt=0, le=30)
    ramp_rest_s: Number = setting("rest between ramps", "s", ge=0, le=60)
    baseline_window_s: Number = setting(
        "torque baseline: the mean over this window before each event", "s", gt=0, le=10
    )
    onset_fraction: Number = setting(
        "time to peak starts at the first sample above this fraction of max", gt=0, le=1
    )
    time_to_peak_min_s: Number = setting("a time to peak below this is not trusted ...", "s", gt=0, le=1)
    time_to_peak_max_s: Number = setting("... nor one above this ...", "s", gt=0, le=2)
    time_to_peak_default_s: Number = setting("... and this is used instead", "s", gt=0, le=2)
    lowpass_cutoff_hz: Number = setting("Butterworth-shaped low-pass before deconvolution", "Hz", gt=0, le=50)
    lowpass_order: Whole = setting("order of that low-pass", ge=1, le=8)
    fft_padding_factor: Whole = setting(
        "each ramp is zero-padded to this multiple of its length", ge=1, le=16
    )

    @property
    def hold_angle_rad(self) -> dict[str, float]:
        return {m: getattr(self.hold_angle_of, m) for m in MUSCLES}


class TorqueMapCalibration(Section):
    """Each muscle's maximum torque over elbow angles and passes (the Gaussian-process map)."""

    rest_before_s: Number = setting("rest before the map, so the muscles recover", "s", ge=0, le=1800)
    angle_min_deg: Number = setting("first angle of the map (within the soft limits)", "deg", ge=-180, le=180)
    angle_max_deg: Number = setting("last angle of the map (within the soft limits)", "deg", ge=-180, le=180)
    angle_count: Whole = setting("angles from first to last, evenly spaced", ge=3, le=50)
    passes: Whole = setting("passes over the angles, each in a new random order", ge=1, le=10)
    move_s: Number = setting("move between angles", "s", gt=0, le=60)
    settle_s: Number = setting("wait before stimulating", "s", ge=0, le=60)
    ramp_s: Number = setting("ramp to pw_max", "s", gt=0, le=10)
    hold_s: Number = setting("hold at pw_max (its second half is measured)", "s", gt=0, le=10)
    rest_s: Number = setting("rest after each stimulation", "s", ge=0, le=120)

    @cached_property
    def angles_rad(self) -> tuple[float, ...]:
        lo, hi, n = self.angle_min_deg, self.angle_max_deg, self.angle_count
        return tuple(deg_to_rad(lo + (hi - lo) * i / (n - 1)) for i in range(n))


class Calibration(Section):
    hold: HoldGains = setting("the posture hold")
    gravity: GravityCalibration = setting("the gravity model")
    recruitment: RecruitmentCalibration = setting("the recruitment curves")
    torque_map: TorqueMapCalibration = setting("the maximum-torque map")


# --------------------------------------------------------------------------------------------
# Conditions and schedule
# --------------------------------------------------------------------------------------------


class Condition(Section):
    """One experimental condition: the controller that drives the exo, whether FES shares the work,
    and the controller's own parameters (a plug-in's; the built-in pd and mpc read ``[control]``).
    ``compare_with`` names a condition this one is tested against in the report (docs/controllers.md)."""

    controller: Text = setting('"pd", "mpc", or a controller an installed package registers')
    fes: Flag = setting("whether FES shares the work (the controller's FES demand is stimulated)")
    label: str = setting("how tables and figures name it (default: the condition's name)", default="")
    compare_with: str | None = setting("another condition this one is tested against", default=None)
    scheduled: Flag = setting(
        "whether sessions run it when schedule.conditions does not list them (false: declared only, "
        "for a protocol that lists it)",
        default=True,
    )
    params: dict[str, Any] = setting("the controller's own parameters (it checks them)", default_factory=dict)
    _name: str = PrivateAttr(default="")

    @property
    def name(self) -> str:
        return self._name

    def named(self, name: str) -> Condition:
        """This condition as declared under ``name`` (its label defaults to the name)."""
        out = self.model_copy(update={"label": self.label or name})
        out._name = name
        return out


def make_condition(name: str, controller: str, fes: bool, label: str) -> Condition:
    return Condition.model_validate({"controller": controller, "fes": fes, "label": label}).named(name)


# the conditions a format-1 protocol ran (format 1 had no [conditions] tables): the paper's 2×2
FORMAT_1_CONDITIONS = (
    make_condition("pd", "pd", False, "PD"),
    make_condition("pd-fes", "pd", True, "PD + FES"),
    make_condition("mpc", "mpc", False, "MPC"),
    make_condition("mpc-fes", "mpc", True, "MPC + FES"),
)


class Schedule(Section):
    """The randomized trials of a session."""

    listed: Names | None = setting(
        "the declared conditions a session runs (default: every one)",
        key="conditions",
        min_length=1,
        default=None,
    )
    repetitions: Whole = setting("trials of each condition", ge=1, le=50)
    rest_after_trial: Whole = setting("a rest break after this many complete trials (0: none)", ge=0)
    rest_s: Number = setting("length of the rest break", "s", ge=0, le=3600)
    inter_trial_rest_s: Number = setting("short rest between the other trials", "s", ge=0, le=3600)

    _declared: tuple[str, ...] = PrivateAttr(default=())

    @property
    def conditions(self) -> tuple[str, ...]:
        """The conditions a session runs, in the file's order of the list (or of the declarations)."""
        return self.listed if self.listed is not None else self._declared

    @property
    def trial_count(self) -> int:
        return len(self.conditions) * self.repetitions


# --------------------------------------------------------------------------------------------
# Control
# --------------------------------------------------------------------------------------------


class ControllerModel(Section):
    """What the controllers assume of the arm and the exo beside what calibration measures."""

    arm_mass_kg: Number = setting("forearm + hand, modelled as a cylinder", "kg", gt=0, le=20)
    exo_inertia_kgm2: Number = setting(
        "the exo's reflected and link inertia (its data sheet)", "kg·m²", gt=0, le=5
    )
    friction_kinetic_nm: Number = setting("measured exo Coulomb friction", "N·m", ge=0, le=5)
    friction_viscous_nms: Number = setting("measured exo viscous friction", "N·m·s/rad", ge=0, le=5)


class PDGains(Section):
    kp: Number = setting("proportional gain", "N·m/rad", gt=0, le=5000)
    kd: Number = setting("derivative gain", "N·m·s/rad", ge=0, le=100)


class PDFesGains(Section):
    kp_fes: Number = setting(
        "proportional FES gain (proportional only: FES is slow)", "N·m/rad", ge=0, le=5000
    )


class MPCSettings(Section):
    """The linearized MPC (docs/method.md §5, docs/mpc.md)."""

    solver: Solver = setting("daqp (condensed QP) | qrqp | osqp | ipopt | sqp (multiple shooting)")
    horizon: Whole = setting("prediction horizon, in MPC samples", ge=1, le=200)
    sample_time_s: Number = setting("MPC sampling time (at least one loop period)", "s", gt=0, le=0.1)
    q_theta: Number = setting("tracking weight on angle error", "1/rad²", gt=0)
    q_theta_dot: Number = setting("tracking weight on velocity error", "s²/rad²", gt=0)
    p_integral: Number = setting("weight on the leaky integral of error", "1/(rad²·s²)", gt=0)
    forgetting_factor: Number = setting("λ of e_i = λ e_(i−1) + T_s (θ_i − θ_d,i)", gt=0, lt=1)
    r_m_exo: Number = setting("input cost of exo torque", "1/(N·m)²", gt=0)
    r_m_fes: Number = setting("input cost of FES torque", "1/(N·m)²", gt=0)
    r_du_exo: Number = setting("rate cost of exo torque", "1/(N·m)²", gt=0)
    r_du_fes: Number = setting("rate cost of FES torque", "1/(N·m)²", gt=0)
    error_threshold_rad: Degrees = setting(
        "above this tracking error the input cost shifts toward the exo",
        key="error_threshold_deg",
        gt=0,
        le=45,
    )
    r_m_shift_rate: Number = setting("how fast the shift follows the error", "1/s", gt=0, le=1000)
    tau_exo_max_nm: Number = setting("exo torque bound of the MPC (≤ the safety limit)", "N·m", gt=0)


class MPCLatency(Section):
    """When an MPC result takes effect in lockstep (simulated time), so the same protocol, subject and
    seed give the same session on any host; on the wall clock a result acts when it arrives."""

    model: LatencyKind = setting(
        '"fixed", "lognormal" (drawn with seed), or "measured" (the host\'s own solve time: not reproducible)'
    )
    fixed_s: Milliseconds = setting("the latency of every solve (model fixed)", key="fixed_ms", gt=0, le=100)
    median_s: Milliseconds = setting("median latency (model lognormal)", key="median_ms", gt=0, le=100)
    p99_s: Milliseconds = setting(
        "99th percentile latency (model lognormal; ≥ the median)", key="p99_ms", gt=0, le=100
    )
    seed: Whole = setting(
        "seed of the lognormal draws (with the subject and the schedule slot)", ge=0, le=2**63 - 1
    )


class AllocationSettings(Section):
    """The FES allocation J = c1 ‖α‖² + c2 (R α − τ)² + c3 Σ k(α_i) (docs/method.md §5)."""

    c1: Number = setting("weight on the activations", gt=0)
    c2: Number = setting("weight on the torque miss", gt=0)
    c3: Number = setting("weight on activations outside [0, 1]", gt=0)
    max_iterations: Whole = setting("quasi-Newton iterations at most", ge=1, le=10000)


class Control(Section):
    loop_rate_hz: Number = setting("the exo loop's rate", "Hz", ge=100, le=10000)
    fes_update_period_s: Number = setting(
        "FES update period (at least one stimulation pulse period)", "s", gt=0, le=1
    )
    model: ControllerModel = setting("the controllers' model")
    pd: PDGains = setting("the PD controller")
    pd_fes: PDFesGains = setting("the proportional FES law of pd-fes")
    mpc: MPCSettings = setting("the MPC")
    mpc_latency: MPCLatency = setting("when an MPC result takes effect in lockstep")
    allocation: AllocationSettings = setting("the FES allocation")

    @property
    def loop_period_s(self) -> float:
        return 1.0 / self.loop_rate_hz

    @property
    def kp_fes(self) -> float:
        return self.pd_fes.kp_fes


class Stimulation(Section):
    frequency_hz: Number = setting("stimulation frequency", "Hz", ge=1, le=100)
    pulse_mode: PulseMode = setting("pulses per period")


# --------------------------------------------------------------------------------------------
# Trajectory, safety, rig
# --------------------------------------------------------------------------------------------


class TrajectorySettings(Section):
    """The reference trajectory: its CSV (``csv_text`` is the file's contents as validated, which is
    what trials follow and what the protocol's hash covers) and how it is mapped."""

    source: Text = setting("CSV file, relative to the protocol file, then to fesexo's protocols/", key="file")
    duration_s: Number = setting("the task's length when the file gives percent of task", "s", gt=0, le=600)
    mapping: Mapping = setting('"scale" maps the profile into [angle_min, angle_max]')
    angle_min_rad: Degrees = setting("lowest angle of the task (within the soft limits)", key="angle_min_deg")
    angle_max_rad: Degrees = setting(
        "highest angle of the task (within the soft limits)", key="angle_max_deg"
    )
    smoothing_rad: Degrees = setting(
        "RMS deviation allowed when smoothing digitized data", key="smoothing_deg", ge=0, le=5
    )
    end_blend_s: Number = setting(
        "first/last part reshaped so the task starts and ends at rest", "s", gt=0, le=10
    )
    lead_in_s: Number = setting("minimum-jerk move from the resting posture to the start", "s", gt=0, le=60)
    rest_angle_rad: Degrees = setting(
        "resting posture before the subject's fit is known", key="rest_angle_deg"
    )
    _file: Path = PrivateAttr(default=Path())
    _csv_text: str = PrivateAttr(default="")

    @property
    def file(self) -> Path:
        """The CSV file as found (absolute)."""
        return self._file

    @property
    def csv_text(self) -> str:
        return self._csv_text

    def with_csv(self, path: Path, csv_text: str) -> TrajectorySettings:
        """The same settings following another CSV file (its text as given)."""
        out = self.model_copy()
        out._file, out._csv_text = path.resolve(), csv_text
        return out

    def reading(self, path: Path) -> TrajectorySettings:
        """The same settings with another CSV file, read now."""
        return self.with_csv(path, read_csv_text(path))


def read_csv_text(path: Path) -> str:
    """A trajectory CSV file's text (ConfigError naming the file if it cannot be read)."""
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(
            f"trajectory file {path} cannot be read ({exc})", hint="give a readable UTF-8 CSV file"
        ) from exc


class Safety(Section):
    """The safety envelope (docs/method.md §9, docs/devices.md): never bypassed."""

    exo_torque_max_nm: Number = setting("exo torque limit (≤ the motor's peak)", "N·m", gt=0, le=100)
    joint_min_rad: Degrees = setting("hard joint limit, extension", key="joint_min_deg", ge=-180, le=180)
    joint_max_rad: Degrees = setting("hard joint limit, flexion", key="joint_max_deg", ge=-180, le=180)
    soft_limit_margin_rad: Degrees = setting(
        "soft limits this far inside the hard ones", key="soft_limit_margin_deg", ge=0
    )
    soft_limit_stiffness_nm_per_rad: NewtonMetresPerDegree = setting(
        "stiffness of the soft limits", key="soft_limit_stiffness_nm_per_deg", ge=0, le=10
    )
    soft_limit_damping_nms: Number = setting("damping of the soft limits", "N·m·s/rad", ge=0, le=10)
    velocity_max_rad_s: DegreesPerSecond = setting(
        "joint speed limit", key="velocity_max_deg_s", gt=0, le=720
    )
    pulse_width_max_s: Microseconds = setting(
        "pulse-width ceiling whatever calibration says", key="pulse_width_max_us", gt=0, le=_DEVICE_PW_MAX_US
    )
    current_max_a: Milliamperes = setting(
        "current ceiling", key="current_max_ma", gt=0, le=_DEVICE_CURRENT_MAX_MA
    )
    pw_slew_max_s: Microseconds = setting(
        "largest pulse-width change per FES update", key="pw_slew_max_us", gt=0, le=500
    )
    encoder_stale_periods: Whole = setting("control periods without a fresh joint state", ge=1, le=1000)
    stimulator_ack_timeout_s: Number = setting("stimulator acknowledgement timeout", "s", gt=0, le=1)
    can_reply_timeout_s: Number = setting("motor reply timeout", "s", gt=0, le=1)
    deadline_miss_budget: Whole = setting(
        "deadline misses per trial before a safety stop", ge=0, le=1_000_000
    )
    deadline_miss_threshold_s: Milliseconds = setting(
        "lateness that counts as a deadline miss", key="deadline_miss_threshold_ms", gt=0, le=100
    )

    @cached_property  # read at every 1 kHz command
    def soft_min_rad(self) -> float:
        return self.joint_min_rad + self.soft_limit_margin_rad

    @cached_property
    def soft_max_rad(self) -> float:
        return self.joint_max_rad - self.soft_limit_margin_rad


class ExoRig(Section):
    interface: Text = setting("any python-can interface: socketcan, pcan, kvaser, virtual, ...")
    channel: Text = setting("the interface's channel")
    bitrate: Whole = setting("CAN bit rate", "bit/s", ge=10_000, le=8_000_000)
    motor_id: Whole = setting("the drive's CAN id", ge=1, le=0x7FF)
    motor_model: MotorModel = setting("the drive (docs/devices.md)")
    transmission_ratio: Number = setting(
        "the drive's output radians per joint radian (1 = the drive on the elbow's axis)",
        gt=0,
        le=100,
        default=1.0,
    )
    direction: Whole = setting(
        "+1 if the drive's positive rotation flexes the elbow, -1 if it extends it", default=1
    )
    reference_posture_rad: Degrees = setting(
        "the elbow angle of the posture the joint is zeroed at (0 = a right angle)",
        key="reference_posture_deg",
        ge=-180,
        le=180,
        default=0.0,
        validate_default=True,
    )
    zero_tolerance_rad: Degrees = setting(
        "how far the drive may read from the stored zero at the reference posture before it refuses to arm",
        key="zero_tolerance_deg",
        gt=0,
        le=20,
        default=3.0,
        validate_default=True,
    )


class MuscleChannels(Section):
    biceps: Whole = setting("stimulator channel of the biceps", ge=1, le=64)
    triceps: Whole = setting("stimulator channel of the triceps", ge=1, le=64)


class MuscleCurrents(Section):
    biceps: Milliamperes = setting("stimulation current of the biceps", gt=0, le=_DEVICE_CURRENT_MAX_MA)
    triceps: Milliamperes = setting("stimulation current of the triceps", gt=0, le=_DEVICE_CURRENT_MAX_MA)


class StimulatorRig(Section):
    """The stimulator; ``current_a`` is what the device will deliver (the typed value quantized toward
    zero onto the device's steps), ``current_requested_a`` what the protocol file says."""

    kind: StimulatorKind = setting("rehastim2 | uecu (docs/devices.md)")
    port: Text = setting('serial port path; "auto" = the simulated rig\'s pty')
    baudrate: Whole = setting("serial baud rate", "baud", ge=1200, le=4_000_000)
    channel_of: MuscleChannels = setting("channel per muscle", key="channels")
    current_of: MuscleCurrents = setting("current per muscle", key="current_ma")

    @property
    def channels(self) -> dict[str, int]:
        return {m: getattr(self.channel_of, m) for m in MUSCLES}

    @property
    def current_requested_a(self) -> dict[str, float]:
        return {m: getattr(self.current_of, m) for m in MUSCLES}

    @cached_property
    def current_a(self) -> dict[str, float]:
        device = STIMULATOR_MODELS[self.kind]
        return {m: device.quantize_current_a(a) for m, a in self.current_requested_a.items()}


class SimulatedBody(Section):
    """What the simulated rig's body adds to the controllers' own model (the ideal body: none)."""

    effects: Effects = setting("effects of a real rig the virtual body has (docs/virtual-arm.md); [] = ideal")


class Rig(Section):
    kind: RigKind = setting('"sim" (virtual subject) or "hardware"')
    cohort_seed: Whole = setting(
        "virtual subjects are drawn from (cohort_seed, subject id)", ge=0, le=2**63 - 1
    )
    exo: ExoRig = setting("the exoskeleton drive")
    stimulator: StimulatorRig = setting("the stimulator")
    body: SimulatedBody = setting("the simulated rig's body (rig.kind = sim)")


class Study(Section):
    name: Text = setting("the study's name")
    description: Text = setting("what it is")


# --------------------------------------------------------------------------------------------
# The file
# --------------------------------------------------------------------------------------------


class ProtocolFile(Section):
    """A whole protocol file. Validate with ``context={"file": Path, "trajectory_text": str | None}``."""

    format_version: Whole = setting(
        f"protocol format (this fesexo reads ≤ {FORMAT_VERSION}; a newer file needs a newer fesexo)",
        key="format",
        ge=1,
        le=FORMAT_VERSION,
    )
    study: Study = setting("the study")
    calibration: Calibration = setting("calibration (docs/method.md §4)")
    conditions: dict[str, Condition] | None = setting(
        "the conditions, [conditions.NAME] (required from format 2 on)", default=None
    )
    schedule: Schedule = setting("the session schedule")
    control: Control = setting("the controllers (docs/method.md §5)")
    stimulation: Stimulation = setting("the stimulation")
    trajectory: TrajectorySettings = setting("the reference trajectory (docs/method.md §6)")
    safety: Safety = setting("the safety envelope (docs/method.md §9)")
    rig: Rig = setting("the rig")

    @field_validator("conditions", mode="after")
    @classmethod
    def _named(cls, conditions: dict[str, Condition] | None) -> dict[str, Condition] | None:
        return None if conditions is None else {name: c.named(name) for name, c in conditions.items()}

    @property
    def declared(self) -> dict[str, Condition]:
        if self.conditions is None:  # a format-1 file
            return {c.name: c for c in FORMAT_1_CONDITIONS}
        return self.conditions

    @model_validator(mode="after")
    def check(self, info: ValidationInfo) -> ProtocolFile:
        """What relates fields of different sections, or a field to a device's documented limits."""
        context = info.context or {}
        check_conditions(self.conditions, self.format_version, self.schedule)
        self.schedule._declared = tuple(n for n, c in self.declared.items() if c.scheduled)
        if self.schedule.rest_after_trial > self.schedule.trial_count:
            raise Problem(
                "schedule.rest_after_trial",
                self.schedule.rest_after_trial,
                f"a whole number ≤ the trial count ({self.schedule.trial_count})",
            )
        _check_safety(self.safety)
        _check_angles(self)
        _check_calibration(self.calibration)
        _check_control(self)
        _check_rig(self)
        file = context.get("file")
        if isinstance(file, Path):
            _find_trajectory(self.trajectory, file, context.get("trajectory_text"))
        return self


def check_conditions(conditions: dict[str, Condition] | None, fmt: int, schedule: Schedule) -> None:
    """Names, ``compare_with`` and the schedule's subset refer to declared conditions."""
    if conditions is None:
        if fmt >= 2:
            raise Problem("conditions", None, "at least one [conditions.NAME] table (format 2)")
        declared = [c.name for c in FORMAT_1_CONDITIONS]
    else:
        if not conditions:
            raise Problem("conditions", {}, "at least one [conditions.NAME] table")
        declared = list(conditions)
        for name, c in conditions.items():
            if not re.match(CONDITION_NAME, name):
                raise Problem(f"conditions.{name}", name, "a name of letters, digits and . _ + - (≤ 40)")
            other = c.compare_with
            if other is not None and (other not in conditions or other == name):
                close = difflib.get_close_matches(other, [n for n in declared if n != name], n=1)
                raise Problem(
                    f"conditions.{name}.compare_with",
                    other,
                    "another declared condition" + (f" (did you mean {close[0]}?)" if close else ""),
                )
    for i, name in enumerate(schedule.listed or ()):
        if name not in declared:
            raise Problem(
                f"schedule.conditions[{i}]", name, "one of " + ", ".join(f'"{n}"' for n in declared)
            )


def _check_safety(s: Safety) -> None:
    lo, hi = math.degrees(s.joint_min_rad), math.degrees(s.joint_max_rad)
    if not s.joint_max_rad > s.joint_min_rad:
        raise Problem("safety.joint_max_deg", round(hi, 6), f"greater than joint_min_deg ({lo:g})")
    margin = math.degrees(s.soft_limit_margin_rad)
    if margin > (hi - lo) / 3 + 1e-9:
        raise Problem(
            "safety.soft_limit_margin_deg",
            round(margin, 6),
            f"≤ {(hi - lo) / 3:g} deg (a third of the range)",
        )


def _check_angles(p: ProtocolFile) -> None:
    """Every posture a protocol asks for lies within the soft limits."""
    s = p.safety
    lo, hi = math.degrees(s.soft_min_rad), math.degrees(s.soft_max_rad)
    allowed = f"in [{lo:g}, {hi:g}] deg (the soft limits)"
    rec, tmap, traj = p.calibration.recruitment, p.calibration.torque_map, p.trajectory
    angles: list[tuple[str, float]] = [
        (f"calibration.gravity.angles_deg[{i}]", math.degrees(a))
        for i, a in enumerate(p.calibration.gravity.angles_rad)
    ]
    angles += [
        (f"calibration.recruitment.hold_angle_deg.{m}", math.degrees(a))
        for m, a in rec.hold_angle_rad.items()
    ]
    angles += [
        ("calibration.torque_map.angle_min_deg", tmap.angle_min_deg),
        ("calibration.torque_map.angle_max_deg", tmap.angle_max_deg),
    ]
    angles += [
        (f"trajectory.{k}_deg", math.degrees(getattr(traj, f"{k}_rad")))
        for k in ("angle_min", "angle_max", "rest_angle")
    ]
    for key, deg in angles:
        if not lo - 1e-9 <= deg <= hi + 1e-9:
            raise Problem(key, round(deg, 6), allowed)
    if not tmap.angle_max_deg > tmap.angle_min_deg:
        raise Problem(
            "calibration.torque_map.angle_max_deg",
            tmap.angle_max_deg,
            f"greater than angle_min_deg ({tmap.angle_min_deg:g})",
        )
    if not traj.angle_max_rad > traj.angle_min_rad:
        raise Problem(
            "trajectory.angle_max_deg",
            round(math.degrees(traj.angle_max_rad), 6),
            f"greater than angle_min_deg ({math.degrees(traj.angle_min_rad):g})",
        )


def _check_calibration(c: Calibration) -> None:
    r = c.recruitment
    if not r.time_to_peak_min_s <= r.time_to_peak_default_s <= r.time_to_peak_max_s:
        raise Problem(
            "calibration.recruitment.time_to_peak_default_s",
            r.time_to_peak_default_s,
            f"between time_to_peak_min_s ({r.time_to_peak_min_s:g}) and time_to_peak_max_s "
            f"({r.time_to_peak_max_s:g})",
        )
    if not r.impulse_interval_s > r.impulse_s:
        raise Problem(
            "calibration.recruitment.impulse_interval_s",
            r.impulse_interval_s,
            f"longer than impulse_s ({r.impulse_s:g} s)",
        )


def _check_control(p: ProtocolFile) -> None:
    c, mpc = p.control, p.control.mpc
    if mpc.tau_exo_max_nm > p.safety.exo_torque_max_nm:
        raise Problem(
            "control.mpc.tau_exo_max_nm",
            mpc.tau_exo_max_nm,
            f"≤ safety.exo_torque_max_nm ({p.safety.exo_torque_max_nm:g} N·m)",
        )
    if mpc.sample_time_s * c.loop_rate_hz < 1 - 1e-9:
        raise Problem(
            "control.mpc.sample_time_s",
            mpc.sample_time_s,
            f"at least one loop period ({1 / c.loop_rate_hz:g} s)",
        )
    latency = c.mpc_latency
    if latency.p99_s < latency.median_s:
        raise Problem(
            "control.mpc_latency.p99_ms",
            round(latency.p99_s * 1e3, 6),
            f"≥ median_ms ({latency.median_s * 1e3:g})",
        )
    pulse_period_s = 1 / p.stimulation.frequency_hz
    if c.fes_update_period_s < pulse_period_s - 1e-9:
        raise Problem(
            "control.fes_update_period_s",
            c.fes_update_period_s,
            f"at least one stimulation pulse period ({pulse_period_s:g} s)",
        )


def _check_drive(exo: ExoRig, safety: Safety) -> None:
    """The joint's limits through the transmission, against the drive's documented ranges."""
    model, ratio = MOTOR_MODELS[exo.motor_model], exo.transmission_ratio
    if exo.direction not in (1, -1):
        raise Problem("rig.exo.direction", exo.direction, "1 or -1")
    joint_peak_nm = model.torque_limit_nm * ratio
    if safety.exo_torque_max_nm > joint_peak_nm + 1e-9:
        raise Problem(
            "safety.exo_torque_max_nm",
            safety.exo_torque_max_nm,
            f"≤ the {model.name}'s peak torque at the joint ({model.torque_limit_nm:g} N·m × ratio "
            f"{ratio:g} = {joint_peak_nm:g} N·m)",
        )
    joint_speed_deg_s = math.degrees(model.velocity_max_rad_s / ratio)
    if safety.velocity_max_rad_s * ratio > model.velocity_max_rad_s + 1e-9:
        raise Problem(
            "safety.velocity_max_deg_s",
            round(math.degrees(safety.velocity_max_rad_s), 6),
            f"≤ {joint_speed_deg_s:g} (the {model.name} reports ±{model.velocity_max_rad_s:g} rad/s, "
            f"÷ ratio {ratio:g} at the joint)",
        )
    span_rad = (safety.joint_max_rad - safety.joint_min_rad) * ratio
    if span_rad > 2 * model.position_max_rad:
        raise Problem(
            "rig.exo.transmission_ratio",
            ratio,
            f"≤ {2 * model.position_max_rad / (safety.joint_max_rad - safety.joint_min_rad):.3g}: the "
            f"joint's range times the ratio must fit the {model.name}'s ±{model.position_max_rad:g} rad",
        )
    if not safety.joint_min_rad <= exo.reference_posture_rad <= safety.joint_max_rad:
        raise Problem(
            "rig.exo.reference_posture_deg",
            round(math.degrees(exo.reference_posture_rad), 6),
            f"an angle inside the joint limits ({math.degrees(safety.joint_min_rad):g}° to "
            f"{math.degrees(safety.joint_max_rad):g}°)",
        )


def _check_rig(p: ProtocolFile) -> None:
    rig, safety = p.rig, p.safety
    if rig.kind == "sim" and rig.exo.interface != "virtual":
        raise Problem("rig.exo.interface", rig.exo.interface, '"virtual" when rig.kind = "sim"')
    _check_drive(rig.exo, safety)
    st = rig.stimulator
    device = STIMULATOR_MODELS[st.kind]
    if rig.kind != "sim" and st.port == "auto":
        raise Problem(
            "rig.stimulator.port",
            st.port,
            'a serial port path (e.g. "/dev/ttyUSB0") when rig.kind = "hardware"',
        )
    for m, channel in st.channels.items():
        if channel > device.channels:
            raise Problem(
                f"rig.stimulator.channels.{m}",
                channel,
                f"a whole number ≥ 1 and ≤ {device.channels} (the {st.kind}'s channels)",
            )
    if len(set(st.channels.values())) != len(st.channels):
        raise Problem("rig.stimulator.channels", st.channels, "a different channel for each muscle")
    limit_ma = min(device.current_max_a, safety.current_max_a) * 1e3
    for m, a in st.current_requested_a.items():
        typed = round(a * 1e3, 6)
        if typed > limit_ma + 1e-9:
            raise Problem(f"rig.stimulator.current_ma.{m}", typed, f"a number > 0 and ≤ {limit_ma:g} mA")
        if st.current_a[m] <= 0.0:
            raise Problem(
                f"rig.stimulator.current_ma.{m}",
                typed,
                f"at least one {st.kind} current step ({device.current_step_a * 1e3:g} mA)",
            )
    pw_min_us = device.pulse_width_min_s * 1e6
    if safety.pw_slew_max_s < device.pulse_width_min_s - 1e-12:
        raise Problem(
            "safety.pw_slew_max_us",
            round(safety.pw_slew_max_s * 1e6, 3),
            f"≥ the {st.kind}'s smallest pulse width ({pw_min_us:g} µs), or stimulation could never start",
        )
    if safety.pulse_width_max_s < device.pulse_width_min_s - 1e-12:
        raise Problem(
            "safety.pulse_width_max_us",
            round(safety.pulse_width_max_s * 1e6, 3),
            f"≥ the {st.kind}'s smallest pulse width ({pw_min_us:g} µs)",
        )
    if safety.pulse_width_max_s > device.pulse_width_max_s:
        raise Problem(
            "safety.pulse_width_max_us",
            round(safety.pulse_width_max_s * 1e6, 3),
            f"≤ the {st.kind} maximum ({device.pulse_width_max_s * 1e6:g} µs)",
        )
    if device.frequency_max_hz is not None and p.stimulation.frequency_hz > device.frequency_max_hz:
        raise Problem(
            "stimulation.frequency_hz",
            p.stimulation.frequency_hz,
            f"≤ the {device.name}'s maximum ({device.frequency_max_hz:g} Hz)",
        )


def _find_trajectory(t: TrajectorySettings, file: Path, pinned_csv: str | None) -> None:
    """Resolve the trajectory CSV (beside the protocol, then fesexo's own) and read it, or keep the
    text a derived protocol (or a session file) pinned."""
    path = Path(t.source)
    if not path.is_absolute():
        candidates = [file.parent / path, builtin_protocols_dir() / path]
        path = next((c for c in candidates if c.is_file()), candidates[0])
    if not path.is_file():
        raise Problem(
            "trajectory.file",
            t.source,
            f"a CSV file that exists (looked in {file.parent} and {builtin_protocols_dir()})",
        )
    t._file = path.resolve()
    t._csv_text = read_csv_text(path) if pinned_csv is None else pinned_csv
