"""Gravity model of the relaxed arm: τ_hold = M sin(θ − θ_rest), fitted by nonlinear least squares."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from fesexo.errors import SessionError


@dataclass
class GravityModel:
    """Estimator of M (N·m) and θ_rest (rad) from steady holding torques at several angles."""

    gravity_gain_nm: float = float("nan")
    theta_rest_rad: float = float("nan")
    r2: float = float("nan")
    residual_rms_nm: float = float("nan")

    def fit(self, theta_rad: np.ndarray, tau_hold_nm: np.ndarray) -> GravityModel:
        theta = np.asarray(theta_rad, dtype=float)
        tau = np.asarray(tau_hold_nm, dtype=float)
        if theta.shape != tau.shape or theta.size < 3:
            raise ValueError("need at least 3 (angle, torque) pairs of equal length")

        def residual(p: np.ndarray) -> np.ndarray:
            return p[0] * np.sin(theta - p[1]) - tau

        # start from the linear least-squares solution of a sin θ + b cos θ = τ
        basis = np.column_stack([np.sin(theta), np.cos(theta)])
        (a, b), *_ = np.linalg.lstsq(basis, tau, rcond=None)
        start = np.array([max(math.hypot(a, b), 1e-3), math.atan2(-b, a)])
        sol = least_squares(residual, start, bounds=([0.0, -math.pi], [50.0, math.pi]))
        self.gravity_gain_nm, self.theta_rest_rad = float(sol.x[0]), float(sol.x[1])
        res = residual(sol.x)
        self.residual_rms_nm = float(np.sqrt(np.mean(res**2)))
        total = float(np.sum((tau - tau.mean()) ** 2))
        self.r2 = 1.0 - float(np.sum(res**2)) / total if total > 0 else 0.0
        return self

    def predict(self, theta_rad: np.ndarray | float) -> np.ndarray:
        """Holding torque the exo needs at these angles (N·m)."""
        return self.gravity_gain_nm * np.sin(np.asarray(theta_rad, dtype=float) - self.theta_rest_rad)

    def acceptable(self, r2_min: float) -> bool:
        return bool(np.isfinite(self.r2) and self.r2 >= r2_min)

    def to_dict(self) -> dict[str, float]:
        return {
            "gravity_gain_nm": self.gravity_gain_nm,
            "theta_rest_rad": self.theta_rest_rad,
            "r2": self.r2,
            "residual_rms_nm": self.residual_rms_nm,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GravityModel:
        try:
            return cls(
                **{k: float(d[k]) for k in ("gravity_gain_nm", "theta_rest_rad", "r2", "residual_rms_nm")}
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise SessionError(
                f"gravity fit is incomplete in the session file ({exc})",
                hint="redo the step: fesexo calibrate --step gravity --redo",
            ) from exc
