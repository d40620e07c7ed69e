"""The simulated body: true physics of the virtual subject's elbow in the exoskeleton at 1 kHz.

Inputs are what the devices deliver (exo motor torque; per-muscle pulse width and current of
the 40 Hz pulse train); the output is the true joint state, plus what the exo's sensors would
read. Muscle chain per docs/method.md §3: recruitment -> transport delay -> critically damped
second-order activation -> fatigue-scaled, angle-dependent torque.

With ``compliance`` (docs/virtual-arm.md) the exo's link and the forearm are two bodies joined by
the cuff's spring-damper: the motor, its friction and the end stops act on the link, gravity and the
muscles on the forearm, and the drive's encoder sees the link. Without it they are one rigid body,
the controllers' own model.

The body's whole state is one float array and its constants another; a period is one call of the
compiled fesexo.hardware.sim.physics.period. This class names that state and does what is not a
period: sensing, resting, placing the arm, the trials' drift, recording.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from typing import NamedTuple

import numpy as np

from fesexo.dynamics import JointStops, activation_zoh
from fesexo.hardware.sim import physics as ph
from fesexo.hardware.sim.subject import FesVariabilityTruth, MuscleTruth, VirtualSubject, subject_seed
from fesexo.protocol.schema import BODY_EFFECTS

_NOISE_BLOCK = 4096
# what a recording keeps after every step: time, the forearm's angle, each muscle's torque at the
# elbow and its torque scale (MuscleState.torque_scale)
RECORDED = ("t", "theta_forearm", "tau_biceps", "tau_triceps", "torque_scale_biceps", "torque_scale_triceps")


class SensorReading(NamedTuple):
    """What the exoskeleton's sensors report: quantized angle, noisy velocity and torque."""

    theta_rad: float
    theta_dot_rad_s: float
    tau_exo_nm: float


class _Normals:
    """Standard normal draws in blocks of one numpy call, taken from the end of the block; the
    compiled period takes its draws from the same block, so the body draws one stream in one order
    whoever draws. ``left``: the draws not taken yet, block[:left]."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self.block = np.empty(0)
        self._values: list[float] = []  # the block as Python floats, for draws taken here
        self.left = 0

    def ensure(self, count: int) -> None:
        """At least ``count`` draws left: a new block goes before the ones left (taken after them)."""
        left = self.left
        if left < count:
            self.block = np.concatenate((self._rng.standard_normal(_NOISE_BLOCK), self.block[:left]))
            self._values = self.block.tolist()
            self.left = _NOISE_BLOCK + left

    def __call__(self) -> float:
        if self.left < 1:
            self.ensure(1)
        self.left -= 1
        return self._values[self.left]


class MuscleState:
    """Activation, fatigue and noise state of one stimulated muscle: its part of the body's state."""

    def __init__(
        self, body: Body, index: int, truth: MuscleTruth, variability: FesVariabilityTruth | None
    ) -> None:
        self.truth = truth
        self._s, self._k = body._s, body._k
        self._index = index
        self._at = ph.MUSCLE_STATE + index * ph.MUSCLE_STATE_SIZE
        self._constants = ph.MUSCLE_CONSTANTS + index * ph.MUSCLE_CONSTANTS_SIZE
        self._variability = variability

    def _get(self, field: int) -> float:
        return float(self._s[self._at + field])

    @property
    def activation(self) -> float:
        return self._get(ph.ACTIVATION)

    @activation.setter
    def activation(self, value: float) -> None:
        self._s[self._at + ph.ACTIVATION] = value

    @property
    def fitness(self) -> float:
        """μ of the fatigue model, 1 = fresh."""
        return self._get(ph.FITNESS)

    @property
    def gain(self) -> float:
        """The trial-to-trial recruitment drift (1 = none)."""
        return self._get(ph.GAIN)

    @gain.setter
    def gain(self, value: float) -> None:
        self._s[self._at + ph.GAIN] = value

    @property
    def potentiation(self) -> float:
        """Fractional twitch potentiation (fes_variability)."""
        return self._get(ph.POTENTIATION)

    @property
    def torque_scale(self) -> float:
        """How strong the muscle is now against its fresh self: fatigue × the trial's recruitment drift
        × potentiation (the truth an online FES gain estimate is measured against; the torque noise
        and the force-velocity factor are excluded, they change within milliseconds)."""
        return self.fitness * self.gain * (1.0 + self.potentiation)

    def torque_nm(self, theta_rad: float, theta_dot_rad_s: float = 0.0) -> float:
        """Signed torque the muscle exerts now at this angle (and velocity, with fes_variability)."""
        return float(ph.muscle_torque(theta_rad, theta_dot_rad_s, self._s, self._k, self._index))

    def rest(self, duration_s: float) -> None:
        """No stimulation for a while: activation decays away and fatigue recovers (exactly)."""
        s, at, k = self._s, self._at, self._constants
        start, length = int(self._k[k + ph.LINE_START]), int(self._k[k + ph.LINE_LENGTH])
        s[start : start + length] = 0.0
        s[at + ph.LINE_HEAD] = s[at + ph.ACTIVATION] = s[at + ph.RATE] = 0.0
        s[at + ph.FITNESS] = 1.0 - (1.0 - self.fitness) * math.exp(-duration_s / self.truth.recovery_time_s)
        if self._variability is not None:
            s[at + ph.POTENTIATION] = self.potentiation * math.exp(
                -duration_s / self._variability.potentiation_decay_s
            )


