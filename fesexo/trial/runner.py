"""One trial: the 1 kHz exo loop along the reference, FES every 25 ms, through the supervisor.

The runner knows no condition by name: the condition's controller (fesexo.trial.registry) gives the
exo torque and the FES demand each sample, through fesexo.control.interface; the runner allocates
the demand onto the muscles at each FES update, applies both through the supervisor and records
every sample (the lead-in too, with its phase). Garbage collection is paused during the trial.
"""

from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fesexo.calibration.recruitment import RecruitmentCurve
from fesexo.calibration.torque_map import TorqueMap
from fesexo.control.allocation import FesAllocator
from fesexo.control.interface import (
    FLAG_FES_SATURATED,
    FLAG_SOLVER_BUSY,
    FLAG_SOLVER_FAILED,
    Reference,
    Sample,
    TrialSetup,
)
from fesexo.control.pd import PDController
from fesexo.dynamics import MuscleDynamics, PlantParams
from fesexo.errors import ConfigError
from fesexo.hardware.exo_can import JointState
from fesexo.loop import ControlLoop, Recording
from fesexo.protocol import Protocol
from fesexo.safety import Supervisor
from fesexo.session.store import TRIAL_DATASETS
from fesexo.trial.registry import controller_class
from fesexo.trial.trajectory import PHASE_TASK, Trajectory


@dataclass
class SubjectModel:
    """What calibration knows of the subject, as the controllers use it."""

    plant: PlantParams
    curves: dict[str, RecruitmentCurve]
    maps: dict[str, TorqueMap]
    theta_rest_rad: float


def _unset() -> np.ndarray:
    return np.empty(0)


CONTROLLER_NOTES = ("cost_shift", "tau_fes_delivered_est", "fes_gain_biceps", "fes_gain_triceps")


@dataclass
class TrialData:
    """Every sample of one trial (SI units) and its outcome figures (phase 1 only)."""

    condition: str
    t: np.ndarray
    phase: np.ndarray
    theta: np.ndarray
    theta_d: np.ndarray
    theta_dot: np.ndarray
    tau_exo: np.ndarray
    tau_fes_cmd: np.ndarray
    tau_fes_est: np.ndarray
    pw_biceps: np.ndarray
    pw_triceps: np.ndarray
    solve_time: np.ndarray  # latency of the plan asked for at this sample (0: none asked)
    flags: np.ndarray
    late: np.ndarray
    solve_time_host: np.ndarray  # the host's computation time of that plan (varies with the host)
    # what a controller notes (NaN where it does not: an older trial, a controller without them)
    cost_shift: np.ndarray = field(default_factory=_unset)  # the MPC's input cost shift toward the exo
    tau_fes_delivered_est: np.ndarray = field(default_factory=_unset)  # FES torque it estimates delivered
    fes_gain_biceps: np.ndarray = field(default_factory=_unset)  # ... each muscle's gain on R(θ)
    fes_gain_triceps: np.ndarray = field(default_factory=_unset)
    status: str = "complete"
    detail: str = ""
    wall_s: float = 0.0
    deadline_misses: int = 0

    def __post_init__(self) -> None:
        for name in CONTROLLER_NOTES:
            if getattr(self, name).shape != self.t.shape:
                setattr(self, name, np.full(self.t.shape, np.nan))

    @property
    def rms_error_deg(self) -> float:
        task = self.phase == PHASE_TASK
        return (
            math.degrees(float(np.sqrt(np.mean((self.theta[task] - self.theta_d[task]) ** 2))))
            if task.any()
            else math.nan
        )

    @property
    def mean_sq_tau_exo(self) -> float:
        task = self.phase == PHASE_TASK
        return float(np.mean(self.tau_exo[task] ** 2)) if task.any() else math.nan

    def head(self, n: int) -> TrialData:
        arrays = {k: getattr(self, k)[:n] for k in ARRAYS}
        return TrialData(
            self.condition,
            **arrays,
            status=self.status,
            detail=self.detail,
            wall_s=self.wall_s,
            deadline_misses=self.deadline_misses,
        )


