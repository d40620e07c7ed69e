"""The simulated body: true physics of the virtual subject's elbow in the exoskeleton at 1 kHz.

Inputs are what the devices deliver (exo motor torque; per-muscle pulse width and current of
the 40 Hz pulse train); the output is the true joint state, plus what the exo's sensors would
read. Muscle chain per docs/method.md §3: recruitment -> transport delay -> critically damped
second-order activation -> fatigue-scaled, angle-dependent torque.

With ``compliance`` (docs/virtual-arm.md) the exo's link and the forearm are two bodies joined by
the cuff's spring-damper: the motor, its friction and the end stops act on the link, gravity and the
muscles on the forearm, and the drive's encoder sees the link. Without it they are one rigid body,
the controllers' own model.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Collection
from typing import NamedTuple

import numpy as np

from fesexo.dynamics import (
    FRICTION_TANH_GAIN,
    Activation,
    JointStops,
    MuscleDynamics,
    PlantParams,
    gravity_torque,
    rk4_step,
    stop_torque,
)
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
    """Standard normal draws in blocks (one numpy call per block keeps the 1 kHz step cheap)."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._block: list[float] = []

    def __call__(self) -> float:
        if not self._block:
            self._block = self._rng.standard_normal(_NOISE_BLOCK).tolist()
        return self._block.pop()


