"""The session file: bytes per trial and the time of a trial's durable write, against #19's target
(≤ 0.4 MB a trial), with the storage before (gzip 4 in 8 kB chunks, every trial's own time base and
reference, the simulator's truth in float64) measured in the same run on the same trials.

One virtual subject is calibrated and run through its 20 trials by the library calls `fesexo calibrate
--yes` and `fesexo run --yes` make; its file's growth per trial is the "after". The same trials, as the
runner handed them to the store, are then written the old way into a scratch file (the "before"), and
every sample series plain h5py reads from the session is checked to be the runner's, value for value.

    python bench/session_size.py
"""

from __future__ import annotations

import shutil
import sys
import time
from pathlib import Path

import h5py
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import WORK, save, table
from fesexo.protocol import load_protocol
from fesexo.session import store
from fesexo.session.store import Session, session_path
from fesexo.workflow.calibrate import calibrate
from fesexo.workflow.operator import Unattended
from fesexo.workflow.trials import run_schedule

SUBJECT = "Z01"
TARGET_MB_PER_TRIAL = 0.4


def _old_layout(
    source: Path, scratch: Path, written: list[tuple[int, dict[str, np.ndarray], dict[str, np.ndarray]]]
) -> int:
    """The trials as they were given to the store, written as before #19 (gzip 4 in 8 kB chunks, each
    trial's own time base and reference, the truth in float64) into a copy of the session's
    calibration: the bytes they add."""
    with h5py.File(source, "r") as f, h5py.File(scratch, "w") as out:
        for name in ("calibration", "protocol", "protocol_trajectory", "subject", "simulator", "events"):
            if name in f:
                f.copy(f[name], out, name)
        out.flush()
        before = scratch.stat().st_size
        options = {"chunks": True, "shuffle": True, "compression": "gzip", "compression_opts": 4}
        for attempt, arrays, truth in written:
            g = out.create_group(f"trials/{attempt:02d}")
            for group, series in ((g, arrays), (g.create_group("truth"), truth)):
                for key, data in series.items():
                    big = data.ndim == 1 and data.size >= store.COMPRESS_FROM
                    group.create_dataset(key, data=data, **(options if big else {}))
    return scratch.stat().st_size - before


def _identical(path: Path, written: list[tuple[int, dict[str, np.ndarray], dict[str, np.ndarray]]]) -> bool:
    """Every sample series plain h5py reads from the session is the one the runner gave the store."""
    with h5py.File(path, "r") as f:
        return all(
            np.array_equal(f[f"trials/{attempt:02d}/{key}"][()], data, equal_nan=True)
            for attempt, arrays, _ in written
            for key, data in arrays.items()
        )


def main() -> dict[str, object]:
    folder = WORK / "session-size"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    protocol = load_protocol()
    path = session_path(folder, SUBJECT)
    result = calibrate(path, SUBJECT, protocol, Unattended())
    calibrated_bytes = path.stat().st_size
    writes: list[float] = []
    written: list[tuple[int, dict[str, np.ndarray], dict[str, np.ndarray]]] = []
    real_write = Session.write_trial

    def timed_write(self: Session, attempt: int, info: object, arrays: dict[str, np.ndarray],
                    events: object, truth: dict[str, np.ndarray] | None = None) -> None:  # fmt: skip
        written.append((attempt, {k: np.array(v) for k, v in arrays.items()},
                        {k: np.array(v) for k, v in (truth or {}).items()}))  # fmt: skip
        start = time.perf_counter()
        real_write(self, attempt, info, arrays, events, truth)  # type: ignore[arg-type]
        writes.append(time.perf_counter() - start)

    Session.write_trial = timed_write  # type: ignore[method-assign]
    try:
        run_schedule(result.session, protocol, Unattended())
    finally:
        Session.write_trial = real_write  # type: ignore[method-assign]
    trials = len(Session.open(path, SUBJECT).trials())
    after_mb = (path.stat().st_size - calibrated_bytes) / trials / 1e6
    before_mb = _old_layout(path, folder / "old-layout.h5", written) / trials / 1e6
    same = _identical(path, written)
    out = {
        "trials": trials,
        "mb_per_trial_before": before_mb,
        "mb_per_trial_after": after_mb,
        "target_mb_per_trial": TARGET_MB_PER_TRIAL,
        "meets_target": after_mb <= TARGET_MB_PER_TRIAL,
        "session_file_mb": path.stat().st_size / 1e6,
        "calibration_mb": calibrated_bytes / 1e6,
        "durable_write_s_median": float(np.median(writes)),
        "durable_write_s_max": float(np.max(writes)),
        "samples_read_back_identical": same,
    }
    table(
        "session file per trial (20 trials of one virtual subject)",
        ["MB/trial before", "MB/trial after", "target", "file MB", "write s median", "write s max",
         "read back identical"],
        [[before_mb, after_mb, TARGET_MB_PER_TRIAL, out["session_file_mb"], out["durable_write_s_median"],
          out["durable_write_s_max"], str(same)]],
    )  # fmt: skip
    save("session_size", out)
    return out


if __name__ == "__main__":
    main()
