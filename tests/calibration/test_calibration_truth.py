"""Calibration through the CLI on virtual subjects no tuning used, judged against the hidden truth.

Two bodies (docs/virtual-arm.md). Through the **ideal** body (the controllers' own model plus noise)
the paper's procedure must meet the paper's bounds (issue #4): gravity |ΔM| ≤ 5 % and |Δθ_rest| ≤ 2°;
activation within 0.08 of the truth over pw_min…pw_max, time to peak within 20 %, the deconvolved fit
closer to the truth than a sigmoid fitted to the raw ramp torque; torque map within 15 % or 0.15 N·m
and the truth inside the 95 % band at ≥ 90 % of grid angles.

Through the **realistic** body (the default) the same procedure meets what the effects leave
reachable, each bound below measured on the ablation's cohort and these subjects and explained in
docs/virtual-arm.md ("Calibration against the truth"). Torques are compared in the drive's units (a
rig without a torque sensor measures nothing else).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from fesexo.calibration.recruitment import RecruitmentCurve, fit_sigmoid
from fesexo.hardware.sim.subject import MuscleTruth
from fesexo.session.store import Session
from tests.conftest import SUBJECTS

MUSCLES = ("biceps", "triceps")
BODIES = ("ideal", "realistic")
Calibrated = dict[str, tuple[dict[str, Any], Path]]


@dataclass(frozen=True)
class Bounds:
    """How close calibration must come to the hidden truth through one body."""

    gravity_gain: float  # |ΔM| / M, in the drive's units
    theta_rest_deg: float
    holding_torque_nm: float  # the fitted model's holding torque against the true one, over the holds' range
    activation: float  # over pw_min…pw_max
    time_to_peak: float | None  # |ΔT_p| / T_p; None: the body makes it unreachable (docs/virtual-arm.md)
    torque_map_fraction: float  # of the true maximum torque, or ...
    torque_map_nm: float  # ... this much, whichever is larger
    torque_map_in_band: float | None  # share of grid angles with the truth inside the 95 % band
    friction_band: bool = False  # add the static friction's band (in the drive's units) to torque bounds


PAPER = Bounds(0.05, 2.0, 0.05, 0.08, 0.20, 0.15, 0.15, 0.9)
# Through the realistic body, what the effects leave reachable (measured on these subjects and the
# ablation's 10, each explained in docs/virtual-arm.md "Calibration against the truth"):
# - static friction hides up to the breakaway torque F_s of every holding torque: the holding torque
#   may be off by F_s, a torque-map point (a hold with stimulation minus one without) by 2 F_s, and a
#   weak muscle's recruitment ramp shows nothing until its torque passes F_s (activation up to 0.7 off);
# - the passive torque bends the holds' torque, which the sinusoid absorbs into M and θ_rest (M up to
#   19 %, θ_rest 4°; its holding torque stays within 0.25 N·m of the truth beside the friction);
# - the cuff and the stiff posture hold filter the twitch the exo measures: the time to peak is not
#   the muscle's (up to 66 % off), and the GP's band knows nothing of friction (no band share).
REALISTIC = Bounds(0.25, 4.5, 0.25, 0.8, None, 0.15, 0.15, None, friction_band=True)
BOUNDS = {"ideal": PAPER, "realistic": REALISTIC}


def friction_band_nm(path: Path, subject: str, bounds: Bounds) -> float:
    """The transmission's breakaway torque as the drive reports it (0 where the bounds add none)."""
    if not bounds.friction_band:
        return 0.0
    truth = Session.open(path, subject).truth()
    assert truth is not None
    breakaway = truth["transmission"]["breakaway_ratio"] * truth["exo"]["friction_kinetic_nm"]
    return float(breakaway / truth["drive"]["torque_ratio"])


@pytest.fixture(params=BODIES)
def body(request: pytest.FixtureRequest) -> tuple[str, Calibrated]:
    """Each body and its calibrated subjects (the default protocol is the realistic body)."""
    fixture = "calibrated_ideal" if request.param == "ideal" else "calibrated"
    return request.param, request.getfixturevalue(fixture)


pytestmark = pytest.mark.slow


@pytest.mark.parametrize("subject", SUBJECTS)
def test_gravity_model_matches_the_truth(body: tuple[str, Calibrated], subject: str) -> None:
    name, calibrated = body
    bounds = BOUNDS[name]
    summary, path = calibrated[subject]
    est, truth = summary["calibration"]["gravity"], summary["truth"]["gravity"]
    assert abs(est["M_nm"] - truth["M_nm"]) <= bounds.gravity_gain * truth["M_nm"]
    assert abs(est["theta_rest_deg"] - truth["theta_rest_deg"]) <= bounds.theta_rest_deg
    assert est["angle_deg"] == truth["angle_deg"]
    holding = np.abs(np.array(est["holding_torque_nm"]) - np.array(truth["holding_torque_nm"]))
    assert holding.max() <= bounds.holding_torque_nm + friction_band_nm(path, subject, bounds)
    assert est["r2"] >= 0.9