ARRAYS = tuple(TRIAL_DATASETS)  # every per-sample array of a trial, as the session file stores them
ARRAY_DTYPES = {name: np.dtype(np.int8 if name in ("phase", "flags") else np.float64) for name in ARRAYS}
# the arrays the loop records (TrialData's name -> Recording's): the trial's laws write the others
FROM_LOOP = {"tau_exo": "tau_exo", "theta": "theta", "theta_dot": "theta_dot", "pw_biceps": "pw_biceps",
             "pw_triceps": "pw_triceps", "late": "late_s"}  # fmt: skip


class _Lookup:
    """R(θ) of both muscles on a fine angle grid, so the 1 kHz loop never calls the GP.

    Linear interpolation as np.interp does it (clamped at the ends), on floats: a scalar np.interp
    call costs ten times the arithmetic, twice every period."""

    POINTS = 600

    def __init__(self, maps: dict[str, TorqueMap], lo_rad: float, hi_rad: float) -> None:
        self.grid = np.linspace(lo_rad, hi_rad, self.POINTS)
        self.bi = np.asarray(maps["biceps"].predict(self.grid))
        self.tri = np.asarray(maps["triceps"].predict(self.grid))
        self._lo_rad, self._step_rad = lo_rad, (hi_rad - lo_rad) / (self.POINTS - 1)
        self._x, self._bi, self._tri = self.grid.tolist(), self.bi.tolist(), self.tri.tolist()

    def __call__(self, theta_rad: float) -> tuple[float, float]:
        position = (theta_rad - self._lo_rad) / self._step_rad
        if not position > 0.0:  # below the grid (or NaN, which the supervisor stops before it gets here)
            return (self._bi[0], self._tri[0]) if position <= 0.0 else (math.nan, math.nan)
        j = int(position)
        if j >= self.POINTS - 1:
            return self._bi[-1], self._tri[-1]
        x, bi, tri = self._x, self._bi, self._tri
        w = (theta_rad - x[j]) / (x[j + 1] - x[j])
        return bi[j] + w * (bi[j + 1] - bi[j]), tri[j] + w * (tri[j + 1] - tri[j])


class _Log:
    """The controller's notes into the trial's arrays."""

    def __init__(self, data: TrialData) -> None:
        self._data = data

    def solve(self, k: int, latency_s: float, host_solve_s: float, success: bool) -> None:
        self._data.solve_time[k] = latency_s
        self._data.solve_time_host[k] = host_solve_s
        if not success:
            self._data.flags[k] |= FLAG_SOLVER_FAILED

    def skipped(self, k: int) -> None:
        self._data.flags[k] |= FLAG_SOLVER_BUSY

    def cost_shift(self, k: int, shift: float) -> None:
        self._data.cost_shift[k] = shift  # it holds until the next plan: filled forward by _fill

    def fes_estimate(self, k: int, delivered_nm: float, gain_biceps: float, gain_triceps: float) -> None:
        d = self._data
        d.tau_fes_delivered_est[k], d.fes_gain_biceps[k], d.fes_gain_triceps[k] = (
            delivered_nm,
            gain_biceps,
            gain_triceps,
        )


