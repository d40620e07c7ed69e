"""`fesexo study --subjects 10`: wall time and peak memory of a whole virtual study.

Runs the installed command in a fresh folder (calibration and 20 trials per subject, subjects
in parallel up to the cores, then the report), as a user would. Peak memory is the largest
resident set of any one process of the study (the parent or a subject's worker).

    python bench/study.py
"""

from __future__ import annotations

import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import WORK, save, table

SUBJECTS = 10


def main() -> dict[str, object]:
    folder = WORK / "study"
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    start = time.perf_counter()
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "fesexo",
            "study",
            "--subjects",
            str(SUBJECTS),
            "--sessions",
            str(folder / "sessions"),
            "--out",
            str(folder / "reports"),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    wall = time.perf_counter() - start
    peak_mib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    if done.returncode != 0:
        print(done.stdout[-4000:], done.stderr[-4000:])
        raise SystemExit(f"fesexo study failed with exit code {done.returncode}")
    size_mib = sum(p.stat().st_size for p in (folder / "sessions").glob("*.h5")) / 2**20
    out = {
        "subjects": SUBJECTS,
        "wall_s": wall,
        "wall_s_per_subject": wall / SUBJECTS,
        "peak_rss_mib_largest_process": peak_mib,
        "session_files_mib": size_mib,
    }
    table(
        f"fesexo study --subjects {SUBJECTS}",
        ["wall s", "s per subject", "peak RSS MiB (largest process)", "session files MiB"],
        [[wall, wall / SUBJECTS, peak_mib, size_mib]],
    )
    save("study", out)
    return out


if __name__ == "__main__":
    main()
