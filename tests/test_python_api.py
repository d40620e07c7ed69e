"""The README's Python API example runs as written, and figures draw on the axes they are given."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def _example() -> str:
    text = README.read_text(encoding="utf-8")
    found = re.search(
        r"<!-- python-api-example -->\s*```python\n(.*?)```\s*<!-- /python-api-example -->", text, re.S
    )
    assert found, "the README lost its Python API example"
    return found.group(1)


@pytest.mark.slow
def test_the_readme_python_api_example_runs(tmp_path: Path) -> None:
    env = {**os.environ, "MPLBACKEND": "Agg"}
    run = [sys.executable, "-c", _example()]
    done = subprocess.run(
        run, cwd=tmp_path, capture_output=True, text=True, timeout=900, check=False, env=env
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "['zero', 'gravity', 'recruitment', 'torque-map'] []" in done.stdout
    assert (tmp_path / "outcomes.pdf").stat().st_size > 1000
    assert (tmp_path / "sessions" / "V01.h5").is_file()


def test_importing_fesexo_and_its_figures_chooses_no_backend() -> None:
    script = (
        "import matplotlib, sys\n"
        "import fesexo\n"
        "fesexo.figures, fesexo.calibrate, fesexo.Session\n"
        "import fesexo.calibration.figures\n"
        "print('pyplot' if 'matplotlib.pyplot' in sys.modules else 'no pyplot')\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "no pyplot"


def test_a_figure_draws_on_the_axes_it_is_given(tmp_path: Path) -> None:
    from matplotlib.figure import Figure

    import fesexo
    from tests.analysis.synthetic import synthetic_session

    effects = {"pd": (0.01, 1.0), "pd-fes": (0.01, 0.8), "mpc": (0.004, 1.0), "mpc-fes": (0.005, 0.6)}
    paths = [synthetic_session(tmp_path, f"A{i}", effects, seed=i) for i in range(3)]
    report = fesexo.build_report(paths)
    mine = Figure()
    axes = mine.subplots(1, 2)
    assert fesexo.figures.outcomes_figure(report, axes) is mine
    assert len(axes[0].patches) >= 4  # the four bars
    with pytest.raises(ValueError, match="draws on 2 axes"):
        fesexo.figures.outcomes_figure(report, [axes[0]])
    own = fesexo.figures.outcomes_figure(report)  # or on a figure of its own
    assert isinstance(own, Figure) and own is not mine
