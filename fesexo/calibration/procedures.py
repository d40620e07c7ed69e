"""What calibration does on the rig: holds, pulse-width search, the recruitment sequence, the
torque-map sweep. Procedures only measure; the estimators in this package turn measurements
into models. Everything passes through the supervisor via the control loop.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fesexo.control.hold import PositionHold, minimum_jerk
from fesexo.errors import CalibrationError
from fesexo.hardware.exo_can import JointState
from fesexo.loop import ControlLoop, PulseLaw, Recording
from fesexo.protocol import GravityCalibration, Protocol, RecruitmentCalibration, TorqueMapCalibration
from fesexo.safety import Supervisor

Progress = Callable[[float], None]  # fraction of the procedure done, 0…1
ActivationModel = Callable[[str, np.ndarray, float], np.ndarray]  # (muscle, pw series, dt) -> activation
AskComfort = Callable[[str, float], bool]  # (muscle, pulse width s) -> the subject accepts it


def _no_progress(_fraction: float) -> None:
    return None


HELD_AT_SETPOINT_RAD = 0.01  # an arm this close to the hold's set-point is held there (see held)
KEEP_SEGMENT_S = 0.02  # the holding thread's segments (see ArmedRig.held): how long a measurement may wait
REST_SETTLE_S = 0.1  # held with stimulation off before a lockstep rest jumps ahead
MAP_ACTIVATION_MIN = 0.05  # a map hold's predicted activation below this cannot be scaled to full


class ArmedRig:
    """An armed rig, driven through its supervisor: move to and hold postures with a PID, rest, and
    the 1 kHz loop (``loop``) the trial runner drives; every segment is recorded. Calibration and trials
    both use it."""

    def __init__(
        self,
        protocol: Protocol,
        supervisor: Supervisor,
        paced: bool,
        fast_forward: Callable[[float], None] | None = None,
    ) -> None:
        """fast_forward: on a lockstep simulated rig, the rig's rest (simulated time jumps ahead with the
        arm held and the muscles recovering exactly); elsewhere rests are held in real time."""
        self.fast_forward = fast_forward
        c = protocol.control
        self.period_s = c.loop_period_s
        self.loop = ControlLoop(
            supervisor, self.period_s, c.fes_update_period_s, paced, protocol.safety.deadline_miss_threshold_s
        )
        g = protocol.calibration.hold
        self.hold_law = PositionHold(g.kp, g.ki, g.kd, protocol.safety.exo_torque_max_nm)
        last = supervisor.exo.last
        self.setpoint_rad = last.theta_rad if last is not None else 0.0
        self._holder: threading.Thread | None = None  # see held()
        self._holder_failure: BaseException | None = None
        self._turn = threading.Lock()
        self._main_idle = threading.Event()  # set while the workflow runs no segment (see held)
        self._main_idle.set()
        self._after_release: list[Callable[[], object]] = []

    def _torque(self, reference: Callable[[float], float]) -> Callable[[float, JointState], float]:
        law, dt = self.hold_law, self.period_s

        def torque(t: float, state: JointState) -> float:
            return law.torque(reference(t), state.theta_rad, state.theta_dot_rad_s, dt)

        return torque

    @contextmanager
    def _my_turn(self) -> Iterator[None]:
        """The workflow's segment: the holding thread (see held) steps aside for it."""
        if self._holder is None:
            yield
            return
        self._main_idle.clear()
        try:
            with self._turn:
                self._raise_holder_failure()
                yield
        finally:
            self._main_idle.set()

    def move(self, target_rad: float, duration_s: float) -> Recording:
        """Minimum-jerk move from where the joint is now (another controller may have moved it)."""
        with self._my_turn():
            last = self.loop.supervisor.exo.last
            start = last.theta_rad if last is not None else self.setpoint_rad
            self.setpoint_rad = target_rad
            return self.loop.run(
                duration_s, self._torque(lambda t: minimum_jerk(t, duration_s, start, target_rad))
            )

    def hold(self, duration_s: float, pulses: PulseLaw | None = None) -> Recording:
        with self._my_turn():
            return self._segment(duration_s, pulses)

    def _segment(self, duration_s: float, pulses: PulseLaw | None) -> Recording:
        target = self.setpoint_rad
        return self.loop.run(duration_s, self._torque(lambda _t: target), pulses)

    def new_measurement(self) -> None:
        """A measurement starts (a hold angle, a search train, a recruitment sequence, a map visit):
        the deadline-miss budget counts per measurement, as it counts per trial in the trials."""
        self.loop.supervisor.reset_deadline_budget()

    @contextmanager
    def held(self) -> Iterator[None]:
        """While inside, the arm stays held whenever this rig runs no segment of its own: the work
        between measurements (a fit, a figure, a durable write, a question to the operator) takes
        from milliseconds to minutes, and a drive left without commands drops its torque after its
        timeout. A thread holds in short segments, taking turns with move/hold/rest; a stop it meets
        is raised at the next segment or on the way out. In lockstep no time passes meanwhile."""
        if not self.loop.paced or self._holder is not None:
            yield
            return
        supervisor = self.loop.supervisor
        last = supervisor.exo.last
        if last is not None and abs(last.theta_rad - self.setpoint_rad) > HELD_AT_SETPOINT_RAD:
            # another controller (a trial) left the arm elsewhere: hold it where it is, afresh
            self.setpoint_rad = last.theta_rad
            self.hold_law.integral = 0.0
        stop = threading.Event()

        def keep() -> None:
            try:
                while not stop.is_set():
                    # blocks (without the GIL) while the workflow runs a segment: a thread that woke to
                    # poll would take the GIL from the loop every period
                    self._main_idle.wait()
                    with self._turn:
                        if self._main_idle.is_set() and not stop.is_set():
                            supervisor.only_holding = True
                            try:
                                self._segment(KEEP_SEGMENT_S, _silence)
                            finally:
                                supervisor.only_holding = False
            except BaseException as exc:  # handed to the workflow's thread, which raises it
                self._holder_failure = exc

        self._holder = threading.Thread(target=keep, name="fesexo-hold", daemon=True)
        self._holder.start()
        try:
            yield
        except BaseException as exc:
            self._stop_holder(stop)
            failure, self._holder_failure = self._holder_failure, None
            if failure is not None:
                exc.add_note(f"the arm's holding had stopped too: {failure}")
            raise
        self._stop_holder(stop)
        self._raise_holder_failure()

    def _stop_holder(self, stop: threading.Event) -> None:
        stop.set()
        self._main_idle.set()
        if self._holder is not None:
            self._holder.join()
        self._holder = None

    def when_released(self, path: Path, draw: Callable[[Path], object]) -> Path:
        """A figure for ``path``: on the wall clock it is drawn at released() (drawing holds the GIL
        for tens of milliseconds, longer than a held arm's loop may wait), in lockstep now."""
        if self.loop.paced:
            self._after_release.append(lambda: draw(path))
        else:
            draw(path)
        return path

    def released(self) -> None:
        """The rig is released: do the work kept for now."""
        while self._after_release:
            self._after_release.pop(0)()

    def _raise_holder_failure(self) -> None:
        failure, self._holder_failure = self._holder_failure, None
        if failure is not None:
            raise failure

    def rest(self, duration_s: float) -> None:
        """The subject rests without stimulation, the arm held where it is; nothing is recorded."""
        if self.fast_forward is None:
            self.hold(duration_s, _silence)
            return
        # stimulation off through the supervisor first (the last segment may have ended stimulating)
        settle_s = min(duration_s, REST_SETTLE_S)
        self.hold(settle_s, _silence)
        self.fast_forward(duration_s - settle_s)


