"""A calibration step stopped partway keeps what it finished: a recruitment stopped in one muscle's
sequence keeps the muscles it finished, a torque map stopped at an angle keeps the visits before it;
a rerun takes them up instead of stimulating again, and a redo that stops keeps the last complete
step."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import h5py
import numpy as np
import pytest

from fesexo.errors import CalibrationError, OperatorStop
from fesexo.protocol import Protocol, load_protocol
from fesexo.session.store import RecruitmentRecord, Session
from fesexo.workflow.calibrate import calibrate
from fesexo.workflow.operator import Progress, Unattended
from tests.quick import QUICK

pytestmark = pytest.mark.slow


class Watching(Unattended):
    """An unattended operator who notes each sequence the rig runs, and presses stop halfway through
    ``stop_in``'s (if given)."""

    def __init__(self, stop_in: str | None = None, after: float = 0.4) -> None:
        super().__init__()
        self.stop_in, self.after = stop_in, after
        self.sequences: list[str] = []
        self.reports: list[float] = []  # the fractions done the last sequence reported

    @contextmanager
    def progress(self, description: str) -> Iterator[Progress]:
        self.sequences.append(description)
        self.reports = []

        def report(fraction: float) -> None:
            self.reports.append(fraction)
            if self.stop_in is not None and description.startswith(self.stop_in) and fraction > self.after:
                raise OperatorStop("the operator pressed stop", hint="rerun to resume")

        yield report

    def measured(self, muscle: str) -> bool:
        return any(d.startswith(f"{muscle}: conditioning") for d in self.sequences)


def _same(a: RecruitmentRecord, b: RecruitmentRecord) -> bool:
    arrays = ("t_s", "pw_s", "tau_exo_nm", "theta_rad", "ramp_pw_s", "ramp_static_nm", "ramp_raw_nm")
    return (
        all(np.array_equal(getattr(a, n), getattr(b, n)) for n in arrays)
        and a.events == b.events
        and a.fit == b.fit
    )


@pytest.fixture(scope="module")
def quick() -> Protocol:
    return load_protocol().derive(QUICK)


