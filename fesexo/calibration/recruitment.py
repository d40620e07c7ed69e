"""Recruitment curves by the deconvolved-ramp method (Durfee & MacLean 1989).

The torque a muscle gives while the pulse width ramps is its static recruitment torque seen
through the muscle's activation dynamics H(s) = ω²/(s + ω)² (ω = 1/T_p) and a transport delay.
Dividing the ramp torque's spectrum by H (after a Butterworth-shaped low-pass) recovers the
static torque at each instantaneous pulse width; a bounded sigmoid fit to those pairs is the
recruitment curve. T_p and the delay come from fitting the same model to the responses to the
short trains (a 200 ms train is not an impulse, so its peak time is not T_p).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import cont2discrete, lfilter

from fesexo.errors import SessionError
from fesexo.protocol import RecruitmentCalibration

_US = 1e6  # fitting works in µs for conditioning; results are stored in SI


def step_response(t_s: np.ndarray, time_to_peak_s: float) -> np.ndarray:
    """Unit step response of ω²/(s + ω)²: 1 − (1 + ωt) e^(−ωt) for t ≥ 0."""
    w = 1.0 / time_to_peak_s
    t = np.maximum(np.asarray(t_s, dtype=float), 0.0)
    return 1.0 - (1.0 + w * t) * np.exp(-w * t)


def train_response(
    t_s: np.ndarray, amplitude: float, delay_s: float, time_to_peak_s: float, train_s: float
) -> np.ndarray:
    """Model response to a rectangular stimulus train starting at t = 0."""
    return amplitude * (
        step_response(t_s - delay_s, time_to_peak_s) - step_response(t_s - delay_s - train_s, time_to_peak_s)
    )


def fit_twitch(t_s: np.ndarray, torque_nm: np.ndarray, train_s: float) -> tuple[float, float, float]:
    """(amplitude, delay, T_p) of one train's response (t = 0 at the train's start)."""
    peak = float(np.max(torque_nm))

    def residual(p: np.ndarray) -> np.ndarray:
        return train_response(t_s, p[0], p[1], p[2], train_s) - torque_nm

    best = None
    for tp0 in (0.06, 0.1, 0.15):
        sol = least_squares(
            residual, [max(peak, 1e-3), 0.03, tp0], bounds=([0.0, 0.0, 0.02], [50.0, 0.15, 0.5])
        )
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    return float(best.x[0]), float(best.x[1]), float(best.x[2])


def deconvolve(
    torque_nm: np.ndarray,
    dt_s: float,
    time_to_peak_s: float,
    delay_s: float,
    cutoff_hz: float,
    order: int,
    padding_factor: int,
) -> np.ndarray:
    """Static torque behind a measured torque: low-pass, divide by H(j2πf) e^(−j2πf d), invert."""
    n = len(torque_nm)
    n_fft = int(2 ** math.ceil(math.log2(max(n * padding_factor, 2))))
    spectrum = np.fft.rfft(torque_nm, n_fft)
    f = np.fft.rfftfreq(n_fft, dt_s)
    lowpass = 1.0 / (1.0 + (f / cutoff_hz) ** (2 * order))
    w = 1.0 / time_to_peak_s
    s = 2j * np.pi * f
    plant = w * w / (s + w) ** 2 * np.exp(-s * delay_s)
    return np.fft.irfft(spectrum * lowpass / plant, n_fft)[:n]


def _sigmoid_us(x_us: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    return a / (1.0 + np.exp(-b * (x_us - c))) - a / (1.0 + np.exp(b * c))


THRESHOLD_BELOW_PW_MIN_S = 10e-6  # how far below pw_min the true zero-torque threshold may lie
SIGMOID_PARAMETERS = 4  # a, b, c and the threshold p0: a ramp over fewer pulse widths cannot fix them


def fit_sigmoid(
    pw_s: np.ndarray, torque_nm: np.ndarray, pw_min_s: float, pw_max_s: float
) -> tuple[float, float, float, float, float]:
    """Bounded least-squares fit of the recruitment sigmoid T(pw − p0), p0 ≤ pw_min the threshold.

    The threshold is free (up to 10 µs below pw_min) because pw_min may be the device's smallest
    pulse width rather than the muscle's threshold. Returns (a N·m, b 1/s, c s, p0 s, rms N·m).

    A ramp repeats each pulse width many times (the stimulator's 1 µs steps: a few dozen values in
    16 000 samples), so the fit runs on each pulse width's mean torque weighted by √(its count): the
    same sum of squares less a constant (the scatter about each mean), so the same minimum, at a
    fraction of the cost.
    """
    pw_us = np.asarray(pw_s) * _US
    y = np.asarray(torque_nm, dtype=float)
    lo_us, hi_us = pw_min_s * _US, pw_max_s * _US
    keep = pw_us >= lo_us - 1e-9
    pw_us, y = pw_us[keep], y[keep]
    span = hi_us - lo_us
    levels_us, level_of, count = np.unique(pw_us, return_inverse=True, return_counts=True)
    level_mean = np.bincount(level_of, weights=y) / count
    weight = np.sqrt(count)

    def model(p: np.ndarray, x_pw: np.ndarray) -> np.ndarray:
        a, b, c, p0 = p
        return np.where(x_pw > p0, _sigmoid_us(x_pw - p0, a, b, c), 0.0)

    def residual(p: np.ndarray) -> np.ndarray:
        return model(p, pw_us) - y

    def level_residual(p: np.ndarray) -> np.ndarray:
        return weight * (model(p, levels_us) - level_mean)

    top = max(float(np.percentile(y, 99)), 1e-3)
    best = None
    lower = [1e-4, 1e-3, -span, lo_us - THRESHOLD_BELOW_PW_MIN_S * _US]
    upper = [20 * top + 1.0, 5.0, 2 * span + THRESHOLD_BELOW_PW_MIN_S * _US, lo_us]
    for b0 in (0.1, 0.3, 0.8):
        for c0 in (0.3 * span, 0.5 * span, 0.8 * span):
            for shift in (0.0, 3.0):
                start = np.clip([1.2 * top, b0, c0 + shift, lo_us - shift], lower, upper)
                sol = least_squares(level_residual, start, bounds=(lower, upper))
                if best is None or sol.cost < best.cost:
                    best = sol
    assert best is not None
    a, b, c, p0 = best.x
    rms = float(np.sqrt(np.mean(residual(best.x) ** 2)))
    return float(a), float(b) * _US, float(c) / _US, float(p0) / _US, rms


@dataclass
class RecruitmentCurve:
    """A muscle's recruitment curve: pulse width (s) ⇄ activation (1 at pw_max), with its provenance."""

    pw_min_s: float = float("nan")
    pw_max_s: float = float("nan")
    current_a: float = float("nan")
    time_to_peak_s: float = float("nan")
    delay_s: float = float("nan")
    a_nm: float = float("nan")
    b_per_s: float = float("nan")
    c_s: float = float("nan")
    threshold_s: float = float("nan")
    fit_rms_nm: float = float("nan")
    time_to_peak_measured: list[float] = field(default_factory=list)

    def fit(self, pw_s: np.ndarray, static_torque_nm: np.ndarray) -> RecruitmentCurve:
        """Fit the sigmoid to (pulse width, static torque) pairs within [pw_min, pw_max]."""
        self.a_nm, self.b_per_s, self.c_s, self.threshold_s, self.fit_rms_nm = fit_sigmoid(
            pw_s, static_torque_nm, self.pw_min_s, self.pw_max_s
        )
        return self

    def _torque(self, x_s: np.ndarray) -> np.ndarray:
        return _sigmoid_us(np.asarray(x_s) * _US, self.a_nm, self.b_per_s / _US, self.c_s * _US)

    def full_torque_nm(self) -> float:
        """Static torque at pw_max during the ramps (the curve's scale)."""
        return float(self._torque(np.array(self.pw_max_s - self.threshold_s)))

    def predict(self, pw_s: np.ndarray | float) -> np.ndarray:
        """Activation at these pulse widths: 0 below pw_min, 1 at pw_max."""
        pw = np.asarray(pw_s, dtype=float)
        x = pw - self.threshold_s
        return np.where((pw >= self.pw_min_s) & (x > 0.0), self._torque(x) / self.full_torque_nm(), 0.0)

    def inverse(self, activation: np.ndarray | float) -> np.ndarray | float:
        """Pulse width (s) that gives these activations; 0 for none, at most pw_max, NaN for NaN (a
        NaN activation is not turned into stimulation: the supervisor stops on the NaN)."""
        if np.ndim(activation) == 0:
            return self._inverse_one(float(activation))  # the 1 kHz loop's case, on floats
        return np.vectorize(lambda x: self._inverse_one(float(x)), otypes=[float])(activation)

    def _inverse_one(self, alpha: float) -> float:
        if alpha != alpha:
            return math.nan
        if alpha <= 0.0:
            return 0.0
        a, b, c = self.a_nm, self.b_per_s / _US, self.c_s * _US
        y = min(alpha, 1.0) * self.full_torque_nm() + a / (1.0 + math.exp(b * c))
        ratio = a / y - 1.0
        pw = self.pw_max_s
        if ratio > 0.0 and b != 0.0:  # otherwise the curve reaches y nowhere below pw_max
            pw = min(self.threshold_s + (c - math.log(ratio) / b) / _US, pw)
        # at or below pw_min the muscle is not stimulated at all (the curve is not known there)
        return 0.0 if pw <= self.pw_min_s else pw

    def activation_response(self, pw_s: np.ndarray, dt_s: float) -> np.ndarray:
        """Activation the model predicts for a pulse-width series starting at rest: recruitment,
        transport delay, then ω²/(s + ω)² (exact zero-order-hold discretization)."""
        u = self.predict(np.asarray(pw_s, dtype=float))
        shift = round(self.delay_s / dt_s)
        u = np.concatenate([np.zeros(shift), u[: len(u) - shift]]) if shift else u
        w = 1.0 / self.time_to_peak_s
        (num, den, _dt) = cont2discrete(([w * w], [1.0, 2.0 * w, w * w]), dt_s, method="zoh")
        return lfilter(np.ravel(num), den, u)

    def to_dict(self) -> dict[str, Any]:
        return {
            "pw_min_s": self.pw_min_s,
            "pw_max_s": self.pw_max_s,
            "current_a": self.current_a,
            "time_to_peak_s": self.time_to_peak_s,
            "delay_s": self.delay_s,
            "a_nm": self.a_nm,
            "b_per_s": self.b_per_s,
            "c_s": self.c_s,
            "threshold_s": self.threshold_s,
            "fit_rms_nm": self.fit_rms_nm,
            "time_to_peak_measured": list(self.time_to_peak_measured),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RecruitmentCurve:
        try:
            scalars = {
                k: float(d[k])
                for k in (
                    "pw_min_s",
                    "pw_max_s",
                    "current_a",
                    "time_to_peak_s",
                    "delay_s",
                    "a_nm",
                    "b_per_s",
                    "c_s",
                    "threshold_s",
                    "fit_rms_nm",
                )
            }
            measured = [float(v) for v in np.atleast_1d(d.get("time_to_peak_measured", []))]
        except (KeyError, TypeError, ValueError) as exc:
            raise SessionError(
                f"recruitment curve is incomplete in the session file ({exc})",
                hint="redo the step: fesexo calibrate --step recruitment --redo",
            ) from exc
        return cls(**scalars, time_to_peak_measured=measured)


def stimulation_ceilings(curves: dict[str, RecruitmentCurve]) -> tuple[dict[str, float], dict[str, float]]:
    """The subject's own ceilings found by calibration, per muscle: (largest pulse width the subject
    accepted, s; current the curve was measured at, A). The supervisor enforces both."""
    return {m: c.pw_max_s for m, c in curves.items()}, {m: c.current_a for m, c in curves.items()}


@dataclass
class SequenceAnalysis:
    """What the deconvolved-ramp method found in one muscle's sequence (for storage and plots)."""

    curve: RecruitmentCurve
    ramp_pw_s: np.ndarray
    ramp_static_nm: np.ndarray
    ramp_raw_nm: np.ndarray


def analyse_sequence(
    t_s: np.ndarray,
    pw_s: np.ndarray,
    tau_exo_nm: np.ndarray,
    events: list[tuple[str, float, float]],
    sign: float,
    pw_min_s: float,
    pw_max_s: float,
    current_a: float,
    settings: RecruitmentCalibration,
) -> SequenceAnalysis:
    """Time-to-peak from the trains, deconvolution of the ramps, sigmoid fit; the raw ramp torque is kept
    beside the deconvolved one so the two can be compared."""
    dt = float(t_s[1] - t_s[0])
    s = settings

    def signal(start: float, end: float) -> tuple[np.ndarray, np.ndarray]:
        base = tau_exo_nm[(t_s >= start - s.baseline_window_s) & (t_s < start)]
        window = (t_s >= start) & (t_s < end)
        return t_s[window] - start, -sign * (tau_exo_nm[window] - float(np.mean(base)))

    fits = []
    for kind, start, duration in events:
        if kind == "impulse":
            rel_t, torque = signal(start, start + s.impulse_interval_s - s.baseline_window_s)
            fits.append(fit_twitch(rel_t, torque, duration))
    tps = [tp for _, _, tp in fits]
    time_to_peak = float(np.mean(tps)) if tps else s.time_to_peak_default_s
    if not s.time_to_peak_min_s <= time_to_peak <= s.time_to_peak_max_s:
        time_to_peak = s.time_to_peak_default_s
    delay = float(np.mean([d for _, d, _ in fits])) if fits else 0.0

    pws, static, raw = [], [], []
    for kind, start, duration in events:
        if kind != "ramp":
            continue
        rel_t, torque = signal(start, start + duration + s.ramp_rest_s - s.baseline_window_s)
        deconvolved = deconvolve(
            torque, dt, time_to_peak, delay, s.lowpass_cutoff_hz, s.lowpass_order, s.fft_padding_factor
        )
        during = rel_t < duration
        pw_window = pw_s[(t_s >= start) & (t_s < start + duration + s.ramp_rest_s - s.baseline_window_s)]
        pws.append(pw_window[during])
        static.append(deconvolved[during])
        raw.append(torque[during])
    pw_all, static_all, raw_all = np.concatenate(pws), np.concatenate(static), np.concatenate(raw)
    curve = RecruitmentCurve(
        pw_min_s, pw_max_s, current_a, time_to_peak, delay, time_to_peak_measured=tps
    ).fit(pw_all, static_all)
    return SequenceAnalysis(curve, pw_all, static_all, raw_all)
