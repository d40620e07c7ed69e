"""The study report: per-subject figures, group statistics, as one plain-data document.

Files that cannot be read are skipped with their message and the rest are reported. The conditions
and the design come from the protocol the sessions recorded (the first file's; a session whose
protocol declares other conditions is skipped, saying so). A subject enters the group statistics
only with at least one complete trial of every condition; group statistics need at least
MIN_SUBJECTS such subjects, and the report says why when they are missing.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fesexo.analysis import stats
from fesexo.analysis.metrics import OPPOSING_MIN_NM, SubjectResults, read_subject
from fesexo.errors import SessionError

MEASURES = {"mean_sq_tau_exo_nm2": "N^2*m^2", "rms_error_deg": "deg"}


@dataclass(frozen=True)
class MeasureStats:
    summary: dict[str, stats.Summary]
    anova: list[stats.AnovaRow]
    tests: list[stats.PairedTest]


@dataclass
class Report:
    subjects: list[SubjectResults]
    design: stats.Design = field(default_factory=lambda: stats.Design.of(()))
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (file, why)
    excluded: dict[str, str] = field(default_factory=dict)  # subject -> why not in the group statistics
    group: dict[str, MeasureStats] = field(default_factory=dict)
    normalized: dict[str, stats.Summary] = field(default_factory=dict)  # squared torque / reference
    group_missing: str = ""

    @property
    def included(self) -> list[SubjectResults]:
        return [s for s in self.subjects if s.subject_id not in self.excluded]

    def values(self, measure: str, subjects: Iterable[SubjectResults] | None = None) -> stats.Values:
        chosen = self.included if subjects is None else subjects
        return {s.subject_id: {c: _measure(s, measure, c) for c in self.design.names} for s in chosen}


def _measure(s: SubjectResults, measure: str, condition: str) -> float:
    return (
        s.mean_sq_tau_exo_nm2(condition) if measure == "mean_sq_tau_exo_nm2" else s.rms_error_deg(condition)
    )


class SubjectReader:
    """``read_subject`` that keeps what it read: a file is read again only once it has changed (another
    inode, size or modification time). A study reads each subject's session as the subject finishes,
    while the others run, and its report then reads only what is new. Safe to share between threads."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._kept: dict[Path, tuple[tuple[int, int, int], SubjectResults]] = {}

    def __call__(self, path: Path) -> SubjectResults:
        file = Path(path).resolve()
        before = _identity(file)
        with self._lock:
            kept = self._kept.get(file)
        if kept is not None and kept[0] == before:
            return kept[1]
        subject = read_subject(Path(path))
        if before is not None and _identity(file) == before:  # not replaced while it was read
            with self._lock:
                self._kept[file] = (before, subject)
        return subject


