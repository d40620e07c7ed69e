"""Before and after, in one run: lockstep trial speed and a virtual calibration's wall time of this
checkout against an earlier revision (issue #19's per-subject targets: pd ≥ 25× real time,
mpc-fes ≥ 12×, a calibration ≤ 10 s).

The earlier revision's package is exported with ``git archive`` into bench/.work/ (gitignored).
Each round runs every condition's trial once in a fresh process of each tree, alternating which
tree goes first, so both meet the machine's same minutes. Trials run on the calibrated subject B01
(bench/common.py), the same session for both trees, so their samples are compared too: the speed
work must not change a number. Each round also calibrates one fresh virtual subject in each tree
(alternating): what the calibrations measured is compared bit for bit; the activations of their
fitted recruitment curves, and the torque maps' points (scaled by those activations), are compared.

    python bench/before_after.py REVISION [--rounds 5]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
CONDITIONS = ("pd", "pd-fes", "mpc", "mpc-fes", "mpc-fes-da")
TARGETS = {"pd": 25.0, "mpc-fes": 12.0}
CALIBRATION_TARGET_S = 10.0
CALIBRATED = "G07"  # a virtual subject calibration succeeds on (some cannot feel enough below comfort)
COMPARED = ("theta", "theta_dot", "tau_exo", "pw_biceps", "pw_triceps")
MEASURED_RECRUITMENT = ("t_s", "pw_s", "tau_exo_nm", "theta_rad", "ramp_raw_nm")  # what a sequence recorded


def _child(tree: str, what: str, session_path: str, out: str) -> None:
    """In a fresh process whose fesexo is the tree's: run what was asked and write its figures."""
    sys.path.insert(0, tree)
    import numpy as np

    import fesexo
    from fesexo.protocol import load_protocol
    from fesexo.session.store import Session
    from fesexo.session.store import session_path as path_of
    from fesexo.workflow.calibrate import calibrate
    from fesexo.workflow.operator import Unattended
    from fesexo.workflow.trials import lone_trial

    if not Path(fesexo.__file__).resolve().is_relative_to(Path(tree).resolve()):
        raise SystemExit(f"fesexo came from {fesexo.__file__}, not from {tree}")
    protocol = load_protocol()
    result: dict[str, object] = {}
    if what == "trials":
        session = Session.open(Path(session_path), "B01")
        arrays = {}
        for condition in CONDITIONS:
            data = lone_trial(session, protocol, condition)
            result[condition] = len(data.t) * protocol.control.loop_period_s / data.wall_s
            arrays.update({f"{condition}/{k}": getattr(data, k) for k in COMPARED})
        np.savez(out + ".npz", **arrays)
    else:
        from fesexo.calibration.recruitment import RecruitmentCurve

        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            calibrate(path_of(Path(tmp), CALIBRATED), CALIBRATED, protocol, Unattended())
            result["calibration_s"] = time.perf_counter() - start
            # what the calibration measured, and the activation its fitted curves give
            session = Session.open(path_of(Path(tmp), CALIBRATED), CALIBRATED)
            arrays = {}
            for muscle, record in session.recruitment().items():
                curve = RecruitmentCurve.from_dict(record.fit)
                grid = np.linspace(curve.pw_min_s, curve.pw_max_s, 200)
                arrays.update({f"{muscle}/{k}": getattr(record, k) for k in MEASURED_RECRUITMENT})
                arrays[f"fit/{muscle}/activation"] = curve.predict(grid)
            for muscle, points in session.torque_maps().items():  # its torques are scaled by the curve
                arrays[f"{muscle}/map_theta_rad"] = points.theta_rad
                arrays[f"fit/{muscle}/map_max_torque_nm"] = points.max_torque_nm
            np.savez(out + ".npz", **arrays)
    Path(out).write_text(json.dumps(result), encoding="utf-8")


def export_tree(revision: str) -> Path:
    """The package and protocols of a revision, exported once into bench/.work/tree-<sha>/."""
    sha = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", revision], check=True, capture_output=True, text=True
    ).stdout.strip()
    tree = ROOT / "bench" / ".work" / f"tree-{sha}"
    if not (tree / "fesexo").is_dir():
        tree.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(
            ["git", "-C", str(ROOT), "archive", "--format=tar", sha, "fesexo", "protocols"],
            check=True,
            capture_output=True,
        ).stdout
        with tempfile.TemporaryFile() as f:
            f.write(archive)
            f.seek(0)
            with tarfile.open(fileobj=f) as tar:
                tar.extractall(tree, filter="data")
    return tree


