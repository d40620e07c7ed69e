"""Shared fixtures: the default protocol and helpers to write modified protocol files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from fesexo.protocol import Protocol, default_protocol_path, load_protocol


def pytest_configure(config: pytest.Config) -> None:
    """Ctrl-C as an operator's terminal sends it: the tests send SIGINT to fesexo, in this process and to
    its subprocesses. Started as a background job or under nohup, pytest inherits SIGINT ignored, which
    fesexo keeps ignored by design (and its subprocesses would inherit); the tests start from the
    default instead."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def protocol() -> Protocol:
    return load_protocol()


@pytest.fixture(scope="session")
def default_text() -> str:
    return default_protocol_path().read_text(encoding="utf-8")


def write_protocol(tmp_path: Path, text: str, name: str = "study.toml") -> Path:
    """Write protocol text beside a copy of the default trajectory file."""
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    csv = default_protocol_path().parent / "cup_task_elbow.csv"
    (tmp_path / csv.name).write_bytes(csv.read_bytes())
    return path


SUBJECTS = ["S11", "S12", "S13", "S14", "S15"]  # tuning used S01–S08; these virtual subjects are fresh


def fesexo_cli(*args: str, timeout_s: float = 900.0, answers: str = "") -> subprocess.CompletedProcess[str]:
    """`python -m fesexo ARGS` in a fresh process, as an operator runs it (wide terminal, output kept;
    ``answers`` typed at its questions)."""
    return subprocess.run(
        [sys.executable, "-m", "fesexo", *args],
        input=answers,
        capture_output=True,
        text=True,
        check=False,
        timeout=timeout_s,
        env={**os.environ, "COLUMNS": "200"},
    )


def _calibrate_all(sessions: Path, protocol_file: Path | None) -> dict[str, tuple[dict[str, Any], Path]]:
    """Calibrate every subject of SUBJECTS through the CLI; each one's `session show --json` and file."""
    chosen = ["--protocol", str(protocol_file)] if protocol_file is not None else []

    def run(subject: str) -> tuple[str, dict[str, Any]]:
        done = fesexo_cli("calibrate", "--subject", subject, "--sessions", str(sessions), "--yes", *chosen)
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
        shown = fesexo_cli("session", "show", subject, "--sessions", str(sessions), "--json")
        assert shown.returncode == 0, shown.stderr
        return subject, json.loads(shown.stdout)

    with ThreadPoolExecutor(max_workers=len(SUBJECTS)) as pool:  # all at once: no core idles at the end
        results = dict(pool.map(run, SUBJECTS))
    return {s: (results[s], sessions / f"{s}.h5") for s in SUBJECTS}


@pytest.fixture(scope="session")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[dict[str, Any], Path]]:
    """SUBJECTS calibrated with the default protocol: through the realistic body."""
    return _calibrate_all(tmp_path_factory.mktemp("sessions"), None)


# The ideal body behind a geared, reversed drive (and each subject's own power-up origin): the
# paper's calibration bounds through it check the joint mapping end to end as well.
IDEAL_GEARED = {"rig.body.effects": [], "rig.exo.transmission_ratio": 2.5, "rig.exo.direction": -1}


@pytest.fixture(scope="session")
def calibrated_ideal(
    tmp_path_factory: pytest.TempPathFactory, protocol: Protocol
) -> dict[str, tuple[dict[str, Any], Path]]:
    """SUBJECTS calibrated through the ideal body (the controllers' own model plus noise), with a
    2.5:1 transmission that turns the other way (IDEAL_GEARED)."""
    folder = tmp_path_factory.mktemp("ideal")
    protocol_file = protocol.derive(IDEAL_GEARED).save(folder / "ideal.toml")
    return _calibrate_all(folder / "sessions", protocol_file)


def hdf5_group(path: Path, group: str) -> dict[str, Any]:
    """Every dataset's values and every attribute under a group of an HDF5 file, by path (plain h5py)."""
    out: dict[str, Any] = {}
    with h5py.File(path, "r") as f:

        def visit(name: str, obj: Any) -> None:
            for key, value in obj.attrs.items():
                out[f"{name}@{key}"] = value
            if isinstance(obj, h5py.Dataset):
                out[name] = obj[()]

        f[group].visititems(visit)
        out.update({f"@{key}": value for key, value in f[group].attrs.items()})
    return out


def same_values(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """The same keys, each with the same value (arrays element by element, NaN equal to NaN)."""
    return a.keys() == b.keys() and all(
        np.array_equal(a[k], b[k], equal_nan=np.asarray(a[k]).dtype.kind == "f") for k in a
    )