# ------------------------------------------------------------------------------------ gravity


@dataclass
class GravityHolds:
    """Steady holds of the relaxed arm: per hold the mean angle and torque, and the raw samples."""

    target_rad: np.ndarray
    theta_rad: np.ndarray
    tau_nm: np.ndarray
    samples: Recording


def measure_gravity(rig: ArmedRig, s: GravityCalibration, progress: Progress = _no_progress) -> GravityHolds:
    parts, thetas, taus = [], [], []
    for i, angle in enumerate(s.angles_rad):
        rig.new_measurement()
        rig.move(angle, s.move_s)
        rig.hold(s.settle_s)
        rec = rig.hold(s.hold_s)
        thetas.append(float(np.mean(rec.theta)))
        taus.append(float(np.mean(rec.tau_exo)))
        parts.append(rec)
        progress((i + 1) / len(s.angles_rad))
    return GravityHolds(
        np.array(s.angles_rad), np.array(thetas), np.array(taus), Recording.concatenate(parts, rig.period_s)
    )


# ------------------------------------------------------------------------------- recruitment


def _silence(_t: float, _st: JointState) -> dict[str, float]:
    """No stimulation, but the stimulator keeps hearing from the host."""
    return {"biceps": 0.0, "triceps": 0.0}


def _only(muscle: str, pw_s: float) -> dict[str, float]:
    return {"biceps": pw_s if muscle == "biceps" else 0.0, "triceps": pw_s if muscle == "triceps" else 0.0}