@pytest.fixture(scope="module")
def recruited_file(quick: Protocol, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Subject R02's session with its zero, gravity and recruitment steps done."""
    path = tmp_path_factory.mktemp("recruited") / "R02.h5"
    calibrate(path, "R02", quick, Unattended(), step="recruitment")
    return path


@pytest.fixture
def recruited(recruited_file: Path, tmp_path: Path) -> Path:
    """A copy of it of this test's own."""
    return Path(shutil.copy(recruited_file, tmp_path / recruited_file.name))


def _visits(p: Protocol) -> int:
    return len(p.calibration.torque_map.angles_rad) * p.calibration.torque_map.passes


def test_a_recruitment_stopped_in_triceps_keeps_biceps_and_the_rerun_measures_only_triceps(
    quick: Protocol, tmp_path: Path
) -> None:
    path = tmp_path / "R01.h5"
    calibrate(path, "R01", quick, Unattended(), step="gravity")
    stopping = Watching(stop_in="triceps:")
    with pytest.raises(OperatorStop):
        calibrate(path, "R01", quick, stopping)
    assert stopping.measured("biceps") and stopping.measured("triceps")
    session = Session.open(path, "R01")
    assert session.steps_done() == ["zero", "gravity"]  # the step itself is not done
    kept = session.recruitment_in_progress()
    assert list(kept) == ["biceps"]  # the muscle it finished, not the one it stopped in
    with h5py.File(path, "r") as f:  # plain h5py sees where it is kept, and no half step
        assert "calibration/recruitment" not in f
        assert "calibration_in_progress/recruitment/biceps/tau_exo" in f

    rerun = Watching()
    result = calibrate(path, "R01", quick, rerun)
    assert result.ran == ["recruitment", "torque-map"] and result.remaining == []
    assert not rerun.measured("biceps") and rerun.measured("triceps")  # biceps is not stimulated again
    assert any("biceps: keeping its sequence" in text for _, text in rerun.said)
    final = Session.open(path, "R01").recruitment()
    assert list(final) == ["biceps", "triceps"]
    assert _same(final["biceps"], kept["biceps"])  # the step holds biceps's sequence as it was measured
    assert final["triceps"].fit["pw_max_s"] > final["triceps"].fit["pw_min_s"] > 0.0
    with h5py.File(path, "r") as f:
        assert "calibration_in_progress" not in f  # taken up by the finished step


def test_a_redo_stopped_midway_keeps_the_last_complete_step_and_the_next_redo_measures_afresh(
    quick: Protocol, recruited: Path
) -> None:
    path = recruited
    complete = Session.open(path, "R02").recruitment()
    with pytest.raises(OperatorStop):
        calibrate(path, "R02", quick, Watching(stop_in="triceps:"), step="recruitment", redo=True)
    session = Session.open(path, "R02")
    assert "recruitment" in session.steps_done()  # the last complete step is never lost to a redo
    assert all(_same(session.recruitment()[m], complete[m]) for m in complete)
    assert list(session.recruitment_in_progress()) == ["biceps"]

    redo = Watching()
    calibrate(path, "R02", quick, redo, step="recruitment", redo=True)
    assert redo.measured("biceps") and redo.measured("triceps")  # a redo measures every muscle again
    assert Session.open(path, "R02").recruitment_in_progress() == {}
    assert not any("torque map was measured with" in text for _, text in redo.said)  # there is none yet


def test_new_recruitment_curves_under_a_complete_torque_map_tell_the_operator_to_redo_it(
    quick: Protocol, recruited: Path
) -> None:
    calibrate(recruited, "R02", quick, Unattended())  # the torque map, with these curves
    redo = Unattended()
    calibrate(recruited, "R02", quick, redo, step="recruitment", redo=True)
    assert ("warning", "the torque map was measured with the curves just replaced: redo it too (fesexo "
            "calibrate --subject R02 --step torque-map --redo)") in redo.said  # fmt: skip


def test_a_torque_map_stopped_after_two_visits_keeps_them_and_the_rerun_makes_only_the_others(
    quick: Protocol, recruited: Path
) -> None:
    path, visits = recruited, _visits(quick)
    with pytest.raises(OperatorStop):  # stopped as the second visit ends
        calibrate(path, "R02", quick, Watching(stop_in="4 angles", after=1.5 / visits))
    session = Session.open(path, "R02")
    assert "torque-map" not in session.steps_done()
    kept = session.torque_map_in_progress()
    assert kept is not None
    order, theta, torque = kept
    assert len(order) == 2 and all(len(theta[m]) == len(torque[m]) == 2 for m in ("biceps", "triceps"))

    rerun = Watching()
    calibrate(path, "R02", quick, rerun)
    assert any("keeping the first 2 of 4 visits" in text for _, text in rerun.said)
    assert rerun.reports == [3 / visits, 4 / visits]  # only the visits not yet done were run
    maps = Session.open(path, "R02").torque_maps()
    for m in ("biceps", "triceps"):
        assert len(maps[m].theta_rad) == visits
        assert list(maps[m].theta_rad[:2]) == theta[m] and list(maps[m].max_torque_nm[:2]) == torque[m]
    with h5py.File(path, "r") as f:
        assert list(f["calibration/torque_map/order"][:2]) == order
        assert "calibration_in_progress" not in f


def test_kept_torque_map_visits_that_do_not_fit_are_refused_and_new_recruitment_curves_discard_them(
    quick: Protocol, recruited: Path
) -> None:
    path = recruited
    with pytest.raises(OperatorStop):
        calibrate(path, "R02", quick, Watching(stop_in="4 angles", after=0.3))
    session = Session.open(path, "R02")
    kept = session.torque_map_in_progress()
    assert kept is not None
    order, theta, torque = kept
    # kept visits this subject's order would not have made (another protocol's, a damaged file)
    session.keep_torque_map_in_progress([order[0] + 0.1, *order[1:]], theta, torque)
    with pytest.raises(CalibrationError, match="kept visit 1 was at") as refused:
        calibrate(path, "R02", quick, Unattended())
    assert "--step torque-map --redo" in refused.value.hint
    # curves measured again: a torque map's visits at the old curves' pulse widths are void
    calibrate(path, "R02", quick, Unattended(), step="recruitment", redo=True)
    assert Session.open(path, "R02").torque_map_in_progress() is None
    rerun = Watching()
    calibrate(path, "R02", quick, rerun)
    assert rerun.reports == [(i + 1) / _visits(quick) for i in range(_visits(quick))]
