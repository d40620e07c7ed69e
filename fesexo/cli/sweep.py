"""`fesexo sweep`: protocol changes (a grid or a list of points) × a virtual cohort, on local worker
processes or a Dask cluster; then the summary table and the Pareto figure (fesexo.workflow.sweep)."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from fesexo.analysis.sweep import matched_rms, pareto, pareto_figure, point_means, sweep_rows
from fesexo.cli.cohort import SchedulerOption, run_with_progress
from fesexo.cli.ui import console, err_console, guarded
from fesexo.errors import ConfigError, SessionError
from fesexo.protocol import load_protocol
from fesexo.session.store import sessions_folder, writable_folder
from fesexo.workflow.cohort import executor_for, units_done, units_total, virtual_subject_ids
from fesexo.workflow.sweep import grid_points, listed_point, plan_sweep, sweep_tasks, write_sweep


def run_sweep(
    grid: list[str],
    point: list[str],
    subjects: int,
    sessions: Path,
    jobs: int,
    protocol_file: Path | None,
    scheduler: str | None,
) -> int:
    if grid and point:
        raise ConfigError("give --grid or --point, not both", hint="a grid's points are its combinations")
    base = load_protocol(protocol_file)
    changes = grid_points(grid) if grid else [listed_point(p) for p in point]
    points = plan_sweep(base, changes)  # every point validated before anything is written
    root = sessions_folder(sessions, create=True).resolve()
    writable_folder(root, "the sweep's folder", "--sessions")
    write_sweep(root, base, points)
    ids = virtual_subject_ids(subjects)
    tasks = sweep_tasks(root, points, ids)
    per_task = units_total(base)
    todo = [t for t in tasks if units_done(t.path, t.subject) < per_task]  # a rerun does what is missing
    shared = sum(1 for t in tasks if t.calibration_from)
    console.print(
        f"sweep: {len(points)} points × {subjects} virtual subjects in {root}; "
        f"{len(tasks) - len(todo)} of {len(tasks)} already done; "
        + (f"on the Dask cluster at {scheduler}" if scheduler else f"{jobs} at a time")
        + (
            f"; {shared} calibrations shared between points that differ in trial settings only"
            if shared
            else ""
        )
    )
    started = time.monotonic()
    executor = executor_for(scheduler, jobs)
    results: dict[str, str] = {}
    # the points that calibrate their subjects first, then those that start from their calibrations
    for phase in ([t for t in todo if not t.calibration_from], [t for t in todo if t.calibration_from]):
        if phase:
            results.update(run_with_progress(executor, phase, per_task))
    errors = {label: why for label, why in results.items() if why}
    console.print(f"sweep finished in {time.monotonic() - started:.0f} s")
    for label, why in errors.items():
        err_console.print(f"[bold red]error:[/] {label}: {why}", highlight=False, soft_wrap=True)
    rows = sweep_rows([(p.name, p.changes, p.sessions(root)) for p in points])
    if rows.empty:
        raise SessionError("no subject of any point finished a trial", hint="see the errors above")
    rows.to_csv(root / "summary.csv", index=False)
    keys = ", ".join(dict.fromkeys(k for p in points for k in p.changes))
    figure = pareto_figure(rows, f"Sweep over {keys}")
    figure.savefig(root / "pareto.png", dpi=150)
    console.print(_means_table(point_means(rows)))
    matched = matched_rms(rows)
    matched.to_csv(root / "matched.csv", index=False)
    if matched.empty:
        console.print(
            "matched accuracy: no two conditions' fronts share a range of RMS error (see pareto.png)"
        )
    else:
        console.print(_matched_table(matched))
    console.print(f"summary: {root / 'summary.csv'}, {root / 'matched.csv'}   figure: {root / 'pareto.png'}")
    return 2 if errors else 0


def _means_table(means: Any) -> Table:
    table = Table(title="Per condition and point: mean over the subjects (* on the Pareto front)")
    for column in ("condition", "point", "subjects", "τ_exo² (N²·m²)", "RMS error (°)"):
        table.add_column(column, justify="left" if column in ("condition", "point") else "right")
    for condition, mine in means.groupby("condition", sort=False):
        xy = list(zip(mine["rms_error_deg"], mine["mean_sq_tau_exo_nm2"], strict=True))
        front = set(pareto(xy))
        for row, (rms, sq) in zip(mine.itertuples(), xy, strict=True):
            star = " *" if (rms, sq) in front else ""
            table.add_row(str(condition), f"{row.point}{star}", str(row.subjects), f"{sq:.3f}", f"{rms:.3f}")
    return table


def _matched_table(matched: Any) -> Table:
    table = Table(title="At matched accuracy: two conditions' fronts read at the same RMS error")
    for column in ("condition", "other", "RMS error (°)", "τ_exo² (N²·m²)", "other's τ_exo² (N²·m²)"):
        table.add_column(column, justify="left" if column in ("condition", "other") else "right")
    for r in matched.to_dict("records"):
        numbers = (r["rms_error_deg"], r["mean_sq_tau_exo_nm2"], r["other_mean_sq_tau_exo_nm2"])
        table.add_row(r["condition"], r["other"], *(f"{x:.3f}" for x in numbers))
    return table


def sweep(
    grid: Annotated[
        list[str] | None,
        typer.Option(
            "--grid",
            help="KEY=V1,V2,…: a protocol key (dotted, in the file's units, e.g. control.mpc.r_du_fes) "
            "and its values; repeat for more keys: every combination is a point.",
        ),
    ] = None,
    point: Annotated[
        list[str] | None,
        typer.Option("--point", help="'KEY=V KEY=V …': one point of a list (repeat for each point)."),
    ] = None,
    subjects: Annotated[
        int, typer.Option("--subjects", min=1, max=999, help="Virtual subjects per point (V01 …).")
    ] = 4,
    sessions: Annotated[
        Path, typer.Option("--sessions", help="The sweep's folder: points, sessions, summary, figure.")
    ] = Path("sweep"),
    jobs: Annotated[
        int | None, typer.Option("--jobs", min=1, help="Local worker processes (default: the cores).")
    ] = None,
    protocol_file: Annotated[Path | None, typer.Option("--protocol", help="Base protocol TOML file.")] = None,
    scheduler: SchedulerOption = None,
) -> None:
    """Sweep protocol changes over a virtual cohort (local or on a Dask cluster): summary, Pareto figure.

    Each point (a combination of --grid values, or a --point) is a derived protocol in its own folder;
    each of its virtual subjects is one task (calibration and the schedule). The summary (summary.csv)
    has a row per point, subject and condition; pareto.png plots squared exo torque against RMS error
    per condition. A rerun does only what is missing."""
    code = guarded(run_sweep)(
        grid or [], point or [], subjects, sessions, jobs or os.cpu_count() or 1, protocol_file, scheduler
    )
    if code:
        raise typer.Exit(code)