class Body:
    """True state of the virtual subject's elbow in the exo, advanced one period at a time.

    ``effects`` (docs/virtual-arm.md) add the physics of a real rig to the controllers' own model:
    compliance, passive_torque, transmission, drive_estimates, fes_variability (stimulator_latency
    is the stimulator's, not the body's)."""

    def __init__(
        self,
        subject: VirtualSubject,
        dt_s: float = 1e-3,
        stops: JointStops | None = None,
        torque_limit_nm: float = math.inf,
        noise: bool = True,
        fatigue: bool = True,
        theta0_rad: float | None = None,
        seed: int | None = None,
        compliance: bool = False,
        effects: Collection[str] = (),
    ) -> None:
        unknown = set(effects) - set(BODY_EFFECTS)
        if unknown:
            raise ValueError(f"unknown body effects {sorted(unknown)}; known: {', '.join(BODY_EFFECTS)}")
        self.effects = frozenset(effects) | ({"compliance"} if compliance else set())
        self.subject = subject
        self.dt_s = dt_s
        self.plant = subject.plant(stops)
        self.compliance = "compliance" in self.effects
        self._drive = subject.drive if "drive_estimates" in self.effects else None
        variability = subject.fes if "fes_variability" in self.effects else None
        self.torque_limit_nm = torque_limit_nm
        self.noise = noise
        seq = (
            subject_seed(subject.cohort_seed, subject.subject_id)
            if seed is None
            else np.random.SeedSequence(seed)
        )
        noise_seq, self._drift_seq = seq.spawn(2)
        self._normals = _Normals(np.random.default_rng(noise_seq))
        self._trial_cv = subject.recruitment_drift if variability is None else variability.trial_cv
        noise_std = subject.torque_noise if variability is None else variability.pulse_cv
        noise_time_s = subject.torque_noise_time_s if variability is None else variability.pulse_noise_time_s
        truths = (subject.muscles["biceps"], subject.muscles["triceps"])
        lines = [max(1, round(m.delay_s / dt_s)) for m in truths]  # a response after the command
        window = (self._drive.velocity_window_steps + 1) if self._drive is not None else 1
        first_line = ph.MUSCLE_STATE + 2 * ph.MUSCLE_STATE_SIZE + window
        self._s = np.zeros(first_line + sum(lines))
        self._k = k = ph.plant_constants(self.plant)
        k[ph.DT], k[ph.TORQUE_LIMIT], k[ph.FATIGUE] = dt_s, torque_limit_nm, float(fatigue)
        k[ph.COMPLIANT] = float(self.compliance)
        k[ph.LINK_INERTIA], k[ph.ARM_INERTIA] = subject.exo.inertia_kgm2, subject.arm_inertia_kgm2
        k[ph.CUFF_STIFFNESS], k[ph.CUFF_DAMPING] = (
            subject.interface.stiffness_nm_per_rad,
            subject.interface_damping_nms,
        )
        k[ph.ENCODER_RESOLUTION] = subject.exo.encoder_resolution_rad
        k[ph.NOISY], k[ph.VELOCITY_NOISE], k[ph.TORQUE_NOISE] = (
            float(noise),
            subject.exo.velocity_noise_rad_s,
            subject.exo.torque_noise_nm,
        )
        if "passive_torque" in self.effects:
            p = subject.passive
            k[
                [
                    ph.HAS_PASSIVE,
                    ph.PASSIVE_EXTENSION,
                    ph.PASSIVE_FLEXION,
                    ph.PASSIVE_DECAY,
                    ph.PASSIVE_VISCOUS,
                ]
            ] = (1.0, p.extension_torque_nm, p.flexion_torque_nm, p.decay_rad, p.viscous_nms)
        if "transmission" in self.effects:
            t = subject.transmission
            k[[ph.HAS_GEAR, ph.BREAKAWAY, ph.LOAD_FRICTION, ph.BACKLASH, ph.ROTOR_INERTIA]] = (
                1.0,
                t.breakaway_ratio,
                t.load_friction_fraction,
                t.backlash_rad,
                t.rotor_inertia_kgm2,
            )
        if self._drive is not None:
            d = self._drive
            k[[ph.HAS_DRIVE, ph.TORQUE_RATIO, ph.RIPPLE_FRACTION, ph.COGGING, ph.RIPPLE_PHASE]] = (
                1.0,
                d.torque_ratio,
                d.ripple_fraction,
                d.cogging_nm,
                d.ripple_phase_rad,
            )
        k[ph.WINDOW_LENGTH], k[ph.WINDOW_START] = window, ph.MUSCLE_STATE + 2 * ph.MUSCLE_STATE_SIZE
        if variability is not None:
            k[ph.HAS_SPREAD], k[ph.SPREAD_BI], k[ph.SPREAD_TRI] = (
                1.0,
                variability.spread["biceps"],
                variability.spread["triceps"],
            )
        start = first_line
        for i, (truth, line) in enumerate(zip(truths, lines, strict=True)):
            m = ph.MUSCLE_CONSTANTS + i * ph.MUSCLE_CONSTANTS_SIZE
            (a11, a12), (a21, a22) = (zoh := activation_zoh(truth.time_to_peak_s, dt_s))[0]
            b1, b2 = zoh[1]
            std = noise_std if noise else 0.0
            decay = dt_s / noise_time_s  # Ornstein-Uhlenbeck step of the torque noise, and one draw's gain
            k[m : m + ph.NOISE_GAIN + 1] = (
                truth.sign,
                truth.pw_threshold_s,
                truth.pw_saturation_span_s,
                truth.steepness_per_s,
                truth.midpoint_s,
                truth.nominal_current_a,
                truth.peak_torque_nm,
                truth.peak_angle_rad,
                truth.width_rad,
                truth.floor_fraction,
                truth.fatigue_min,
                truth.fatigue_time_s,
                truth.recovery_time_s,
                a11,
                a12,
                a21,
                a22,
                b1,
                b2,
                line,
                start,
                std,
                decay,
                std * math.sqrt(2.0 * decay),
            )
            if variability is not None:
                k[m + ph.HAS_FORCE_VELOCITY] = 1.0
                k[m + ph.MAX_SHORTENING], k[m + ph.HILL_CURVATURE] = (
                    variability.max_shortening_rad_s,
                    variability.hill_curvature,
                )
                if variability.potentiation_max > 0.0:
                    k[
                        [
                            m + ph.HAS_POTENTIATION,
                            m + ph.POTENTIATION_MAX,
                            m + ph.POTENTIATION_RISE,
                            m + ph.POTENTIATION_DECAY,
                        ]
                    ] = (
                        1.0,
                        variability.potentiation_max,
                        variability.potentiation_rise_s,
                        variability.potentiation_decay_s,
                    )
            start += line
        s = self._s
        for i in range(2):
            s[ph.MUSCLE_STATE + i * ph.MUSCLE_STATE_SIZE + ph.FITNESS] = 1.0
            s[ph.MUSCLE_STATE + i * ph.MUSCLE_STATE_SIZE + ph.GAIN] = 1.0
        self.muscles = {
            name: MuscleState(self, i, truth, variability)
            for i, (name, truth) in enumerate(zip(("biceps", "triceps"), truths, strict=True))
        }
        theta = subject.theta_rest_rad if theta0_rad is None else theta0_rad  # the forearm
        s[ph.THETA] = s[ph.LINK] = theta
        self.time_s = 0.0
        self._seen_now: ph.Observed | None = None  # see _seen
        self._fill_window()
        self._recording: list[tuple[float, float]] | None = None  # (time, forearm angle) after each step
        self._recorded_state: list[np.ndarray] = []  # ... and the state at _recorded_at then
        # the state a recording keeps: each muscle's torque, then its fitness, gain and potentiation
        self._recorded_at = np.array(
            [ph.TAU_BI, ph.TAU_TRI]
            + [m._at + f for m in self.muscles.values() for f in (ph.FITNESS, ph.GAIN, ph.POTENTIATION)]
        )

    def _fill_window(self, reading_rad: float | None = None) -> None:
        """The drive's velocity window holds only this encoder reading (the arm still; none: the
        reading now)."""
        self._observe()
        k = self._k
        start, length = int(k[ph.WINDOW_START]), int(k[ph.WINDOW_LENGTH])
        self._s[start : start + length] = self._encoder_reading_rad() if reading_rad is None else reading_rad
        self._s[ph.WINDOW_HEAD] = 0.0
        self._observe()

    def _observe(self) -> None:
        """What the rest of the rig reads, after a change of the state made here (not a period)."""
        self._seen_now = ph.observe(self._s, self._k, self._normals.left)

    @property
    def _seen(self) -> ph.Observed:
        """What physics.observe returns for the state now (worked out once after a compiled period,
        whose caller most often reads none of it)."""
        seen = self._seen_now
        if seen is None:
            seen = self._seen_now = ph.observe(self._s, self._k, self._normals.left)
        return seen

    @property
    def theta_rad(self) -> float:
        """The forearm's true angle."""
        return self._seen[1]

    @theta_rad.setter
    def theta_rad(self, value: float) -> None:
        """Move the forearm alone (the link follows at the next period; tests' disturbances)."""
        self._s[ph.THETA] = value
        self._observe()

    @property
    def theta_dot_rad_s(self) -> float:
        return self._seen[2]

    @property
    def link_theta_rad(self) -> float:
        """The exo's link (the forearm itself without compliance)."""
        return self._seen[3]

    @property
    def link_theta_dot_rad_s(self) -> float:
        return self._seen[4]

    @property
    def tau_exo_nm(self) -> float:
        """The torque the drive reports (its current times the datasheet constant)."""
        return self._seen[5]

    @property
    def encoder_theta_rad(self) -> float:
        """Where the drive's encoder is: the rotor side, the link plus the backlash gap."""
        return self._seen[6]

    def _encoder_reading_rad(self) -> float:
        """The encoder's angle as it reads it: quantized to its resolution."""
        return self._seen[7]

    def drive_velocity_rad_s(self) -> float:
        """The velocity the drive knows: with drive_estimates its encoder's differences averaged over
        its window (quantized, delayed by half the window), else the rotor's true velocity."""
        return self._seen[8]

    @property
    def gap_rad(self) -> float:
        """Transmission: the rotor's position in the backlash, relative to the link."""
        return float(self._s[ph.GAP])

    @property
    def stuck(self) -> bool:
        """Transmission: the link is held by static friction this period."""
        return bool(self._s[ph.STUCK])

    def fes_torque_nm(self) -> float:
        """Sum of the muscles' torques now (true, not measured)."""
        theta, theta_dot = self.theta_rad, self.theta_dot_rad_s
        return sum(m.torque_nm(theta, theta_dot) for m in self.muscles.values())

    def step(
        self,
        tau_exo_nm: float,
        pw_biceps_s: float = 0.0,
        pw_triceps_s: float = 0.0,
        current_biceps_a: float = 0.0,
        current_triceps_a: float = 0.0,
    ) -> tuple[float, float]:
        """Advance one period with these device outputs held; returns the true (θ, θ̇) of the forearm."""
        s, k, block, left = self.period_inputs(ph.NORMALS_PER_PERIOD)
        seen = ph.period(
            s, k, tau_exo_nm, pw_biceps_s, pw_triceps_s, current_biceps_a, current_triceps_a, block, left
        )
        self.period_done(seen, seen[0])
        return seen[1], seen[2]

    def warm_up(self) -> None:
        """Run once each compiled function a wall-clock rig calls, on copies of this body's state, so
        that loading them (from numba's cache, or compiling them) happens now, not inside the first
        periods a host commands: there it took 4–8 ms, and the first reply after a served rig's first
        arming came later than the host waits. The body, its time and its random draws are untouched."""
        s, k = self._s.copy(), self._k.copy()
        draws = np.zeros(max(ph.NORMALS_PER_PERIOD, ph.NORMALS_PER_READING))
        ph.observe(s, k, len(draws))
        ph.sense(s, k, draws, len(draws))
        ph.through_gear(0.0, s, k)
        for m in self.muscles.values():
            ph.muscle_torque(0.0, 0.0, s, k, m._index)
        ph.period(s, k, 0.0, 0.0, 0.0, 0.0, 0.0, draws, len(draws))

    def period_inputs(self, draws: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """For a compiled caller running ``physics.period`` itself (the simulated drive's frame): the
        state, the constants, the normal draws and how many are left (at least ``draws``)."""
        normals = self._normals
        if normals.left < draws:
            normals.ensure(draws)
        return self._s, self._k, normals.block, normals.left

    def period_done(self, seen: ph.Observed | None, draws_left: int) -> None:
        """A period has run (``seen``: what physics.period returned, or None for ``observe`` to work
        out when it is next read; the normal draws left now)."""
        self._seen_now = seen
        self._normals.left = draws_left
        self.time_s += self.dt_s
        if self._recording is not None:  # its torque scales are worked out when it stops
            self._recording.append((self.time_s, float(self._s[ph.THETA])))
            self._recorded_state.append(self._s[self._recorded_at])

    def _through_gear(self, tau_motor_nm: float) -> float:
        """Transmission: the torque that reaches the link now for this motor torque (see
        fesexo.hardware.sim.physics.through_gear), the rotor's travel in the backlash taken."""
        tau = float(ph.through_gear(tau_motor_nm, self._s, self._k))
        self._observe()
        return tau

    def start_recording(self) -> float:
        """Keep the simulator's truth after every step from now on (RECORDED); the time it starts."""
        self._recording, self._recorded_state = [], []
        return self.time_s

    def stop_recording(self) -> dict[str, np.ndarray]:
        """The truth after each step since ``start_recording``: RECORDED names → arrays."""
        head = np.array(self._recording or [], dtype=float).reshape(-1, 2)
        state = np.array(self._recorded_state, dtype=float).reshape(-1, len(self._recorded_at))
        self._recording, self._recorded_state = None, []
        # MuscleState.torque_scale, each step: fitness × gain × (1 + potentiation)
        scale = [state[:, i] * state[:, i + 1] * (1.0 + state[:, i + 2]) for i in (2, 5)]
        columns = (head[:, 0], head[:, 1], state[:, 0], state[:, 1], *scale)
        return dict(zip(RECORDED, columns, strict=True))

    def sense(self) -> SensorReading:
        """The drive's readings now (fesexo.hardware.sim.physics.sense)."""
        normals = self._normals
        if normals.left < ph.NORMALS_PER_READING:
            normals.ensure(ph.NORMALS_PER_READING)
        left, theta, velocity, tau = ph.sense(self._s, self._k, normals.block, normals.left)
        normals.left = left
        return SensorReading(theta, velocity, tau)

    def start_trial(self, repetition: int) -> None:
        """A new trial, its condition's `repetition`-th (from 0): each muscle's recruitment gain drifts
        by a few percent (FES is the uncertain source). The drift is the subject's for that repetition,
        whatever the condition and whatever ran before: the k-th trials of two conditions meet the same
        muscles (common random numbers, so a comparison of controllers on the virtual subject is paired
        trial by trial), and a resumed session meets the drift it would have met in one go."""
        if repetition < 0:
            raise ValueError(f"a trial's repetition counts from 0, not {repetition}")
        spawn_key = (*self._drift_seq.spawn_key, repetition)
        draws = np.random.default_rng(
            np.random.SeedSequence(self._drift_seq.entropy, spawn_key=spawn_key)
        ).standard_normal(len(self.muscles))
        for m, z in zip(self.muscles.values(), draws, strict=True):
            m.gain = 1.0 + (self._trial_cv * float(z) if self.noise else 0.0)

    def place(self, theta_rad: float) -> None:
        """The operator holds the arm still at this angle (forearm, link and rotor together)."""
        s = self._s
        s[ph.THETA] = s[ph.LINK] = theta_rad
        s[ph.THETA_DOT] = s[ph.LINK_DOT] = s[ph.GAP_RATE] = s[ph.GAP] = 0.0
        self._fill_window()

    def rest(self, duration_s: float, advance_time: bool = True) -> None:
        """The subject rests without stimulation (the exo holds the arm still)."""
        for m in self.muscles.values():
            m.rest(duration_s)
        s = self._s
        s[ph.THETA_DOT] = s[ph.LINK_DOT] = s[ph.GAP_RATE] = 0.0
        if self._drive is not None:  # at rest the drive's estimate settles to zero
            k = self._k
            newest = (int(s[ph.WINDOW_HEAD]) - 1) % int(k[ph.WINDOW_LENGTH])
            self._fill_window(float(s[int(k[ph.WINDOW_START]) + newest]))
        self._observe()
        if advance_time:
            self.time_s += duration_s
