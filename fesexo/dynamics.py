"""The lumped arm + exoskeleton elbow model (docs/method.md §2), written once.

    J θ̈ = τ_exo + τ_fes − F_k tanh(k θ̇) − F_c θ̇ − M sin(θ − θ_rest) [+ τ_stops(θ, θ̇)]

The same expression serves vectorized numpy code and the controllers (CasADi symbols,
linearization); only the math namespace passed in differs. The simulator's compiled period
(fesexo.hardware.sim.physics) computes it on floats, held equal to it by a test.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from functools import cached_property
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np
from scipy.linalg import expm

FRICTION_TANH_GAIN = 10.0  # s/rad: sharpness of the smooth Coulomb friction term

MATH = SimpleNamespace(sin=math.sin, tanh=math.tanh, fmax=max, fmin=min)
NUMPY = SimpleNamespace(sin=np.sin, tanh=np.tanh, fmax=np.maximum, fmin=np.minimum)
CASADI = SimpleNamespace(sin=ca.sin, tanh=ca.tanh, fmax=ca.fmax, fmin=ca.fmin)


@dataclass(frozen=True)
class JointStops:
    """Mechanical end stops: a stiff spring-damper that acts only beyond the hard joint limits."""

    theta_min_rad: float
    theta_max_rad: float
    stiffness_nm_per_rad: float = 500.0
    damping_nms: float = 5.0


@dataclass(frozen=True)
class PlantParams:
    """Parameters of the elbow plant; the simulator holds the true ones, controllers estimates."""

    inertia_kgm2: float
    gravity_gain_nm: float  # M = m g l
    theta_rest_rad: float
    friction_kinetic_nm: float
    friction_viscous_nms: float
    stops: JointStops | None = None

    @cached_property
    def inside_stops(self) -> PlantParams:
        """The plant where the end stops are not engaged (their torque is exactly zero there)."""
        return replace(self, stops=None)


def arm_inertia_kgm2(arm_mass_kg: float, circumference_m: float, length_m: float) -> float:
    """Inertia of a solid cylinder (the forearm) about the elbow: m (r²/4 + L²/3), r = C / 2π."""
    radius = circumference_m / (2.0 * math.pi)
    return arm_mass_kg * (radius**2 / 4.0 + length_m**2 / 3.0)


def gravity_torque(theta: Any, p: PlantParams, xp: SimpleNamespace = MATH) -> Any:
    """Torque gravity exerts on the forearm, pulling it toward θ_rest: −M sin(θ − θ_rest)."""
    return -p.gravity_gain_nm * xp.sin(theta - p.theta_rest_rad)


def stop_torque(theta: Any, theta_dot: Any, stops: JointStops, xp: SimpleNamespace = MATH) -> Any:
    """Restoring torque of the end stops; zero inside the hard limits."""
    over = xp.fmax(theta - stops.theta_max_rad, 0.0)
    under = xp.fmin(theta - stops.theta_min_rad, 0.0)
    spring = -stops.stiffness_nm_per_rad * (over + under)
    # damping only while penetrating a stop
    engaged = xp.fmin(1.0, (over - under) * 1e4)
    return spring - stops.damping_nms * theta_dot * engaged


def acceleration(
    theta: Any,
    theta_dot: Any,
    tau_exo: Any,
    tau_fes: Any,
    p: PlantParams,
    xp: SimpleNamespace = MATH,
) -> Any:
    """θ̈ of the elbow for the given state and input torques (any math namespace)."""
    torque = (
        tau_exo
        + tau_fes
        - p.friction_kinetic_nm * xp.tanh(FRICTION_TANH_GAIN * theta_dot)
        - p.friction_viscous_nms * theta_dot
        + gravity_torque(theta, p, xp)
    )
    if p.stops is not None:
        torque = torque + stop_torque(theta, theta_dot, p.stops, xp)
    return torque / p.inertia_kgm2


def state_derivative(x: np.ndarray, u: np.ndarray, p: PlantParams) -> np.ndarray:
    """ẋ = f(x, u) with x = [θ, θ̇], u = [τ_exo, τ_fes] (numpy, vectorized over trailing axes)."""
    return np.array([x[1], acceleration(x[0], x[1], u[0], u[1], p, NUMPY)])


def casadi_dynamics(p: PlantParams) -> ca.Function:
    """CasADi function f(x, u) -> ẋ of the same model, for controllers and code generation."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 2)
    xdot = ca.vertcat(x[1], acceleration(x[0], x[1], u[0], u[1], p, CASADI))
    return ca.Function("elbow_dynamics", [x, u], [xdot], ["x", "u"], ["xdot"])


