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

Optionally (``model_error_time_s`` > 0) the same residual also carries the plant model's own error, the
torque a gravity model with M and θ_rest off misses: M' sin(θ − θ') − M sin(θ − θ_rest) is exactly
a sin θ + b cos θ. A second recursive fit with its own memory finds (a, b) from F[τ_fes] −
Σ g_m F[p_m] against F[sin θ], F[cos θ] while the muscles' predicted torque is small (``quiet_nm``:
there the error cannot be mistaken for them), and the gains then fit what is left: one estimator per
parameter group, each updated with the other's latest value, each with its own forgetting (as
Vahidi, Stefanopoulou & Peng estimate a vehicle's mass and the road's grade, Veh Syst Dyn 43:31,
2005). Without it the model's error lands in the gains, which it biases by ΔG(θ)/(R_m(θ) a_m): a
different bias at every angle and activation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fesexo.dynamics import Activation, MuscleDynamics, PlantParams, acceleration


@dataclass(frozen=True)
class EstimatorSettings:
    forgetting_time_s: float = 1.5  # memory of the fit, counted over the samples a muscle is active
    cutoff_hz: float = 3.0  # the low-pass on both sides of the regression
    excitation_nm: float = 0.05  # a muscle's filtered predicted torque above this updates its gain
    gain_min: float = 0.2
    gain_max: float = 3.0
    initial_variance: float = 0.05  # of each gain (1/(N·m)² units of the regression)
    model_error_time_s: float = 0.0  # memory of the plant model's error a sin θ + b cos θ (0: not estimated)
    model_error_variance: float = 0.05  # of a and b (N·m)²
    quiet_nm: float = 0.3  # the model's error is learned while the muscles' predicted torque is below this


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
        # the plant model's error a sin θ + b cos θ: a 2-D fit with its own memory (see the module)
        self.model_error = [0.0, 0.0]
        self._error_forgetting = math.exp(-dt_s / s.model_error_time_s) if s.model_error_time_s > 0 else 0.0
        self._error_p = [[s.model_error_variance, 0.0], [0.0, s.model_error_variance]]
        self._sin, self._cos = _low_pass(s.cutoff_hz, dt_s), _low_pass(s.cutoff_hz, dt_s)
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
            self._sin.settle(math.sin(theta_rad))
            self._cos.settle(math.cos(theta_rad))
            self._started = True
        self._velocity.step(theta_dot_rad_s)
        # F[J θ̈ − J f]: the filtered acceleration is the rate of the filtered velocity
        measured = j * (self._velocity.rate_per_s - self._model.step(model_acc))
        phi = (self._predicted[0].step(predicted_bi_nm), self._predicted[1].step(predicted_tri_nm))
        s, g, var = self.settings, self.gains, self._variance
        missed = 0.0
        if self._error_forgetting > 0.0:  # only then the model's error is estimated (see the module)
            psi = (self._sin.step(math.sin(theta_rad)), self._cos.step(math.cos(theta_rad)))
            if abs(phi[0]) + abs(phi[1]) < s.quiet_nm:
                self._update_model_error(measured - g[0] * phi[0] - g[1] * phi[1], psi)
            c = self.model_error
            missed = c[0] * psi[0] + c[1] * psi[1]
        for m in (0, 1):
            x = phi[m]
            if abs(x) < s.excitation_nm:
                continue
            target = measured - missed - g[1 - m] * phi[1 - m]  # this muscle's, the other's removed
            v = var[m] / self._forgetting
            k = v * x / (1.0 + x * v * x)
            g[m] = min(max(g[m] + k * (target - g[m] * x), s.gain_min), s.gain_max)
            var[m] = min((1.0 - k * x) * v, s.initial_variance)
        self.delivered_nm = g[0] * predicted_bi_nm + g[1] * predicted_tri_nm

    def _update_model_error(self, target: float, psi: tuple[float, float]) -> None:
        """One step of the (a, b) fit against the filtered (sin θ, cos θ), covariance kept at or below
        its prior."""
        lam, c, pm = self._error_forgetting, self.model_error, self._error_p
        h0, h1 = psi
        p00, p01, p11 = pm[0][0] / lam, pm[0][1] / lam, pm[1][1] / lam
        ph0, ph1 = p00 * h0 + p01 * h1, p01 * h0 + p11 * h1
        denom = 1.0 + h0 * ph0 + h1 * ph1
        k0, k1 = ph0 / denom, ph1 / denom
        miss = target - (c[0] * h0 + c[1] * h1)
        c[0] += k0 * miss
        c[1] += k1 * miss
        cap = self.settings.model_error_variance
        p00, p01, p11 = p00 - k0 * ph0, p01 - k0 * ph1, p11 - k1 * ph1
        scale = min(1.0, cap / max(p00, p11, 1e-300))  # no wind-up beyond the prior
        pm[0][0], pm[0][1], pm[1][0], pm[1][1] = p00 * scale, p01 * scale, p01 * scale, p11 * scale

    def model_error_nm(self, theta_rad: np.ndarray) -> np.ndarray:
        """The torque the plant model misses at these angles, as estimated now."""
        return self.model_error[0] * np.sin(theta_rad) + self.model_error[1] * np.cos(theta_rad)
