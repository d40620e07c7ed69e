"""The session store's durability: every update reaches the disk before it replaces the file."""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import pytest

from fesexo.protocol import Protocol, load_protocol
from fesexo.session import store as store_module
from fesexo.session.store import Session


def test_an_update_is_fsynced_before_it_replaces_the_file_and_the_folder_after(
    protocol: Protocol, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without the fsyncs a power cut after the rename can leave an empty or partial session file."""
    path = tmp_path / "D01.h5"
    store = Session.create(path, "D01", protocol, {"rig_kind": "sim"}, None)
    steps: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        steps.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src: str | Path, dst: str | Path) -> None:
        steps.append(("replace", str(dst)))
        real_replace(src, dst)

    monkeypatch.setattr(store_module.os, "fsync", fsync)
    monkeypatch.setattr(store_module.os, "replace", replace)
    store.add_events([(1.0, "operator", "a note")])
    kinds = [k for k, _ in steps]
    assert kinds == ["fsync", "replace", "fsync"], steps
    assert steps[0][1].endswith(".tmp") and Path(steps[0][1]).parent == tmp_path  # the new file's data
    assert steps[1][1] == str(path)
    assert steps[2][1] == str(tmp_path)  # the folder entry of the rename
    with h5py.File(path, "r") as f:
        assert f["events/kind"][()].tolist() == [b"operator"]


def test_the_trials_come_as_a_dataframe_per_trial_and_per_sample_with_units(tmp_path: Path) -> None:
    from tests.analysis.synthetic import synthetic_session

    effects = {"pd": (0.01, 1.0), "pd-fes": (0.01, 0.8), "mpc": (0.004, 1.0), "mpc-fes": (0.005, 0.6)}
    path = synthetic_session(tmp_path, "F01", effects, trials_per_condition=2, aborted=("pd",))
    session = Session.open(path, "F01")
    trials = session.trials_frame()
    assert len(trials) == 9 and list(trials["status"]).count("aborted") == 1
    assert set(trials["condition"]) == set(effects)
    assert trials.attrs["units"]["rms_error_deg"] == "deg"
    samples = session.trials_frame(per="sample")
    arrays = session.trial_arrays(("theta",))
    assert len(samples) == sum(len(a["theta"]) for a in arrays.values())
    first = samples[samples["number"] == "01"]
    assert (first["theta_rad"].to_numpy() == arrays["01"]["theta"]).all()
    assert samples.attrs["units"]["tau_exo_nm"] == "N·m"
    with pytest.raises(ValueError, match="per must be"):
        session.trials_frame(per="subject")


def test_strings_are_stored_as_utf8_text(protocol: Protocol, tmp_path: Path) -> None:
    path = tmp_path / "U01.h5"
    session = Session.create(
        path, "U01", protocol, {"rig_kind": "sim", "checklist": "électrodes ok; 5 µs"}, None
    )
    session.add_events([(0.5, "operator", "elbow at −40°")])
    assert Session.open(path).subject()["checklist"] == "électrodes ok; 5 µs"
    assert Session.open(path).events() == [(0.5, "operator", "elbow at −40°")]
    with h5py.File(path, "r") as f:  # a plain h5py reader: UTF-8 strings
        assert f["events/detail"].asstr()[0] == "elbow at −40°"
        assert h5py.check_string_dtype(f["events/detail"].dtype).encoding == "utf-8"
        assert f["protocol"].asstr()[()] == protocol.text


def test_no_module_but_the_session_names_an_hdf5_group() -> None:
    package = Path(__file__).resolve().parents[1] / "fesexo"
    users = sorted(
        str(p.relative_to(package)) for p in package.rglob("*.py") if "h5py" in p.read_text(encoding="utf-8")
    )
    assert users == ["session/store.py"]


def test_trial_samples_are_stored_compressed_and_read_back_identical(tmp_path: Path) -> None:
    import numpy as np

    from fesexo.workflow.trials import write_trial
    from tests.analysis.synthetic import synthetic_trial

    session = Session.create(tmp_path / "C01.h5", "C01", load_protocol(), {}, None)
    data = synthetic_trial("pd", 0.01, 1.0, np.random.default_rng(0))
    write_trial(session, 1, 0, data, [])
    arrays = session.trial_arrays()["01"]
    for name, values in arrays.items():
        assert np.array_equal(values, getattr(data, name), equal_nan=True), name  # lossless
    with h5py.File(tmp_path / "C01.h5", "r") as f:  # plain h5py reads it; long series are compressed
        assert f["trials/01/theta"].compression == "gzip" and f["trials/01/theta"].shuffle


def test_a_time_base_and_reference_the_trials_share_are_stored_once_and_read_as_each_trials_own(
    tmp_path: Path,
) -> None:
    import dataclasses

    import numpy as np

    from fesexo.workflow.trials import write_trial
    from tests.analysis.synthetic import synthetic_trial

    session = Session.create(tmp_path / "L01.h5", "L01", load_protocol(), {}, None)
    rng = np.random.default_rng(1)
    first = synthetic_trial("pd", 0.01, 1.0, rng)
    second = synthetic_trial("mpc", 0.005, 1.0, rng)
    second = dataclasses.replace(
        second, t=first.t.copy(), phase=first.phase.copy(), theta_d=first.theta_d.copy()
    )
    other = dataclasses.replace(synthetic_trial("pd", 0.01, 1.0, rng), theta_d=first.theta_d + 1e-12)
    for attempt, data in enumerate((first, second, other), start=1):
        write_trial(session, attempt, attempt - 1, data, [])
    arrays = session.trial_arrays()
    for number, data in zip(("01", "02", "03"), (first, second, other), strict=True):
        for name, values in arrays[number].items():
            assert np.array_equal(values, getattr(data, name), equal_nan=True), (number, name)
    with h5py.File(tmp_path / "L01.h5", "r") as f:  # plain h5py: one object behind both names
        assert f["trials/02/theta_d"] == f["trials/01/theta_d"] and f["trials/02/t"] == f["trials/01/t"]
        assert f["trials/03/theta_d"] != f["trials/01/theta_d"]  # other values: a dataset of its own
        assert f["trials/02/theta"] != f["trials/01/theta"]


def test_a_session_another_process_is_recording_is_refused_in_one_line(tmp_path: Path) -> None:
    from tests.conftest import fesexo_cli

    sessions = tmp_path / "sessions"
    sessions.mkdir()
    with store_module.recording(sessions / "K01.h5"), store_module.recording(sessions / "K01.h5"):  # nests
        done = fesexo_cli("calibrate", "--subject", "K01", "--sessions", str(sessions), "--yes")
    assert done.returncode == 2, done.stdout[-2000:] + done.stderr[-2000:]
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert (
        len(lines) == 1
        and f"being recorded by another process ({os.uname().nodename}:{os.getpid()})" in lines[0]
    )
    assert not (sessions / "K01.h5").exists()
    # the lock ends with its holder: now the same command records the session
    with store_module.recording(sessions / "K01.h5"):
        pass


def test_a_killed_writers_working_copy_is_removed_by_the_next_update_and_a_live_ones_is_kept(
    protocol: Protocol, tmp_path: Path
) -> None:
    """A SIGKILL in the middle of an update leaves that writer's copy (as large as the file) behind."""
    import subprocess
    import sys

    path = tmp_path / "W01.h5"
    store = Session.create(path, "W01", protocol, {"rig_kind": "sim"}, None)
    gone = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    with subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"]) as living:
        try:
            killed = tmp_path / f".W01.h5.{int(gone.stdout)}.tmp"
            writing = tmp_path / f".W01.h5.{living.pid}.tmp"
            for copy in (killed, writing):
                copy.write_bytes(path.read_bytes()[:1000])  # cut short where the kill landed
            store.add_events([(1.0, "operator", "a note")])
            assert not killed.exists()
            assert writing.exists()  # another process's update in flight is never touched
        finally:
            living.kill()
    with h5py.File(path, "r") as f:
        assert f["events/kind"][()].tolist() == [b"operator"]


def test_the_truth_is_read_by_name_and_an_unknown_name_is_refused(tmp_path: Path) -> None:
    import numpy as np

    from fesexo.workflow.trials import write_trial
    from tests.analysis.synthetic import synthetic_trial

    session = Session.create(tmp_path / "T01.h5", "T01", load_protocol(), {}, None)
    data = synthetic_trial("pd", 0.01, 1.0, np.random.default_rng(0))
    truth = {
        name: np.linspace(0.0, i + 1.0, len(data.t)) for i, name in enumerate(store_module.TRUTH_DATASETS)
    }
    write_trial(session, 1, 0, data, [], truth=truth)
    everything = session.trial_truth()["01"]
    assert set(everything) == set(store_module.TRUTH_DATASETS)
    some = session.trial_truth(("tau_triceps", "theta_forearm"))["01"]
    assert set(some) == {"tau_triceps", "theta_forearm"}
    for name, values in some.items():
        assert np.array_equal(values, truth[name].astype(np.float32))
    with pytest.raises(ValueError, match="no truth dataset 'tau_deltoid'"):
        session.trial_truth(("tau_deltoid",))
