"""`fesexo session show`: what a session file holds, as tables or as one JSON document."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.table import Table

from fesexo.calibration.gravity import GravityModel
from fesexo.calibration.recruitment import RecruitmentCurve
from fesexo.calibration.torque_map import TorqueMap
from fesexo.cli.ui import console, guarded
from fesexo.errors import SessionError
from fesexo.hardware.sim.subject import MuscleTruth, PassiveJointTruth
from fesexo.session.journal import read_journal
from fesexo.session.store import Session, session_path

app = typer.Typer(help="Inspect session files.", no_args_is_help=True)
GRID_POINTS = 25
MAP_RANGE_DEG = (-65.0, 20.0)


def _curve_grid(c: RecruitmentCurve) -> np.ndarray:
    return np.linspace(c.pw_min_s, c.pw_max_s, GRID_POINTS)


def _angle_grid() -> np.ndarray:
    return np.radians(np.linspace(*MAP_RANGE_DEG, GRID_POINTS))


def summarize(session: Session) -> dict[str, Any]:
    """The session as plain data: calibration on fixed grids, and the simulator's truth on the same grids."""
    subject = session.subject()
    out: dict[str, Any] = {
        "subject": str(subject["id"]),
        "rig": str(subject.get("rig_kind", "hardware")),
        "steps_done": session.steps_done(),
        "calibration_source": None,
        "calibration": {},
        "trials": [],
        "events": [],
    }
    source = session.calibration_source()
    if source is not None:
        out["calibration_source"] = {"file": source[0], "protocol_sha256": source[1]}
    cal: dict[str, Any] = out["calibration"]
    curves: dict[str, RecruitmentCurve] = {}
    if "zero" in out["steps_done"]:
        z = session.joint_zero()
        cal["zero"] = {
            "transmission_ratio": z["transmission_ratio"],
            "direction": z["direction"],
            "reference_deg": math.degrees(z["reference_rad"]),
            "drive_rad_at_reference": z["drive_rad_at_reference"],
        }
    if "gravity" in out["steps_done"]:
        g = GravityModel.from_dict(session.gravity_fit())
        cal["gravity"] = {
            "M_nm": g.gravity_gain_nm,
            "theta_rest_deg": math.degrees(g.theta_rest_rad),
            "r2": g.r2,
            "angle_deg": np.degrees(_angle_grid()).tolist(),
            "holding_torque_nm": np.asarray(g.predict(_angle_grid())).tolist(),
        }
    if "recruitment" in out["steps_done"]:
        cal["recruitment"] = {}
        for muscle, fit in session.recruitment_fits().items():
            c = RecruitmentCurve.from_dict(fit)
            curves[muscle] = c
            grid = _curve_grid(c)
            cal["recruitment"][muscle] = {
                "pw_min_us": c.pw_min_s * 1e6,
                "pw_max_us": c.pw_max_s * 1e6,
                "time_to_peak_s": c.time_to_peak_s,
                "curve": {"pw_us": (grid * 1e6).tolist(), "activation": c.predict(grid).tolist()},
            }
    if "torque-map" in out["steps_done"]:
        cal["torque_map"] = {}
        grid = _angle_grid()
        for muscle, r in session.torque_maps().items():
            tm = TorqueMap.from_dict({**r.fit, "theta_rad": r.theta_rad, "max_torque_nm": r.max_torque_nm})
            mean, std = tm.predict(grid, return_std=True)
            cal["torque_map"][muscle] = {
                "angle_deg": np.degrees(grid).tolist(),
                "max_torque_nm": mean.tolist(),
                "std_nm": std.tolist(),
            }
    for t in session.trials():
        out["trials"].append(
            {
                "trial": t.number,
                "condition": t.condition,
                "status": t.status,
                "schedule_index": t.schedule_index,
                "rms_error_deg": t.rms_error_deg,
                "mean_sq_tau_exo_nm2": t.mean_sq_tau_exo_nm2,
                "deadline_misses": t.deadline_misses,
            }
        )
    truth = session.truth()
    if truth is not None:
        effects = session.protocol().rig.body.effects
        ratio = truth["drive"]["torque_ratio"] if "drive_estimates" in effects else 1.0
        passive = PassiveJointTruth(**truth["passive"]) if "passive_torque" in effects else None
        out["truth"] = _truth(truth, curves, ratio, passive)
    out["events"] = [{"time_s": t, "kind": k, "detail": d} for t, k, d in session.events()]
    out["trial_cut_short"] = _cut_short(session)
    return out


def _cut_short(session: Session) -> dict[str, Any] | None:
    """The trial a journal beside the file holds that never reached it (the next `fesexo run` or
    `fesexo calibrate` keeps it as aborted); None if there is none."""
    try:
        left = read_journal(session.path)
    except SessionError as exc:
        return {"unreadable": exc.message, "fix": exc.hint}
    if left is None:
        return None
    return {**left.header, "samples": left.samples}


