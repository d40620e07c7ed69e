"""A short calibration and session for tests that must run whole sessions (on the wall clock, or many
subjects at once): fewer angles, shorter holds and rests, coarser pulse-width steps."""

from __future__ import annotations

from typing import Any

# the served rig answers in real time (the hardware path cannot fast-forward a rest): all of this
# calibration runs on the wall clock there
QUICK: dict[str, Any] = {
    "calibration.gravity.angles_deg": [-60.0, -40.0, -20.0, 0.0, 15.0],
    "calibration.gravity.move_s": 1.5,
    "calibration.gravity.settle_s": 0.5,
    "calibration.gravity.hold_s": 1.0,
    # from 10 µs in steps of 3 µs: coarser steps can find the first measurable torque only at a
    # subject's comfort limit (no range to calibrate), all the more on a loaded host, where the onset
    # can be measured a step late
    "calibration.recruitment.pw_search_start_us": 10,
    "calibration.recruitment.pw_search_step_us": 3,
    "calibration.recruitment.pw_search_train_s": 0.3,
    "calibration.recruitment.pw_search_rest_s": 0.3,
    "calibration.recruitment.conditioning_s": 0.5,
    "calibration.recruitment.conditioning_rest_s": 1.0,
    "calibration.recruitment.impulse_count": 2,
    "calibration.recruitment.impulse_interval_s": 1.0,
    "calibration.recruitment.ramp_count": 2,
    "calibration.recruitment.ramp_up_s": 1.0,
    "calibration.recruitment.ramp_down_s": 1.0,
    "calibration.recruitment.ramp_rest_s": 1.0,
    "calibration.torque_map.rest_before_s": 1.0,
    "calibration.torque_map.angle_count": 4,
    "calibration.torque_map.passes": 1,
    "calibration.torque_map.move_s": 1.5,
    "calibration.torque_map.settle_s": 0.5,
    "calibration.torque_map.rest_s": 1.0,
}

# ... and a session of it: one trial each of two conditions, the 10 s task after a 2 s lead-in
QUICK_SESSION: dict[str, Any] = {
    **QUICK,
    "schedule.conditions": ["pd", "mpc-fes"],
    "schedule.repetitions": 1,
    "schedule.inter_trial_rest_s": 2.0,
    "schedule.rest_after_trial": 1,
    "schedule.rest_s": 5.0,
    "trajectory.lead_in_s": 2.0,
}
