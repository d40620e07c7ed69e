"""Running a calibrated subject's schedule: the randomized trials, each durable before the next."""

from __future__ import annotations

import difflib
import time
from dataclasses import dataclass, field

import numpy as np

from fesexo.calibration.procedures import ArmedRig
from fesexo.calibration.recruitment import stimulation_ceilings
from fesexo.errors import ConfigError, OperatorStop, SessionError
from fesexo.hardware.connect import Wiring
from fesexo.hardware.sim.rig import SimulatedRig
from fesexo.hardware.trace import trace_path
from fesexo.loop import Recording
from fesexo.protocol import Protocol
from fesexo.safety import Supervisor
from fesexo.session.journal import (
    JournalColumn,
    TrialJournal,
    discard_journal,
    read_journal,
    remove_unfinished_headers,
    set_aside_hint,
)
from fesexo.session.store import Event, Session, TrialInfo, recording
from fesexo.trial.model import load_subject_model
from fesexo.trial.registry import check_controllers
from fesexo.trial.runner import (
    ARRAY_DTYPES,
    ARRAYS,
    SubjectModel,
    TrialData,
    recorded_columns,
    run_trial,
    trial_from_columns,
)
from fesexo.trial.schedule import make_schedule, schedule_seed, trial_seed
from fesexo.trial.trajectory import load_trajectory
from fesexo.workflow.operator import Operator, SampleView, Unattended
from fesexo.workflow.rig import connected_rig
from fesexo.workflow.zeroing import check_session_zero


@dataclass
class ScheduleResult:
    """What a run of the schedule did: the trials it ran (in order) and where the schedule stands."""

    trials: list[TrialData] = field(default_factory=list)
    complete: int = 0  # schedule slots complete, this run's and earlier ones
    total: int = 0

    @property
    def trials_left(self) -> bool:
        return self.complete < self.total


def write_trial(
    session: Session,
    attempt: int,
    slot: int,
    data: TrialData,
    events: list[Event],
    truth: dict[str, np.ndarray] | None = None,
    wire_trace: str = "",
) -> None:
    """One trial attempt into the session file, with the safety events since the last write (and, on
    the simulated rig, the simulator's truth at its samples; the wire trace's file if one ran)."""
    info = TrialInfo(
        number=f"{attempt:02d}",
        condition=data.condition,
        status=data.status,
        schedule_index=slot,
        detail=data.detail,
        rms_error_deg=data.rms_error_deg,
        mean_sq_tau_exo_nm2=data.mean_sq_tau_exo,
        deadline_misses=data.deadline_misses,
        wall_s=data.wall_s,
        finished=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        wire_trace=wire_trace,
    )
    session.write_trial(attempt, info, {name: getattr(data, name) for name in ARRAYS}, events, truth)


def _trial_truth(sim: SimulatedRig | None, data: TrialData) -> dict[str, np.ndarray] | None:
    """The simulator's truth (TRUTH_DATASETS) at each of the trial's samples: the recording's last
    step is the trial's last sample (a wall-clock trial's warm-up hold comes before its first)."""
    if sim is None:
        return None
    recorded = sim.stop_recording()
    times = recorded.pop("t")
    if times.size == 0 or data.t.size == 0:
        return None
    at = times[-1] - (data.t[-1] - data.t)
    return {name: np.interp(at, times, values) for name, values in recorded.items()}


# The journal keeps a trial's samples this far behind the loop: a controller notes a plan at the
# sample that asked for it once the plan is in, within the MPC's sample period (10 ms) on the wall clock
JOURNAL_LAG_SAMPLES = 100
JOURNAL_COLUMNS = [JournalColumn(name, ARRAY_DTYPES[name].str) for name in ARRAYS]
INTERRUPTED = (
    "the trial never reached the session file (its process was killed or crashed, the power was lost, or "
    "the file's write failed)"
)


class _Journaled:
    """The trial's sample view, which also tells the trial's journal how far the trial is recorded
    (the loop's thread only notes that; the journal's thread writes)."""

    def __init__(self) -> None:
        self.view: SampleView | None = None  # the operator's, once the trial's view is open
        self._data: TrialData | None = None
        self._rec: Recording | None = None
        self._k = 0

    def __call__(self, k: int, data: TrialData, rec: Recording) -> None:
        self._data, self._rec = data, rec
        self._k = k  # last: the journal reads k, then the arrays it counts
        if self.view is not None:
            self.view(k, data, rec)

    def progress(self) -> int:
        return max(0, self._k - JOURNAL_LAG_SAMPLES) if self._data is not None else 0

    def rows(self, start: int, stop: int) -> dict[str, np.ndarray]:
        assert self._data is not None and self._rec is not None
        return recorded_columns(self._data, self._rec, start, stop)