def response_nm(rec: Recording, sign: float, baseline_end_s: float, start_s: float, end_s: float) -> float:
    """Mean muscle torque magnitude in [start, end) against the unstimulated baseline [0, baseline_end):
    the exo's extra holding torque, sign-corrected."""
    t = rec.t
    base = rec.tau_exo[t < baseline_end_s]
    window = rec.tau_exo[(t >= start_s) & (t < end_s)]
    return float(-sign * (np.mean(window) - np.mean(base)))


def search_pulse_widths(
    rig: ArmedRig,
    muscle: str,
    sign: float,
    s: RecruitmentCalibration,
    device_min_s: float,
    ceiling_s: float,
    ask_comfort: AskComfort,
    progress: Progress = _no_progress,
) -> tuple[float, float]:
    """Guided search: raise pw in small steps; pw_min = first measurable torque, pw_max = last accepted."""
    pw = max(s.pw_search_start_s, device_min_s)
    pw_min: float | None = None
    accepted: float | None = None
    rig.hold(s.baseline_window_s)
    while pw <= ceiling_s + 1e-12:
        if not ask_comfort(muscle, pw):
            break
        rig.new_measurement()
        accepted = pw

        def train(t: float, _st: JointState, level: float = pw) -> dict[str, float]:
            return _only(muscle, level if t >= s.baseline_window_s else 0.0)

        rec = rig.hold(s.baseline_window_s + s.pw_search_train_s, train)
        half = s.baseline_window_s + 0.5 * s.pw_search_train_s
        if (
            pw_min is None
            and response_nm(rec, sign, s.baseline_window_s, half, rec.t[-1] + 1e-9) >= s.measurable_torque_nm
        ):
            pw_min = pw
        rig.rest(s.pw_search_rest_s)
        progress(min(pw / ceiling_s, 1.0))
        pw = round((pw + s.pw_search_step_s) * 1e7) / 1e7  # whole 0.1 µs, no float creep
    if accepted is None:
        raise CalibrationError(
            f"the subject accepted no {muscle} pulse width from {s.pw_search_start_s * 1e6:.0f} µs on",
            hint="check the electrodes and lower the stimulation current, then run the wizard again",
        )
    if pw_min is None:
        raise CalibrationError(
            f"no measurable {muscle} torque (≥ {s.measurable_torque_nm:.2f} N·m) up to the comfort limit "
            f"{accepted * 1e6:.0f} µs",
            hint="move the electrodes onto the motor point, or raise rig.stimulator.current_ma."
            f"{muscle} within the subject's comfort, then run the wizard again (it resumes here)",
        )
    if pw_min >= accepted:
        # the recruitment curve needs a range to ramp over: at one pulse width nothing can be fitted
        raise CalibrationError(
            f"{muscle}: the first measurable torque (≥ {s.measurable_torque_nm:.2f} N·m) came only at the "
            f"comfort limit {accepted * 1e6:.0f} µs, which leaves no pulse-width range to calibrate",
            hint="move the electrodes onto the motor point or raise rig.stimulator.current_ma."
            f"{muscle} within the subject's comfort (a lower pw_search_step_us finds the onset closer), "
            "then run the wizard again (it resumes here)",
        )
    return pw_min, accepted


