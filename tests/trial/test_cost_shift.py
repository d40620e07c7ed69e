"""The paper's shift of the MPC's input cost toward the exo acts when tracking gets worse.

A subject whose torque map was calibrated three times too strong: the MPC + FES asks the muscles for
torque they cannot give, tracking falls behind, and past the error threshold (1°, reached in practice)
the cost shifts toward the exo, which takes work back; without the shift the error stays larger.
"""

from __future__ import annotations

import numpy as np
import pytest

from fesexo.control.mpc import CostShift
from fesexo.protocol import Protocol
from fesexo.trial.trajectory import PHASE_TASK
from tests.exact_model import exact_trial


def test_the_input_cost_shifts_to_the_exo_when_fes_falls_short(protocol: Protocol) -> None:
    ideal = protocol.derive({"rig.body.effects": []})
    shifted = exact_trial(ideal, "mpc-fes", map_scale=3.0)
    unshifted = exact_trial(ideal.derive({"control.mpc.error_threshold_deg": 45.0}), "mpc-fes", map_scale=3.0)
    task = shifted.phase == PHASE_TASK
    assert np.nanmax(shifted.cost_shift[task]) > 0.2  # it acted ...
    assert np.nanmax(unshifted.cost_shift[task]) == 0.0  # ... where the threshold is never reached
    assert shifted.rms_error_deg < 0.97 * unshifted.rms_error_deg  # it kept the accuracy better
    assert shifted.mean_sq_tau_exo > unshifted.mean_sq_tau_exo  # by the exo's work


def test_the_shift_starts_at_the_threshold_and_is_whole_at_twice_it(protocol: Protocol) -> None:
    """(The delay-aware MPC shifts its cost by the same rule.)"""
    s = protocol.control.mpc.model_copy(update={"r_m_shift_rate": 1e3})  # follows at once
    shift = CostShift(s)
    threshold = s.error_threshold_rad
    assert shift.update(0.9 * threshold) == 0.0
    assert shift.update(-1.5 * threshold) == pytest.approx(0.5)
    assert shift.update(3.0 * threshold) == pytest.approx(1.0)
    slow = CostShift(protocol.control.mpc)
    assert 0.0 < slow.update(3.0 * threshold) < 0.1  # at 5/s it takes a few hundred ms