def keep_interrupted_trial(session: Session, operator: Operator) -> None:
    """A trial that never reached the session file (the journal it left beside it: its process was
    killed, or its write failed) into the session as aborted, with the samples its journal kept,
    then the journal removed: the subject was stimulated and moved in it, and the session says so.
    Refuses an unreadable journal (the error says how to set it aside)."""
    remove_unfinished_headers(session.path)  # (we hold the session's lock: their writers are gone)
    recovered = read_journal(session.path)
    if recovered is None:
        return
    trial = recovered.header
    try:
        attempt, slot, condition = int(trial["attempt"]), int(trial["slot"]), str(trial["condition"])
        period_s, began = float(trial["period_s"]), str(trial["began"])
        missing = set(ARRAYS) - set(recovered.columns)
        if missing:
            raise KeyError(", ".join(sorted(missing)))
    except (KeyError, TypeError, ValueError) as exc:
        raise SessionError(
            f"the trial journal beside {session.path.name} lacks what a trial needs ({exc})",
            hint=set_aside_hint(session.path),
        ) from exc
    if f"{attempt:02d}" not in {t.number for t in session.trials()}:  # else its process kept it, then died
        seconds = recovered.samples * period_s
        detail = f"{INTERRUPTED}; {seconds:.1f} s of samples kept from its journal"
        data = trial_from_columns(condition, recovered.columns, "aborted", detail)
        write_trial(session, attempt, slot, data, [], None, str(trial.get("wire_trace", "")))
        operator.say(
            f"trial {slot + 1} ({condition}, begun {began}) never reached the session file: kept as "
            f"aborted with the {seconds:.1f} s of samples its journal holds",
            "warning",
        )
    discard_journal(session.path)


def lone_trial(session: Session, protocol: Protocol, condition: str, realtime: bool = False) -> TrialData:
    """One trial of a calibrated subject outside its schedule, written nowhere (benchmarks, sweeps):
    connected as ``run_schedule`` connects (the subject's stimulation ceilings, the zero checked), the
    arm moved to rest and held, then the trial; ``protocol`` may differ from the session's in its
    controllers' settings. A virtual subject meets its first trial's drift each time, so lone trials
    of two settings are paired."""
    return lone_trial_and_truth(session, protocol, condition, realtime)[0]


def lone_trial_and_truth(
    session: Session, protocol: Protocol, condition: str, realtime: bool = False
) -> tuple[TrialData, dict[str, np.ndarray] | None]:
    """``lone_trial``, and the simulator's truth at each of its samples as a session keeps it
    (TRUTH_DATASETS; None on a hardware rig)."""
    model = load_subject_model(session, protocol)
    trajectory = load_trajectory(protocol.trajectory, protocol.safety, rest_angle_rad=model.theta_rest_rad)
    ceilings = stimulation_ceilings(model.curves)
    with connected_rig(protocol, session.subject_id, realtime, ceilings) as (sim, devices, sup):
        check_session_zero(session, protocol, devices, sup, sim, Unattended())
        sup.arm(protocol.stimulation.frequency_hz)
        rig = ArmedRig(protocol, sup, paced=realtime)
        rig.move(model.theta_rest_rad, 2.0)
        rig.hold(0.5)
        if sim is not None:
            sim.body.start_trial(0)  # the subject's first trial of a condition, every time
            sim.start_recording()
        data = run_trial(protocol, sup, rig.loop, condition, model, trajectory)
        sup.release()
        truth = _trial_truth(sim, data)
    return data, truth


def _carry(carried: dict[str, tuple[float, float]], condition: str, bi: np.ndarray, tri: np.ndarray) -> None:
    if bi.size and tri.size and np.isfinite(bi[-1]) and np.isfinite(tri[-1]):
        carried[condition] = (float(bi[-1]), float(tri[-1]))


def last_fes_gains(session: Session) -> dict[str, tuple[float, float]]:
    """Per condition, each muscle's FES gain its last complete trial in the session ended with
    (conditions whose controller estimates none, or files that predate it, have none)."""
    carried: dict[str, tuple[float, float]] = {}
    infos = {t.number: t for t in session.trials()}
    arrays = session.trial_arrays(("fes_gain_biceps", "fes_gain_triceps"))
    for number in sorted(arrays):
        if infos[number].status == "complete":
            a = arrays[number]
            _carry(carried, infos[number].condition, a["fes_gain_biceps"], a["fes_gain_triceps"])
    return carried