def _run(tree: Path, what: str, session_path: Path) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "out.json")
        env = {**os.environ, "PYTHONPATH": str(tree)}
        subprocess.run(
            [sys.executable, __file__, "--child", str(tree), what, str(session_path), out],
            check=True,
            env=env,
        )
        figures: dict[str, Any] = json.loads(Path(out).read_text(encoding="utf-8"))
        import numpy as np

        figures["_arrays"] = dict(np.load(out + ".npz"))
    return figures


def _round(trees: dict[str, Path], what: str, session_path: Path, r: int) -> dict[str, dict[str, Any]]:
    """One round: ``what`` in a fresh process of each tree, the first tree first in even rounds."""
    order = list(trees) if r % 2 == 0 else list(reversed(trees))
    return {name: _run(trees[name], what, session_path) for name in order}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("revision", help="the earlier revision (a commit, tag or branch)")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    sys.path.insert(0, str(ROOT))
    import numpy as np

    from bench.common import calibrated, save, table
    from fesexo.protocol import load_protocol

    session_path = calibrated(load_protocol())
    trees = {"before": export_tree(args.revision), "after": ROOT}
    speeds: dict[str, dict[str, list[float]]] = {t: {c: [] for c in CONDITIONS} for t in trees}
    identical = True
    for r in range(args.rounds):
        figures = _round(trees, "trials", session_path, r)
        arrays = {name: f.pop("_arrays") for name, f in figures.items()}
        for name, f in figures.items():
            for c in CONDITIONS:
                speeds[name][c].append(f[c])
        identical &= all(np.array_equal(arrays["before"][k], arrays["after"][k]) for k in arrays["before"])
        print(f"round {r + 1}/{args.rounds}: trials done", flush=True)
    calibration: dict[str, list[float]] = {t: [] for t in trees}
    measured_identical, activation_gap, map_gap = True, 0.0, 0.0
    for r in range(args.rounds):
        figures = _round(trees, "calibration", session_path, r)
        before, after = (figures[name].pop("_arrays") for name in ("before", "after"))
        for name, f in figures.items():
            calibration[name].append(f["calibration_s"])
        measured_identical &= before.keys() == after.keys() and all(
            np.array_equal(before[k], after[k]) for k in before if not k.startswith("fit/")
        )
        activation_gap = max(
            [activation_gap]
            + [float(np.max(np.abs(before[k] - after[k]))) for k in before if k.endswith("/activation")]
        )
        map_gap = max(
            [map_gap]
            + [
                float(np.max(np.abs(before[k] - after[k]) / np.abs(before[k])))
                for k in before
                if k.endswith("/map_max_torque_nm")
            ]
        )
        print(f"round {r + 1}/{args.rounds}: calibrations done", flush=True)
    rows = []
    results: dict[str, object] = {"revision": args.revision, "rounds": args.rounds, "identical": identical}
    for c in CONDITIONS:
        b, a = statistics.median(speeds["before"][c]), statistics.median(speeds["after"][c])
        target = TARGETS.get(c)
        rows.append([c, b, min(speeds["before"][c]), a, min(speeds["after"][c]), a / b,
                     "" if target is None else target])  # fmt: skip
        results[c] = {"before_x": speeds["before"][c], "after_x": speeds["after"][c], "target_x": target}
    table(
        f"lockstep trial, × real time (median and worst of {args.rounds}), {args.revision} → this checkout",
        ["condition", "before", "worst", "after", "worst", "after / before", "target"],
        rows,
    )
    table(
        f"virtual calibration of {CALIBRATED} (median and worst of {args.rounds}, fresh processes)",
        ["tree", "wall s", "worst s", "target s"],
        [[name, statistics.median(s), max(s), CALIBRATION_TARGET_S] for name, s in calibration.items()],
    )
    print("every trial's samples identical before and after:", identical)
    print("every calibration measurement identical before and after:", measured_identical)
    print(f"largest activation difference of the fitted recruitment curves: {activation_gap:.2g}")
    print(f"largest relative difference of the torque maps' points (scaled by the curves): {map_gap:.2g}")
    results["calibration_s"] = calibration
    results["calibration_measurements_identical"] = measured_identical
    results["recruitment_activation_gap"] = activation_gap
    results["torque_map_relative_gap"] = map_gap
    save("before_after", results)
    if not identical:
        raise SystemExit("the trials' samples differ between the trees")
    if not measured_identical:
        raise SystemExit("the calibrations measured different numbers in the two trees")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        _child(*sys.argv[2:6])
    else:
        main()