def _identity(path: Path) -> tuple[int, int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None  # read_subject says what is wrong
    return st.st_ino, st.st_size, st.st_mtime_ns


def build_report(paths: Iterable[Path], read: Callable[[Path], SubjectResults] = read_subject) -> Report:
    """The report of these session files, each read with ``read``."""
    report = Report(subjects=[])
    seen: dict[str, Path] = {}
    for path in paths:
        try:
            subject = read(Path(path))
        except SessionError as exc:
            report.skipped.append((str(path), exc.message))
            continue
        if subject.subject_id in seen:
            report.skipped.append(
                (
                    str(path),
                    f"subject {subject.subject_id} is already reported from {seen[subject.subject_id]}",
                )
            )
            continue
        if not report.subjects:
            report.design = stats.Design.of(subject.declared)
        elif subject.declared != report.design.conditions:
            theirs = ", ".join(c.name for c in subject.declared)
            why = f"its protocol schedules other conditions ({theirs}) than {report.subjects[0].subject_id}'s"
            report.skipped.append((str(path), f"{why} ({', '.join(report.design.names)})"))
            continue
        seen[subject.subject_id] = Path(path)
        report.subjects.append(subject)
        missing = [c for c in report.design.names if subject.count(c) == 0]
        if missing:
            report.excluded[subject.subject_id] = f"no complete trial of {', '.join(missing)}"
    n = len(report.included)
    if n < stats.MIN_SUBJECTS:
        report.group_missing = (
            f"group statistics need at least {stats.MIN_SUBJECTS} subjects with every condition; "
            f"{n} {'has' if n == 1 else 'have'} them"
        )
        return report
    design = report.design
    for measure in MEASURES:
        values = report.values(measure)
        report.group[measure] = MeasureStats(
            stats.per_condition(values, design),
            stats.rm_anova(values, design),
            stats.paired_tests(values, design),
        )
    squared = report.values("mean_sq_tau_exo_nm2")
    report.normalized = stats.per_condition(stats.normalized(squared, design.reference), design)
    return report


def _number(x: float) -> float | None:
    return x if math.isfinite(x) else None


def to_json(report: Report) -> dict[str, Any]:
    """The report as one JSON-ready document (NaN becomes null)."""

    def clean(d: dict[str, Any]) -> dict[str, Any]:
        return {k: _number(v) if isinstance(v, float) else v for k, v in d.items()}

    subjects = []
    design = report.design
    for s in report.subjects:
        sq_ref = s.mean_sq_tau_exo_nm2(design.reference)
        subjects.append(
            {
                "subject": s.subject_id,
                "file": str(s.path),
                "in_group_statistics": s.subject_id not in report.excluded,
                "excluded_because": report.excluded.get(s.subject_id),
                "conditions": {
                    c: clean(
                        {
                            "complete_trials": s.count(c),
                            "aborted_trials": s.aborted.get(c, 0),
                            "mean_sq_tau_exo_nm2": s.mean_sq_tau_exo_nm2(c),
                            "normalized_sq_tau_exo": s.mean_sq_tau_exo_nm2(c) / sq_ref
                            if sq_ref > 0
                            else math.nan,
                            "rms_error_deg": s.rms_error_deg(c),
                            # simulated sessions: the forearm's own tracking (the simulator's truth)
                            "rms_error_forearm_deg": s.rms_error_forearm_deg(c),
                            # exo against the FES delivered (truth if simulated, else the estimate)
                            "opposing_share": s.opposing_share(c),
                        }
                    )
                    for c in design.names
                },
            }
        )
    group: dict[str, Any] = {}
    for measure, m in report.group.items():
        group[measure] = {
            "unit": MEASURES[measure],
            "per_condition": {c: clean(stats.as_dict(v)) for c, v in m.summary.items()},
            "anova": [clean(stats.as_dict(r)) for r in m.anova],
            "paired_t_tests": [clean(stats.as_dict(t)) for t in m.tests],
        }
    forearm = {c: [s.rms_error_forearm_deg(c) for s in report.included] for c in design.names}
    if report.group and all(v and all(math.isfinite(x) for x in v) for v in forearm.values()):
        group["rms_error_forearm_deg"] = {  # descriptive: the simulator's truth, not a measurement
            "unit": "deg (forearm, simulator's truth)",
            "per_condition": {c: clean(stats.as_dict(stats.summarize(v))) for c, v in forearm.items()},
        }
    opposing = {c: [s.opposing_share(c) for s in report.included] for c in design.names}
    known = {c: v for c, v in opposing.items() if v and all(math.isfinite(x) for x in v)}
    if report.group and known:
        group["opposing_share"] = {  # descriptive: where the FES torque delivered is known
            "unit": f"1 (share of task samples, both torques above {OPPOSING_MIN_NM} N·m)",
            "per_condition": {c: clean(stats.as_dict(stats.summarize(v))) for c, v in known.items()},
        }
    if report.normalized:
        group["normalized_sq_tau_exo"] = {
            "unit": f"1 (relative to {design.reference})",
            "per_condition": {c: clean(stats.as_dict(v)) for c, v in report.normalized.items()},
        }
    return {
        "conditions": [
            {
                "name": c.name,
                "controller": c.controller,
                "fes": c.fes,
                "label": c.label,
                "compare_with": c.compare_with,
            }
            for c in design.conditions
        ],
        "anova_factors": {c: {"controller": f[0], "fes": f[1]} for c, f in design.factors.items()},
        "subjects": subjects,
        "group": group or None,
        "group_missing": report.group_missing or None,
        "n_subjects_in_group": len(report.included),
        "skipped_files": [{"file": f, "error": e} for f, e in report.skipped],
        "alpha": stats.ALPHA,
        "bonferroni_comparisons": len(design.comparisons),
    }
