"""One control period of the virtual subject's true physics, compiled (numba).

The simulated body (fesexo.hardware.sim.body) keeps its whole state in one float array and its
constants in another; ``period`` advances them by one period: the muscles' recruitment, delay,
activation, fatigue, noise and potentiation, the drive's delivered torque, the passive joint, the
gear's backlash and friction, and one classical Runge-Kutta step of the rigid or the compliant
(link + cuff + forearm) plant. The functions are plain Python over floats and arrays that numba
compiles: the same source runs interpreted as each function's ``py_func``, and a test holds the two
equal bit for bit. Every expression keeps the operations and their order of the plant's written
model (fesexo.dynamics.acceleration, held equal by a test), so compiling changed no number.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numba import njit

from fesexo import dynamics
from fesexo.dynamics import FRICTION_TANH_GAIN, PlantParams

jit = njit(cache=True)  # compiled once, cached beside the module; the GIL kept (a call is ~2 µs)

# --- the state array: the body, then each muscle's block, then the drive's velocity window and the
# muscles' delay lines (their offsets are constants)
THETA, THETA_DOT, LINK, LINK_DOT, TAU_EXO, GAP, GAP_RATE, STUCK, TAU_BI, TAU_TRI, WINDOW_HEAD = range(11)
MUSCLE_STATE = WINDOW_HEAD + 1  # first muscle's block; the second follows
ACTIVATION, RATE, FITNESS, GAIN, NOISE, POTENTIATION, LINE_HEAD = range(7)
MUSCLE_STATE_SIZE = 7

# --- the constants array
(
    DT,
    TORQUE_LIMIT,
    HAS_DRIVE,
    HAS_SPREAD,
    SPREAD_BI,
    SPREAD_TRI,
    HAS_PASSIVE,
    PASSIVE_EXTENSION,
    PASSIVE_FLEXION,
    PASSIVE_DECAY,
    PASSIVE_VISCOUS,
    HAS_GEAR,
    BREAKAWAY,
    LOAD_FRICTION,
    BACKLASH,
    ROTOR_INERTIA,
    COMPLIANT,
    FATIGUE,
    STOP_LO,
    STOP_HI,
    STOP_STIFFNESS,
    STOP_DAMPING,
    INERTIA,
    GRAVITY,
    THETA_REST,
    FRICTION_KINETIC,
    FRICTION_VISCOUS,
    LINK_INERTIA,
    ARM_INERTIA,
    CUFF_STIFFNESS,
    CUFF_DAMPING,
    ENCODER_RESOLUTION,
    TORQUE_RATIO,
    RIPPLE_FRACTION,
    COGGING,
    RIPPLE_PHASE,
    WINDOW_LENGTH,
    WINDOW_START,
    NOISY,
    VELOCITY_NOISE,
    TORQUE_NOISE,
) = range(41)
MUSCLE_CONSTANTS = TORQUE_NOISE + 1  # first muscle's block; the second follows
(
    SIGN,
    THRESHOLD,
    SPAN,
    STEEPNESS,
    MIDPOINT,
    NOMINAL_CURRENT,
    PEAK_TORQUE,
    PEAK_ANGLE,
    WIDTH,
    FLOOR,
    FATIGUE_MIN,
    FATIGUE_TIME,
    RECOVERY_TIME,
    A11,
    A12,
    A21,
    A22,
    B1,
    B2,
    LINE_LENGTH,
    LINE_START,
    NOISE_STD,
    NOISE_DECAY,
    NOISE_GAIN,
    HAS_POTENTIATION,
    POTENTIATION_MAX,
    POTENTIATION_RISE,
    POTENTIATION_DECAY,
    HAS_FORCE_VELOCITY,
    MAX_SHORTENING,
    HILL_CURVATURE,
) = range(31)
MUSCLE_CONSTANTS_SIZE = HILL_CURVATURE + 1
CONSTANTS_SIZE = MUSCLE_CONSTANTS + 2 * MUSCLE_CONSTANTS_SIZE  # the body's constants and its two muscles'
RIPPLE_PERIODS_PER_TURN = 126.0  # the drive's torque ripple, AK80-6: 21 pole pairs behind a 6:1 gear
# the elbow's anatomical ends in fesexo's angle (0 at a right angle, flexion +): full extension is an
# elbow angle of 0°, full flexion about 145°
FULL_EXTENSION_RAD = math.radians(-90.0)
FULL_FLEXION_RAD = math.radians(55.0)
NORMALS_PER_PERIOD = 2  # the most standard normal draws one period takes (each muscle's noise)
NORMALS_PER_READING = 2  # ... and one reading of the sensors (velocity and torque noise)


@jit
def acceleration(
    theta: float,
    theta_dot: float,
    tau_exo: float,
    tau_fes: float,
    friction_kinetic: float,
    friction_viscous: float,
    gravity: float,
    theta_rest: float,
    inertia: float,
    stop_lo: float,
    stop_hi: float,
    stop_stiffness: float,
    stop_damping: float,
) -> float:
    """θ̈ of fesexo.dynamics.acceleration on floats; inside [stop_lo, stop_hi] the stops' torque is
    left out, being exactly zero there (±inf: no stops)."""
    torque = (
        tau_exo
        + tau_fes
        - friction_kinetic * math.tanh(FRICTION_TANH_GAIN * theta_dot)
        - friction_viscous * theta_dot
        + -gravity * math.sin(theta - theta_rest)
    )
    if stop_lo <= theta <= stop_hi:
        return torque / inertia
    over = max(theta - stop_hi, 0.0)
    under = min(theta - stop_lo, 0.0)
    return (
        torque
        + (-stop_stiffness * (over + under) - stop_damping * theta_dot * min(1.0, (over - under) * 1e4))
    ) / inertia


def plant_constants(plant: PlantParams) -> np.ndarray:
    """A constants array holding this rigid plant (the rest zero)."""
    k = np.zeros(CONSTANTS_SIZE)
    k[[INERTIA, GRAVITY, THETA_REST, FRICTION_KINETIC, FRICTION_VISCOUS]] = (
        plant.inertia_kgm2,
        plant.gravity_gain_nm,
        plant.theta_rest_rad,
        plant.friction_kinetic_nm,
        plant.friction_viscous_nms,
    )
    stops = plant.stops
    k[[STOP_LO, STOP_HI, STOP_STIFFNESS, STOP_DAMPING]] = (
        (stops.theta_min_rad, stops.theta_max_rad, stops.stiffness_nm_per_rad, stops.damping_nms)
        if stops is not None
        else (-math.inf, math.inf, 0.0, 0.0)
    )
    return k


@lru_cache(maxsize=64)
def _constants_of(plant: PlantParams) -> np.ndarray:
    return plant_constants(plant)


def rk4_step(
    theta: float, theta_dot: float, tau_exo: float, tau_fes: float, plant: PlantParams, dt_s: float
) -> tuple[float, float]:
    """One classical Runge-Kutta step of this rigid plant with the torques held (the simulator's)."""
    theta_next, theta_dot_next = _rk4(theta, theta_dot, tau_exo, tau_fes, _constants_of(plant), dt_s)
    return float(theta_next), float(theta_dot_next)


@jit
def _rk4(
    theta: float, theta_dot: float, tau_exo: float, tau_fes: float, c: np.ndarray, dt_s: float
) -> tuple[float, float]:
    """One classical Runge-Kutta step of the rigid plant whose constants ``c`` holds, torques held. A
    stage inside the end stops leaves their torque out, exactly zero there (the same numbers)."""
    fk, fv, g, rest, j = c[FRICTION_KINETIC], c[FRICTION_VISCOUS], c[GRAVITY], c[THETA_REST], c[INERTIA]
    lo, hi, ks, ds = c[STOP_LO], c[STOP_HI], c[STOP_STIFFNESS], c[STOP_DAMPING]
    h = 0.5 * dt_s
    a1 = acceleration(theta, theta_dot, tau_exo, tau_fes, fk, fv, g, rest, j, lo, hi, ks, ds)
    v2, theta2 = theta_dot + h * a1, theta + h * theta_dot
    a2 = acceleration(theta2, v2, tau_exo, tau_fes, fk, fv, g, rest, j, lo, hi, ks, ds)
    v3, theta3 = theta_dot + h * a2, theta + h * v2
    a3 = acceleration(theta3, v3, tau_exo, tau_fes, fk, fv, g, rest, j, lo, hi, ks, ds)
    v4, theta4 = theta_dot + dt_s * a3, theta + dt_s * v3
    a4 = acceleration(theta4, v4, tau_exo, tau_fes, fk, fv, g, rest, j, lo, hi, ks, ds)
    theta_next = theta + dt_s / 6.0 * (theta_dot + 2.0 * v2 + 2.0 * v3 + v4)
    theta_dot_next = theta_dot + dt_s / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    return theta_next, theta_dot_next


@jit
def recruitment(
    pw_s: float,
    current_a: float,
    threshold_s: float,
    span_s: float,
    steepness_per_s: float,
    midpoint_s: float,
    nominal_current_a: float,
) -> float:
    """Fraction of a muscle one pulse recruits: the sigmoid in x = pw_eff − threshold, normalized to
    1 at the span (MuscleTruth.recruitment)."""
    x = pw_s * (current_a / nominal_current_a) - threshold_s
    if x <= 0.0 or current_a <= 0.0:
        return 0.0
    b, c = steepness_per_s, midpoint_s
    at_x = 1.0 / (1.0 + math.exp(-b * (x - c))) - 1.0 / (1.0 + math.exp(b * c))
    at_span = 1.0 / (1.0 + math.exp(-b * (span_s - c))) - 1.0 / (1.0 + math.exp(b * c))
    return at_x / at_span


@jit
def max_torque(
    theta_rad: float, peak_nm: float, peak_angle_rad: float, width_rad: float, floor: float
) -> float:
    """A fresh muscle's full-recruitment torque magnitude at this angle (MuscleTruth.max_torque_nm)."""
    z = (theta_rad - peak_angle_rad) / width_rad
    return peak_nm * (floor + (1.0 - floor) * math.exp(-0.5 * z * z))


force_velocity = jit(dynamics.force_velocity)


@jit
def _recruited(pw_s: float, current_a: float, k: np.ndarray, m: int) -> float:
    if not pw_s > 0:
        return 0.0
    return recruitment(
        pw_s,
        current_a,
        k[m + THRESHOLD],
        k[m + SPAN],
        k[m + STEEPNESS],
        k[m + MIDPOINT],
        k[m + NOMINAL_CURRENT],
    )


@jit
def muscle_torque(theta_rad: float, theta_dot_rad_s: float, s: np.ndarray, k: np.ndarray, i: int) -> float:
    """Signed torque muscle ``i`` (0 biceps, 1 triceps) exerts now at this angle and velocity."""
    ms, m = MUSCLE_STATE + i * MUSCLE_STATE_SIZE, MUSCLE_CONSTANTS + i * MUSCLE_CONSTANTS_SIZE
    sign = k[m + SIGN]
    scale = s[ms + FITNESS] * s[ms + GAIN] * (1.0 + s[ms + NOISE])
    if k[m + HAS_FORCE_VELOCITY] != 0.0:
        scale *= (1.0 + s[ms + POTENTIATION]) * force_velocity(
            sign * theta_dot_rad_s, k[m + MAX_SHORTENING], k[m + HILL_CURVATURE]
        )
    return (
        sign
        * scale
        * s[ms + ACTIVATION]
        * max_torque(theta_rad, k[m + PEAK_TORQUE], k[m + PEAK_ANGLE], k[m + WIDTH], k[m + FLOOR])
    )


@jit
def _muscle_step(
    s: np.ndarray, k: np.ndarray, i: int, recruited: float, spread: float, normals: np.ndarray, left: int
) -> int:
    """One period of muscle ``i``: its delay line, activation, fatigue, noise and potentiation; the
    normal draws left after it."""
    ms, m = MUSCLE_STATE + i * MUSCLE_STATE_SIZE, MUSCLE_CONSTANTS + i * MUSCLE_CONSTANTS_SIZE
    commanded = min(1.0, recruited + spread) if spread != 0.0 else recruited
    # the transport delay: the command from LINE_LENGTH periods ago reaches the muscle now
    head, length, start = int(s[ms + LINE_HEAD]), int(k[m + LINE_LENGTH]), int(k[m + LINE_START])
    u = s[start + head]
    s[start + head] = commanded
    s[ms + LINE_HEAD] = float((head + 1) % length)
    a, r = s[ms + ACTIVATION], s[ms + RATE]
    activation = s[ms + ACTIVATION] = k[m + A11] * a + k[m + A12] * r + k[m + B1] * u
    s[ms + RATE] = k[m + A21] * a + k[m + A22] * r + k[m + B2] * u
    act = 0.0 if activation < 0.0 else 1.0 if activation > 1.0 else activation
    dt = k[DT]
    if k[FATIGUE] != 0.0:
        fitness = s[ms + FITNESS]
        s[ms + FITNESS] = fitness + dt * (
            (k[m + FATIGUE_MIN] - fitness) * act / k[m + FATIGUE_TIME]
            + (1.0 - fitness) * (1.0 - act) / k[m + RECOVERY_TIME]
        )
    if k[m + NOISE_STD] > 0.0:
        left -= 1
        noise = s[ms + NOISE]
        s[ms + NOISE] = noise + (-noise * k[m + NOISE_DECAY] + k[m + NOISE_GAIN] * normals[left])
    if k[m + HAS_POTENTIATION] != 0.0:
        target = k[m + POTENTIATION_MAX] * act
        potentiation = s[ms + POTENTIATION]
        time_s = k[m + POTENTIATION_RISE] if target > potentiation else k[m + POTENTIATION_DECAY]
        s[ms + POTENTIATION] = potentiation + dt * (target - potentiation) / time_s
    return left


@jit
def delivered(
    commanded_nm: float,
    rotor_theta_rad: float,
    torque_ratio: float,
    ripple_fraction: float,
    cogging_nm: float,
    ripple_phase_rad: float,
) -> float:
    """Torque the motor delivers for a commanded (reported) torque at this rotor angle (DriveTruth)."""
    ripple = (ripple_fraction * abs(commanded_nm) + cogging_nm) * math.sin(
        RIPPLE_PERIODS_PER_TURN * rotor_theta_rad + ripple_phase_rad
    )
    return torque_ratio * commanded_nm + ripple


@jit
def passive(
    theta_rad: float,
    theta_dot_rad_s: float,
    extension_nm: float,
    flexion_nm: float,
    decay_rad: float,
    viscous_nms: float,
) -> float:
    """The elbow's signed passive torque (PassiveJointTruth)."""
    d = decay_rad
    return (
        extension_nm * math.exp(-(theta_rad - FULL_EXTENSION_RAD) / d)
        - flexion_nm * math.exp(-(FULL_FLEXION_RAD - theta_rad) / d)
        - viscous_nms * theta_dot_rad_s
    )


@jit
def through_gear(tau_motor_nm: float, s: np.ndarray, k: np.ndarray) -> float:
    """Transmission: the torque that reaches the link through the backlash and the load-dependent
    friction. In contact on the side the motor pushes toward, all of it; inside the gap none,
    while the rotor crosses it on its own inertia."""
    half = 0.5 * k[BACKLASH]
    g = s[GAP]
    side = 1.0 if g >= half else -1.0 if g <= -half else 0.0
    if side != 0.0 and tau_motor_nm * side >= 0.0:
        s[GAP_RATE] = 0.0
    else:  # free in the gap
        rate = s[GAP_RATE] + tau_motor_nm / k[ROTOR_INERTIA] * k[DT]
        g += rate * k[DT]
        if abs(g) >= half:  # it closes within this period: contact from here on
            g, rate = math.copysign(half, g), 0.0
        s[GAP], s[GAP_RATE] = g, rate
        if abs(g) < half:
            return 0.0
    w = s[LINK_DOT]
    return tau_motor_nm - k[LOAD_FRICTION] * abs(tau_motor_nm) * math.tanh(FRICTION_TANH_GAIN * w)


@jit
def _sticks(theta_dot_before: float, theta_dot_after: float, net_torque_nm: float, k: np.ndarray) -> bool:
    """Transmission: the link's velocity reached or crossed zero this period and the torque on it
    (friction aside) is below the static friction: it sticks (Karnopp's model)."""
    if k[HAS_GEAR] == 0.0:
        return False
    stopping = theta_dot_before == 0.0 or theta_dot_before * theta_dot_after <= 0.0
    return stopping and abs(net_torque_nm) <= k[BREAKAWAY] * k[FRICTION_KINETIC]


@jit
def _held_or_moved(
    position: float,
    velocity: float,
    new_position: float,
    new_velocity: float,
    net_torque_nm: float,
    s: np.ndarray,
    k: np.ndarray,
) -> tuple[float, float]:
    """Transmission: the link's state after the period, kept where it was if static friction holds
    it (its STUCK flag set for the next period)."""
    stuck = _sticks(velocity, new_velocity, net_torque_nm, k)
    s[STUCK] = 1.0 if stuck else 0.0
    return (position, 0.0) if stuck else (new_position, new_velocity)


@jit
def _stops_torque(theta: float, k: np.ndarray) -> float:
    """fesexo.dynamics.stop_torque at rest (θ̇ = 0, so no damping): the end stops' spring, zero
    inside them."""
    over = max(theta - k[STOP_HI], 0.0)
    under = min(theta - k[STOP_LO], 0.0)
    return -k[STOP_STIFFNESS] * (over + under)


@jit
def _rigid_step(tau_motor_nm: float, tau_arm_nm: float, s: np.ndarray, k: np.ndarray) -> None:
    theta, theta_dot = s[THETA], s[THETA_DOT]
    new_theta, new_theta_dot = _rk4(theta, theta_dot, tau_motor_nm, tau_arm_nm, k, k[DT])
    if k[HAS_GEAR] != 0.0:
        net = tau_motor_nm + tau_arm_nm + -k[GRAVITY] * math.sin(theta - k[THETA_REST])
        if math.isfinite(k[STOP_LO]):
            net += _stops_torque(theta, k)
        new_theta, new_theta_dot = _held_or_moved(theta, theta_dot, new_theta, new_theta_dot, net, s, k)
    s[THETA], s[THETA_DOT] = new_theta, new_theta_dot
    s[LINK], s[LINK_DOT] = new_theta, new_theta_dot


@jit
def _link_acceleration(
    q: float, w: float, tau_motor_nm: float, cuff: float, held: bool, k: np.ndarray
) -> float:
    if held:
        return 0.0
    return acceleration(
        q,
        w,
        tau_motor_nm,
        -cuff,
        k[FRICTION_KINETIC],
        k[FRICTION_VISCOUS],
        0.0,
        0.0,
        k[LINK_INERTIA],
        k[STOP_LO],
        k[STOP_HI],
        k[STOP_STIFFNESS],
        k[STOP_DAMPING],
    )


@jit
def _arm_acceleration(a: float, v: float, cuff: float, tau_arm_nm: float, k: np.ndarray) -> float:
    inf = math.inf
    return acceleration(
        a, v, cuff, tau_arm_nm, 0.0, 0.0, k[GRAVITY], k[THETA_REST], k[ARM_INERTIA], -inf, inf, 0.0, 0.0
    )


@jit
def _coupled_step(tau_motor_nm: float, tau_arm_nm: float, s: np.ndarray, k: np.ndarray) -> None:
    """One classical Runge-Kutta step of link and forearm joined by the cuff (torques held); a link
    held by static friction stays put while the forearm moves on the cuff."""
    kc, c, dt = k[CUFF_STIFFNESS], k[CUFF_DAMPING], k[DT]
    q, w, a, v = s[LINK], s[LINK_DOT], s[THETA], s[THETA_DOT]
    held = s[STUCK] != 0.0 and k[HAS_GEAR] != 0.0
    # the four stages' rates; the cuff passes k (q − a) + c (w − v) from the link to the forearm
    h = 0.5 * dt
    cuff = kc * (q - a) + c * (w - v)
    dw1, dv1 = (
        _link_acceleration(q, w, tau_motor_nm, cuff, held, k),
        _arm_acceleration(a, v, cuff, tau_arm_nm, k),
    )
    q2, w2, a2, v2 = q + h * w, w + h * dw1, a + h * v, v + h * dv1
    cuff = kc * (q2 - a2) + c * (w2 - v2)
    dw2 = _link_acceleration(q2, w2, tau_motor_nm, cuff, held, k)
    dv2 = _arm_acceleration(a2, v2, cuff, tau_arm_nm, k)
    q3, w3, a3, v3 = q + h * w2, w + h * dw2, a + h * v2, v + h * dv2
    cuff = kc * (q3 - a3) + c * (w3 - v3)
    dw3 = _link_acceleration(q3, w3, tau_motor_nm, cuff, held, k)
    dv3 = _arm_acceleration(a3, v3, cuff, tau_arm_nm, k)
    q4, w4, a4, v4 = q + dt * w3, w + dt * dw3, a + dt * v3, v + dt * dv3
    cuff = kc * (q4 - a4) + c * (w4 - v4)
    dw4 = _link_acceleration(q4, w4, tau_motor_nm, cuff, held, k)
    dv4 = _arm_acceleration(a4, v4, cuff, tau_arm_nm, k)
    new_q = q + dt / 6.0 * (w + 2.0 * w2 + 2.0 * w3 + w4)
    new_w = w + dt / 6.0 * (dw1 + 2.0 * dw2 + 2.0 * dw3 + dw4)
    s[THETA] = a + dt / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4)
    s[THETA_DOT] = v + dt / 6.0 * (dv1 + 2.0 * dv2 + 2.0 * dv3 + dv4)
    if k[HAS_GEAR] != 0.0:
        net = tau_motor_nm - (kc * (q - a) + c * (w - v))
        if not k[STOP_LO] <= q <= k[STOP_HI]:  # inside the stops their torque is exactly 0
            net += _stops_torque(q, k)
        new_q, new_w = _held_or_moved(q, w, new_q, new_w, net, s, k)
    s[LINK], s[LINK_DOT] = new_q, new_w