def run_trial(
    protocol: Protocol,
    supervisor: Supervisor,
    loop: ControlLoop,
    condition: str,
    model: SubjectModel,
    trajectory: Trajectory,
    on_sample: Callable[[int, TrialData, Recording], None] | None = None,
    seed: int = 0,
    carried_fes_gain: tuple[float, float] | None = None,
) -> TrialData:
    """Run one trial of a declared condition (``seed``: the trial's own, for its controller's
    draws; ``carried_fes_gain``: what the session's last trial of it estimated, see TrialSetup); on
    a safety stop the partial data are marked aborted and the stop re-raised with the data attached
    as ``exc.trial``."""
    declared = protocol.conditions.get(condition)
    if declared is None:
        raise ConfigError(
            f"{condition!r} is not a condition of {protocol.path.name}",
            hint=f"use one of {', '.join(protocol.conditions)}",
        )
    c = protocol.control
    dt = c.loop_period_s
    ref = trajectory.sample(1.0 / dt)
    n = len(ref["t"])

    def zeros() -> np.ndarray:
        return np.zeros(n)

    data = TrialData(condition, t=ref["t"], phase=ref["phase"], theta=zeros(), theta_d=ref["theta_d"],
                     theta_dot=zeros(), tau_exo=zeros(), tau_fes_cmd=zeros(), tau_fes_est=zeros(),
                     pw_biceps=zeros(), pw_triceps=zeros(), solve_time=zeros(),
                     flags=np.zeros(n, dtype=ARRAY_DTYPES["flags"]), late=zeros(),
                     solve_time_host=zeros())  # fmt: skip
    s = protocol.safety
    lookup = _Lookup(model.maps, s.joint_min_rad, s.joint_max_rad)
    fes = declared.fes
    reference = Reference(
        ref["t"],
        ref["theta_d"],
        ref["theta_dot_d"],
        np.interp(ref["theta_d"], lookup.grid, lookup.bi),
        np.interp(ref["theta_d"], lookup.grid, lookup.tri),
    )
    muscles = {m: MuscleDynamics(curve.delay_s, curve.time_to_peak_s) for m, curve in model.curves.items()}
    setup = TrialSetup(
        declared,
        c,
        model.plant,
        reference,
        s.exo_torque_max_nm,
        loop.paced,
        _Log(data),
        seed,
        muscles,
        carried_fes_gain,
    )
    controller = controller_class(declared)(setup)
    alloc = FesAllocator(c.allocation.c1, c.allocation.c2, c.allocation.c3, c.allocation.max_iterations)
    fes_every = max(1, round(c.fes_update_period_s / dt))
    # the command of the sample being run: at an FES update the stimulation is decided first (the
    # loop sets pulse widths before the torque), from the same sample the torque then uses
    now: dict[str, float] = {"k": -1.0, "tau_exo": 0.0, "tau_fes": 0.0, "alpha_bi": 0.0, "alpha_tri": 0.0,
                             "gain_bi": 1.0, "gain_tri": 1.0}  # fmt: skip

    def decide(t: float, st: JointState) -> tuple[int, float, float]:
        k = min(round(t / dt), n - 1)
        r_bi, r_tri = lookup(st.theta_rad)
        sample = Sample(k, st.theta_rad, st.theta_dot_rad_s, r_bi, r_tri, fes and k % fes_every == 0,
                        st.tau_exo_nm, now["alpha_bi"], now["alpha_tri"])  # fmt: skip
        now["k"] = k
        now["tau_exo"], tau_fes = controller.command(sample)
        now["tau_fes"] = tau_fes if fes else 0.0
        data.tau_fes_cmd[k] = now["tau_fes"]
        return k, r_bi, r_tri

    def torque(t: float, st: JointState) -> float:
        k = min(round(t / dt), n - 1)
        if now["k"] != k:
            k, r_bi, r_tri = decide(t, st)
        else:
            r_bi, r_tri = lookup(st.theta_rad)
        data.tau_fes_est[k] = (
            now["gain_bi"] * r_bi * now["alpha_bi"] + now["gain_tri"] * r_tri * now["alpha_tri"]
        )
        if on_sample is not None and k % 100 == 0:
            on_sample(k, data, recording)  # before sample k: the loop has recorded those before it
        return now["tau_exo"]

    def after(t: float, _st: JointState) -> None:
        controller.after_command(min(round(t / dt), n - 1))

    def pulses(t: float, st: JointState) -> dict[str, float]:
        k, r_bi, r_tri = decide(t, st)
        demand = now["tau_fes"]
        # the controller's estimate of what each muscle gives now, on the calibrated map
        now["gain_bi"], now["gain_tri"] = controller.fes_gain()
        r_bi, r_tri = now["gain_bi"] * r_bi, now["gain_tri"] * r_tri
        alpha = alloc(r_bi, r_tri, demand)
        now["alpha_bi"], now["alpha_tri"] = float(alpha[0]), float(alpha[1])
        if abs(r_bi * alpha[0] + r_tri * alpha[1] - demand) > 0.02 * abs(demand) + 1e-3:
            data.flags[k] |= FLAG_FES_SATURATED
        return {
            m: float(model.curves[m].inverse(a)) for m, a in zip(("biceps", "triceps"), alpha, strict=True)
        }

    hold_pd = PDController(c.pd.kp, c.pd.kd, s.exo_torque_max_nm)
    theta_start = float(ref["theta_d"][0])

    def hold() -> None:
        loop.run(0.05, lambda _t, st: hold_pd(st.theta_rad, st.theta_dot_rad_s, theta_start))

    recording = Recording.empty(n)
    start = time.perf_counter()
    gc_was_enabled = gc.isenabled()
    # the young generations hold what the last trial left behind; a full pass would also walk the
    # hundreds of thousands of long-lived objects the imports built (0.1-0.3 s on every trial)
    gc.collect(1)
    gc.disable()
    trial_started = False
    try:
        supervisor.reset_deadline_budget()  # holding while the controller gets ready: a stretch of its own
        controller.wait_ready(hold)
        supervisor.reset_deadline_budget()
        trial_started = True
        # without FES the stimulator is only kept alive: its pulse widths stay zero
        loop.run(n * dt, torque, pulses if fes else None, into=recording, after=after)
    except BaseException as exc:
        done = loop.samples_done if trial_started else 0  # a stop while holding has no trial samples
        data = _fill(data, recording).head(done)
        data.status, data.detail, data.wall_s = "aborted", str(exc), time.perf_counter() - start
        data.deadline_misses = supervisor.deadline_misses
        exc.trial = data  # type: ignore[attr-defined]
        raise
    finally:
        controller.close()
        if gc_was_enabled:
            gc.enable()
    supervisor.stimulation_off()  # the trial is over: no stimulation after it
    data = _fill(data, recording)
    data.wall_s = time.perf_counter() - start
    data.deadline_misses = supervisor.deadline_misses
    supervisor.reset_deadline_budget()  # the moves to the next trial count their own
    return data


