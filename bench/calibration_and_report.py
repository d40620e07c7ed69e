"""Calibration estimators and `fesexo report`: wall time and peak memory of each stage.

Stages run on a calibrated virtual subject's stored raw data (the recruitment sequences and the
torque-map points of its session file), through the same functions the wizard calls; each stage
is repeated REPEATS times (median and p99 wall time; peak memory by tracemalloc). The report runs
over the 10 subjects of the study benchmark (`bench/study.py`), or over 10 copies (new subject ids)
of the session files in a folder given on the command line; the whole command is timed too
(target: ≤ 5 s).

    python bench/calibration_and_report.py [SESSIONS_DIR]
"""

from __future__ import annotations

import resource
import shutil
import subprocess
import sys
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import WORK, calibrated, save, table
from fesexo.analysis.figures import report_figures
from fesexo.analysis.report import build_report, to_json
from fesexo.calibration import recruitment
from fesexo.calibration.torque_map import TorqueMap
from fesexo.hardware.sim.subject import MUSCLE_SIGN
from fesexo.protocol import load_protocol

REPEATS = 20
STUDY_SUBJECTS = 10


def measure(work: Callable[[], Any], repeats: int = REPEATS) -> dict[str, float]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        work()
        times.append(time.perf_counter() - start)
    tracemalloc.start()
    work()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    t = np.array(times) * 1e3
    return {"median_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99)), "peak_mib": peak / 2**20}


def calibration_stages() -> dict[str, dict[str, float]]:
    protocol = load_protocol()
    s = protocol.calibration.recruitment
    out: dict[str, dict[str, float]] = {}
    with h5py.File(calibrated(protocol), "r") as f:
        for muscle in ("biceps", "triceps"):
            out.update(_muscle_stages(f, muscle, s))
    return out


def _muscle_stages(f: h5py.File, muscle: str, s: Any) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    g = f[f"calibration/recruitment/{muscle}"]
    t, pw, tau = g["t"][()], g["pw"][()], g["tau_exo"][()]
    kinds = [k.decode() if isinstance(k, bytes) else str(k) for k in g["event_kind"][()]]
    events = list(zip(kinds, g["event_start"][()].tolist(), g["event_duration"][()].tolist(), strict=True))
    fit = dict(g["fit"].attrs)
    sign = MUSCLE_SIGN[muscle]
    analysis = recruitment.analyse_sequence(
        t, pw, tau, events, sign, fit["pw_min_s"], fit["pw_max_s"], fit["current_a"], s
    )
    dt = float(t[1] - t[0])
    ramp = next((start, d) for kind, start, d in events if kind == "ramp")
    window = (t >= ramp[0]) & (t < ramp[0] + ramp[1] + s.ramp_rest_s - s.baseline_window_s)
    ramp_torque = -sign * tau[window]
    tp, delay = analysis.curve.time_to_peak_s, analysis.curve.delay_s
    out[f"deconvolution ({muscle}, one ramp)"] = measure(
        lambda: recruitment.deconvolve(
            ramp_torque, dt, tp, delay, s.lowpass_cutoff_hz, s.lowpass_order, s.fft_padding_factor
        )
    )
    out[f"sigmoid fit ({muscle}, all ramps)"] = measure(
        lambda: recruitment.RecruitmentCurve(
            pw_min_s=fit["pw_min_s"], pw_max_s=fit["pw_max_s"], current_a=fit["current_a"]
        ).fit(analysis.ramp_pw_s, analysis.ramp_static_nm)
    )
    out[f"whole sequence analysis ({muscle})"] = measure(
        lambda: recruitment.analyse_sequence(
            t, pw, tau, events, sign, fit["pw_min_s"], fit["pw_max_s"], fit["current_a"], s
        ),
        repeats=5,
    )
    m = f[f"calibration/torque_map/{muscle}"]
    theta, max_torque = m["theta"][()], m["max_torque"][()]
    out[f"GPR fit ({muscle}, {theta.size} points)"] = measure(
        lambda: TorqueMap(sign=sign).fit(theta, max_torque), repeats=5
    )
    return out


def _ten_session_files(source: Path) -> list[Path]:
    """10 session files: the study's, or copies of the real ones in `source` under new subject ids."""
    found = sorted(source.glob("*.h5"))
    if not found:
        raise SystemExit(f"no session files in {source}: run bench/study.py or give a folder of sessions")
    if len(found) >= STUDY_SUBJECTS:
        return found[:STUDY_SUBJECTS]
    folder = WORK / "report10"
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    paths = []
    for i in range(STUDY_SUBJECTS):
        dest = folder / f"R{i + 1:02d}.h5"
        shutil.copy(found[i % len(found)], dest)
        with h5py.File(dest, "r+") as f:
            f["subject"].attrs["id"] = dest.stem
        paths.append(dest)
    return paths


def report_over_study(source: Path) -> dict[str, float]:
    paths = _ten_session_files(source)
    out_dir = WORK / "report-figures"

    def report() -> None:
        to_json(build_report(paths))

    def report_with_figures() -> None:
        report_figures(build_report(paths), out_dir)

    def command() -> None:
        subprocess.run(
            [sys.executable, "-m", "fesexo", "report", *map(str, paths), "--out", str(out_dir), "--json"],
            capture_output=True,
            check=True,
        )

    return {
        "subjects": float(len(paths)),
        "from_distinct_sessions": float(len(set(sorted(source.glob("*.h5"))[:STUDY_SUBJECTS]))),
        **{f"numbers {k}": v for k, v in measure(report, repeats=3).items()},
        **{f"numbers+figures {k}": v for k, v in measure(report_with_figures, repeats=3).items()},
        **{f"fesexo report --json {k}": v for k, v in _command_stats(command).items()},
    }


def _command_stats(command: Callable[[], None]) -> dict[str, float]:
    """Wall time of the command; its peak memory is the child's resident set, not tracemalloc's."""
    stats = measure(command, repeats=3)
    stats["peak_mib"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return stats


def main() -> dict[str, object]:
    stages = calibration_stages()
    table(
        f"calibration stages ({REPEATS} repeats; GPR and whole analysis 5)",
        ["stage", "median ms", "p99 ms", "peak MiB"],
        [[k, v["median_ms"], v["p99_ms"], v["peak_mib"]] for k, v in stages.items()],
    )
    source = Path(sys.argv[1]) if len(sys.argv) > 1 else WORK / "study" / "sessions"
    report = report_over_study(source)
    table(
        f"fesexo report over {int(report['subjects'])} study subjects (target ≤ 5 s)",
        ["what", "median ms", "p99 ms", "peak MiB"],
        [
            [w, report[f"{w} median_ms"], report[f"{w} p99_ms"], report[f"{w} peak_mib"]]
            for w in ("numbers", "numbers+figures", "fesexo report --json")
        ],
    )
    out = {"calibration_stages": stages, "report": report}
    save("calibration_and_report", out)
    return out


if __name__ == "__main__":
    main()
