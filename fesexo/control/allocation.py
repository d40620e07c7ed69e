"""FES allocation: activations α (biceps, triceps) whose torque R(θ)·α gives a demanded τ_fes.

Minimizes J = c1 ‖α‖² + c2 (R α − τ)² + c3 Σ k(α_i) with k = α² below 0, (1 − α)² above 1,
by a quasi-Newton method (BFGS with the analytic gradient and a backtracking line search),
warm-started from the last α, then polished exactly over the activations inside the box.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ARMIJO = 1e-4  # sufficient-decrease constant of the backtracking line search


@dataclass
class FesAllocator:
    """Two activations, solved every FES period inside the 1 kHz loop: a 2-D BFGS on Python floats
    (scipy.optimize.minimize costs ~2 ms a call here, which would break the loop's deadlines)."""

    c1: float
    c2: float
    c3: float
    max_iterations: int = 50
    alpha: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def cost(self, a0: float, a1: float, r0: float, r1: float, tau: float) -> tuple[float, float, float]:
        """J and its gradient at α = (a0, a1)."""
        miss = r0 * a0 + r1 * a1 - tau
        k0 = a0 if a0 < 0.0 else (a0 - 1.0 if a0 > 1.0 else 0.0)
        k1 = a1 if a1 < 0.0 else (a1 - 1.0 if a1 > 1.0 else 0.0)
        value = self.c1 * (a0 * a0 + a1 * a1) + self.c2 * miss * miss + self.c3 * (k0 * k0 + k1 * k1)
        g0 = 2.0 * (self.c1 * a0 + self.c2 * miss * r0 + self.c3 * k0)
        g1 = 2.0 * (self.c1 * a1 + self.c2 * miss * r1 + self.c3 * k1)
        return value, g0, g1

    def __call__(self, r_biceps_nm: float, r_triceps_nm: float, tau_fes_nm: float) -> np.ndarray:
        """Activations in [0, 1] (biceps, triceps) for the demanded FES torque at this angle."""
        r0, r1, tau = float(r_biceps_nm), float(r_triceps_nm), float(tau_fes_nm)
        a0, a1 = float(self.alpha[0]), float(self.alpha[1])  # warm start
        f, g0, g1 = self.cost(a0, a1, r0, r1, tau)
        # inverse-Hessian estimate, started from the curvature of the quadratic part
        h = 1.0 / (2.0 * (self.c1 + self.c2 * (r0 * r0 + r1 * r1)))
        h00, h01, h11 = h, 0.0, h
        gtol = 1e-9 * (1.0 + self.c2 * abs(tau) * max(abs(r0), abs(r1)))
        for _ in range(self.max_iterations):
            if max(abs(g0), abs(g1)) <= gtol:
                break
            p0, p1 = -(h00 * g0 + h01 * g1), -(h01 * g0 + h11 * g1)
            slope = g0 * p0 + g1 * p1
            if slope >= 0.0:  # not a descent direction: restart from steepest descent
                h00, h01, h11 = h, 0.0, h
                p0, p1 = -h * g0, -h * g1
                slope = g0 * p0 + g1 * p1
            step = 1.0
            for _ in range(40):
                n0, n1 = a0 + step * p0, a1 + step * p1
                fn, q0, q1 = self.cost(n0, n1, r0, r1, tau)
                if fn <= f + ARMIJO * step * slope:
                    break
                step *= 0.5
            s0, s1, y0, y1 = n0 - a0, n1 - a1, q0 - g0, q1 - g1
            a0, a1, f, g0, g1 = n0, n1, fn, q0, q1
            sy = s0 * y0 + s1 * y1
            if sy > 1e-18:  # BFGS update of the inverse Hessian: H ← (I − ρsyᵀ) H (I − ρysᵀ) + ρssᵀ
                rho = 1.0 / sy
                hy0, hy1 = h00 * y0 + h01 * y1, h01 * y0 + h11 * y1
                yhy = y0 * hy0 + y1 * hy1
                c = rho * rho * yhy + rho
                h00 += c * s0 * s0 - 2.0 * rho * hy0 * s0
                h01 += c * s0 * s1 - rho * (hy0 * s1 + hy1 * s0)
                h11 += c * s1 * s1 - 2.0 * rho * hy1 * s1
        self.alpha = self._polish(min(max(a0, 0.0), 1.0), min(max(a1, 0.0), 1.0), r0, r1, tau)
        return self.alpha

    def _polish(self, a0: float, a1: float, r0: float, r1: float, tau: float) -> np.ndarray:
        """The soft box penalty lets the optimum lean slightly outside [0, 1] (an opposing muscle
        'pulling negative'); clipping that alone loses torque. Keep the clipped activations at their
        bounds and solve the remaining quadratic c1‖α‖² + c2 (Rα − τ)² exactly over the free ones."""
        c1, c2 = self.c1, self.c2
        for _ in range(2):
            free0, free1 = 0.0 < a0 < 1.0, 0.0 < a1 < 1.0
            if free0 and free1:
                # (c1 I + c2 r rᵀ) α = c2 r τ  →  α = c2 τ r / (c1 + c2 ‖r‖²)
                scale = c2 * tau / (c1 + c2 * (r0 * r0 + r1 * r1))
                n0, n1 = min(max(scale * r0, 0.0), 1.0), min(max(scale * r1, 0.0), 1.0)
            elif free0:
                n0, n1 = min(max(c2 * r0 * (tau - r1 * a1) / (c1 + c2 * r0 * r0), 0.0), 1.0), a1
            elif free1:
                n0, n1 = a0, min(max(c2 * r1 * (tau - r0 * a0) / (c1 + c2 * r1 * r1), 0.0), 1.0)
            else:
                break
            if abs(n0 - a0) <= 1e-12 and abs(n1 - a1) <= 1e-12:
                break
            a0, a1 = n0, n1
        return np.array([a0, a1])

    def reset(self) -> None:
        self.alpha = np.zeros(2)
