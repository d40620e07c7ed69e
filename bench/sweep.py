"""A sweep's wall time, this checkout against an earlier revision in one run: issue #19's sweep (two
values of one weight × 4 virtual subjects, the default protocol, 2 local workers) through
`fesexo sweep`, each tree in its own fresh folder, one after the other; then both summaries compared
(the same points, subjects and conditions, the same squared exo torque and RMS error).

    python bench/sweep.py REVISION [--subjects 4] [--jobs 2]
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
GRID = "control.mpc.r_du_fes=10,100"


def _sweep(tree: Path, folder: Path, subjects: int, jobs: int) -> tuple[float, list[dict[str, str]]]:
    env = {**os.environ, "PYTHONPATH": str(tree), "COLUMNS": "200"}
    command = [sys.executable, "-m", "fesexo", "sweep", "--grid", GRID, "--subjects", str(subjects),
               "--jobs", str(jobs), "--sessions", str(folder)]  # fmt: skip
    start = time.perf_counter()
    subprocess.run(command, check=True, env=env, cwd=tree, stdout=subprocess.DEVNULL)
    wall_s = time.perf_counter() - start
    with open(folder / "summary.csv", newline="") as fh:
        return wall_s, list(csv.DictReader(fh))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("revision", help="the earlier revision (a commit, tag or branch)")
    parser.add_argument("--subjects", type=int, default=4)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    sys.path.insert(0, str(ROOT))
    from bench.before_after import export_tree
    from bench.common import save, table

    trees = {"before": export_tree(args.revision), "after": ROOT}
    walls, rows = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, tree in trees.items():
            walls[name], rows[name] = _sweep(tree, Path(tmp) / name, args.subjects, args.jobs)
    keys = ("point", "subject", "condition", "mean_sq_tau_exo_nm2", "rms_error_deg")
    same = [[r[k] for k in keys] for r in rows["before"]] == [[r[k] for k in keys] for r in rows["after"]]
    table(
        f"fesexo sweep --grid {GRID} --subjects {args.subjects} --jobs {args.jobs}",
        ["tree", "wall s"],
        [[f"{args.revision} (before)", walls["before"]], ["this checkout", walls["after"]],
         ["after / before", walls["after"] / walls["before"]]],
    )  # fmt: skip
    print("the two summaries are the same, row for row:", same)
    save("sweep", {"revision": args.revision, "grid": GRID, "subjects": args.subjects, "jobs": args.jobs,
                   "wall_s": walls, "summaries_identical": same})  # fmt: skip
    if not same:
        raise SystemExit("the sweeps' summaries differ")


if __name__ == "__main__":
    main()