def casadi_linearization(p: PlantParams) -> ca.Function:
    """CasADi function (x, u) -> (A, B) with A = ∂ẋ/∂x and B = ∂ẋ/∂u at any state and input."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 2)
    xdot = casadi_dynamics(p)(x, u)
    return ca.Function(
        "elbow_linearization",
        [x, u],
        [ca.jacobian(xdot, x), ca.jacobian(xdot, u)],
        ["x", "u"],
        ["A", "B"],
    )


def linearize(p: PlantParams, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Numeric A, B of the model about (x, u)."""
    a, b = casadi_linearization(p)(x, u)
    return np.asarray(a, dtype=float), np.asarray(b, dtype=float)


def activation_zoh(time_to_peak_s: float, dt_s: float) -> tuple[list[list[float]], list[float]]:
    """The muscle's activation dynamics H(s) = ω²/(s + ω)², ω = 1/T_p (docs/method.md §3), discretized
    exactly for an input held over dt_s: [a, ȧ]ₖ₊₁ = A [a, ȧ]ₖ + B uₖ, as Python floats."""
    w = 1.0 / time_to_peak_s
    m = np.zeros((3, 3))
    m[:2, :2] = [[0.0, 1.0], [-w * w, -2.0 * w]]
    m[1, 2] = w * w
    e = expm(m * dt_s)
    return e[:2, :2].tolist(), e[:2, 2].tolist()


def force_velocity(shortening_rad_s: float, max_shortening_rad_s: float, curvature: float) -> float:
    """A muscle's torque over its isometric torque at this shortening velocity (negative: lengthening):
    Hill's hyperbola while shortening (curvature a/F0; Hill, Proc R Soc B 126:136, 1938), rising to
    1.5 × isometric while lengthening (Katz, J Physiol 96:45, 1939). The simulator's truth and the
    delay-aware controller's nominal model."""
    v_max, k = max_shortening_rad_s, curvature
    if shortening_rad_s >= 0.0:
        v = min(shortening_rad_s, v_max)
        return (1.0 - v / v_max) / (1.0 + v / (k * v_max))
    w = -shortening_rad_s
    return 1.0 + 0.5 * w / (w + k * v_max)


@dataclass(frozen=True)
class MuscleDynamics:
    """A muscle's calibrated response to stimulation: transport delay and twitch time-to-peak (s)."""

    delay_s: float
    time_to_peak_s: float


class Activation:
    """One muscle's activation through its transport delay and twitch dynamics (docs/method.md §3),
    stepped once a period on Python floats: the simulator's truth and the controllers' model."""

    def __init__(self, dynamics: MuscleDynamics, dt_s: float) -> None:
        self.dynamics = dynamics
        self.dt_s = dt_s
        self.delay_samples = max(1, round(dynamics.delay_s / dt_s))  # a response after the command
        self._line: deque[float] = deque([0.0] * self.delay_samples)
        a_zoh, b_zoh = activation_zoh(dynamics.time_to_peak_s, dt_s)
        (self._a11, self._a12), (self._a21, self._a22) = a_zoh
        self._b1, self._b2 = b_zoh
        self.activation = 0.0
        self.rate_per_s = 0.0

    def step(self, commanded: float) -> float:
        """One period with ``commanded`` as the stimulation's activation now; the activation after it."""
        self._line.append(commanded)
        u = self._line.popleft()
        a, r = self.activation, self.rate_per_s
        self.activation = self._a11 * a + self._a12 * r + self._b1 * u
        self.rate_per_s = self._a21 * a + self._a22 * r + self._b2 * u
        return self.activation

    def settle(self, value: float) -> None:
        """As if ``value`` had been commanded for ever (a filter started at its input's first value)."""
        self._line = deque([value] * self.delay_samples)
        self.activation, self.rate_per_s = value, 0.0

    def in_flight(self, every: int, count: int) -> list[float]:
        """The commands that will reach the muscle at the next ``count`` instants ``every`` periods
        apart (the oldest first); past the delay line, the latest command."""
        line, last = self._line, self._line[-1]
        return [line[i * every] if i * every < len(line) else last for i in range(count)]
