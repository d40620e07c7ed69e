"""Maximum-torque map R(θ) of one muscle: Gaussian-process regression with a linear mean.

Kernel: constant × RBF + white noise on the residual of a linear fit (the explicit linear
basis). Stored as numbers only — training data, linear coefficients and fitted
hyperparameters — and rebuilt from them with the optimizer off, never unpickled.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

from fesexo.errors import SessionError


def _kernel(constant: float, length_scale_rad: float, noise: float, fixed: bool) -> Any:
    if fixed:
        return ConstantKernel(constant, "fixed") * RBF(length_scale_rad, "fixed") + WhiteKernel(
            noise, "fixed"
        )
    return ConstantKernel(constant, (1e-4, 1e2)) * RBF(length_scale_rad, (0.1, 10.0)) + WhiteKernel(
        noise, (1e-6, 1.0)
    )


@dataclass
class TorqueMap:
    """Signed maximum torque (N·m) a muscle gives at each elbow angle, with predictive std."""

    sign: float = 1.0
    theta_rad: list[float] = field(default_factory=list)
    max_torque_nm: list[float] = field(default_factory=list)
    slope_nm_per_rad: float = 0.0
    intercept_nm: float = 0.0
    constant: float = 1.0
    length_scale_rad: float = 1.0
    noise: float = 1e-2
    _gp: GaussianProcessRegressor | None = field(default=None, repr=False, compare=False)
    fit_notes: list[str] = field(default_factory=list, repr=False, compare=False)  # not stored

    def fit(self, theta_rad: np.ndarray, max_torque_nm: np.ndarray, seed: int = 0) -> TorqueMap:
        """Fit on signed max torques (biceps positive, triceps negative) measured at these angles."""
        x = np.asarray(theta_rad, dtype=float)
        y = np.asarray(max_torque_nm, dtype=float)
        self.theta_rad, self.max_torque_nm = x.tolist(), y.tolist()
        self.slope_nm_per_rad, self.intercept_nm = (float(v) for v in np.polyfit(x, y, 1))
        residual = y - (self.slope_nm_per_rad * x + self.intercept_nm)
        gp = GaussianProcessRegressor(
            _kernel(max(float(np.var(residual)), 1e-3), 0.5, 1e-2, fixed=False),
            normalize_y=False,
            n_restarts_optimizer=3,
            random_state=seed,
        )
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ConvergenceWarning)
            gp.fit(x[:, None], residual)
        # a hyperparameter at its bound is worth telling the operator, not a stray library warning
        self.fit_notes = [
            str(w.message).split(".")[0] for w in caught if issubclass(w.category, ConvergenceWarning)
        ]
        params = gp.kernel_.get_params()
        self.constant = float(params["k1__k1__constant_value"])
        self.length_scale_rad = float(params["k1__k2__length_scale"])
        self.noise = float(params["k2__noise_level"])
        self._gp = gp
        return self

    def _model(self) -> GaussianProcessRegressor:
        if self._gp is None:
            x = np.asarray(self.theta_rad, dtype=float)
            residual = np.asarray(self.max_torque_nm) - (self.slope_nm_per_rad * x + self.intercept_nm)
            gp = GaussianProcessRegressor(
                _kernel(self.constant, self.length_scale_rad, self.noise, fixed=True),
                optimizer=None,
                normalize_y=False,
            )
            self._gp = gp.fit(x[:, None], residual)
        return self._gp

    def predict(self, theta_rad: np.ndarray | float, return_std: bool = False) -> Any:
        """Mean signed max torque at these angles (and the predictive std of the mean, if asked)."""
        x = np.atleast_1d(np.asarray(theta_rad, dtype=float))
        mean, std = self._model().predict(x[:, None], return_std=True)
        mean = mean + self.slope_nm_per_rad * x + self.intercept_nm
        if return_std:
            return mean, std  # predictive std of a measurement at θ (white noise included)
        return mean

    def to_dict(self) -> dict[str, Any]:
        return {
            "sign": self.sign,
            "theta_rad": list(self.theta_rad),
            "max_torque_nm": list(self.max_torque_nm),
            "slope_nm_per_rad": self.slope_nm_per_rad,
            "intercept_nm": self.intercept_nm,
            "constant": self.constant,
            "length_scale_rad": self.length_scale_rad,
            "noise": self.noise,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TorqueMap:
        try:
            m = cls(
                sign=float(d["sign"]),
                theta_rad=[float(v) for v in np.atleast_1d(d["theta_rad"])],
                max_torque_nm=[float(v) for v in np.atleast_1d(d["max_torque_nm"])],
                slope_nm_per_rad=float(d["slope_nm_per_rad"]),
                intercept_nm=float(d["intercept_nm"]),
                constant=float(d["constant"]),
                length_scale_rad=float(d["length_scale_rad"]),
                noise=float(d["noise"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise SessionError(
                f"torque map is incomplete in the session file ({exc})",
                hint="redo the step: fesexo calibrate --step torque-map --redo",
            ) from exc
        if len(m.theta_rad) != len(m.max_torque_nm) or len(m.theta_rad) < 3:
            raise SessionError(
                "torque map training data is inconsistent in the session file",
                hint="redo the step: fesexo calibrate --step torque-map --redo",
            )
        return m