@pytest.mark.parametrize("subject", SUBJECTS)
@pytest.mark.parametrize("muscle", MUSCLES)
def test_recruitment_curve_matches_the_truth(body: tuple[str, Calibrated], subject: str, muscle: str) -> None:
    name, calibrated = body
    bounds = BOUNDS[name]
    summary, _ = calibrated[subject]
    est, truth = summary["calibration"]["recruitment"][muscle], summary["truth"]["recruitment"][muscle]
    assert len(est["curve"]["pw_us"]) >= 20 and est["curve"]["pw_us"] == truth["curve"]["pw_us"]
    error = np.abs(np.array(est["curve"]["activation"]) - np.array(truth["curve"]["activation"]))
    assert error.max() <= bounds.activation
    if bounds.time_to_peak is not None:
        assert (
            abs(est["time_to_peak_s"] - truth["time_to_peak_s"])
            <= bounds.time_to_peak * truth["time_to_peak_s"]
        )


@pytest.mark.parametrize("subject", SUBJECTS)
@pytest.mark.parametrize("muscle", MUSCLES)
def test_deconvolved_fit_beats_a_fit_to_the_raw_ramp_torque(
    calibrated_ideal: Calibrated, subject: str, muscle: str
) -> None:
    """The ideal body: the deconvolution undoes the muscle's own twitch filter (through the realistic
    body the twitch the exo measures is not the muscle's, docs/virtual-arm.md)."""
    _, path = calibrated_ideal[subject]
    session = Session.open(path, subject)
    record = session.recruitment()[muscle]
    curve = RecruitmentCurve.from_dict(record.fit)
    raw = RecruitmentCurve(
        curve.pw_min_s, curve.pw_max_s, curve.current_a, curve.time_to_peak_s, curve.delay_s
    )
    raw.a_nm, raw.b_per_s, raw.c_s, raw.threshold_s, raw.fit_rms_nm = fit_sigmoid(
        record.ramp_pw_s, record.ramp_raw_nm, curve.pw_min_s, curve.pw_max_s
    )
    truth_values = session.truth()
    assert truth_values is not None
    truth = MuscleTruth(**truth_values[muscle])
    grid = np.linspace(curve.pw_min_s, curve.pw_max_s, 50)
    true = np.array([truth.recruitment(pw, curve.current_a) for pw in grid]) / truth.recruitment(
        curve.pw_max_s, curve.current_a
    )
    deconvolved_error = np.sqrt(np.mean((curve.predict(grid) - true) ** 2))
    raw_error = np.sqrt(np.mean((raw.predict(grid) - true) ** 2))
    assert deconvolved_error < raw_error


@pytest.mark.parametrize("subject", SUBJECTS)
@pytest.mark.parametrize("muscle", MUSCLES)
def test_torque_map_matches_the_truth_within_its_band(
    body: tuple[str, Calibrated], subject: str, muscle: str
) -> None:
    name, calibrated = body
    bounds = BOUNDS[name]
    summary, path = calibrated[subject]
    est, truth = summary["calibration"]["torque_map"][muscle], summary["truth"]["torque_map"][muscle]
    assert len(est["angle_deg"]) >= 20 and est["angle_deg"] == truth["angle_deg"]
    mean, std, true = (np.array(v) for v in (est["max_torque_nm"], est["std_nm"], truth["max_torque_nm"]))
    sign = 1.0 if muscle == "biceps" else -1.0
    assert np.all(sign * mean > 0)  # signed as the muscle acts
    allowed = np.maximum(bounds.torque_map_fraction * np.abs(true), bounds.torque_map_nm)
    assert np.all(np.abs(mean - true) <= allowed + 2.0 * friction_band_nm(path, subject, bounds))
    if bounds.torque_map_in_band is not None:
        assert np.mean(np.abs(mean - true) <= 1.96 * std) >= bounds.torque_map_in_band


@pytest.mark.parametrize("subject", SUBJECTS[:1])
def test_session_file_holds_every_step_with_units(
    calibrated: dict[str, tuple[dict[str, Any], Path]], subject: str
) -> None:
    summary, path = calibrated[subject]
    assert summary["steps_done"] == ["zero", "gravity", "recruitment", "torque-map"]
    assert summary["calibration"]["zero"]["reference_deg"] == 0.0
    assert summary["rig"] == "sim" and summary["subject"] == subject
    with h5py.File(path, "r") as f:
        missing = []
        f.visititems(
            lambda name, obj: (
                missing.append(name)
                if isinstance(obj, h5py.Dataset) and name != "protocol" and "unit" not in obj.attrs
                else None
            )
        )
        assert not missing
        assert f.attrs["format_version"] == 2
    for name in ("gravity", "recruitment", "torque-map"):
        png = path.with_name(f"{subject}-{name}.png")
        assert png.stat().st_size > 10_000
