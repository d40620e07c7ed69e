"""A plan the solver failed to find is never applied; a solver that keeps failing stops the trial."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fesexo.control.mpc import LinearMPC, MPCResult
from fesexo.errors import SafetyStop
from fesexo.protocol import Protocol
from fesexo.trial.runner import FLAG_SOLVER_FAILED
from tests.exact_model import exact_trial

GARBAGE_NM = -7.5  # what a failed solve returned (inside the drive's limit, so only the plan stops it)


def _failing(every: int, from_solve: int = 0):  # type: ignore[no-untyped-def]
    """LinearMPC.solve_packed, with every n-th solve (from one on) failing with a garbage command."""
    real = LinearMPC.solve_packed
    count = [0]

    def solve_packed(self: LinearMPC, request: np.ndarray) -> MPCResult:
        result = real(self, request)
        count[0] += 1
        if count[0] >= from_solve and count[0] % every == 0:
            return dataclasses.replace(result, tau_exo_nm=GARBAGE_NM, success=False)
        return result

    return solve_packed


def test_a_failed_plan_is_not_applied_the_last_good_one_holds(
    protocol: Protocol, monkeypatch: pytest.MonkeyPatch
) -> None:
    ideal = protocol.derive({"rig.body.effects": []})
    monkeypatch.setattr(LinearMPC, "solve_packed", _failing(every=5))
    data = exact_trial(ideal, "mpc")
    failed = (data.flags & FLAG_SOLVER_FAILED) != 0
    assert failed.sum() >= 100  # one plan in five failed ...
    assert np.min(data.tau_exo) > GARBAGE_NM / 2  # ... and none reached the motor
    assert data.status == "complete" and data.rms_error_deg < 0.5  # tracking as if nothing failed


def test_a_solver_that_keeps_failing_stops_the_trial(
    protocol: Protocol, monkeypatch: pytest.MonkeyPatch
) -> None:
    ideal = protocol.derive({"rig.body.effects": []})
    monkeypatch.setattr(LinearMPC, "solve_packed", _failing(every=1, from_solve=200))
    with pytest.raises(SafetyStop, match="no valid plan for"):
        exact_trial(ideal, "mpc")
