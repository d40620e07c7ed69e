"""FES allocation: activations α (biceps, triceps) whose torque R(θ)·α gives a demanded τ_fes.

Minimizes J = c1 ‖α‖² + c2 (R α − τ)² + c3 Σ k(α_i) with k = α² below 0, (1 − α)² above 1,
by a quasi-Newton method (BFGS with the analytic gradient), warm-started from the last α.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize


@dataclass
class FesAllocator:
    c1: float
    c2: float
    c3: float
    max_iterations: int = 50
    alpha: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def cost(self, alpha: np.ndarray, r: np.ndarray, tau: float) -> tuple[float, np.ndarray]:
        miss = float(r @ alpha) - tau
        low = np.minimum(alpha, 0.0)
        high = np.maximum(alpha - 1.0, 0.0)
        value = self.c1 * float(alpha @ alpha) + self.c2 * miss**2 + self.c3 * float(low @ low + high @ high)
        grad = 2.0 * self.c1 * alpha + 2.0 * self.c2 * miss * r + 2.0 * self.c3 * (low + high)
        return value, grad

    def __call__(self, r_biceps_nm: float, r_triceps_nm: float, tau_fes_nm: float) -> np.ndarray:
        """Activations in [0, 1] (biceps, triceps) for the demanded FES torque at this angle."""
        r = np.array([r_biceps_nm, r_triceps_nm])
        sol = minimize(
            self.cost,
            self.alpha,
            args=(r, tau_fes_nm),
            jac=True,
            method="BFGS",
            options={"maxiter": self.max_iterations, "gtol": 1e-9},
        )
        self.alpha = self._polish(np.clip(sol.x, 0.0, 1.0), r, tau_fes_nm)
        return self.alpha

    def _polish(self, alpha: np.ndarray, r: np.ndarray, tau: float) -> np.ndarray:
        """The soft box penalty lets the optimum lean slightly outside [0, 1] (an opposing muscle
        'pulling negative'); clipping that alone loses torque. Keep the clipped activations at their
        bounds and solve the remaining quadratic c1‖α‖² + c2 (Rα − τ)² exactly over the free ones."""
        for _ in range(len(alpha)):
            free = (alpha > 0.0) & (alpha < 1.0)
            if not free.any():
                break
            rf = r[free]
            rest = tau - float(r[~free] @ alpha[~free])
            lhs = self.c1 * np.eye(int(free.sum())) + self.c2 * np.outer(rf, rf)
            solved = np.clip(np.linalg.solve(lhs, self.c2 * rf * rest), 0.0, 1.0)
            if np.allclose(solved, alpha[free], atol=1e-12):
                break
            alpha = alpha.copy()
            alpha[free] = solved
        return alpha

    def reset(self) -> None:
        self.alpha = np.zeros(2)
