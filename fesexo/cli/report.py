"""`fesexo report`: per-subject outcomes, group statistics and figures from session files."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from itertools import combinations
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from fesexo.analysis import stats
from fesexo.analysis.figures import report_figures
from fesexo.analysis.metrics import SubjectResults, read_subject
from fesexo.analysis.report import Report, build_report, to_json
from fesexo.cli.report_folder import FIGURES_MANIFEST, report_folder, sources_of
from fesexo.cli.ui import console, err_console, guarded
from fesexo.errors import SessionError
from fesexo.session.store import sessions_folder

TITLES = {
    "mean_sq_tau_exo_nm2": "Mean squared exo torque (N²·m²)",
    "rms_error_deg": "RMS position error (deg)",
}


def _f(x: float, digits: int = 3) -> str:
    return f"{x:.{digits}f}" if math.isfinite(x) else "—"


def _p(p: float, significant: bool) -> str:
    return f"{p:.4f}{' *' if significant else ''}" if math.isfinite(p) else "—"


def _subject_table(report: Report) -> Table:
    design = report.design
    table = Table(title="Per subject: mean over complete trials (normalized squared torque in brackets)")
    table.add_column("subject")
    for c in design.names:
        table.add_column(c, justify="right")
    table.add_column("trials", justify="right")
    for s in report.subjects:
        ref = s.mean_sq_tau_exo_nm2(design.reference)
        cells = []
        for c in design.names:
            sq = s.mean_sq_tau_exo_nm2(c)
            norm = sq / ref if ref > 0 else math.nan
            cells.append(
                f"{_f(sq)} N²m² [{_f(norm, 2)}]\n{_f(s.rms_error_deg(c), 2)}°" if s.count(c) else "—"
            )
        aborted = sum(s.aborted.values())
        name = s.subject_id + (" (not in group)" if s.subject_id in report.excluded else "")
        table.add_row(name, *cells, f"{len(s.trials)}" + (f" +{aborted} aborted" if aborted else ""))
    return table


def _mean_sem(summary: stats.Summary) -> str:
    return f"{_f(summary.mean)} ± {_f(summary.sem)}"


def _group_table(report: Report, measure: str) -> Table:
    """Per controller of the design's grid: without FES, with FES, the difference and its p; then
    the controllers compared at each FES setting, and every other test (a condition against the one
    it declares to be compared with)."""
    m, design = report.group[measure], report.design
    summary, tests = m.summary, {(t.a, t.b): t for t in m.tests}
    table = Table(title=f"{TITLES[measure]} — mean ± SEM, n = {len(report.included)}")
    for col in ("condition", "without FES", "with FES", "difference", "p (Bonferroni)"):
        table.add_column(col, justify="left" if col == "condition" else "right")
    grid: dict[str, dict[str, str]] = {}
    for name, (controller, fes) in design.factors.items():
        grid.setdefault(controller, {})[fes] = name
    shown = set()
    for cells in grid.values():
        off, on = cells["off"], cells["on"]
        t = tests[(off, on)]
        shown.add((off, on))
        row = [design.label(off).removesuffix(" off"), _mean_sem(summary[off]), _mean_sem(summary[on])]
        table.add_row(*row, f"{t.mean_difference:+.3f}", _p(t.p_bonferroni, t.significant))
    controllers = list(grid.values())
    for a, b in combinations(controllers, 2):
        pair_on, pair_off = tests[(a["on"], b["on"])], tests[(a["off"], b["off"])]
        shown |= {(a["on"], b["on"]), (a["off"], b["off"])}
        table.add_row(
            f"{design.label(b['off'])} − {design.label(a['off'])}",
            f"{pair_off.mean_difference:+.3f} (p {_p(pair_off.p_bonferroni, pair_off.significant)})",
            f"{pair_on.mean_difference:+.3f} (p {_p(pair_on.p_bonferroni, pair_on.significant)})",
            "",
            "",
        )
    for t in m.tests:  # the rest: conditions outside the grid against what they are compared with
        if (t.a, t.b) in shown:
            continue
        with_fes = next(c.fes for c in design.conditions if c.name == t.b)
        value = f"{_mean_sem(summary[t.b])} (vs {t.a})"
        row = [design.label(t.b), "" if with_fes else value, value if with_fes else ""]
        table.add_row(*row, f"{t.mean_difference:+.3f}", _p(t.p_bonferroni, t.significant))
    tested = {name for pair in tests for name in pair}
    for c in design.conditions:  # conditions in no test: their values only
        if c.name not in tested:
            value = _mean_sem(summary[c.name])
            table.add_row(design.label(c.name), "" if c.fes else value, value if c.fes else "", "", "")
    if measure == "mean_sq_tau_exo_nm2":
        n = report.normalized
        by_fes = {
            fes: " · ".join(f"{c.label} {_f(n[c.name].mean, 2)}" for c in design.conditions if c.fes == fes)
            for fes in (False, True)
        }
        table.add_row(f"normalized to {design.label(design.reference)}", by_fes[False], by_fes[True], "", "")
    return table


def _anova_table(report: Report) -> Table:
    controllers = len({controller for controller, _fes in report.design.factors.values()})
    table = Table(title=f"{controllers}×2 repeated-measures ANOVA (controller × FES)")
    for col in ("measure", "effect", "F", "df", "p", "partial η²"):
        table.add_column(col, justify="left" if col in ("measure", "effect") else "right")
    for measure, m in report.group.items():
        for r in m.anova:
            row = [
                TITLES[measure].split(" (")[0],
                r.effect,
                _f(r.f_value, 2),
                f"{r.df_num:.0f}, {r.df_den:.0f}",
            ]
            table.add_row(*row, _p(r.p, r.p < stats.ALPHA), _f(r.partial_eta_sq, 2))
    return table


def print_report(report: Report) -> None:
    """The report as rich tables on the terminal."""
    console.print(_subject_table(report))
    if report.group_missing:
        console.print(f"[yellow]no group statistics[/]: {report.group_missing}")
    else:
        for measure in report.group:
            console.print(_group_table(report, measure))
        if report.design.factors:
            console.print(_anova_table(report))
        else:
            console.print("no ANOVA: the conditions do not form a controller × FES grid of two controllers")
        m = len(report.design.comparisons)
        console.print(
            f"p (Bonferroni) is the paired t-test's p multiplied by {m} (at most 1); * significant: "
            f"adjusted p < {stats.ALPHA:g}, i.e. raw p < {stats.ALPHA / m:.4f} (α = {stats.ALPHA:g} over {m} "
            f"paired t-tests). ANOVA p-values are unadjusted, * at p < {stats.ALPHA:g}."
        )
    for s, why in report.excluded.items():
        console.print(f"[yellow]{s} left out of the group statistics[/]: {why}")
    aborted = sum(sum(s.aborted.values()) for s in report.subjects)
    if aborted:
        console.print(f"{aborted} aborted trial(s) excluded")


def session_files(files: list[Path] | None, sessions: Path) -> list[Path]:
    if files:
        return list(files)
    found = sorted(sessions_folder(sessions, create=False).glob("*.h5"))
    if not found:
        raise SessionError(
            f"no session files in {sessions}",
            hint="give session files, or --sessions DIR; run fesexo study or fesexo run first",
        )
    return found


def produce_report(
    paths: list[Path], out: Path, as_json: bool, read: Callable[[Path], SubjectResults] = read_subject
) -> int:
    """Read (with ``read``), print (or emit JSON) and draw the report into ``out`` (see ``report_folder``);
    the exit code (2 when a file was skipped)."""
    report = build_report(paths, read)
    if not report.subjects:  # one line naming what was wrong with each file
        reasons = "; ".join(f"{path}: {why}" for path, why in report.skipped)
        raise SessionError(
            f"no readable session file to report ({reasons})",
            hint="name session files that `fesexo calibrate` and `fesexo run` wrote",
        )
    for path, why in report.skipped:
        err_console.print(f"[bold red]error:[/] skipped {path}: {why}", highlight=False, soft_wrap=True)
    figures = report_figures(report, out)
    manifest = {"sessions_folders": sources_of(paths), "sessions": sorted(str(p.resolve()) for p in paths)}
    (out / FIGURES_MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    if as_json:
        typer.echo(json.dumps(to_json(report), indent=2, allow_nan=False))
        err_console.print(f"figures: {len(figures)} files in {out}", highlight=False)
    else:
        print_report(report)
        console.print(f"figures: {', '.join(p.name for p in figures)} in {out}", highlight=False)
    return 2 if report.skipped else 0


def report(
    files: Annotated[
        list[Path] | None, typer.Argument(help="Session files (default: every .h5 in --sessions).")
    ] = None,
    sessions: Annotated[Path, typer.Option("--sessions", help="Folder of session files.")] = Path("sessions"),
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="Folder for the figures (PNG and PDF; default: report/ beside the sessions)."
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the numbers as one JSON document.")] = False,
) -> None:
    """Summarize sessions: squared exo torque and RMS error per condition, statistics, figures."""
    paths = guarded(session_files)(files, sessions)
    folder = guarded(report_folder)(paths, out)
    code = guarded(produce_report)(paths, folder, as_json)
    if code:
        raise typer.Exit(code)