@dataclass
class SequenceEvent:
    kind: str  # conditioning | impulse | ramp
    start_s: float
    duration_s: float


@dataclass
class RecruitmentSequence:
    """The conditioning, impulse and ramp sequence as run: its events and every sample."""

    muscle: str
    pw_min_s: float
    pw_max_s: float
    events: list[SequenceEvent]
    recording: Recording


def sequence_events(s: RecruitmentCalibration) -> tuple[list[SequenceEvent], float]:
    """Event timeline of the sequence (starting after one baseline window) and its total length."""
    t = s.baseline_window_s
    events = [SequenceEvent("conditioning", t, s.conditioning_s)]
    t += s.conditioning_s + s.conditioning_rest_s
    for _ in range(s.impulse_count):
        events.append(SequenceEvent("impulse", t, s.impulse_s))
        t += s.impulse_interval_s
    for _ in range(s.ramp_count):
        events.append(SequenceEvent("ramp", t, s.ramp_up_s + s.ramp_down_s))
        t += s.ramp_up_s + s.ramp_down_s + s.ramp_rest_s
    return events, t


def sequence_pulse_width(
    t: float, events: list[SequenceEvent], s: RecruitmentCalibration, pw_min_s: float, pw_max_s: float
) -> float:
    for e in events:
        if e.start_s <= t < e.start_s + e.duration_s:
            if e.kind != "ramp":
                return pw_max_s
            x = t - e.start_s
            frac = x / s.ramp_up_s if x < s.ramp_up_s else 1.0 - (x - s.ramp_up_s) / s.ramp_down_s
            return pw_min_s + (pw_max_s - pw_min_s) * frac
    return 0.0


def run_recruitment_sequence(
    rig: ArmedRig,
    muscle: str,
    s: RecruitmentCalibration,
    pw_min_s: float,
    pw_max_s: float,
    progress: Progress = _no_progress,
) -> RecruitmentSequence:
    events, total = sequence_events(s)
    rig.new_measurement()
    rig.hold(1.0)  # settle before the baseline
    chunks, done = [], 0.0
    step = 2.0
    while done < total - 1e-9:
        length = min(step, total - done)

        def pulses(t: float, _st: JointState, offset: float = done) -> dict[str, float]:
            return _only(muscle, sequence_pulse_width(offset + t, events, s, pw_min_s, pw_max_s))

        chunks.append(
            rig.hold(
                length,
                pulses,
            )
        )
        done += length
        progress(done / total)
    return RecruitmentSequence(
        muscle, pw_min_s, pw_max_s, events, Recording.concatenate(chunks, rig.period_s)
    )


# -------------------------------------------------------------------------------- torque map


@dataclass
class TorqueMapPoints:
    """Per muscle: the angle (rad) and signed max torque (N·m) of every measurement, in order run."""

    order_rad: list[float]
    theta_rad: dict[str, list[float]]
    max_torque_nm: dict[str, list[float]]


