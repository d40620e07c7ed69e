"""A regular (non-editable) install carries the default protocol and its trajectory data."""

from __future__ import annotations

import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_wheel_install_runs_help_and_finds_default_protocol(tmp_path: Path) -> None:
    wheels = tmp_path / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(wheels), str(ROOT)],
        check=True,
        cwd=tmp_path,
    )
    env_dir = tmp_path / "env"
    venv.create(env_dir, with_pip=True)
    python = env_dir / "bin" / "python"
    # the new environment borrows the test environment's dependencies, but not its fesexo
    purelib = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    deps = [p for p in sys.path if p.endswith("site-packages")]
    Path(purelib, "borrowed_deps.pth").write_text("\n".join(deps) + "\n")
    wheel = next(wheels.glob("fesexo-*.whl"))
    subprocess.run(
        [str(python), "-m", "pip", "install", "--quiet", "--no-deps", "--ignore-installed", str(wheel)],
        check=True,
        cwd=tmp_path,
    )
    fesexo = env_dir / "bin" / "fesexo"
    # run from an empty folder so nothing is found through the source checkout
    work = tmp_path / "elsewhere"
    work.mkdir()
    help_ = subprocess.run([str(fesexo), "--help"], capture_output=True, text=True, cwd=work, check=False)
    assert help_.returncode == 0, help_.stderr
    assert "calibrate" in help_.stdout
    shown = subprocess.run(
        [str(fesexo), "protocol", "show"], capture_output=True, text=True, cwd=work, check=False
    )
    assert shown.returncode == 0, shown.stderr
    (work / "copy.toml").write_text(shown.stdout)
    checked = subprocess.run(
        [str(fesexo), "protocol", "check", "copy.toml"], capture_output=True, text=True, cwd=work, check=False
    )
    assert checked.returncode == 0, checked.stderr + checked.stdout
    where = subprocess.run(
        [str(python), "-c", "import fesexo; print(fesexo.__file__)"],
        capture_output=True,
        text=True,
        cwd=work,
        check=True,
    )
    assert str(env_dir) in where.stdout