def _fill(data: TrialData, rec: Recording) -> TrialData:
    n = len(data.t)
    for name, recorded in FROM_LOOP.items():
        getattr(data, name)[:] = getattr(rec, recorded)[:n]
    data.cost_shift[:] = _held(data.cost_shift)
    return data


def recorded_columns(data: TrialData, rec: Recording, start: int, stop: int) -> dict[str, np.ndarray]:
    """Samples [start, stop) of every per-sample array (ARRAYS) of a trial still running, as far as
    it has recorded them (the loop's from its recording): what the trial's journal keeps."""
    return {
        name: (getattr(rec, FROM_LOOP[name]) if name in FROM_LOOP else getattr(data, name))[start:stop]
        for name in ARRAYS
    }


def trial_from_columns(condition: str, columns: dict[str, np.ndarray], status: str, detail: str) -> TrialData:
    """A trial from its recorded columns (a journal's, of a trial that never reached the session
    file), as the trial would have been kept (the MPC's cost shift carried forward between plans)."""
    arrays: dict[str, Any] = {name: columns[name] for name in ARRAYS}
    data = TrialData(condition, **arrays, status=status, detail=detail)
    data.cost_shift = _held(data.cost_shift)
    return data


def _held(values: np.ndarray) -> np.ndarray:
    """Each value carried forward over the NaNs after it (those before the first stay NaN)."""
    known = ~np.isnan(values)
    if not known.any():
        return values
    last = np.maximum.accumulate(np.where(known, np.arange(values.size), 0))
    out = values[last]
    out[: int(np.argmax(known))] = np.nan
    return out
