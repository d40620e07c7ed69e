"""R(θ) in the 1 kHz loop: the float lookup answers what np.interp would, clamped at the ends."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from fesexo.trial.runner import _Lookup


class _Map:
    def __init__(self, peak_nm: float, phase_rad: float) -> None:
        self.peak_nm, self.phase_rad = peak_nm, phase_rad

    def predict(self, theta_rad: np.ndarray) -> np.ndarray:
        return self.peak_nm * (1.2 + np.sin(3.0 * theta_rad + self.phase_rad))


LOOKUP = _Lookup({"biceps": _Map(6.0, 0.3), "triceps": _Map(-4.0, 1.1)}, -0.2, 2.4)


@given(st.floats(min_value=-1.0, max_value=3.5, allow_nan=False))
def test_the_lookup_equals_np_interp_inside_and_outside_the_grid(theta_rad: float) -> None:
    r_bi, r_tri = LOOKUP(theta_rad)
    assert math.isclose(r_bi, np.interp(theta_rad, LOOKUP.grid, LOOKUP.bi), rel_tol=1e-12, abs_tol=1e-12)
    assert math.isclose(r_tri, np.interp(theta_rad, LOOKUP.grid, LOOKUP.tri), rel_tol=1e-12, abs_tol=1e-12)


def test_the_lookup_is_exact_on_the_grid_points_and_nan_in_nan_out() -> None:
    for i in (0, 1, 299, 598, 599):
        r_bi, r_tri = LOOKUP(float(LOOKUP.grid[i]))
        assert r_bi == pytest.approx(float(LOOKUP.bi[i]), rel=1e-12)
        assert r_tri == pytest.approx(float(LOOKUP.tri[i]), rel=1e-12)
    assert all(math.isnan(r) for r in LOOKUP(math.nan))
