"""A sweep's outcome: one row per point, subject and condition (squared exo torque, RMS error), the
Pareto front of squared exo torque against RMS error per condition, and its figure.

The rows come from the points' session files (each subject's complete trials, averaged per condition),
so the summary always says what is on disk.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from fesexo.session.store import Session, subjects_in

SUMMARY_COLUMNS = ("point", "subject", "condition", "trials", "mean_sq_tau_exo_nm2", "rms_error_deg")


def sweep_rows(points: Sequence[tuple[str, dict[str, Any], Path]]) -> Any:
    """A pandas DataFrame: per (point, subject, condition) the mean of its complete trials' squared exo
    torque (N²·m²) and RMS error (°), with each changed key as a column of its own. ``points``:
    (name, changes, sessions folder)."""
    import pandas as pd

    rows: list[dict[str, Any]] = []
    for name, changes, sessions in points:
        for subject in subjects_in(sessions):
            frame = Session.open(sessions / f"{subject}.h5", subject).trials_frame()
            if frame.empty:
                continue
            done = frame[frame["status"] == "complete"]
            for condition, trials in done.groupby("condition", sort=False):
                rows.append(
                    {
                        "point": name,
                        **changes,
                        "subject": subject,
                        "condition": condition,
                        "trials": len(trials),
                        "mean_sq_tau_exo_nm2": float(trials["mean_sq_tau_exo_nm2"].mean()),
                        "rms_error_deg": float(trials["rms_error_deg"].mean()),
                    }
                )
    keys = [k for _, changes, _ in points for k in changes]
    columns = ["point", *dict.fromkeys(keys), *SUMMARY_COLUMNS[1:]]
    return pd.DataFrame(rows, columns=columns)


def pareto(points: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """The (RMS error, τ²) points no other point beats on both, by increasing RMS error."""
    front: list[tuple[float, float]] = []
    for rms, sq in sorted(points):
        if not front or sq < front[-1][1]:
            front.append((rms, sq))
    return front


def at_rms(front: Sequence[tuple[float, float]], rms: float) -> float:
    """τ² on a front at this RMS error (linear between its points; NaN outside them)."""
    xs, ys = zip(*front, strict=True)
    return float(np.interp(rms, xs, ys)) if xs[0] <= rms <= xs[-1] else float("nan")


def point_means(rows: Any) -> Any:
    """Per condition and point, the cohort's mean squared exo torque and RMS error (and how many
    subjects): the points of the Pareto figure."""
    grouped = rows.groupby(["condition", "point"], sort=False)
    means = grouped[["mean_sq_tau_exo_nm2", "rms_error_deg"]].mean()
    means["subjects"] = grouped["subject"].nunique()
    return means.reset_index()


def matched_rms(rows: Any, steps: int = 5) -> Any:
    """The conditions compared at matched accuracy, two at a time: for each pair whose fronts share a
    range of RMS error, ``steps`` RMS errors across it and each front's squared exo torque there
    (linear between its points). A pandas DataFrame (condition, other, rms_error_deg,
    mean_sq_tau_exo_nm2, other_mean_sq_tau_exo_nm2); empty where no two fronts overlap."""
    import pandas as pd

    means = point_means(rows)
    fronts = {
        str(condition): pareto(list(zip(mine["rms_error_deg"], mine["mean_sq_tau_exo_nm2"], strict=True)))
        for condition, mine in means.groupby("condition", sort=False)
    }
    out: list[dict[str, Any]] = []
    names = list(fronts)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            lo = max(fronts[a][0][0], fronts[b][0][0])
            hi = min(fronts[a][-1][0], fronts[b][-1][0])
            if lo > hi:
                continue
            for rms in np.linspace(lo, hi, steps) if hi > lo else [lo]:
                out.append({"condition": a, "other": b, "rms_error_deg": float(rms),
                            "mean_sq_tau_exo_nm2": at_rms(fronts[a], float(rms)),
                            "other_mean_sq_tau_exo_nm2": at_rms(fronts[b], float(rms))})  # fmt: skip
    columns = ["condition", "other", "rms_error_deg", "mean_sq_tau_exo_nm2", "other_mean_sq_tau_exo_nm2"]
    return pd.DataFrame(out, columns=columns)


def pareto_figure(rows: Any, title: str = "Sweep: each point's mean over the subjects") -> Figure:
    """Squared exo torque against RMS error, a colour per condition: every point, its front joined."""
    means = point_means(rows)
    fig = Figure(figsize=(6.4, 4.4))
    ax = fig.subplots()
    for condition, mine in means.groupby("condition", sort=False):
        xy = list(zip(mine["rms_error_deg"], mine["mean_sq_tau_exo_nm2"], strict=True))
        (line,) = ax.plot(*zip(*pareto(xy), strict=True), "-", label=f"{condition} (front)")
        ax.plot(*zip(*xy, strict=True), "o", color=line.get_color(), alpha=0.6)
        for (x, y), name in zip(xy, mine["point"], strict=True):
            ax.annotate(name, (x, y), fontsize=6, alpha=0.7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlabel("RMS tracking error (°)")
    ax.set_ylabel("mean squared exo torque (N²·m²)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
