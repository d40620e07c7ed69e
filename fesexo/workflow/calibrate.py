"""Calibrating a subject: the subject's details and checklist, the gravity model, the recruitment
curves and the maximum-torque map, one numbered step at a time, each durable before the next.

``calibrate`` takes the session file's path, the subject, the protocol and an operator; the command
line supplies a RichOperator, a notebook or a study an Unattended one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np

from fesexo.calibration import figures
from fesexo.calibration.gravity import GravityModel
from fesexo.calibration.procedures import (
    ArmedRig,
    RecruitmentSequence,
    TorqueMapPoints,
    measure_gravity,
    measure_torque_map,
    run_recruitment_sequence,
    search_pulse_widths,
)
from fesexo.calibration.recruitment import (
    SIGMOID_PARAMETERS,
    RecruitmentCurve,
    SequenceAnalysis,
    analyse_sequence,
    stimulation_ceilings,
)
from fesexo.calibration.torque_map import TorqueMap
from fesexo.devices import STIMULATOR_MODELS
from fesexo.errors import ConfigError, SessionError
from fesexo.hardware.connect import Wiring
from fesexo.hardware.interfaces import Devices
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.hardware.sim.subject import MUSCLE_SIGN, virtual_subject
from fesexo.protocol import Protocol
from fesexo.session.store import STEPS, RecruitmentRecord, Session, TorqueMapRecord, recording
from fesexo.trial.registry import check_controllers
from fesexo.workflow.operator import Operator, Progress
from fesexo.workflow.rig import connected_rig
from fesexo.workflow.trials import keep_interrupted_trial
from fesexo.workflow.zeroing import check_session_zero, take_zero

T = TypeVar("T")
CHECKLIST = (
    "electrodes placed at the biceps and triceps motor points",
    "forearm strapped into the exoskeleton",
    "emergency stop tested",
    "joint limits checked",
)

MODEL_STEPS = ("gravity", "recruitment", "torque-map")  # what the controllers run on (the zero is the rig's)


@dataclass
class CalibrationResult:
    """What a calibration run did: the session, the steps it ran, and the steps still to do."""

    session: Session
    ran: list[str] = field(default_factory=list)
    remaining: list[str] = field(default_factory=list)


def calibrate(
    path: Path | str,
    subject: str,
    protocol: Protocol,
    operator: Operator,
    step: str | None = None,
    redo: bool = False,
    wiring: Wiring | None = None,
) -> CalibrationResult:
    """Calibrate a subject into the session file at ``path``: a new file starts with the subject's
    details; an existing one resumes at its first unfinished step (or runs ``step``, again with
    ``redo``). Refuses a session recorded with another protocol. ``wiring``: where a hardware rig's
    devices are today, if not where the protocol says."""
    path = Path(path)
    if step is not None and step not in STEPS:
        raise ConfigError(f"{step!r} is not a calibration step", hint=f"use one of {', '.join(STEPS)}")
    if redo and step is None:
        raise ConfigError(
            "redo needs a step", hint="say which step to repeat, e.g. --step recruitment --redo"
        )
    check_controllers(protocol)  # a condition naming a controller that is not installed fails now
    if path.exists():  # a bad, foreign or mismatched file is refused before anything is written
        Session.open(path, subject).check_protocol(protocol)
    with recording(path):  # one process records a session at a time
        return _calibrate(path, subject, protocol, operator, step, wiring, redo)


def _calibrate(
    path: Path,
    subject: str,
    protocol: Protocol,
    operator: Operator,
    step: str | None,
    wiring: Wiring | None,
    redo: bool,
) -> CalibrationResult:
    if path.exists():
        session = Session.open(path, subject)
        session.check_protocol(protocol)
        keep_interrupted_trial(session, operator)  # a trial cut short is recorded before any redo is judged
        done = session.steps_done()
        operator.say(f"resuming {path}: done so far: {', '.join(done) or 'subject details'}")
    else:
        session = _subject_step(protocol, subject, path, operator)
        done = []
    result = CalibrationResult(session)
    if step is not None:
        if step in done and not redo:
            operator.say(f"{step} is already done; add --redo to repeat it", "warning")
            result.remaining = [s for s in STEPS if s not in done]
            return result
        if step in done and step in MODEL_STEPS and (attempts := len(session.trials())):
            # the trials ran on this step's models: replacing them would lose what they ran with
            raise ConfigError(
                f"{subject} has {attempts} trial attempt{'s' if attempts > 1 else ''} recorded with this "
                f"calibration: redoing {step} would replace the {step} they ran with",
                hint="keep this session as it is; to calibrate the subject afresh, start a new session "
                f"(e.g. fesexo calibrate --subject {subject}-2)",
            )
        todo = [step]
    else:
        todo = [s for s in STEPS if s not in done]
    if not todo:
        operator.say("calibration is complete; nothing to do (use --step S --redo to repeat a step)", "good")
        return result
    if "torque-map" in todo and "recruitment" not in done and "recruitment" not in todo:
        raise ConfigError(
            "the torque map needs the recruitment curves first",
            hint=f"run: fesexo calibrate --subject {subject} --step recruitment",
        )
    if "zero" not in done and "zero" not in todo:
        todo.insert(0, "zero")  # nothing is armed before the joint has its zero
    with connected_rig(protocol, subject, wiring=wiring) as (sim, devices, sup), sup.signals():
        written = 0

        def keep_events() -> None:
            nonlocal written
            session.add_events([(e.time_s, e.kind, e.detail) for e in sup.events[written:]])
            written = len(sup.events)

        try:
            if "zero" in todo:  # the joint's zero first: nothing is armed before it
                _zero_step(protocol, devices, sim, session, operator)
                result.ran.append("zero")
            else:
                check_session_zero(session, protocol, devices, sup, sim, operator)
            keep_events()
            steps = [name for name in todo if name != "zero"]
            if steps:
                sup.arm(protocol.stimulation.frequency_hz)
                rig = ArmedRig(
                    protocol, sup, paced=sim is None, fast_forward=sim.rest if sim is not None else None
                )
                with rig.held():  # the arm is held through the fits, writes and questions too
                    for name in steps:
                        if name == "torque-map":  # from here on the subject's own ceilings hold
                            sup.set_subject_limits(*stimulation_ceilings(stored_curves(session)))
                        _run_step(name, protocol, rig, sim, session, operator, redo)
                        keep_events()
                        result.ran.append(name)
                sup.release()
                keep_events()
                rig.released()  # the figures, drawn now that no loop needs the interpreter
        except BaseException as exc:
            # a stop keeps its events (why the rig stopped), written once the rig is safe; if they
            # cannot be written, the stop is still what is reported
            if sup.armed:
                sup.record("safe-state", f"stopped by {type(exc).__name__}: {exc}")
                sup.safe_state()
            try:
                keep_events()
            except Exception as write_exc:
                exc.add_note(f"the stop's safety events could not be saved: {write_exc}")
            raise
    result.remaining = session.steps_missing()
    if result.remaining:
        operator.say("done", "good")
    else:
        operator.say(f"calibration of {subject} complete", "good")
    return result


def _with_progress(operator: Operator, description: str, work: Callable[[Progress], T]) -> T:
    with operator.progress(description) as progress:
        return work(progress)


def stored_curves(session: Session) -> dict[str, RecruitmentCurve]:
    return {m: RecruitmentCurve.from_dict(fit) for m, fit in session.recruitment_fits().items()}


def _subject_step(protocol: Protocol, subject_id: str, path: Path, operator: Operator) -> Session:
    operator.step(1, 5, "subject details and pre-session checklist")
    sim = protocol.rig.kind == "sim"
    virtual = (
        virtual_subject(subject_id, protocol.rig.cohort_seed, protocol.rig.body.effects) if sim else None
    )
    measured = {  # question -> (the virtual subject's value or a typical one, cm)
        "forearm circumference": virtual.forearm_circumference_m * 100 if virtual else 26.0,
        "forearm length (elbow to wrist)": virtual.forearm_length_m * 100 if virtual else 30.0,
    }
    circumference, length = (operator.number(q, round(v, 1), 15.0, 45.0, "cm") for q, v in measured.items())
    confirmed = []
    for item in CHECKLIST:
        while not operator.confirm(f"checklist: {item}?"):
            operator.say("the session cannot start until every item is confirmed", "warning")
        confirmed.append(item)
    attrs = {
        "forearm_circumference_m": circumference / 100.0,
        "forearm_length_m": length / 100.0,
        "rig_kind": protocol.rig.kind,
        "motor_model": protocol.rig.exo.motor_model,
        "motor_id": protocol.rig.exo.motor_id,
        "stimulator": protocol.rig.stimulator.kind,
        "checklist": "; ".join(confirmed),
    }
    store = Session.create(path, subject_id, protocol, attrs, virtual.to_dict() if virtual else None)
    operator.say(f"session file created: {path}", "good")
    return store


def _zero_step(
    protocol: Protocol, devices: Devices, sim: SimulatedRig | None, store: Session, operator: Operator
) -> None:
    operator.step(2, 5, "joint zero at the reference posture (motor released)")
    zero, spread_rad = take_zero(protocol, devices, sim, operator)
    store.write_zero(zero.to_dict(), spread_rad)
    devices.exo.zero = zero
    exo = protocol.rig.exo
    operator.say(
        f"joint zeroed at {math.degrees(exo.reference_posture_rad):g}° (transmission ratio "
        f"{exo.transmission_ratio:g}, direction {exo.direction:+d}; the drive read "
        f"{zero.drive_rad_at_reference:.4f} rad, spread {math.degrees(spread_rad):.3f}°)",
        "good",
    )


def _gravity_step(protocol: Protocol, rig: ArmedRig, store: Session, operator: Operator) -> None:
    operator.step(3, 5, "gravity model (relaxed arm, no stimulation)")
    s = protocol.calibration.gravity
    for attempt in range(1, 4):
        holds = _with_progress(
            operator, f"holding {len(s.angles_rad)} angles", lambda p: measure_gravity(rig, s, p)
        )
        model = GravityModel().fit(holds.theta_rad, holds.tau_nm)
        ok = model.acceptable(s.r2_min)
        operator.table(
            "gravity fit",
            ["M (N·m)", "θ_rest (°)", "residual RMS (N·m)", "R²"],
            [[f"{model.gravity_gain_nm:.3f}", f"{math.degrees(model.theta_rest_rad):.1f}",
              f"{model.residual_rms_nm:.4f}", f"{model.r2:.4f}" + ("" if ok else " (poor)")]],
        )  # fmt: skip
        if ok:
            break
        operator.say(f"R² {model.r2:.3f} is below {s.r2_min:g}: the arm was probably not relaxed", "error")
        if attempt == 3 or not operator.confirm("repeat the gravity holds?", default=True):
            raise SessionError(
                "the gravity fit is too poor to use",
                hint="make sure the subject relaxes, then: fesexo calibrate --step gravity --redo",
            )
    figure = rig.when_released(
        store.path.with_name(f"{store.subject_id}-gravity.png"),
        lambda p: figures.gravity_figure(p, holds.theta_rad, holds.tau_nm, model),
    )

    store.write_gravity(
        holds.target_rad, holds.theta_rad, holds.tau_nm, holds.samples.theta, holds.samples.tau_exo,
        model.to_dict(),
    )  # fmt: skip
    operator.say(f"gravity model saved (plot: {figure.name})", "good")


def _pulse_width_range(
    protocol: Protocol, muscle: str, rig: ArmedRig, sim: SimulatedRig | None, operator: Operator, subject: str
) -> tuple[float, float]:
    """The muscle's [pw_min, pw_max], searched or typed; a range of too few pulse widths for the curve
    is said as a warning (the step goes on: stimulation stays within the range the subject accepted)."""
    device = STIMULATOR_MODELS[protocol.rig.stimulator.kind]
    pw_min, pw_max = _searched_or_typed(protocol, muscle, rig, sim, operator, device.pulse_width_min_s)
    levels = device.pulse_width_steps(pw_max) - device.pulse_width_steps(pw_min) + 1
    if levels < SIGMOID_PARAMETERS:
        operator.say(
            f"{muscle}: only {levels} pulse widths from pw_min to pw_max, too few to fix the recruitment "
            f"curve's {SIGMOID_PARAMETERS} parameters, so its activations between them are a guess (the "
            "first torque the exo measured came just below the comfort limit). Move the electrodes onto "
            f"the motor point, or hold the arm where the muscle is stronger (calibration.recruitment."
            f"hold_angle_deg.{muscle}), then redo the step (fesexo calibrate --subject {subject} --step "
            "recruitment --redo)",
            "warning",
        )
    return pw_min, pw_max


def _searched_or_typed(
    protocol: Protocol, muscle: str, rig: ArmedRig, sim: SimulatedRig | None, operator: Operator,
    device_min: float,
) -> tuple[float, float]:  # fmt: skip
    s = protocol.calibration.recruitment
    ceiling = protocol.safety.pulse_width_max_s
    how = operator.choose(
        f"{muscle}: find pw_min/pw_max by guided [search] or [type] them", ("search", "type"), "search"
    )
    if how == "type":
        pw_min = operator.number(f"{muscle} pw_min", 20.0, device_min * 1e6, ceiling * 1e6, "µs")
        while True:
            pw_max = operator.number(
                f"{muscle} pw_max", max(pw_min + 20.0, 40.0), device_min * 1e6, ceiling * 1e6, "µs"
            )
            if pw_max > pw_min:
                return pw_min * 1e-6, pw_max * 1e-6
            operator.say(
                f"pw_max {pw_max:g} µs is not above pw_min {pw_min:g} µs — type a larger pw_max", "error"
            )
    current = protocol.rig.stimulator.current_a[muscle]

    def ask_comfort(m: str, pw_s: float) -> bool:
        if sim is not None:  # the virtual subject answers from its own comfort limit
            return pw_s <= sim.subject.muscles[m].comfort_pw_at(current) + 1e-12
        # a person must answer this one, --yes or not: no default may raise stimulation
        return operator.confirm(  # the arm stays held meanwhile (ArmedRig.held)
            f"{m} at {pw_s * 1e6:.0f} µs: is it comfortable?", default=False, subject=True
        )

    result = _with_progress(
        operator,
        f"{muscle}: pulse-width search",
        lambda p: search_pulse_widths(
            rig, muscle, MUSCLE_SIGN[muscle], s, device_min, ceiling, ask_comfort, p
        ),
    )
    pw_min, pw_max = result
    operator.say(
        f"{muscle}: pw_min {pw_min * 1e6:.0f} µs (first measurable torque), pw_max {pw_max * 1e6:.0f} µs"
    )
    return float(pw_min), float(pw_max)


def _recruitment_step(
    protocol: Protocol,
    rig: ArmedRig,
    sim: SimulatedRig | None,
    store: Session,
    operator: Operator,
    redo: bool,
) -> None:
    operator.step(4, 5, "recruitment curves (deconvolved ramps)")
    s = protocol.calibration.recruitment
    if redo:
        store.discard_in_progress("recruitment")
    kept = store.recruitment_in_progress()  # muscles a stopped run of this step finished
    records: dict[str, RecruitmentRecord] = {}
    analyses: dict[str, SequenceAnalysis] = {}
    for muscle in s.muscles:
        if muscle in kept:
            operator.say(
                f"{muscle}: keeping its sequence from the run of this step that stopped (redo the step "
                "to measure it again)"
            )
            records[muscle] = r = kept[muscle]
            analyses[muscle] = SequenceAnalysis(
                RecruitmentCurve.from_dict(r.fit), r.ramp_pw_s, r.ramp_static_nm, r.ramp_raw_nm
            )
            continue
        rig.move(s.hold_angle_rad[muscle], protocol.calibration.gravity.move_s)
        pw_min, pw_max = _pulse_width_range(protocol, muscle, rig, sim, operator, store.subject_id)

        def sequence(
            progress: Callable[[float], None], m: str = muscle, a: float = pw_min, b: float = pw_max
        ) -> RecruitmentSequence:
            return run_recruitment_sequence(rig, m, s, a, b, progress)

        seq = _with_progress(operator, f"{muscle}: conditioning, trains, ramps", sequence)
        rec = seq.recording
        pw = rec.pw_biceps if muscle == "biceps" else rec.pw_triceps
        events = [(e.kind, e.start_s, e.duration_s) for e in seq.events]
        a = analyses[muscle] = analyse_sequence(
            rec.t,
            pw,
            rec.tau_exo,
            events,
            MUSCLE_SIGN[muscle],
            pw_min,
            pw_max,
            protocol.rig.stimulator.current_a[muscle],
            s,
        )
        records[muscle] = RecruitmentRecord(
            rec.t, pw, rec.tau_exo, rec.theta, events, a.ramp_pw_s, a.ramp_static_nm, a.ramp_raw_nm,
            a.curve.to_dict(),
        )  # fmt: skip
        if len(records) < len(s.muscles):  # a stop in the next muscle's sequence does not lose this one
            store.keep_recruitment_in_progress(muscle, records[muscle])
    rows = []
    for muscle, a in analyses.items():
        c = a.curve
        rows.append(
            [muscle, f"{c.pw_min_s * 1e6:.0f}", f"{c.pw_max_s * 1e6:.0f}", f"{c.time_to_peak_s * 1e3:.0f}",
             f"{c.delay_s * 1e3:.0f}", f"{c.fit_rms_nm:.3f}", f"{float(c.inverse(0.5)) * 1e6:.1f}"]
        )  # fmt: skip
    operator.table(
        "recruitment curves",
        ["muscle", "pw_min (µs)", "pw_max (µs)", "T_p (ms)", "delay (ms)", "fit RMS (N·m)", "50 % at (µs)"],
        rows,
    )
    figure = rig.when_released(
        store.path.with_name(f"{store.subject_id}-recruitment.png"),
        lambda p: figures.recruitment_figure(p, analyses),
    )
    store.write_recruitment(records)
    operator.say(f"recruitment curves saved (plot: {figure.name})", "good")
    if redo and "torque-map" in store.steps_done():  # its torques are scaled by the curves' activation
        operator.say(
            "the torque map was measured with the curves just replaced: redo it too "
            f"(fesexo calibrate --subject {store.subject_id} --step torque-map --redo)",
            "warning",
        )


def _torque_map_step(
    protocol: Protocol,
    rig: ArmedRig,
    store: Session,
    curves: dict[str, RecruitmentCurve],
    operator: Operator,
    redo: bool,
) -> None:
    operator.step(5, 5, "maximum-torque map (Gaussian-process regression)")
    s = protocol.calibration.torque_map
    seed = int.from_bytes(store.subject_id.encode()[:8].ljust(8, b"\0"), "little") ^ protocol.rig.cohort_seed
    rng = np.random.default_rng(seed)
    if redo:
        store.discard_in_progress("torque-map")
    kept = store.torque_map_in_progress()  # the visits a stopped run of this step finished
    resume = None if kept is None else TorqueMapPoints(*kept)
    if resume is not None:
        visits = s.passes * len(s.angles_rad)
        operator.say(
            f"keeping the first {len(resume.order_rad)} of {visits} visits from the run of this step "
            "that stopped (redo the step to measure them again)"
        )

    def keep(points: TorqueMapPoints) -> None:  # a stop at a later angle does not lose these
        store.keep_torque_map_in_progress(points.order_rad, points.theta_rad, points.max_torque_nm)

    points = _with_progress(
        operator,
        f"{len(s.angles_rad)} angles × {s.passes} passes, both muscles",
        lambda p: measure_torque_map(
            rig,
            s,
            {m: (c.pw_min_s, c.pw_max_s) for m, c in curves.items()},
            MUSCLE_SIGN,
            protocol.calibration.recruitment.baseline_window_s,
            rng,
            p,
            lambda m, pw, dt: curves[m].activation_response(pw, dt),
            resume,
            keep,
        ),
    )
    maps = {
        m: TorqueMap(sign=MUSCLE_SIGN[m]).fit(
            np.array(points.theta_rad[m]), np.array(points.max_torque_nm[m])
        )
        for m in curves
    }
    rows = []
    for angle in s.angles_rad:
        cells = [f"{math.degrees(angle):.0f}"]
        for tm in maps.values():
            mean, std = tm.predict(angle, return_std=True)
            cells.append(f"{float(mean[0]):+.2f} ± {1.96 * float(std[0]):.2f}")
        rows.append(cells)
    operator.table("max-torque map (mean ± 1.96 std)", ["angle (°)", *(f"{m} (N·m)" for m in maps)], rows)
    for m, tm in maps.items():
        for note in tm.fit_notes:
            operator.say(f"note ({m} map): {note} — check the plot for wiggles between angles", "warning")
    figure = rig.when_released(
        store.path.with_name(f"{store.subject_id}-torque-map.png"),
        lambda p: figures.torque_map_figure(p, maps),
    )

    store.write_torque_map(
        np.asarray(points.order_rad),
        {
            m: TorqueMapRecord(
                np.asarray(tm.theta_rad),
                np.asarray(tm.max_torque_nm),
                {k: v for k, v in tm.to_dict().items() if k not in ("theta_rad", "max_torque_nm")},
            )
            for m, tm in maps.items()
        },
    )
    operator.say(f"torque map saved (plot: {figure.name})", "good")


def _run_step(
    name: str,
    protocol: Protocol,
    rig: ArmedRig,
    sim: SimulatedRig | None,
    store: Session,
    operator: Operator,
    redo: bool,
) -> None:
    if name == "gravity":
        _gravity_step(protocol, rig, store, operator)
    elif name == "recruitment":
        _recruitment_step(protocol, rig, sim, store, operator, redo)
    else:
        _torque_map_step(protocol, rig, store, stored_curves(store), operator, redo)
