"""A sweep of the MPC weights on calibrated virtual subjects: the Pareto front of squared exo torque
against RMS error per condition, and the conditions compared at matched RMS error.

Each point of the grid (every combination of the weights given) sets the weight in ``[control.mpc]``
and, for a condition whose controller takes it as a parameter (``mpc-da``), in its ``params`` too.
Every subject runs one trial of each condition at each point, from a rested arm, through the simulated
rig's full driver stack (``run_trial``, as ``fesexo run`` runs it, without writing a session). The
subjects' calibrations come from existing session files (``--sessions``, e.g. an ablation's), so the
sweep measures the controllers, not calibration. Writes the rows as JSON and the figure as PNG.
(`fesexo sweep` sweeps any protocol key, each point's subjects calibrated anew, locally or on a Dask
cluster; this tool reuses calibrations for a quick look at the weights.)

    python tools/weight_sweep.py --sessions ABLATION/all/sessions --subjects V01 V02 V03 V04 \\
        --grid r_m_exo=3,10,30 --grid r_du_fes=1,10,100 --out docs/figures/weight-sweep
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from fesexo.analysis.sweep import at_rms, pareto
from fesexo.protocol import Protocol, load_protocol
from fesexo.session.store import Session, session_path
from fesexo.workflow.trials import lone_trial

WEIGHTS = ("r_m_exo", "r_m_fes", "r_du_exo", "r_du_fes", "q_theta", "p_integral")


def point_protocol(base: Protocol, point: dict[str, float]) -> Protocol:
    """The session's protocol with this point's weights, for every condition that reads them."""
    changes: dict[str, Any] = {f"control.mpc.{k}": v for k, v in point.items()}
    for name, condition in base.conditions.items():
        if condition.controller == "mpc-da":
            changes.update({f"conditions.{name}.params.{k}": v for k, v in point.items()})
    return base.derive(changes)


def one_trial(sessions: str, subject: str, condition: str, point: dict[str, float]) -> dict[str, Any]:
    session = Session.open(session_path(Path(sessions), subject), subject)
    data = lone_trial(session, point_protocol(session.protocol(), point), condition)
    return {"subject": subject, "condition": condition, **point, "status": data.status,
            "rms_error_deg": data.rms_error_deg, "mean_sq_tau_exo_nm2": data.mean_sq_tau_exo}  # fmt: skip


def summarize(rows: list[dict[str, Any]], keys: list[str]) -> dict[str, Any]:
    """Per condition and point, the cohort's means; per condition, its front."""
    out: dict[str, Any] = {"points": {}, "fronts": {}}
    for condition in sorted({r["condition"] for r in rows}):
        means = []
        for point in sorted({tuple(r[k] for k in keys) for r in rows if r["condition"] == condition}):
            mine = [r for r in rows if r["condition"] == condition and tuple(r[k] for k in keys) == point]
            rms = float(np.mean([r["rms_error_deg"] for r in mine]))
            sq = float(np.mean([r["mean_sq_tau_exo_nm2"] for r in mine]))
            means.append({**dict(zip(keys, point, strict=True)), "rms_error_deg": rms,
                          "mean_sq_tau_exo_nm2": sq, "trials": len(mine)})  # fmt: skip
        out["points"][condition] = means
        out["fronts"][condition] = pareto([(m["rms_error_deg"], m["mean_sq_tau_exo_nm2"]) for m in means])
    # matched accuracy: each front's τ² at RMS errors every front reaches
    fronts = out["fronts"]
    lo = max(f[0][0] for f in fronts.values())
    hi = min(f[-1][0] for f in fronts.values())
    grid = np.linspace(lo, hi, 5).tolist() if lo <= hi else []
    out["matched"] = [{"rms_error_deg": r, **{c: at_rms(f, r) for c, f in fronts.items()}} for r in grid]
    return out


def figure(summary: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for condition, means in summary["points"].items():
        rms = [m["rms_error_deg"] for m in means]
        sq = [m["mean_sq_tau_exo_nm2"] for m in means]
        (line,) = ax.plot(*zip(*summary["fronts"][condition], strict=True), "-", label=f"{condition} (front)")
        ax.plot(rms, sq, "o", color=line.get_color(), alpha=0.5)
    ax.set_xlabel("RMS tracking error (°)")
    ax.set_ylabel("mean squared exo torque (N²·m²)")
    ax.set_title("Weight sweep: each point one setting, mean over the subjects")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", type=Path, required=True, help="calibrated virtual subjects' sessions")
    parser.add_argument("--subjects", nargs="+", required=True)
    parser.add_argument("--conditions", nargs="+", default=["mpc-fes", "mpc-fes-da"])
    parser.add_argument("--grid", action="append", default=[], help="WEIGHT=v1,v2,... (repeatable)")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True, help="writes OUT.json and OUT.png")
    args = parser.parse_args(argv)
    grid: dict[str, list[float]] = {}
    for item in args.grid:
        key, _, values = item.partition("=")
        if key not in WEIGHTS or not values:
            raise SystemExit(f"--grid {item!r}: give WEIGHT=v1,v2 with WEIGHT one of {', '.join(WEIGHTS)}")
        grid[key] = [float(v) for v in values.split(",")]
    keys = list(grid)
    points = [dict(zip(keys, values, strict=True)) for values in itertools.product(*grid.values())]
    load_protocol()  # fail early on a broken installation
    jobs = [(str(args.sessions), s, c, p) for p in points for c in args.conditions for s in args.subjects]
    with ProcessPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(one_trial, *zip(*jobs, strict=True)))
    summary = summarize(rows, keys)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    document = {"grid": grid, "subjects": args.subjects, "rows": rows, **summary}
    args.out.with_suffix(".json").write_text(json.dumps(document, indent=1) + "\n", encoding="utf-8")
    figure(summary, args.out.with_suffix(".png"))
    for condition, means in summary["points"].items():
        for m in means:
            print(condition, json.dumps(m), file=sys.stdout)
    for row in summary["matched"]:
        print("at matched RMS", json.dumps(row), file=sys.stdout)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
