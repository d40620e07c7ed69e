"""What FES delivers, estimated online: the muscles' torque and a gain per muscle on the calibrated map.

The calibrated model predicts each muscle's torque from the stimulation commanded: p_m = R_m(θ) a_m,
a_m the activation its delay and twitch dynamics give (fesexo.dynamics.Activation). What the arm did
says what the muscles delivered: from the plant model of docs/method.md §2,

    τ_fes = J θ̈ − J f(θ, θ̇, τ_exo)           f: the model's acceleration without FES

with θ̈ the derivative of the measured θ̇. Both sides pass through the same low-pass F(s) = ω²/(s + ω)²
(so θ̈ is never differentiated raw and the filter's lag cancels), and a recursive least-squares fit with
exponential forgetting per muscle finds the gain g_m in F[τ_fes] ≈ Σ g_m F[p_m]. Fatigue, a day's
drift of the recruitment and a calibration that was off all show as a gain ≠ 1. A muscle updates only
while its predicted torque is measurable (no forgetting, so no covariance wind-up, while it rests),
and the gain stays within [gain_min, gain_max]: the allocation divides by it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from fesexo.dynamics import Activation, MuscleDynamics, PlantParams, acceleration


@dataclass(frozen=True)
class EstimatorSettings:
    forgetting_time_s: float = 1.5  # memory of the fit, counted over the samples a muscle is active
    cutoff_hz: float = 3.0  # the low-pass on both sides of the regression
    excitation_nm: float = 0.05  # a muscle's filtered predicted torque above this updates its gain
    gain_min: float = 0.2
    gain_max: float = 3.0
    initial_variance: float = 0.05  # of each gain (1/(N·m)² units of the regression)


def _low_pass(cutoff_hz: float, dt_s: float) -> Activation:
    """F(s) = ω²/(s + ω)² (the activation dynamics' form, one period late: both sides alike)."""
    return Activation(MuscleDynamics(0.0, 1.0 / (2.0 * math.pi * cutoff_hz)), dt_s)


class FesGainEstimator:
    """Per-sample estimate of the FES torque delivered and of each muscle's gain (biceps, triceps)."""

    def __init__(self, plant: PlantParams, dt_s: float, settings: EstimatorSettings | None = None) -> None:
        s = settings or EstimatorSettings()
        self.settings, self.plant, self.dt_s = s, plant, dt_s
        self._forgetting = math.exp(-dt_s / s.forgetting_time_s)
        self._velocity = _low_pass(s.cutoff_hz, dt_s)
        self._model = _low_pass(s.cutoff_hz, dt_s)
        self._predicted = (_low_pass(s.cutoff_hz, dt_s), _low_pass(s.cutoff_hz, dt_s))
        self.gains = [1.0, 1.0]
        self._variance = [s.initial_variance, s.initial_variance]
        self._started = False
        self.delivered_nm = 0.0

    def update(
        self, theta_rad: float, theta_dot_rad_s: float, tau_exo_nm: float, predicted_bi_nm: float,
        predicted_tri_nm: float,
    ) -> None:  # fmt: skip
        """One loop sample: the measured joint, the exo torque the drive reports, and each muscle's
        torque the calibrated model predicts at unit gain (signed: triceps ≤ 0)."""
        p = self.plant
        j = p.inertia_kgm2
        model_acc = acceleration(theta_rad, theta_dot_rad_s, tau_exo_nm, 0.0, p)
        if not self._started:  # start the filters at the first sample's values, not from zero
            self._velocity.settle(theta_dot_rad_s)
            self._model.settle(model_acc)
            self._started = True
        self._velocity.step(theta_dot_rad_s)
        # F[J θ̈ − J f]: the filtered acceleration is the rate of the filtered velocity
        measured = j * (self._velocity.rate_per_s - self._model.step(model_acc))
        phi = (self._predicted[0].step(predicted_bi_nm), self._predicted[1].step(predicted_tri_nm))
        s, g, var = self.settings, self.gains, self._variance
        for m in (0, 1):
            x = phi[m]
            if abs(x) < s.excitation_nm:
                continue
            target = measured - g[1 - m] * phi[1 - m]  # what this muscle delivered, the other's removed
            v = var[m] / self._forgetting
            k = v * x / (1.0 + x * v * x)
            g[m] = min(max(g[m] + k * (target - g[m] * x), s.gain_min), s.gain_max)
            var[m] = min((1.0 - k * x) * v, s.initial_variance)
        self.delivered_nm = g[0] * predicted_bi_nm + g[1] * predicted_tri_nm