class MuscleState:
    """Activation, fatigue and noise state of one stimulated muscle."""

    def __init__(
        self,
        truth: MuscleTruth,
        dt_s: float,
        normals: _Normals,
        noisy: bool,
        noise_std: float,
        noise_time_s: float,
        fatigue: bool,
        variability: FesVariabilityTruth | None = None,
    ) -> None:
        self.truth = truth
        self._variability = variability
        self.dt_s = dt_s
        self._normals = normals
        self._noisy = noisy
        self._fatigue = fatigue
        self._fatigue_constants = (truth.fatigue_min, truth.fatigue_time_s, truth.recovery_time_s)
        self._activation = Activation(MuscleDynamics(truth.delay_s, truth.time_to_peak_s), dt_s)
        self.activation = 0.0
        self.fitness = 1.0  # μ of the fatigue model, 1 = fresh
        self.gain = 1.0  # trial-to-trial recruitment drift
        self._noise = 0.0
        self._noise_std = noise_std if noisy else 0.0
        # Ornstein-Uhlenbeck step of the torque noise: decay per period, and the gain of one draw
        self._noise_decay = dt_s / noise_time_s
        self._noise_gain = self._noise_std * math.sqrt(2.0 * self._noise_decay)
        self._pw_s = -1.0
        self._current_a = -1.0
        self._recruited = 0.0
        self.potentiation = 0.0  # fractional twitch potentiation (fes_variability)
        self._potentiation = (
            (variability.potentiation_max, variability.potentiation_rise_s, variability.potentiation_decay_s)
            if variability is not None and variability.potentiation_max > 0.0
            else None
        )

    def recruitment(self, pw_s: float, current_a: float) -> float:
        if pw_s != self._pw_s or current_a != self._current_a:
            self._pw_s, self._current_a = pw_s, current_a
            self._recruited = self.truth.recruitment(pw_s, current_a) if pw_s > 0 else 0.0
        return self._recruited

    def step(self, pw_s: float, current_a: float, spread: float = 0.0) -> None:
        """One period; ``spread``: recruitment the antagonist's channel adds by current spread."""
        recruited = self.recruitment(pw_s, current_a)
        activation = self.activation = self._activation.step(
            min(1.0, recruited + spread) if spread else recruited
        )
        act = 0.0 if activation < 0.0 else 1.0 if activation > 1.0 else activation  # clamped to [0, 1]
        dt = self.dt_s
        if self._fatigue:
            fitness_min, fatigue_time_s, recovery_time_s = self._fatigue_constants
            fitness = self.fitness
            self.fitness = fitness + dt * (
                (fitness_min - fitness) * act / fatigue_time_s
                + (1.0 - fitness) * (1.0 - act) / recovery_time_s
            )
        if self._noise_std > 0.0:
            self._noise += -self._noise * self._noise_decay + self._noise_gain * self._normals()
        if self._potentiation is not None:
            potentiation_max, rise_s, decay_s = self._potentiation
            target = potentiation_max * act
            potentiation = self.potentiation
            time_s = rise_s if target > potentiation else decay_s
            self.potentiation = potentiation + dt * (target - potentiation) / time_s

    @property
    def torque_scale(self) -> float:
        """How strong the muscle is now against its fresh self: fatigue × the trial's recruitment drift
        × potentiation (the truth an online FES gain estimate is measured against; the torque noise
        and the force-velocity factor are excluded, they change within milliseconds)."""
        return self.fitness * self.gain * (1.0 + self.potentiation)

    def torque_nm(self, theta_rad: float, theta_dot_rad_s: float = 0.0) -> float:
        """Signed torque the muscle exerts now at this angle (and velocity, with fes_variability)."""
        scale = self.fitness * self.gain * (1.0 + self._noise)
        v = self._variability
        if v is not None:
            scale *= (1.0 + self.potentiation) * v.force_velocity(self.truth.sign * theta_dot_rad_s)
        return self.truth.sign * scale * self.activation * self.truth.max_torque_nm(theta_rad)

    def rest(self, duration_s: float) -> None:
        """No stimulation for a while: activation decays away and fatigue recovers (exactly)."""
        self._activation = Activation(self._activation.dynamics, self.dt_s)
        self.activation = 0.0
        self.fitness = 1.0 - (1.0 - self.fitness) * math.exp(-duration_s / self.truth.recovery_time_s)
        if self._variability is not None:
            self.potentiation *= math.exp(-duration_s / self._variability.potentiation_decay_s)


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
        self._passive = subject.passive if "passive_torque" in self.effects else None
        self._transmission = subject.transmission if "transmission" in self.effects else None
        self._drive = subject.drive if "drive_estimates" in self.effects else None
        variability = subject.fes if "fes_variability" in self.effects else None
        self._spread = variability.spread if variability is not None else None
        # the two sides of a compliant coupling, each in the one plant expression of fesexo.dynamics
        self._link = PlantParams(subject.exo.inertia_kgm2, 0.0, 0.0, subject.exo.friction_kinetic_nm,
                                 subject.exo.friction_viscous_nms, stops)  # fmt: skip
        self._arm = PlantParams(
            subject.arm_inertia_kgm2, subject.gravity_gain_nm, subject.theta_rest_rad, 0.0, 0.0
        )
        self._k_nm_per_rad = subject.interface.stiffness_nm_per_rad
        self._c_nms = subject.interface_damping_nms
        self.torque_limit_nm = torque_limit_nm
        self.noise = noise
        seq = (
            subject_seed(subject.cohort_seed, subject.subject_id)
            if seed is None
            else np.random.SeedSequence(seed)
        )
        noise_seq, self._drift_seq = seq.spawn(2)
        self._rng = np.random.default_rng(noise_seq)
        self._normals = _Normals(self._rng)
        self._trial_cv = subject.recruitment_drift if variability is None else variability.trial_cv
        noise_std = subject.torque_noise if variability is None else variability.pulse_cv
        noise_time_s = subject.torque_noise_time_s if variability is None else variability.pulse_noise_time_s
        self.muscles = {
            name: MuscleState(
                truth, dt_s, self._normals, noise, noise_std, noise_time_s, fatigue, variability
            )
            for name, truth in subject.muscles.items()
        }
        self._biceps, self._triceps = self.muscles["biceps"], self.muscles["triceps"]
        self.time_s = 0.0
        self.theta_rad = subject.theta_rest_rad if theta0_rad is None else theta0_rad  # the forearm
        self.theta_dot_rad_s = 0.0
        self.link_theta_rad = self.theta_rad  # the exo's link
        self.link_theta_dot_rad_s = 0.0
        self.tau_exo_nm = 0.0  # the torque the drive reports (its current times the datasheet constant)
        self.gap_rad = 0.0  # transmission: the rotor's position in the backlash, relative to the link
        self._gap_rate_rad_s = 0.0
        self.stuck = False  # transmission: the link is held by static friction this period
        self._encoder_resolution_rad = subject.exo.encoder_resolution_rad
        self._velocity_window: deque[float] = deque(
            [self._encoder_reading_rad()] * ((self._drive.velocity_window_steps + 1) if self._drive else 1)
        )
        self._recording: list[tuple[float, ...]] | None = None  # RECORDED rows

    @property
    def encoder_theta_rad(self) -> float:
        """Where the drive's encoder is: the rotor side, the link plus the backlash gap."""
        return self.link_theta_rad + self.gap_rad

    def _encoder_reading_rad(self) -> float:
        """The encoder's angle as it reads it: quantized to its resolution."""
        q = self._encoder_resolution_rad
        return round((self.link_theta_rad + self.gap_rad) / q) * q

    @property
    def encoder_theta_dot_rad_s(self) -> float:
        return self.link_theta_dot_rad_s + self._gap_rate_rad_s

    def drive_velocity_rad_s(self) -> float:
        """The velocity the drive knows: with drive_estimates its encoder's differences averaged over
        its window (quantized, delayed by half the window), else the rotor's true velocity."""
        if self._drive is None:
            return self.encoder_theta_dot_rad_s
        window = self._velocity_window
        return (window[-1] - window[0]) / ((len(window) - 1) * self.dt_s)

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
        limit = self.torque_limit_nm
        tau = min(max(tau_exo_nm, -limit), limit)
        self.tau_exo_nm = tau
        if self._drive is not None:
            tau = self._drive.delivered_nm(tau, self.encoder_theta_rad)
        bi, tri = self._biceps, self._triceps
        if self._spread is None:
            bi.step(pw_biceps_s, current_biceps_a)
            tri.step(pw_triceps_s, current_triceps_a)
        else:  # current spread: each channel also recruits a share of its antagonist
            from_bi = self._spread["biceps"] * bi.recruitment(pw_biceps_s, current_biceps_a)
            from_tri = self._spread["triceps"] * tri.recruitment(pw_triceps_s, current_triceps_a)
            bi.step(pw_biceps_s, current_biceps_a, from_tri)
            tri.step(pw_triceps_s, current_triceps_a, from_bi)
        theta, theta_dot = self.theta_rad, self.theta_dot_rad_s
        tau_bi, tau_tri = bi.torque_nm(theta, theta_dot), tri.torque_nm(theta, theta_dot)
        tau_arm = tau_bi + tau_tri
        if self._passive is not None:
            tau_arm += self._passive.torque_nm(theta, theta_dot)
        if self._transmission is not None:
            tau = self._through_gear(tau)
        if self.compliance:
            self._coupled_step(tau, tau_arm)
        else:
            self._rigid_step(tau, tau_arm)
        self.time_s += self.dt_s
        if self._drive is not None:
            self._velocity_window.append(self._encoder_reading_rad())
            self._velocity_window.popleft()
        if self._recording is not None:
            self._recording.append(
                (self.time_s, self.theta_rad, tau_bi, tau_tri, bi.torque_scale, tri.torque_scale)
            )
        return self.theta_rad, self.theta_dot_rad_s

    def _through_gear(self, tau_motor_nm: float) -> float:
        """Transmission: the torque that reaches the link through the backlash and the load-dependent
        friction. In contact on the side the motor pushes toward, all of it; inside the gap none,
        while the rotor crosses it on its own inertia."""
        t = self._transmission
        assert t is not None
        half = 0.5 * t.backlash_rad
        g = self.gap_rad
        side = 1.0 if g >= half else -1.0 if g <= -half else 0.0
        if side != 0.0 and tau_motor_nm * side >= 0.0:
            self._gap_rate_rad_s = 0.0
        else:  # free in the gap
            rate = self._gap_rate_rad_s + tau_motor_nm / t.rotor_inertia_kgm2 * self.dt_s
            g += rate * self.dt_s
            if abs(g) >= half:  # it closes within this period: contact from here on
                g, rate = math.copysign(half, g), 0.0
            self.gap_rad, self._gap_rate_rad_s = g, rate
            if abs(g) < half:
                return 0.0
        w = self.link_theta_dot_rad_s
        return tau_motor_nm - t.load_friction_fraction * abs(tau_motor_nm) * math.tanh(FRICTION_TANH_GAIN * w)

    def _sticks(self, theta_dot_before: float, theta_dot_after: float, net_torque_nm: float) -> bool:
        """Transmission: the link's velocity reached or crossed zero this period and the torque on it
        (friction aside) is below the static friction: it sticks (Karnopp's model)."""
        t = self._transmission
        if t is None:
            return False
        stopping = theta_dot_before == 0.0 or theta_dot_before * theta_dot_after <= 0.0
        return stopping and abs(net_torque_nm) <= t.breakaway_ratio * self.subject.exo.friction_kinetic_nm

    def _rigid_step(self, tau_motor_nm: float, tau_arm_nm: float) -> None:
        theta, theta_dot = self.theta_rad, self.theta_dot_rad_s
        new_theta, new_theta_dot = rk4_step(theta, theta_dot, tau_motor_nm, tau_arm_nm, self.plant, self.dt_s)
        if self._transmission is not None:
            net = tau_motor_nm + tau_arm_nm + gravity_torque(theta, self.plant)
            if self.plant.stops is not None:
                net += stop_torque(theta, 0.0, self.plant.stops)
            self.stuck = self._sticks(theta_dot, new_theta_dot, net)
            if self.stuck:
                new_theta, new_theta_dot = theta, 0.0
        self.theta_rad, self.theta_dot_rad_s = new_theta, new_theta_dot
        self.link_theta_rad, self.link_theta_dot_rad_s = new_theta, new_theta_dot

    def start_recording(self) -> float:
        """Keep the simulator's truth after every step from now on (RECORDED); the time it starts."""
        self._recording = []
        return self.time_s

    def stop_recording(self) -> dict[str, np.ndarray]:
        """The truth after each step since ``start_recording``: RECORDED names → arrays."""
        rows = np.array(self._recording or [], dtype=float).reshape(-1, len(RECORDED))
        self._recording = None
        return {name: rows[:, i] for i, name in enumerate(RECORDED)}

    def _coupled_step(self, tau_motor_nm: float, tau_arm_nm: float) -> None:
        """One classical Runge-Kutta step of link and forearm joined by the cuff (torques held); a link
        held by static friction stays put while the forearm moves on the cuff."""
        k, c, link, dt = self._k_nm_per_rad, self._c_nms, self._link, self.dt_s
        lo, hi, free, stopped = link.stages
        arm_acc = self._arm.accelerate
        q, w, a, v = self.link_theta_rad, self.link_theta_dot_rad_s, self.theta_rad, self.theta_dot_rad_s
        held = self.stuck and self._transmission is not None
        # the four stages' rates; the cuff passes k (q − a) + c (w − v) from the link to the forearm
        h = 0.5 * dt
        cuff = k * (q - a) + c * (w - v)
        dw1, dv1 = (
            0.0 if held else (free if lo <= q <= hi else stopped)(q, w, tau_motor_nm, -cuff),
            arm_acc(a, v, cuff, tau_arm_nm),
        )
        q2, w2, a2, v2 = q + h * w, w + h * dw1, a + h * v, v + h * dv1
        cuff = k * (q2 - a2) + c * (w2 - v2)
        dw2, dv2 = (
            0.0 if held else (free if lo <= q2 <= hi else stopped)(q2, w2, tau_motor_nm, -cuff),
            arm_acc(a2, v2, cuff, tau_arm_nm),
        )
        q3, w3, a3, v3 = q + h * w2, w + h * dw2, a + h * v2, v + h * dv2
        cuff = k * (q3 - a3) + c * (w3 - v3)
        dw3, dv3 = (
            0.0 if held else (free if lo <= q3 <= hi else stopped)(q3, w3, tau_motor_nm, -cuff),
            arm_acc(a3, v3, cuff, tau_arm_nm),
        )
        q4, w4, a4, v4 = q + dt * w3, w + dt * dw3, a + dt * v3, v + dt * dv3
        cuff = k * (q4 - a4) + c * (w4 - v4)
        dw4, dv4 = (
            0.0 if held else (free if lo <= q4 <= hi else stopped)(q4, w4, tau_motor_nm, -cuff),
            arm_acc(a4, v4, cuff, tau_arm_nm),
        )
        new_q = q + dt / 6.0 * (w + 2.0 * w2 + 2.0 * w3 + w4)
        new_w = w + dt / 6.0 * (dw1 + 2.0 * dw2 + 2.0 * dw3 + dw4)
        self.theta_rad = a + dt / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4)
        self.theta_dot_rad_s = v + dt / 6.0 * (dv1 + 2.0 * dv2 + 2.0 * dv3 + dv4)
        if self._transmission is not None:
            net = tau_motor_nm - (k * (q - a) + c * (w - v))
            if link.stops is not None and not lo <= q <= hi:  # inside the stops their torque is exactly 0
                net += stop_torque(q, 0.0, link.stops)
            self.stuck = self._sticks(w, new_w, net)
            if self.stuck:
                new_q, new_w = q, 0.0
        self.link_theta_rad, self.link_theta_dot_rad_s = new_q, new_w

    def sense(self) -> SensorReading:
        """The drive's readings now: its encoder's quantized angle (rotor side), its velocity (the true
        one plus noise, or with drive_estimates its own estimate) and its torque (the current it drove
        times the datasheet constant, plus noise)."""
        exo = self.subject.exo
        theta = self._encoder_reading_rad()
        velocity = self.drive_velocity_rad_s()
        if not self.noise:
            return SensorReading(theta, velocity, self.tau_exo_nm)
        return SensorReading(
            theta,
            velocity + (0.0 if self._drive is not None else exo.velocity_noise_rad_s * self._normals()),
            self.tau_exo_nm + exo.torque_noise_nm * self._normals(),
        )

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
        self.theta_rad = self.link_theta_rad = theta_rad
        self.theta_dot_rad_s = self.link_theta_dot_rad_s = self._gap_rate_rad_s = self.gap_rad = 0.0
        self._velocity_window = deque([self._encoder_reading_rad()] * len(self._velocity_window))

    def rest(self, duration_s: float, advance_time: bool = True) -> None:
        """The subject rests without stimulation (the exo holds the arm still)."""
        for m in self.muscles.values():
            m.rest(duration_s)
        self.theta_dot_rad_s = self.link_theta_dot_rad_s = self._gap_rate_rad_s = 0.0
        if self._drive is not None:  # at rest the drive's estimate settles to zero
            self._velocity_window = deque([self._velocity_window[-1]] * len(self._velocity_window))
        if advance_time:
            self.time_s += duration_s