Observed = tuple[int, float, float, float, float, float, float, float, float]


@jit
def observe(s: np.ndarray, k: np.ndarray, left: int) -> Observed:
    """What the rest of the rig reads of the state, in one call: (normal draws left, θ, θ̇ of the
    forearm, θ, θ̇ of the link, the reported torque, the encoder's angle, its reading (quantized), the
    drive's velocity (its estimate with drive_estimates, else the rotor's true one))."""
    encoder = s[LINK] + s[GAP]
    if k[HAS_DRIVE] != 0.0:
        length, start, head = int(k[WINDOW_LENGTH]), int(k[WINDOW_START]), int(s[WINDOW_HEAD])
        newest, oldest = s[start + (head - 1) % length], s[start + head]
        velocity = (newest - oldest) / ((length - 1) * k[DT])
    else:
        velocity = s[LINK_DOT] + s[GAP_RATE]
    q = k[ENCODER_RESOLUTION]
    reading = round(encoder / q) * q
    return left, s[THETA], s[THETA_DOT], s[LINK], s[LINK_DOT], s[TAU_EXO], encoder, reading, velocity


@jit
def period(
    s: np.ndarray,
    k: np.ndarray,
    tau_exo_nm: float,
    pw_biceps_s: float,
    pw_triceps_s: float,
    current_biceps_a: float,
    current_triceps_a: float,
    normals: np.ndarray,
    left: int,
) -> Observed:
    """Advance the state ``s`` one period with these device outputs held; what ``observe`` returns
    after it. ``normals``: standard normal draws, taken from normals[left − 1] downward (at least
    NORMALS_PER_PERIOD left)."""
    limit = k[TORQUE_LIMIT]
    tau = min(max(tau_exo_nm, -limit), limit)
    s[TAU_EXO] = tau
    if k[HAS_DRIVE] != 0.0:
        rotor = s[LINK] + s[GAP]
        tau = delivered(tau, rotor, k[TORQUE_RATIO], k[RIPPLE_FRACTION], k[COGGING], k[RIPPLE_PHASE])
    bi, tri = MUSCLE_CONSTANTS, MUSCLE_CONSTANTS + MUSCLE_CONSTANTS_SIZE
    recruited_bi = _recruited(pw_biceps_s, current_biceps_a, k, bi)
    recruited_tri = _recruited(pw_triceps_s, current_triceps_a, k, tri)
    if k[HAS_SPREAD] == 0.0:
        left = _muscle_step(s, k, 0, recruited_bi, 0.0, normals, left)
        left = _muscle_step(s, k, 1, recruited_tri, 0.0, normals, left)
    else:  # current spread: each channel also recruits a share of its antagonist
        from_bi = k[SPREAD_BI] * recruited_bi
        from_tri = k[SPREAD_TRI] * recruited_tri
        left = _muscle_step(s, k, 0, recruited_bi, from_tri, normals, left)
        left = _muscle_step(s, k, 1, recruited_tri, from_bi, normals, left)
    theta, theta_dot = s[THETA], s[THETA_DOT]
    tau_bi, tau_tri = muscle_torque(theta, theta_dot, s, k, 0), muscle_torque(theta, theta_dot, s, k, 1)
    s[TAU_BI], s[TAU_TRI] = tau_bi, tau_tri
    tau_arm = tau_bi + tau_tri
    if k[HAS_PASSIVE] != 0.0:
        tau_arm += passive(
            theta, theta_dot, k[PASSIVE_EXTENSION], k[PASSIVE_FLEXION], k[PASSIVE_DECAY], k[PASSIVE_VISCOUS]
        )
    if k[HAS_GEAR] != 0.0:
        tau = through_gear(tau, s, k)
    if k[COMPLIANT] != 0.0:
        _coupled_step(tau, tau_arm, s, k)
    else:
        _rigid_step(tau, tau_arm, s, k)
    if k[HAS_DRIVE] != 0.0:  # the newest encoder reading replaces the oldest in the velocity window
        head, start = int(s[WINDOW_HEAD]), int(k[WINDOW_START])
        q = k[ENCODER_RESOLUTION]
        s[start + head] = round((s[LINK] + s[GAP]) / q) * q
        s[WINDOW_HEAD] = float((head + 1) % int(k[WINDOW_LENGTH]))
    return observe(s, k, left)


@jit
def sense(s: np.ndarray, k: np.ndarray, normals: np.ndarray, left: int) -> tuple[int, float, float, float]:
    """The drive's readings now, with the normal draws left after them (at least NORMALS_PER_READING
    left before): its encoder's quantized angle (rotor side), its velocity (the true one plus noise,
    or with drive_estimates its own estimate) and its torque (the current it drove times the
    datasheet constant, plus noise)."""
    seen = observe(s, k, left)
    theta, velocity, tau = seen[7], seen[8], seen[5]
    if k[NOISY] == 0.0:
        return left, theta, velocity, tau
    if k[HAS_DRIVE] != 0.0:
        velocity = velocity + 0.0
    else:
        left -= 1
        velocity = velocity + k[VELOCITY_NOISE] * normals[left]
    left -= 1
    return left, theta, velocity, tau + k[TORQUE_NOISE] * normals[left]