def _truth(
    truth: dict[str, Any],
    curves: dict[str, RecruitmentCurve],
    torque_ratio: float,
    passive: PassiveJointTruth | None,
) -> dict[str, Any]:
    """The virtual subject's true values, expressed the way the estimates are (for evaluation only).

    Torques are in the drive's units, as calibration measures them: a drive whose true torque
    constant is ``torque_ratio`` times its datasheet's reports torques 1 / ratio times the true ones
    (effect drive_estimates); a rig without a torque sensor cannot tell. ``M_true_nm`` is in N·m.
    ``holding_torque_nm`` is what truly holds the relaxed arm at each angle: gravity and, with the
    effect passive_torque, the joint's own passive torque, which the gravity model fits with it."""
    angles = _angle_grid()
    holding = truth["gravity_gain_nm"] * np.sin(angles - truth["theta_rest_rad"])
    if passive is not None:
        holding = holding - np.array([passive.torque_nm(float(a), 0.0) for a in angles])
    out: dict[str, Any] = {
        "drive_torque_ratio": torque_ratio,
        "gravity": {
            "M_nm": truth["gravity_gain_nm"] / torque_ratio,
            "M_true_nm": truth["gravity_gain_nm"],
            "theta_rest_deg": math.degrees(truth["theta_rest_rad"]),
            "r2": 1.0,
            "angle_deg": np.degrees(angles).tolist(),
            "holding_torque_nm": (holding / torque_ratio).tolist(),
        },
        "recruitment": {},
        "torque_map": {},
    }
    for muscle in ("biceps", "triceps"):
        m = MuscleTruth(**truth[muscle])
        c = curves.get(muscle)
        if c is None:
            continue
        grid = _curve_grid(c)
        full = m.recruitment(c.pw_max_s, c.current_a)
        out["recruitment"][muscle] = {
            "pw_min_us": c.pw_min_s * 1e6,
            "pw_max_us": c.pw_max_s * 1e6,
            "time_to_peak_s": m.time_to_peak_s,
            "curve": {
                "pw_us": (grid * 1e6).tolist(),
                "activation": [m.recruitment(pw, c.current_a) / full for pw in grid],
            },
        }
        out["torque_map"][muscle] = {
            "angle_deg": np.degrees(angles).tolist(),
            "max_torque_nm": [m.sign * m.max_torque_nm(a) * full / torque_ratio for a in angles],
            "std_nm": [0.0] * len(angles),
        }
    return out


@app.command("show")
@guarded
def show(
    subject: Annotated[str, typer.Argument(help="Subject id.")],
    sessions: Annotated[Path, typer.Option("--sessions", help="Folder of session files.")] = Path("sessions"),
    as_json: Annotated[
        bool, typer.Option("--json", help="Print one JSON document instead of tables.")
    ] = False,
) -> None:
    """Summarize a subject's session file."""
    summary = summarize(Session.open(session_path(sessions, subject), subject))
    if as_json:
        typer.echo(json.dumps(summary, indent=1))
        return
    console.print(
        f"[bold]{summary['subject']}[/] ({summary['rig']} rig) — steps done: "
        f"{', '.join(summary['steps_done']) or 'none'}"
    )
    source = summary["calibration_source"]
    if source is not None:
        console.print(
            f"calibration copied from {source['file']} of protocol {source['protocol_sha256'][:12]}… "
            "(it calibrates as this session's protocol does)"
        )
    cal = summary["calibration"]
    if "zero" in cal:
        z = cal["zero"]
        console.print(
            f"joint zero: {z['reference_deg']:g}° where the drive read {z['drive_rad_at_reference']:.4f} rad "
            f"(transmission ratio {z['transmission_ratio']:g}, direction {z['direction']:+d})"
        )
    if "gravity" in cal:
        g = cal["gravity"]
        console.print(
            f"gravity: M = {g['M_nm']:.3f} N·m, θ_rest = {g['theta_rest_deg']:.1f}°, R² = {g['r2']:.4f}"
        )
    if "recruitment" in cal:
        t = Table(title="recruitment", header_style="bold")
        for col in ("muscle", "pw_min (µs)", "pw_max (µs)", "T_p (ms)"):
            t.add_column(col)
        for m, r in cal["recruitment"].items():
            t.add_row(m, f"{r['pw_min_us']:.0f}", f"{r['pw_max_us']:.0f}", f"{r['time_to_peak_s'] * 1e3:.0f}")
        console.print(t)
    if "torque_map" in cal:
        t = Table(title="max-torque map (N·m)", header_style="bold")
        t.add_column("angle (°)")
        muscles = list(cal["torque_map"])
        for m in muscles:
            t.add_column(m)
        grid = cal["torque_map"][muscles[0]]["angle_deg"]
        for i in range(0, len(grid), 4):
            t.add_row(
                f"{grid[i]:.0f}", *(f"{cal['torque_map'][m]['max_torque_nm'][i]:+.2f}" for m in muscles)
            )
        console.print(t)
    if summary["trials"]:
        t = Table(title="trials", header_style="bold")
        for col in (
            "trial",
            "condition",
            "status",
            "RMS error (°)",
            "mean τ_exo² (N²·m²)",
            "deadline misses",
        ):
            t.add_column(col)
        for tr in summary["trials"]:
            t.add_row(
                tr["trial"],
                tr["condition"],
                tr["status"],
                f"{tr['rms_error_deg']:.2f}",
                f"{tr['mean_sq_tau_exo_nm2']:.3f}",
                str(tr["deadline_misses"]),
            )
        console.print(t)
    console.print(f"trials: {len(summary['trials'])}; events: {len(summary['events'])}")
    cut = summary["trial_cut_short"]
    if cut is not None and "unreadable" in cut:
        console.print(f"[yellow]a trial journal beside the file: {cut['unreadable']} — fix: {cut['fix']}[/]")
    elif cut is not None:
        console.print(
            f"[yellow]trial {cut.get('attempt')} ({cut.get('condition')}) never reached the session "
            f"file ({cut['samples']} samples in its journal): the next fesexo run or calibrate of "
            f"{summary['subject']} keeps it as aborted[/]"
        )
