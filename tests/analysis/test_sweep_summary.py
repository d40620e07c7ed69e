"""A sweep's summary: the Pareto front per condition and the conditions compared at matched accuracy."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from fesexo.analysis.sweep import matched_rms, pareto, point_means


def _rows(points: dict[str, dict[str, tuple[float, float]]]) -> pd.DataFrame:
    """Two subjects per point whose mean is the (RMS, τ²) given."""
    rows = []
    for condition, by_point in points.items():
        for point, (rms, sq) in by_point.items():
            for subject, d in (("V01", -0.01), ("V02", 0.01)):
                rows.append({"point": point, "subject": subject, "condition": condition, "trials": 1,
                             "rms_error_deg": rms + d, "mean_sq_tau_exo_nm2": sq - d})  # fmt: skip
    return pd.DataFrame(rows)


def test_the_front_keeps_only_points_no_other_beats_on_both() -> None:
    assert pareto([(0.5, 1.0), (0.3, 2.0), (0.6, 1.5), (0.2, 2.0), (0.9, 0.4)]) == [
        (0.2, 2.0),
        (0.5, 1.0),
        (0.9, 0.4),
    ]


def test_conditions_are_compared_two_at_a_time_on_their_fronts_at_the_same_rms_error() -> None:
    rows = _rows(
        {
            "mpc-fes": {"a": (0.4, 1.0), "b": (0.8, 0.6), "c": (0.9, 0.9)},  # c is off the front
            "mpc-fes-da": {"a": (0.2, 0.7), "b": (0.6, 0.5)},
            "pd": {"a": (1.2, 3.0)},  # reaches no accuracy the others do
        }
    )
    means = point_means(rows)
    assert set(means["subjects"]) == {2}
    matched = matched_rms(rows, steps=3)
    assert set(zip(matched["condition"], matched["other"], strict=True)) == {("mpc-fes", "mpc-fes-da")}
    assert matched["rms_error_deg"].tolist() == pytest.approx([0.4, 0.5, 0.6])  # the range both reach
    assert matched["mean_sq_tau_exo_nm2"].tolist() == pytest.approx([1.0, 0.9, 0.8])
    assert matched["other_mean_sq_tau_exo_nm2"].tolist() == pytest.approx([0.6, 0.55, 0.5])  # less at each


def test_fronts_that_share_no_accuracy_are_not_compared() -> None:
    rows = _rows({"pd": {"a": (1.2, 3.0)}, "mpc": {"a": (0.05, 3.5), "b": (0.1, 3.4)}})
    matched = matched_rms(rows)
    assert matched.empty and "other_mean_sq_tau_exo_nm2" in matched.columns
    assert not math.isnan(point_means(rows)["rms_error_deg"].iloc[0])