def check_condition(protocol: Protocol, condition: str | None) -> None:
    """Refuse a condition the protocol's schedule does not run, naming the closest one."""
    scheduled = protocol.schedule.conditions
    if condition is not None and condition in protocol.conditions and condition not in scheduled:
        raise ConfigError(
            f"--condition {condition!r} is declared in {protocol.path.name} but its schedule does not run it",
            hint=f'list it in the protocol\'s [schedule] conditions = ["{condition}", ...] (a new study: '
            "a session keeps the protocol it was recorded with)",
        )
    if condition is not None and condition not in scheduled:
        close = difflib.get_close_matches(condition, scheduled, n=1, cutoff=0.4)
        raise ConfigError(
            f"--condition {condition!r} is not a condition of {protocol.path.name}"
            + (f" (did you mean {close[0]}?)" if close else ""),
            hint=f"use one of {', '.join(scheduled)}",
        )


def run_schedule(
    session: Session,
    protocol: Protocol,
    operator: Operator,
    condition: str | None = None,
    trials: int | None = None,
    realtime: bool = False,
    wiring: Wiring | None = None,
    wire_trace: str | None = None,
) -> ScheduleResult:
    """Run the subject's schedule on from where it stopped (or the next trials of one condition):
    creates the seeded schedule on the first run, a rest break after ``schedule.rest_after_trial``
    complete trials (the operator confirms it is over), every trial written before the next starts,
    an aborted one kept as aborted. Refuses a session recorded with another protocol or an
    incomplete calibration. ``wiring``: where a hardware rig's devices are today. ``wire_trace``
    ("blf" or "asc"): every CAN frame and stimulator byte of the run into a log beside the session
    file, named in each trial it covers."""
    check_condition(protocol, condition)
    check_controllers(protocol)  # every condition's controller found and its params valid, first
    session.check_protocol(protocol)  # before anything else is read: the session's own protocol
    model = load_subject_model(session, protocol)  # refuses an incomplete calibration, naming the step
    with recording(session.path):  # one process records a session at a time
        return _run_schedule(
            session, protocol, operator, model, condition, trials, realtime, wiring, wire_trace
        )


