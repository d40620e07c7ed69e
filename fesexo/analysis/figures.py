"""Report figures: position and torques over the task, and the outcomes per condition.

Each figure function draws on the axes it is given (or on a new figure) and returns the figure, so a
notebook can place it; nothing here chooses a matplotlib backend. The style is one a journal takes:
one font and size throughout, conditions grouped by controller (PD, MPC, then any other the protocol
declares) without and with FES, a colour per controller (dark without FES, light with), a line style
per condition so every condition stays visible where lines overlap, each subject's values drawn over
the group bars, and brackets for the paired tests. Saved as vector PDF beside a 300 dpi PNG.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from fesexo.analysis import stats
from fesexo.analysis.metrics import CURVE_STEP_S, SubjectResults
from fesexo.analysis.report import Report
from fesexo.protocol import Condition

# (without FES, with FES) per controller, in the order the protocol declares them: blues, reds, ...
PALETTE = (
    ("#1f4e9c", "#6b9bd8"),
    ("#a3271f", "#e0806f"),
    ("#2e7d32", "#81c784"),
    ("#6a1b9a", "#ba68c8"),
    ("#e65100", "#ffb74d"),
    ("#424242", "#9e9e9e"),
)
LINESTYLES: tuple[Any, ...] = ("-", "--", "-.", ":", (0, (5, 1, 1, 1)), (0, (1, 1)), (0, (8, 2)))
CONTROLLER_GAP = 1.5  # between the bars of two controllers (1 between the bars of one)
STYLE: dict[str, Any] = {  # one font and size for every figure; TrueType fonts in the PDF
    "font.size": 8.0,
    "axes.titlesize": 8.0,
    "axes.labelsize": 8.0,
    "legend.fontsize": 7.0,
    "xtick.labelsize": 7.0,
    "ytick.labelsize": 7.0,
    "font.family": "sans-serif",
    "pdf.fonttype": 42,
}
PNG_DPI = 300


F = TypeVar("F", bound=Callable[..., Figure])


@dataclass(frozen=True)
class Look:
    """How each condition of a design is drawn: label, colour, line style, bar position."""

    label: dict[str, str]
    color: dict[str, str]
    linestyle: dict[str, Any]
    position: dict[str, float]
    groups: tuple[tuple[str, ...], ...]  # the conditions of each controller, in order

    @staticmethod
    def of(design: stats.Design) -> Look:
        by_controller: dict[str, list[Condition]] = {}
        for c in design.conditions:
            by_controller.setdefault(c.controller, []).append(c)
        label, color, linestyle, position = {}, {}, {}, {}
        x, i = 0.0, 0
        for g, members in enumerate(by_controller.values()):
            dark, light = PALETTE[g % len(PALETTE)]
            for c in members:
                label[c.name], color[c.name] = c.label, light if c.fes else dark
                linestyle[c.name], position[c.name] = LINESTYLES[i % len(LINESTYLES)], x
                x, i = x + 1.0, i + 1
            x += CONTROLLER_GAP - 1.0
        groups = tuple(tuple(c.name for c in members) for members in by_controller.values())
        return Look(label, color, linestyle, position, groups)


def _styled(draw: F) -> F:
    """Draw in the report's style (one font and size) whoever calls, the report or a notebook."""

    @functools.wraps(draw)
    def wrapper(*args: Any, **kwargs: Any) -> Figure:
        import matplotlib as mpl

        with mpl.rc_context(STYLE):  # type: ignore[arg-type]
            return draw(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def _stack(subjects: list[SubjectResults], condition: str, name: str) -> np.ndarray:
    """One row per complete trial of the condition, cut to the shortest trial."""
    rows = [getattr(t.curves, name) for s in subjects for t in s.trials if t.condition == condition]
    if not rows:
        return np.zeros((0, 0))
    n = min(len(r) for r in rows)
    return np.vstack([r[:n] for r in rows])


def _axes(
    axes: Sequence[Axes] | Axes | None, count: int, size_in: tuple[float, float], **grid: Any
) -> list[Axes]:
    """The given axes, or ``count`` new ones on a new figure of ``size_in`` (inches)."""
    if axes is None:
        fig = Figure(figsize=size_in, layout="constrained")
        made = fig.subplots(**grid, squeeze=False)
        return list(np.asarray(made).flat)
    found = [axes] if isinstance(axes, Axes) else list(axes)
    if len(found) != count:
        raise ValueError(f"this figure draws on {count} axes, {len(found)} given")
    return found


def _figure(ax: Axes) -> Figure:
    fig = ax.get_figure()
    assert isinstance(fig, Figure)
    return fig


def save_figure(fig: Figure, out: Path, name: str) -> list[Path]:
    """The figure as vector PDF and 300 dpi PNG in ``out``. The PNG keeps the layout its engine made for
    the PDF (one layout pass, not two: 0.1 s a report figure); the figure's engine is restored after."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{name}.pdf", out / f"{name}.png"]
    engine = fig.get_layout_engine()
    try:
        for path in paths:
            fig.savefig(path, dpi=PNG_DPI)
            if engine is not None:
                fig.set_layout_engine("none")  # what it laid out stays where it is
    finally:
        if engine is not None:
            fig.set_layout_engine(engine)
    return paths


def _design(subjects: list[SubjectResults]) -> stats.Design:
    return stats.Design.of(subjects[0].declared if subjects else ())


@_styled
def position_figure(subjects: list[SubjectResults], axes: Sequence[Axes] | None = None) -> Figure:
    """Mean ± 1 SD of the elbow angle over the task, one panel per condition, beside θ_d."""
    design = _design(subjects)
    look = Look.of(design)
    rows = max(1, math.ceil(len(design.names) / 2))
    panels = _axes(axes, len(design.names), (7.0, 2.3 * rows), nrows=rows, ncols=2, sharex=True, sharey=True)
    for ax in panels[len(design.names) :]:  # an odd count leaves one empty panel on a new figure
        ax.set_visible(False)
    panels = panels[: len(design.names)]
    for ax, c in zip(panels, design.names, strict=True):
        theta = np.degrees(_stack(subjects, c, "theta_rad"))
        desired = np.degrees(_stack(subjects, c, "theta_d_rad"))
        ax.set_title(f"{look.label[c]} ({theta.shape[0]} trials)")
        if theta.size:
            t = np.arange(theta.shape[1]) * CURVE_STEP_S
            mean, sd = theta.mean(axis=0), theta.std(axis=0)
            ax.plot(t, desired.mean(axis=0), color="black", lw=0.8, ls="--", label="desired θ_d")
            ax.plot(t, mean, color=look.color[c], lw=1.0, ls=look.linestyle[c], label="mean θ")
            ax.fill_between(t, mean - sd, mean + sd, color=look.color[c], alpha=0.25, lw=0, label="± 1 SD")
        ax.grid(alpha=0.3, lw=0.4)
    for ax in panels[-2:]:
        ax.set_xlabel("time into the task (s)")
    for ax in panels[::2]:
        ax.set_ylabel("elbow angle (deg)")
    if panels:
        _legend(panels[0], loc="best")
    return _figure(panels[0]) if panels else Figure()


@_styled
def torque_figure(subjects: list[SubjectResults], axes: Sequence[Axes] | None = None) -> Figure:
    """Mean exoskeleton and (estimated) FES torque over the task, every condition in its own style."""
    ax_exo, ax_fes = _axes(axes, 2, (7.0, 4.6), nrows=2, ncols=1, sharex=True)
    look = Look.of(_design(subjects))
    for c in look.label:
        for ax, name in ((ax_exo, "tau_exo_nm"), (ax_fes, "tau_fes_nm")):
            x = _stack(subjects, c, name)
            if x.size:
                t = np.arange(x.shape[1]) * CURVE_STEP_S
                ax.plot(
                    t, x.mean(axis=0), color=look.color[c], ls=look.linestyle[c], lw=1.0, label=look.label[c]
                )
    ax_exo.set(ylabel="mean exo torque (N·m)", title="Exoskeleton torque")
    ax_fes.set(
        ylabel="mean FES torque (N·m)", xlabel="time into the task (s)", title="FES torque (estimated)"
    )
    for ax in (ax_exo, ax_fes):
        ax.grid(alpha=0.3, lw=0.4)
        _legend(ax, ncol=4, loc="best")
    return _figure(ax_exo)


def _legend(ax: Axes, **kwargs: Any) -> None:
    """A legend when something was drawn (a session without complete trials draws nothing)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(frameon=False, **kwargs)


def _per_subject(report: Report, measure: str) -> dict[str, list[float]]:
    subjects = report.included or report.subjects
    names = report.design.names
    out: dict[str, list[float]] = {c: [] for c in names}
    for s in subjects:
        ref = s.mean_sq_tau_exo_nm2(report.design.reference)
        for c in names:
            value = s.mean_sq_tau_exo_nm2(c) / ref if measure == "normalized" else s.rms_error_deg(c)
            out[c].append(value)
    return out


def _brackets(ax: Axes, tests: list[stats.PairedTest], top: float, position: dict[str, float]) -> None:
    """A bracket over each paired comparison: its Bonferroni-adjusted p, starred when significant."""
    step = 0.09 * top if top > 0 else 0.1
    level = top + 0.5 * step
    for t in tests:
        x0, x1 = position[t.a], position[t.b]
        ax.plot(
            [x0, x0, x1, x1], [level, level + 0.25 * step, level + 0.25 * step, level], color="black", lw=0.6
        )
        p = "p < 0.001" if t.p_bonferroni < 0.001 else f"p = {t.p_bonferroni:.3f}"
        label = p + (" *" if t.significant else "")
        ax.text((x0 + x1) / 2, level + 0.3 * step, label, ha="center", va="bottom", fontsize=6.5)
        level += step
    ax.set_ylim(top=level + 0.3 * step)


@_styled
def outcomes_figure(report: Report, axes: Sequence[Axes] | None = None) -> Figure:
    """Normalized squared exo torque and RMS error per condition: group mean ± SEM bars, every
    subject's values as points joined per subject within a controller, and brackets for the paired
    t-tests."""
    look = Look.of(report.design)
    width_in = max(7.0, 0.9 * len(look.label) + 3.4)
    ax_sq, ax_rms = _axes(axes, 2, (width_in, 3.2), nrows=1, ncols=2)
    conditions = list(look.label)
    x = [look.position[c] for c in conditions]
    reference = look.label.get(report.design.reference, "reference") if conditions else "reference"
    panels = (
        (
            ax_sq,
            "normalized",
            f"mean τ_exo² / {reference}",
            "Normalized squared exo torque",
            "mean_sq_tau_exo_nm2",
        ),
        (ax_rms, "rms", "RMS error (deg)", "Tracking error", "rms_error_deg"),
    )
    for ax, measure, ylabel, title, test_measure in panels:
        values = _per_subject(report, measure)
        if report.group:
            summary = report.normalized if measure == "normalized" else report.group["rms_error_deg"].summary
            ax.bar(x, [summary[c].mean for c in conditions], yerr=[summary[c].sem for c in conditions],
                   color=[look.color[c] for c in conditions], width=0.8, capsize=3, error_kw={"lw": 0.8},
                   alpha=0.85, zorder=1)  # fmt: skip
        n = len(next(iter(values.values()), []))
        for i in range(n):  # each subject's values over the bars, joined within a controller
            for group in look.groups:
                ax.plot([look.position[c] for c in group], [values[c][i] for c in group], color="0.25",
                        lw=0.5, marker="o", ms=2.5, mfc="white", mew=0.6, zorder=3)  # fmt: skip
        top = max((v for vs in values.values() for v in vs if np.isfinite(v)), default=1.0)
        if report.group:
            _brackets(ax, report.group[test_measure].tests, top, look.position)
        note = f"mean ± SEM, n = {len(report.included)}" if report.group else "per subject"
        ax.set(ylabel=ylabel, title=f"{title} ({note})")
        crowded = len(conditions) > 4  # long labels side by side would overlap: slant them
        ax.set_xticks(x, [look.label[c] for c in conditions], rotation=25 if crowded else 0,
                      ha="right" if crowded else "center", rotation_mode="anchor")  # fmt: skip
        ax.grid(axis="y", alpha=0.3, lw=0.4)
        ax.set_axisbelow(True)
    return _figure(ax_sq)


def report_figures(report: Report, out: Path) -> list[Path]:
    """Every report figure, as PDF and 300 dpi PNG, into the folder out (created if needed)."""
    subjects = report.included or report.subjects
    figures = {
        "position": position_figure(subjects),
        "torque": torque_figure(subjects),
        "outcomes": outcomes_figure(report),
    }
    return [path for name, fig in figures.items() for path in save_figure(fig, out, name)]
