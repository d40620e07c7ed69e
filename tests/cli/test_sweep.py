"""`fesexo sweep`: a weight × a virtual cohort, locally and on a Dask cluster (a worker killed mid-task).

The sessions are short (tests/quick.py: a short calibration, one trial each of pd and mpc-fes), so the
sweep is small enough for CI; the command and its tasks are exactly a full sweep's.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest

from fesexo.protocol import Protocol, load_protocol
from fesexo.session.store import Session
from fesexo.workflow.cohort import units_done, units_total
from fesexo.workflow.sweep import grid_points, listed_point, point_name
from tests.conftest import fesexo_cli, hdf5_group, same_values
from tests.quick import QUICK_SESSION

GRID = "control.mpc.r_du_fes=10,100"
POINTS = ("r_du_fes=10", "r_du_fes=100")
SUBJECTS = ("V01", "V02")


def _quick(protocol: Protocol, folder: Path) -> Path:
    return protocol.derive(QUICK_SESSION).save(folder / "quick.toml")


def _sweep(protocol_file: Path, folder: Path, *extra: str) -> list[str]:
    return ["sweep", "--protocol", str(protocol_file), "--grid", GRID, "--subjects", "2",
            "--sessions", str(folder), *extra]  # fmt: skip


def _check_complete(folder: Path, protocol: Protocol) -> None:
    """Every point's subjects have whole, complete sessions; the summary has a row per point, subject
    and condition; nothing half-written is left."""
    total = units_total(protocol.derive(QUICK_SESSION))
    for point in POINTS:
        assert (folder / point / "protocol.toml").exists()
        for subject in SUBJECTS:
            path = folder / point / "sessions" / f"{subject}.h5"
            with h5py.File(path, "r") as f:  # a whole HDF5 file, readable with plain h5py
                assert "calibration/torque_map" in f
            assert units_done(path, subject) == total
        assert not list((folder / point / "sessions").glob(".*.tmp"))
    # the second point changes a trial setting only: it starts from the first point's calibrations
    first = load_protocol(folder / POINTS[0] / "protocol.toml")
    for subject in SUBJECTS:
        own, shared = (folder / p / "sessions" / f"{subject}.h5" for p in POINTS)
        assert Session.open(own).calibration_source() is None
        assert Session.open(shared).calibration_source() == (f"{subject}.h5", first.sha256)
        assert same_values(hdf5_group(own, "calibration"), hdf5_group(shared, "calibration"))
    with open(folder / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert {(r["point"], r["subject"], r["condition"]) for r in rows} == {
        (p, s, c) for p in POINTS for s in SUBJECTS for c in ("pd", "mpc-fes")
    }
    assert {r["control.mpc.r_du_fes"] for r in rows} == {"10", "100"}
    assert all(float(r["mean_sq_tau_exo_nm2"]) > 0 and float(r["rms_error_deg"]) > 0 for r in rows)
    assert (folder / "pareto.png").stat().st_size > 10_000
    assert (folder / "matched.csv").read_text().startswith("condition,other,rms_error_deg,")


def test_grid_and_listed_points_are_parsed_as_toml_values_and_named_for_their_changes() -> None:
    points = grid_points(["control.mpc.r_du_fes=10,100", 'control.mpc.solver="osqp","qrqp"'])
    assert len(points) == 4 and points[0] == {"control.mpc.r_du_fes": 10, "control.mpc.solver": "osqp"}
    assert point_name(points[3]) == "r_du_fes=100_solver=qrqp"
    assert listed_point("control.pd.kp=20 schedule.repetitions=2") == {
        "control.pd.kp": 20,
        "schedule.repetitions": 2,
    }
    assert point_name({"control.mpc.r_m_exo": 3.0, "conditions.mpc-fes-da.params.r_m_exo": 1.5}) == (
        "control.mpc.r_m_exo=3.0_conditions.mpc-fes-da.params.r_m_exo=1.5"
    )


def test_a_bad_sweep_key_is_one_line_before_anything_is_written(tmp_path: Path) -> None:
    done = fesexo_cli("sweep", "--grid", "control.mpc.r_du_fess=1,2", "--sessions", str(tmp_path / "s"))
    assert done.returncode == 2
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "r_du_fess" in lines[0] and "did you mean r_du_fes" in lines[0]
    assert not (tmp_path / "s").exists()
    bad = fesexo_cli("sweep", "--grid", "control.mpc.r_du_fes=ten", "--sessions", str(tmp_path / "s"))
    assert bad.returncode == 2 and "not a TOML value" in bad.stderr and not (tmp_path / "s").exists()


@pytest.mark.slow
def test_a_sweep_runs_locally_and_its_rerun_on_a_dask_cluster_survives_a_worker_killed_mid_subject(
    protocol: Protocol, tmp_path: Path
) -> None:
    """Locally first (two worker processes); then two of its subjects' sessions are lost, and the rerun
    on a two-worker LocalCluster does only those two, while one of its workers is killed mid-subject:
    that subject is rerun by the other worker, and every session ends whole and complete."""
    distributed = pytest.importorskip("distributed")
    quick, folder = _quick(protocol, tmp_path), tmp_path / "sweep"
    done = fesexo_cli(*_sweep(quick, folder, "--jobs", "2"), timeout_s=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    _check_complete(folder, protocol)
    for subject in SUBJECTS:
        (folder / POINTS[1] / "sessions" / f"{subject}.h5").unlink()
    kept = {p: p.stat().st_mtime_ns for p in folder.glob("*/sessions/*.h5")}
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        proc = subprocess.Popen(
            [sys.executable, "-m", "fesexo", *_sweep(quick, folder, "--scheduler", cluster.scheduler_address)],  # noqa: E501
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "COLUMNS": "200"},
        )  # fmt: skip
        # once a subject is part-way (its session file has a finished step), kill the worker running it
        deadline, victim = time.monotonic() + 300, None
        while victim is None and time.monotonic() < deadline and proc.poll() is None:
            busy = [w for w, tasks in client.processing().items() if tasks]
            started = [
                p for p in (folder / POINTS[1] / "sessions").glob("*.h5") if units_done(p, p.stem) >= 2
            ]
            if busy and started:
                victim = busy[0]
            else:
                time.sleep(0.2)
        assert victim is not None, "no task got under way"
        pid = client.run(os.getpid, workers=[victim])[victim]
        os.kill(pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, out[-3000:] + err[-3000:]
    assert "2 of 4 already done" in out and "on the Dask cluster at" in out and "2 calibrations shared" in out
    # the tasks' own progress reports: both subjects done, neither by the killed worker
    assert out.count("done (tcp://") == 2 and f"done ({victim})" not in out
    assert all(p.stat().st_mtime_ns == t for p, t in kept.items())  # the rest untouched
    _check_complete(folder, protocol)