def _run_schedule(
    session: Session,
    protocol: Protocol,
    operator: Operator,
    model: SubjectModel,
    condition: str | None,
    trials: int | None,
    realtime: bool,
    wiring: Wiring | None,
    wire_trace: str | None,
) -> ScheduleResult:
    subject = session.subject_id
    keep_interrupted_trial(session, operator)  # before the attempts are counted: it is one of them
    schedule, status = session.schedule(), session.slot_status()
    attempts = len(session.trials())
    sched = protocol.schedule
    if not schedule:
        seed = schedule_seed(subject, protocol.rig.cohort_seed)
        schedule = make_schedule(sched.conditions, sched.repetitions, seed)
        session.write_schedule(schedule, seed)
        operator.say(f"schedule created (seed {seed}): {' '.join(schedule)}")
    result = ScheduleResult(total=len(schedule))
    todo = [i for i, c in enumerate(schedule) if status.get(i) != "complete" and condition in (None, c)]
    if not todo:
        operator.say(
            "every scheduled trial is complete"
            if condition is None
            else f"every {condition} trial is complete",
            "good",
        )
        result.complete = sum(1 for s in status.values() if s == "complete")
        return result
    todo = todo[: trials if trials is not None else (1 if condition is not None else len(todo))]
    trajectory = load_trajectory(protocol.trajectory, protocol.safety, rest_angle_rad=model.theta_rest_rad)
    forearm_cm = float(session.subject()["forearm_length_m"]) * 100
    operator.say(
        f"{subject}: {len(todo)} trial(s) to run; model J = {model.plant.inertia_kgm2:.3f} kg·m², "
        f"M = {model.plant.gravity_gain_nm:.2f} N·m (forearm {forearm_cm:.0f} cm)"
    )
    rig_supervisor: Supervisor | None = None
    written = 0  # the supervisor's events already in the session file

    def pending_events() -> list[Event]:
        nonlocal written
        if rig_supervisor is None:
            return []
        new = [(e.time_s, e.kind, e.detail) for e in rig_supervisor.events[written:]]
        written = len(rig_supervisor.events)
        return new

    trace = None if wire_trace is None else trace_path(session.path, fmt=wire_trace)
    traced = "" if trace is None else trace.name
    try:
        ceilings = stimulation_ceilings(model.curves)  # the subject's own, enforced by the supervisor
        with (
            connected_rig(protocol, subject, realtime, ceilings, wiring, trace) as (sim, devices, sup),
            sup.signals(),
        ):
            rig_supervisor = sup
            check_session_zero(session, protocol, devices, sup, sim, operator)  # refuses a lost zero
            sup.arm(protocol.stimulation.frequency_hz)
            rig = ArmedRig(protocol, sup, paced=sim is None or realtime)
            carried = last_fes_gains(session)
            for slot in todo:
                if slot != todo[0] and sched.inter_trial_rest_s > 0 and sim is not None:
                    sim.rest(sched.inter_trial_rest_s)  # the short rest between trials
                attempts += 1
                cond = schedule[slot]
                rig.move(model.theta_rest_rad, 2.0)
                rig.hold(0.5)
                if rig.loop.paced and slot == todo[0]:
                    operator.say(f"1 kHz loop on the wall clock: {rig.loop.scheduling}")
                if sim is not None:  # the virtual subject's recruitment drifts from trial to trial
                    sim.body.start_trial(schedule[:slot].count(cond))
                    sim.start_recording()
                header = f"trial {slot + 1}/{len(schedule)} ({cond})"
                journaled = _Journaled()
                journal = TrialJournal(
                    session.path,
                    {"attempt": attempts, "slot": slot, "condition": cond, "period_s": rig.period_s,
                     "began": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "wire_trace": traced},
                    JOURNAL_COLUMNS,
                    journaled.rows,
                    journaled.progress,
                )  # fmt: skip
                try:
                    with rig.held():  # the journal's header is written to disk; the arm stays held meanwhile
                        journal.begin()
                    with operator.trial_view(header) as view:
                        journaled.view = view
                        seed = trial_seed(subject, slot, protocol.rig.cohort_seed)
                        data = run_trial(protocol, sup, rig.loop, cond, model, trajectory, journaled, seed,
                                         carried.get(cond))  # fmt: skip
                        # all of it in the journal before anything else can fail (the view's end, the write)
                        _journal_ended(journal, operator, through=len(data.t))
                except BaseException as exc:
                    _journal_ended(journal, operator)
                    partial = getattr(exc, "trial", None)
                    if partial is not None:
                        truth = _trial_truth(sim, partial)
                        write_trial(session, attempts, slot, partial, pending_events(), truth, traced)
                        operator.say(
                            f"{header} aborted after {len(partial.t) / 1000:.1f} s; kept as aborted", "error"
                        )
                    if journal.begun and (partial is not None or journal.written == 0):
                        journal.discard()  # the session holds what the trial recorded, or it recorded none
                    raise
                with rig.held():  # the durable write takes its time; the arm stays held meanwhile
                    truth = _trial_truth(sim, data)
                    write_trial(session, attempts, slot, data, pending_events(), truth, traced)
                    journal.discard()
                status[slot] = "complete"
                result.trials.append(data)
                _carry(carried, cond, data.fes_gain_biceps, data.fes_gain_triceps)
                operator.say(
                    f"{header}: RMS error {data.rms_error_deg:.2f}°, "
                    f"mean τ_exo² {data.mean_sq_tau_exo:.3f} N²·m², "
                    f"deadline misses {data.deadline_misses}, {data.wall_s:.1f} s"
                )
                complete = sum(1 for s in status.values() if s == "complete")
                if complete == sched.rest_after_trial and slot != todo[-1]:
                    _rest_break(protocol, rig, sim, operator)
            sup.release()
            session.add_events(pending_events())  # the release too
    except BaseException as exc:
        # A stop outside a trial (arming, the moves and rests between trials) keeps its events too,
        # written once the rig is safe; if they cannot be written, the stop is still what is reported.
        try:
            session.add_events(pending_events())
        except Exception as write_exc:
            exc.add_note(f"the stop's safety events could not be saved: {write_exc}")
        raise
    result.complete = sum(1 for s in status.values() if s == "complete")
    operator.say(f"{result.complete}/{len(schedule)} trials complete", "good")
    return result


def _journal_ended(journal: TrialJournal, operator: Operator, through: int | None = None) -> None:
    """The trial's journal stopped (with its samples up to ``through``, a trial run to its end); an
    append that failed is said (the trial itself is kept)."""
    error = journal.end(through)
    if error is not None:
        operator.say(
            f"the trial journal {journal.samples_path.name} could not be written ({error}): the trial "
            "is kept, but had the process died in it, nothing of it would be — free disk space or fix "
            "the sessions folder's permissions",
            "warning",
        )


def _rest_break(protocol: Protocol, rig: ArmedRig, sim: SimulatedRig | None, operator: Operator) -> None:
    rest = protocol.schedule.rest_s
    operator.say(f"rest break: {rest:.0f} s after trial {protocol.schedule.rest_after_trial}")
    with rig.held():  # on the wall clock the arm stays held while the operator waits for the subject
        rested = operator.confirm("the subject has rested; continue?", default=True)
    if not rested:
        raise OperatorStop("stopped at the rest break", hint="rerun the command to go on with the schedule")
    if sim is not None:
        sim.rest(rest)