def measure_torque_map(
    rig: ArmedRig,
    s: TorqueMapCalibration,
    pw_range_s: dict[str, tuple[float, float]],
    signs: dict[str, float],
    baseline_window_s: float,
    rng: np.random.Generator,
    progress: Progress = _no_progress,
    expected_activation: ActivationModel | None = None,
    resume: TorqueMapPoints | None = None,
    visited: Callable[[TorqueMapPoints], None] | None = None,
) -> TorqueMapPoints:
    """Max torque per angle and muscle: the extra holding torque over the second half of the hold at
    pw_max, divided by the activation the muscle's own calibrated dynamics predict there (so the
    hold need not wait for the last percent of the rise, and the muscle tires less). Each muscle's
    ramp rises from its pw_min (no torque below it, and never a pulse width the stimulator cannot
    deliver) to its pw_max; ``pw_range_s`` gives (pw_min, pw_max) per muscle.

    ``resume``: the points of the first visits of a stopped run (``rng`` seeded as it was), taken as
    measured; ``visited`` is given the points so far after each visit but the last (to keep them)."""
    order: list[float] = []
    theta: dict[str, list[float]] = {m: [] for m in pw_range_s}
    torque: dict[str, list[float]] = {m: [] for m in pw_range_s}
    total = s.passes * len(s.angles_rad)
    kept = 0 if resume is None else len(resume.order_rad)
    if resume is not None:
        if kept >= total or any(len(resume.theta_rad.get(m, ())) != kept for m in pw_range_s):
            raise CalibrationError(
                f"the torque map's kept points ({kept} visits) do not fit this map of {total}",
                hint="redo the step: fesexo calibrate --step torque-map --redo",
            )
        order = list(resume.order_rad)
        theta = {m: list(resume.theta_rad[m]) for m in pw_range_s}
        torque = {m: list(resume.max_torque_nm[m]) for m in pw_range_s}
    rig.rest(s.rest_before_s)
    visit = 0
    for _ in range(s.passes):
        for angle in rng.permutation(np.array(s.angles_rad)):
            visit += 1
            if visit <= kept:  # measured before the stop: the same draw of the order, not run again
                if not math.isclose(order[visit - 1], float(angle), abs_tol=1e-12):
                    raise CalibrationError(
                        f"the torque map's kept visit {visit} was at {math.degrees(order[visit - 1]):.1f}°, "
                        f"not the {math.degrees(float(angle)):.1f}° this subject's order visits",
                        hint="redo the step: fesexo calibrate --step torque-map --redo",
                    )
                continue
            order.append(float(angle))
            rig.new_measurement()
            rig.move(float(angle), s.move_s)
            rig.hold(s.settle_s)
            for muscle, (pw_min, pw_max) in pw_range_s.items():

                def pulses(
                    t: float,
                    _st: JointState,
                    muscle: str = muscle,
                    pw_min: float = pw_min,
                    pw_max: float = pw_max,
                ) -> dict[str, float]:
                    x = t - baseline_window_s
                    if x < 0 or x >= s.ramp_s + s.hold_s:
                        return _only(muscle, 0.0)
                    return _only(muscle, pw_min + (pw_max - pw_min) * min(x / s.ramp_s, 1.0))

                rec = rig.hold(baseline_window_s + s.ramp_s + s.hold_s, pulses)
                start = baseline_window_s + s.ramp_s + 0.5 * s.hold_s
                magnitude = response_nm(rec, signs[muscle], baseline_window_s, start, rec.t[-1] + 1e-9)
                if expected_activation is not None:
                    pw = rec.pw_biceps if muscle == "biceps" else rec.pw_triceps
                    activation = float(np.mean(expected_activation(muscle, pw, rig.period_s)[rec.t >= start]))
                    if not activation > MAP_ACTIVATION_MIN:
                        raise CalibrationError(
                            f"{muscle}: its recruitment curve predicts no activation ({activation:.2f}) at "
                            f"pw_max {pw_max * 1e6:.0f} µs, so the map's torque cannot be scaled to full",
                            hint="redo the recruitment curves: fesexo calibrate --step recruitment --redo",
                        )
                    magnitude /= activation
                theta[muscle].append(float(np.mean(rec.theta[rec.t >= start])))
                torque[muscle].append(signs[muscle] * magnitude)
                rig.rest(s.rest_s)
            if visited is not None and visit < total:
                visited(TorqueMapPoints(list(order), {m: list(v) for m, v in theta.items()},
                                        {m: list(v) for m, v in torque.items()}))  # fmt: skip
            progress(len(order) / total)
    return TorqueMapPoints(order, theta, torque)
