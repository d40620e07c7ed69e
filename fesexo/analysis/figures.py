"""Report figures (PNG and PDF): position and torques over the task, bar charts of the outcomes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from fesexo.analysis import stats
from fesexo.analysis.metrics import CURVE_STEP_S, SubjectResults
from fesexo.analysis.report import Report

LABELS = {"pd": "PD", "pd-fes": "PD + FES", "mpc": "MPC", "mpc-fes": "MPC + FES"}
COLORS = {"pd": "tab:blue", "pd-fes": "tab:cyan", "mpc": "tab:red", "mpc-fes": "tab:orange"}


def _stack(subjects: list[SubjectResults], condition: str, name: str) -> np.ndarray:
    """One row per complete trial of the condition, cut to the shortest trial."""
    rows = [getattr(t.curves, name) for s in subjects for t in s.trials if t.condition == condition]
    if not rows:
        return np.zeros((0, 0))
    n = min(len(r) for r in rows)
    return np.vstack([r[:n] for r in rows])


def _save(fig: Figure, out: Path, name: str) -> list[Path]:
    paths = [out / f"{name}.png", out / f"{name}.pdf"]
    fig.tight_layout()
    for p in paths:
        fig.savefig(p, dpi=120)
    plt.close(fig)
    return paths


def position_figure(subjects: list[SubjectResults], out: Path) -> list[Path]:
    fig, axes = plt.subplots(2, 2, figsize=(10, 6.5), sharex=True, sharey=True)
    for ax, c in zip(axes.flat, stats.FACTORS, strict=True):
        theta = np.degrees(_stack(subjects, c, "theta_rad"))
        desired = np.degrees(_stack(subjects, c, "theta_d_rad"))
        ax.set_title(f"{LABELS[c]} ({theta.shape[0]} trials)", fontsize=10)
        if theta.size:
            t = np.arange(theta.shape[1]) * CURVE_STEP_S
            mean, sd = theta.mean(axis=0), theta.std(axis=0)
            ax.plot(t, desired.mean(axis=0), "k--", lw=1, label="desired θ_d")
            ax.plot(t, mean, color=COLORS[c], lw=1.2, label="mean θ")
            ax.fill_between(t, mean - sd, mean + sd, color=COLORS[c], alpha=0.3, label="± 1 SD")
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("time into the task (s)")
    for ax in axes[:, 0]:
        ax.set_ylabel("elbow angle (deg)")
    _legend(axes[0, 0], fontsize=8, loc="best")
    return _save(fig, out, "position")


def _legend(ax: Any, **kwargs: Any) -> None:
    """A legend when something was drawn (a session without complete trials draws nothing)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kwargs)


def torque_figure(subjects: list[SubjectResults], out: Path) -> list[Path]:
    fig, (ax_exo, ax_fes) = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    for c in stats.FACTORS:
        for ax, name in ((ax_exo, "tau_exo_nm"), (ax_fes, "tau_fes_nm")):
            x = _stack(subjects, c, name)
            if x.size:
                ax.plot(
                    np.arange(x.shape[1]) * CURVE_STEP_S, x.mean(axis=0), color=COLORS[c], label=LABELS[c]
                )
    ax_exo.set(ylabel="mean exo torque (N·m)", title="Exoskeleton torque")
    ax_fes.set(
        ylabel="mean FES torque (N·m)", xlabel="time into the task (s)", title="FES torque (estimated)"
    )
    for ax in (ax_exo, ax_fes):
        ax.grid(alpha=0.3)
        _legend(ax, fontsize=8, ncol=4)
    return _save(fig, out, "torque")


def bar_figure(report: Report, out: Path) -> list[Path]:
    """Normalized squared torque and RMS error per condition: group mean ± SEM, or per subject."""
    fig, (ax_sq, ax_rms) = plt.subplots(1, 2, figsize=(10, 4))
    conditions = list(stats.FACTORS)
    x = np.arange(len(conditions))
    colors = [COLORS[c] for c in conditions]
    if report.group:
        sq = [report.normalized[c] for c in conditions]
        rms = [report.group["rms_error_deg"].summary[c] for c in conditions]
        ax_sq.bar(x, [s.mean for s in sq], yerr=[s.sem for s in sq], color=colors, capsize=4)
        ax_rms.bar(x, [s.mean for s in rms], yerr=[s.sem for s in rms], color=colors, capsize=4)
        note = f"mean ± SEM, n = {len(report.included)}"
    else:
        width = 0.8 / max(1, len(report.subjects))
        for i, s in enumerate(report.subjects):
            ref = s.mean_sq_tau_exo_nm2("pd")
            offset = (i - (len(report.subjects) - 1) / 2) * width
            ax_sq.bar(
                x + offset, [s.mean_sq_tau_exo_nm2(c) / ref for c in conditions], width, label=s.subject_id
            )
            ax_rms.bar(x + offset, [s.rms_error_deg(c) for c in conditions], width, label=s.subject_id)
        ax_sq.legend(fontsize=8)
        note = "per subject (too few subjects for group statistics)"
    ax_sq.set(ylabel="mean τ_exo² / PD", title=f"Normalized squared exo torque ({note})")
    ax_rms.set(ylabel="RMS error (deg)", title=f"Tracking error ({note})")
    for ax in (ax_sq, ax_rms):
        ax.set_xticks(x, [LABELS[c] for c in conditions])
        ax.title.set_fontsize(9)
        ax.grid(axis="y", alpha=0.3)
    return _save(fig, out, "outcomes")


def report_figures(report: Report, out: Path) -> list[Path]:
    """Every report figure, as PNG and PDF, into the folder out (created if needed)."""
    out.mkdir(parents=True, exist_ok=True)
    subjects = report.included or report.subjects
    return [*position_figure(subjects, out), *torque_figure(subjects, out), *bar_figure(report, out)]
