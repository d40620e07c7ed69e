"""Linearized MPC for the hybrid elbow (METHOD.md section 5), built once in CasADi. Pure.

Every solve linearizes the plant about the current state and input (A = ∂ẋ/∂x, B = ∂ẋ/∂u from
fesexo.dynamics), discretizes it exactly over T_s (zero-order hold, matrix exponential), and
solves one QP over the horizon in multiple-shooting form: states [θ, θ̇, e] with the leaky
integral e_i = λ e_(i−1) + T_s (θ_i − θ_d,i); inputs [τ_exo, τ_fes] with |τ_exo| ≤ τ_max and
R_tri(θ_d,i) ≤ τ_fes ≤ R_bi(θ_d,i); cost Σ Q (y − r)² + P e² + R_m u² + R Δu². When the tracking
error exceeds its threshold, the exo's input cost shifts toward the FES one, so accuracy is kept.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, cast

import casadi as ca
import numpy as np
from scipy.linalg import expm

from fesexo.dynamics import PlantParams, casadi_dynamics, casadi_linearization
from fesexo.protocol import MPCSettings

QP_SOLVERS: dict[str, dict[str, Any]] = {
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False},
    "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6}, "error_on_fail": False},
}


@dataclass
class MPCResult:
    tau_exo_nm: float
    tau_fes_nm: float
    solve_time_s: float
    success: bool


@dataclass
class LinearMPC:
    """One MPC instance per trial: call ``solve`` every T_s with the state and the reference ahead."""

    plant: PlantParams
    settings: MPCSettings
    with_fes: bool
    _u_prev: np.ndarray = field(default_factory=lambda: np.zeros(2))
    _e: float = 0.0
    _shift: float = 0.0
    _warm: np.ndarray | None = None

    def __post_init__(self) -> None:
        s, n = self.settings, self.settings.horizon
        self._f = casadi_dynamics(self.plant)
        self._jac = casadi_linearization(self.plant)
        nx, nu = 3, 2
        z = ca.SX.sym("z", (n + 1) * nx + n * nu)
        # parameters: x0 (3), u_prev (2), Ad (4), Bd (4), cd (2), theta_d (n+1), theta_dot_d (n+1), r_exo (1)
        p = ca.SX.sym("p", 3 + 2 + 4 + 4 + 2 + 2 * (n + 1) + 1)
        x = [z[k * nx : (k + 1) * nx] for k in range(n + 1)]
        u = [z[(n + 1) * nx + k * nu : (n + 1) * nx + (k + 1) * nu] for k in range(n)]
        x0, u_prev = p[0:3], p[3:5]
        ad, bd, cd = ca.reshape(p[5:9], 2, 2), ca.reshape(p[9:13], 2, 2), p[13:15]
        th_d, thd_d = p[15 : 16 + n], p[16 + n : 17 + 2 * n]
        r_exo = p[17 + 2 * n]
        lam, ts = s.forgetting_factor, s.sample_time_s
        g = [x[0] - x0]
        cost: Any = 0
        for k in range(n):
            nxt = ca.mtimes(ad, x[k][0:2]) + ca.mtimes(bd, u[k]) + cd
            g.append(x[k + 1][0:2] - nxt)
            g.append(x[k + 1][2] - (lam * x[k][2] + ts * (x[k + 1][0] - th_d[k + 1])))
            err, derr = x[k + 1][0] - th_d[k + 1], x[k + 1][1] - thd_d[k + 1]
            du = u[k] - (u_prev if k == 0 else u[k - 1])
            cost += s.q_theta * err**2 + s.q_theta_dot * derr**2 + s.p_integral * x[k + 1][2] ** 2
            cost += r_exo * u[k][0] ** 2 + s.r_m_fes * u[k][1] ** 2
            cost += s.r_du_exo * du[0] ** 2 + s.r_du_fes * du[1] ** 2
        problem: dict[str, Any] = {"x": z, "p": p, "f": cost, "g": ca.vertcat(*g)}
        if s.solver == "ipopt":
            opts = {
                "ipopt.print_level": 0,
                "print_time": False,
                "ipopt.sb": "yes",
                "ipopt.warm_start_init_point": "yes",
            }
            self._solver = ca.nlpsol("mpc", "ipopt", problem, cast(Any, opts))
        elif s.solver == "sqp":
            opts = {
                "qpsol": "qrqp",
                "qpsol_options": QP_SOLVERS["qrqp"],
                "print_time": False,
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
                "max_iter": 1,
                "error_on_fail": False,
            }
            self._solver = ca.nlpsol("mpc", "sqpmethod", problem, cast(Any, opts))
        else:
            self._solver = ca.qpsol("mpc", s.solver, problem, QP_SOLVERS[s.solver])
        self._ng = int(ca.vertcat(*g).shape[0])
        self._nz = int(z.shape[0])
        self._n, self._nx, self._nu = n, nx, nu

    def reset(self) -> None:
        self._u_prev, self._e, self._shift, self._warm = np.zeros(2), 0.0, 0.0, None

    def _discretize(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a, b = (np.asarray(m, dtype=float) for m in self._jac(x, u))
        f0 = np.asarray(self._f(x, u), dtype=float).ravel()
        c = f0 - a @ x - b @ u  # affine term of the linearization
        m = np.zeros((5, 5))
        m[:2, :2], m[:2, 2:4], m[:2, 4] = a, b, c
        e = expm(m * self.settings.sample_time_s)
        return e[:2, :2], e[:2, 2:4], e[:2, 4]

    def solve(
        self,
        theta_rad: float,
        theta_dot_rad_s: float,
        theta_d: np.ndarray,
        theta_dot_d: np.ndarray,
        fes_lo_nm: np.ndarray,
        fes_hi_nm: np.ndarray,
    ) -> MPCResult:
        """Inputs to apply now; references and FES bounds cover the N + 1 (N) samples ahead."""
        start = time.perf_counter()
        s, n = self.settings, self._n
        x_now = np.array([theta_rad, theta_dot_rad_s])
        self._e = s.forgetting_factor * self._e + s.sample_time_s * (theta_rad - float(theta_d[0]))
        ad, bd, cd = self._discretize(x_now, self._u_prev)
        error = abs(theta_rad - float(theta_d[0]))
        over = 1.0 if error > s.error_threshold_rad else 0.0
        self._shift += min(1.0, s.r_m_shift_rate * s.sample_time_s) * (over - self._shift)
        r_exo = s.r_m_exo * (1.0 - self._shift) + s.r_m_fes * self._shift if self.with_fes else 0.0
        params = np.concatenate(
            [
                [theta_rad, theta_dot_rad_s, self._e],
                self._u_prev,
                ad.ravel(order="F"),
                bd.ravel(order="F"),
                cd,
                theta_d,
                theta_dot_d,
                [r_exo],
            ]
        )
        lbz, ubz = np.full(self._nz, -np.inf), np.full(self._nz, np.inf)
        off = (n + 1) * self._nx
        lbz[off::2], ubz[off::2] = -s.tau_exo_max_nm, s.tau_exo_max_nm
        if self.with_fes:
            lbz[off + 1 :: 2], ubz[off + 1 :: 2] = np.minimum(fes_lo_nm, 0.0), np.maximum(fes_hi_nm, 0.0)
        else:
            lbz[off + 1 :: 2] = ubz[off + 1 :: 2] = 0.0
        args: dict[str, Any] = {"p": params, "lbx": lbz, "ubx": ubz, "lbg": 0.0, "ubg": 0.0}
        if self._warm is not None:
            args["x0"] = self._warm
        sol = self._solver(**args)
        z = np.asarray(sol["x"], dtype=float).ravel()
        success = bool(self._solver.stats().get("success", True))
        if not np.all(np.isfinite(z)):
            z = np.full(self._nz, np.nan)
        # shift the solution one stage for the next warm start
        states, inputs = z[:off].reshape(n + 1, 3), z[off:].reshape(n, 2)
        self._warm = np.concatenate(
            [np.vstack([states[1:], states[-1:]]).ravel(), np.vstack([inputs[1:], inputs[-1:]]).ravel()]
        )
        u0 = inputs[0]
        self._u_prev = np.nan_to_num(u0)
        return MPCResult(float(u0[0]), float(u0[1]), time.perf_counter() - start, success)
