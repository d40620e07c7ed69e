"""Outcome figures of each trial and each subject, computed from the raw datasets of a session file.

The figures of docs/method.md §7: per trial, the RMS of θ − θ_d (deg) and the mean of τ_exo²
(N²·m²) over the functional task (phase 1); per subject and condition, their means over the
complete trials. Aborted trials are excluded and counted. Time courses over the task are kept on
a common grid for the figures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from fesexo.errors import ConfigError, SessionError
from fesexo.protocol import Condition
from fesexo.session.store import Session

PHASE_TASK = 1
CURVE_STEP_S = 0.01  # the figures' time grid over the task (100 Hz is finer than anything plotted)


@dataclass(frozen=True)
class TrialCurves:
    """One trial's task phase on the grid t = 0, CURVE_STEP_S, … from the start of the task."""

    theta_rad: np.ndarray
    theta_d_rad: np.ndarray
    tau_exo_nm: np.ndarray
    tau_fes_nm: np.ndarray


@dataclass(frozen=True)
class TrialOutcome:
    number: str
    condition: str
    rms_error_deg: float
    mean_sq_tau_exo_nm2: float
    curves: TrialCurves
    # a simulated trial's RMS of the forearm's own angle − θ_d (the encoder sees the exo's link)
    rms_error_forearm_deg: float = math.nan
    # the share of task samples where the exo torque opposes the FES torque delivered (both above
    # OPPOSING_MIN_NM): the simulator's truth, else the controller's own estimate, else NaN
    opposing_share: float = math.nan


@dataclass
class SubjectResults:
    """The complete trials of one subject, and how many were aborted, per condition."""

    subject_id: str
    path: Path
    declared: tuple[Condition, ...] = ()  # the conditions the session's protocol schedules
    trials: list[TrialOutcome] = field(default_factory=list)
    aborted: dict[str, int] = field(default_factory=dict)

    def count(self, condition: str) -> int:
        return sum(1 for t in self.trials if t.condition == condition)

    def mean_sq_tau_exo_nm2(self, condition: str) -> float:
        values = [t.mean_sq_tau_exo_nm2 for t in self.trials if t.condition == condition]
        return float(np.mean(values)) if values else math.nan

    def rms_error_deg(self, condition: str) -> float:
        values = [t.rms_error_deg for t in self.trials if t.condition == condition]
        return float(np.mean(values)) if values else math.nan

    def opposing_share(self, condition: str) -> float:
        """Mean over the condition's complete trials (NaN if any lacks it: no FES known there)."""
        values = [t.opposing_share for t in self.trials if t.condition == condition]
        return float(np.mean(values)) if values and all(math.isfinite(v) for v in values) else math.nan

    def rms_error_forearm_deg(self, condition: str) -> float:
        """The simulator's truth: NaN unless every complete trial of the condition recorded it."""
        values = [t.rms_error_forearm_deg for t in self.trials if t.condition == condition]
        return float(np.mean(values)) if values and all(math.isfinite(v) for v in values) else math.nan


TRIAL_ARRAYS = ("phase", "t", "theta", "theta_d", "tau_exo", "tau_fes_est", "tau_fes_delivered_est")
# the simulator's truth the outcomes use: the forearm's own tracking error, the muscles' real opposition
TRUTH_USED = ("theta_forearm", "tau_biceps", "tau_triceps")
OPPOSING_MIN_NM = 0.05  # below this either torque counts as none


def opposing_share(tau_exo_nm: np.ndarray, tau_fes_nm: np.ndarray) -> float:
    """The share of samples where exo and FES torque push against each other, both above
    OPPOSING_MIN_NM (the exo undoing what the muscles deliver); NaN where FES is not known."""
    if not np.isfinite(tau_fes_nm).all() or tau_fes_nm.size == 0:
        return math.nan
    against = (
        (tau_exo_nm * tau_fes_nm < 0)
        & (np.abs(tau_exo_nm) > OPPOSING_MIN_NM)
        & (np.abs(tau_fes_nm) > OPPOSING_MIN_NM)
    )
    return float(np.mean(against))


def trial_outcome(number: str, condition: str, samples: dict[str, np.ndarray]) -> TrialOutcome:
    """RMS error and mean squared exo torque of one trial over its task phase, from its raw samples."""
    task = samples["phase"] == PHASE_TASK
    if not task.any():
        raise SessionError(
            f"trial {number} has no samples of the task phase",
            hint="the trial is damaged; rerun it (fesexo run resumes the schedule)",
        )
    t, theta, theta_d, tau_exo, tau_fes, delivered = (samples[k][task] for k in TRIAL_ARRAYS[1:])
    rms_deg = math.degrees(float(np.sqrt(np.mean((theta - theta_d) ** 2))))
    grid = np.arange(0.0, t[-1] - t[0] + 1e-9, CURVE_STEP_S)
    rel = t - t[0]
    curves = TrialCurves(*(np.interp(grid, rel, x) for x in (theta, theta_d, tau_exo, tau_fes)))
    return TrialOutcome(
        number, condition, rms_deg, float(np.mean(tau_exo**2)), curves,
        opposing_share=opposing_share(tau_exo, delivered),
    )  # fmt: skip


def read_subject(path: Path) -> SubjectResults:
    """Every complete trial of one session file (SessionError if the file is not a readable session)."""
    try:
        session = Session.open(Path(path))
        results = SubjectResults(
            str(session.subject().get("id", path.stem)), Path(path), session.conditions()
        )
        infos = session.trials()
        samples = session.trial_arrays(TRIAL_ARRAYS) if infos else {}
        truth = session.trial_truth(TRUTH_USED) if infos else {}
        for info in infos:
            if info.status != "complete":
                results.aborted[info.condition] = results.aborted.get(info.condition, 0) + 1
                continue
            outcome = trial_outcome(info.number, info.condition, samples[info.number])
            hidden = truth.get(info.number, {})
            task = samples[info.number]["phase"] == PHASE_TASK
            if "theta_forearm" in hidden:
                error = hidden["theta_forearm"][task] - samples[info.number]["theta_d"][task]
                outcome = replace(
                    outcome, rms_error_forearm_deg=math.degrees(float(np.sqrt(np.mean(error**2))))
                )
            if "tau_biceps" in hidden:
                fes = hidden["tau_biceps"][task] + hidden["tau_triceps"][task]
                outcome = replace(
                    outcome, opposing_share=opposing_share(samples[info.number]["tau_exo"][task], fes)
                )
            results.trials.append(outcome)
        return results
    except (KeyError, ValueError, OSError, ConfigError) as exc:
        raise SessionError(
            f"{path} is damaged: {exc}",
            hint="restore the file from backup, or leave it out of the report",
        ) from exc
