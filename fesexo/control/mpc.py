"""Linearized MPC for the hybrid elbow (docs/method.md §5), built once in CasADi. Pure.

Every solve linearizes the plant about the current state and input (A = ∂ẋ/∂x, B = ∂ẋ/∂u from
fesexo.dynamics), discretizes it exactly over T_s (zero-order hold, matrix exponential), and
solves one QP over the horizon — in multiple-shooting form for the sparse solvers, condensed
(states eliminated) for the dense default, DAQP — with states [θ, θ̇, e], the leaky
integral e_i = λ e_(i−1) + T_s (θ_i − θ_d,i); inputs [τ_exo, τ_fes] with |τ_exo| ≤ τ_max and
R_tri(θ_d,i) ≤ τ_fes ≤ R_bi(θ_d,i); cost Σ Q (y − r)² + P e² + R_m u² + R Δu². When the tracking
error exceeds its threshold, the exo's input cost shifts toward the FES one, so accuracy is kept.

Linearization, discretization, bounds, the solve and the warm-start shift are one
CasADi function of one vector to one vector: converting arguments between numpy and CasADi costs
more than a small QP (docs/mpc.md), so a solve crosses that boundary once each way.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import casadi as ca
import numpy as np

from fesexo.dynamics import PlantParams, casadi_dynamics, casadi_linearization
from fesexo.protocol import MPCSettings

QP_SOLVERS: dict[str, dict[str, Any]] = {
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False},
    "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6}, "error_on_fail": False},
    "daqp": {"error_on_fail": False},
}
# dense active-set solvers: given the condensed QP (inputs only, strictly convex, box bounds)
CONDENSED_SOLVERS = frozenset({"daqp"})
# the solve's CasADi functions evaluate each common subexpression once (CasADi's cse): the condensed QP's
# 13 140 operations become 6 693, 20 µs less a solve, and the values are the same bit for bit (the same
# operations, in the same order, on the same numbers)
FUNCTION_OPTIONS: dict[str, Any] = {"cse": True}
# a returned plan whose constraints are violated by more than this (rad, rad/s) counts as failed
FEASIBILITY_TOL = 1e-4
_NX, _NU = 3, 2


@dataclass
class MPCResult:
    tau_exo_nm: float
    tau_fes_nm: float
    solve_time_s: float  # the host's computation time of this solve
    success: bool
    latency_s: float = math.nan  # from the request to the sample the result takes effect at
    cost_shift: float = 0.0  # how far the input cost has shifted toward the exo (0 … 1)
    alpha: tuple[float, float] | None = None  # activations to command now (biceps, triceps), if planned


def _expm(m: ca.SX, order: int = 10, squarings: int = 4) -> ca.SX:
    """exp(m) by scaled Taylor series and squaring, exact to rounding for ‖m‖ ≲ 2 (m is ≤ T_s A)."""
    scaled = m / 2.0**squarings
    term, total = ca.SX.eye(m.shape[0]), ca.SX.eye(m.shape[0])
    for i in range(1, order + 1):
        term = ca.mtimes(term, scaled) / i
        total = total + term
    for _ in range(squarings):
        total = ca.mtimes(total, total)
    return total


def discretized_plant(plant: PlantParams, x: ca.SX, u: ca.SX, ts: float) -> tuple[ca.SX, ca.SX, ca.SX]:
    """The plant linearized about (x, u) and discretized exactly over ts (zero-order hold):
    x⁺ = Ad x + Bd u + cd, with x = [θ, θ̇] and u = [τ_exo, τ_fes]."""
    a, b = casadi_linearization(plant)(x, u)
    c = casadi_dynamics(plant)(x, u) - ca.mtimes(a, x) - ca.mtimes(b, u)
    m = ca.SX.zeros(5, 5)
    m[0:2, 0:2], m[0:2, 2:4], m[0:2, 4] = a, b, c
    ed = _expm(m * ts)
    return ed[0:2, 0:2], ed[0:2, 2:4], ed[0:2, 4]


# the QP's parameters: x0 (3), u_prev (2), Ad (4), Bd (4), cd (2), then θ_d (n+1), θ̇_d (n+1), r_exo (1)
PARAMETERS_BEFORE_REFERENCE = 15


def _parameters(p: ca.SX, n: int) -> tuple[ca.SX, ...]:
    """The QP's parameter vector, by part: x0, u_prev, Ad, Bd, cd, θ_d, θ̇_d, r_exo."""
    ad, bd = ca.reshape(p[5:9], 2, 2), ca.reshape(p[9:13], 2, 2)
    return p[0:3], p[3:5], ad, bd, p[13:15], p[15 : 16 + n], p[16 + n : 17 + 2 * n], p[17 + 2 * n]


def condensed_qp(s: MPCSettings, n: int, p: ca.SX) -> tuple[ca.SX, ca.SX]:
    """The horizon QP with the states eliminated, ½ uᵀHu + gᵀu over u = [u_0…u_(N−1)], built from the
    prediction's structure rather than by differentiating the cost: half the operations, a third of the
    time (about 55 µs a solve against 150 µs for the cost's Hessian and gradient; the same QP to rounding).

    With the integral in the state, x̃ = [θ, θ̇, e] moves as x̃_(k+1) = Ã x̃_k + B̃ u_k + c̃_k, so
    x̃_(k+1) = f_(k+1) + Σ_(i≤k) G_(k−i) u_i with G_m = Ã^m B̃ and f the free response. The tracking
    part of H, 2 Σ_(k≥max(i,j)) G_(k−i)ᵀ Q G_(k−j), depends on j − i and N − 1 − j only, and is
    accumulated along each diagonal; its part of g is a backward recursion through Ãᵀ."""
    x0, u_prev, ad, bd, cd, th_d, thd_d, r_exo = _parameters(p, n)
    lam, ts = s.forgetting_factor, s.sample_time_s
    a = ca.SX.zeros(3, 3)
    a[0:2, 0:2], a[2, 0:2], a[2, 2] = ad, ts * ad[0, :], lam
    b = ca.vertcat(bd, ts * bd[0, :])
    q = (s.q_theta, s.q_theta_dot, s.p_integral)
    g_blocks = [b]  # G_m, m = 0 … N−1
    for _ in range(1, n):
        g_blocks.append(ca.mtimes(a, g_blocks[-1]))
    qg2 = [ca.vertcat(*(2.0 * q[r] * gm[r, :] for r in range(3))) for gm in g_blocks]  # 2 Q G_m
    h = ca.SX.zeros(_NU * n, _NU * n)
    for d in range(n):  # the blocks (i, j = i + d), from the last j back
        block = ca.SX.zeros(_NU, _NU)
        for last in range(n - d):
            block = block + ca.mtimes(g_blocks[last + d].T, qg2[last])
            j = n - 1 - last
            i = j - d
            h[_NU * i : _NU * i + _NU, _NU * j : _NU * j + _NU] = block
            if d:
                h[_NU * j : _NU * j + _NU, _NU * i : _NU * i + _NU] = block.T
    effort, rate = (r_exo, s.r_m_fes), (s.r_du_exo, s.r_du_fes)
    for k in range(n):  # the input and its rate: Σ R u_k² + S (u_k − u_(k−1))², u_(−1) = u_prev
        for c in range(_NU):
            v = _NU * k + c
            h[v, v] += 2.0 * effort[c] + (4.0 if k < n - 1 else 2.0) * rate[c]
            if k < n - 1:
                h[v, v + _NU] -= 2.0 * rate[c]
                h[v + _NU, v] -= 2.0 * rate[c]
    free = [x0]  # f_k: the states with every input zero
    for k in range(n):
        free.append(ca.mtimes(a, free[-1]) + ca.vertcat(cd, ts * (cd[0] - th_d[k + 1])))
    costate = ca.SX.zeros(3)
    g: list[ca.SX] = [ca.SX()] * n
    for k in range(n - 1, -1, -1):
        err = free[k + 1] - ca.vertcat(th_d[k + 1], thd_d[k + 1], 0.0)
        costate = ca.vertcat(*(q[r] * err[r] for r in range(3))) + ca.mtimes(a.T, costate)
        g[k] = 2.0 * ca.mtimes(b.T, costate)
    g[0] = g[0] - 2.0 * ca.vertcat(rate[0] * u_prev[0], rate[1] * u_prev[1])
    return h, ca.vertcat(*g)


class CostShift:
    """The paper's shift of the input cost toward the exo when tracking gets worse (docs/method.md §5):
    0 while the error stays under the threshold, rising to 1 at twice it, followed at the set rate."""

    def __init__(self, settings: MPCSettings) -> None:
        self.threshold_rad = settings.error_threshold_rad
        self.rate = min(1.0, settings.r_m_shift_rate * settings.sample_time_s)
        self.value = 0.0

    def update(self, error_rad: float) -> float:
        target = min(1.0, max(0.0, abs(error_rad) / self.threshold_rad - 1.0))
        self.value += self.rate * (target - self.value)
        return self.value


def solver_for(s: MPCSettings, problem: dict[str, Any]) -> ca.Function:
    """The protocol's solver on the horizon QP (IPOPT and the SQP treat it as an NLP). A dense QP given
    by its Hessian's sparsity alone ({"h": …}) gets the conic itself, taking H and g as inputs."""
    if "h" in problem:
        return ca.conic("mpc", s.solver, problem, QP_SOLVERS[s.solver])
    if s.solver == "ipopt":
        opts = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.sb": "yes",
            "ipopt.warm_start_init_point": "yes",
        }
        return ca.nlpsol("mpc", "ipopt", problem, cast(Any, opts))
    if s.solver == "sqp":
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
        return ca.nlpsol("mpc", "sqpmethod", problem, cast(Any, opts))
    return ca.qpsol("mpc", s.solver, problem, QP_SOLVERS[s.solver])


def read_solution(
    out: np.ndarray, u0: np.ndarray, warm: np.ndarray, violation: float
) -> tuple[bool, np.ndarray, np.ndarray | None]:
    """A solve's output vector, of which ``u0`` and ``warm`` are parts: (success, the inputs to
    remember as the last ones, made finite, and the next solve's warm start, None if not finite).
    One finiteness check for the usual case, a finite solution (np.nan_to_num costs 10 µs)."""
    if np.isfinite(out).all():
        return bool(violation <= FEASIBILITY_TOL), u0, warm
    return False, np.nan_to_num(u0), (warm if np.isfinite(warm).all() else None)


class VectorFunction:
    """A CasADi function of one vector to one vector, evaluated through its buffer (no DM built or
    converted per call: 70 µs less per MPC solve, the same numbers). Each call returns a new array."""

    def __init__(self, function: ca.Function) -> None:
        self.function = function
        self._arg = np.zeros(function.nnz_in(0))
        self._res = np.zeros(function.nnz_out(0))
        self._buffer: Any = None  # made at the first call, in the process that evaluates it
        self._evaluate: Any = None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self._buffer is None:
            self._buffer, self._evaluate = self.function.buffer()
            self._buffer.set_arg(0, self._arg.data)
            self._buffer.set_res(0, self._res.data)
        self._arg[:] = x
        self._evaluate()
        return self._res.copy()


# Only these solvers' solves are a function of their arguments alone: CasADi's OSQP keeps its workspace
# and warm-starts from its last solve, so a shared one would make a trial's numbers depend on the trial
# the process ran before it.
STATELESS_SOLVERS = frozenset({"daqp", "qrqp", "ipopt", "sqp"})
BUILT_STEPS_KEPT = 3  # a schedule's MPC conditions (mpc, mpc-fes, mpc-fes-da); 1.9 MiB each
_BUILT_STEPS: dict[tuple[Any, ...], VectorFunction] = {}  # oldest first


def shared_step(key: tuple[Any, ...], solver: str, build: Callable[[], VectorFunction]) -> VectorFunction:
    """The MPC step ``build`` makes, built once per process for its ``key`` (everything it is made of):
    a schedule builds each condition's once, where each build takes about 0.1 s. A stateful solver's
    is built anew each time."""
    if solver not in STATELESS_SOLVERS:
        return build()
    step = _BUILT_STEPS.get(key)
    if step is None:
        step = build()
        if len(_BUILT_STEPS) >= BUILT_STEPS_KEPT:
            del _BUILT_STEPS[next(iter(_BUILT_STEPS))]
        _BUILT_STEPS[key] = step
    return step


@dataclass
class LinearMPC:
    """One MPC instance per trial: call ``solve`` every T_s with the state and the reference ahead."""

    plant: PlantParams
    settings: MPCSettings
    with_fes: bool
    _u_prev: np.ndarray = field(default_factory=lambda: np.zeros(2))
    _e: float = 0.0
    _warm: np.ndarray | None = None

    def __post_init__(self) -> None:
        s, n = self.settings, self.settings.horizon
        self._shift = CostShift(s)
        # dense solvers take the condensed QP, sparse ones the multiple-shooting QP
        self._nzx = 0 if s.solver in CONDENSED_SOLVERS else (n + 1) * _NX
        self._n, self._nz = n, self._nzx + n * _NU
        # packed input: x (2), e, u_prev (2), r_exo, θ_d (n+1), θ̇_d (n+1), lo (n), hi (n), warm (nz)
        self._nw = 6 + 2 * (n + 1) + 2 * n + self._nz
        # the step depends on nothing else: the trials of one condition of a session share it
        self._step = shared_step(("linear", self.plant, s, self.with_fes), s.solver, self._build_step)

    def _build_step(self) -> VectorFunction:
        """The solve as one CasADi function of the packed input (about 0.1 s to build)."""
        s, n, nx, nu = self.settings, self._n, _NX, _NU
        w = ca.SX.sym("w", self._nw)
        p, lbz, ubz, z0 = self._prepare(w)
        w_mx = ca.MX.sym("w", self._nw)
        off = self._nzx
        if off:  # multiple shooting, the dynamics as equality constraints
            qp, qp_constraints = self._qp(s, n)
            solver = solver_for(s, qp)
            prepare = ca.Function("mpc_prepare", [w], [p, lbz, ubz, z0], FUNCTION_OPTIONS)
            p_mx, lbz_mx, ubz_mx, z0_mx = prepare(w_mx)
            zero_g = ca.DM.zeros(int(qp["g"].shape[0]))
            z = solver(x0=z0_mx, p=p_mx, lbx=lbz_mx, ubx=ubz_mx, lbg=zero_g, ubg=zero_g)["x"]
            states = [z[nx:off], z[off - nx : off]]
        else:  # condensed: the dense QP's H and g from the prediction's structure, then the conic
            h, g = condensed_qp(s, n, p)
            solver = solver_for(s, {"h": h.sparsity()})
            prepare = ca.Function("mpc_prepare", [w], [h, g, lbz, ubz, z0], FUNCTION_OPTIONS)
            h_mx, g_mx, lbz_mx, ubz_mx, z0_mx = prepare(w_mx)
            z = solver(h=h_mx, g=g_mx, x0=z0_mx, lbx=lbz_mx, ubx=ubz_mx)["x"]
            states = []
        violation = ca.fmax(ca.mmax(lbz_mx - z), ca.mmax(z - ubz_mx))
        if off:  # multiple shooting: the dynamics must hold too
            violation = ca.fmax(violation, ca.norm_inf(qp_constraints(z, p_mx)))
        shifted = ca.vertcat(*states, z[off + nu :], z[self._nz - nu :])
        return VectorFunction(
            ca.Function(
                "mpc_step", [w_mx], [ca.vertcat(z[off : off + nu], shifted, violation)], FUNCTION_OPTIONS
            )
        )

    def _qp(self, s: MPCSettings, n: int) -> tuple[dict[str, Any], ca.Function]:
        """The horizon QP in multiple-shooting form with parameters p, as a plain SX problem:
        z = [x_0…x_N, u_0…u_(N−1)], the dynamics as equality constraints (the sparse solvers')."""
        nx, nu, nzx = _NX, _NU, self._nzx
        z = ca.SX.sym("z", self._nz)
        p = ca.SX.sym("p", PARAMETERS_BEFORE_REFERENCE + 2 * (n + 1) + 1)
        u = [z[nzx + k * nu : nzx + (k + 1) * nu] for k in range(n)]
        x0, u_prev, ad, bd, cd, th_d, thd_d, r_exo = _parameters(p, n)
        lam, ts = s.forgetting_factor, s.sample_time_s
        x = [z[k * nx : (k + 1) * nx] for k in range(n + 1)]
        g: list[ca.SX] = [x[0] - x0]
        for k in range(n):
            nxt = ca.mtimes(ad, x[k][0:2]) + ca.mtimes(bd, u[k]) + cd
            g.append(x[k + 1][0:2] - nxt)
            g.append(x[k + 1][2] - (lam * x[k][2] + ts * (x[k + 1][0] - th_d[k + 1])))
        cost: Any = 0
        for k in range(n):
            err, derr = x[k + 1][0] - th_d[k + 1], x[k + 1][1] - thd_d[k + 1]
            du = u[k] - (u_prev if k == 0 else u[k - 1])
            cost += s.q_theta * err**2 + s.q_theta_dot * derr**2 + s.p_integral * x[k + 1][2] ** 2
            cost += r_exo * u[k][0] ** 2 + s.r_m_fes * u[k][1] ** 2
            cost += s.r_du_exo * du[0] ** 2 + s.r_du_fes * du[1] ** 2
        constraints = ca.vertcat(*g)
        problem = {"x": z, "p": p, "f": cost, "g": constraints}
        return problem, ca.Function("mpc_constraints", [z, p], [constraints])

    def _prepare(self, w: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
        """From the packed input: QP parameters (the model discretized about now), bounds, warm start."""
        s, n = self.settings, self._n
        x_now, e, u_prev, r_exo = w[0:2], w[2], w[3:5], w[5]
        th_d, thd_d = w[6 : 7 + n], w[7 + n : 8 + 2 * n]
        lo, hi = w[8 + 2 * n : 8 + 3 * n], w[8 + 3 * n : 8 + 4 * n]
        warm = w[8 + 4 * n :]
        ad, bd, cd = discretized_plant(self.plant, x_now, u_prev, s.sample_time_s)
        p = ca.vertcat(x_now, e, u_prev, ca.vec(ad), ca.vec(bd), cd, th_d, thd_d, r_exo)
        tau_max = s.tau_exo_max_nm
        if self.with_fes:
            fes_lo, fes_hi = ca.fmin(lo, 0.0), ca.fmax(hi, 0.0)
        else:
            fes_lo = fes_hi = ca.SX.zeros(n)
        states_inf = ca.inf * ca.SX.ones(self._nzx)
        lbz = ca.vertcat(-states_inf, ca.vec(ca.horzcat(-tau_max * ca.SX.ones(n), fes_lo).T))
        ubz = ca.vertcat(states_inf, ca.vec(ca.horzcat(tau_max * ca.SX.ones(n), fes_hi).T))
        return p, lbz, ubz, warm

    def reset(self) -> None:
        self._u_prev, self._e, self._warm = np.zeros(2), 0.0, None
        self._shift.value = 0.0

    @staticmethod
    def pack(
        theta_rad: float,
        theta_dot_rad_s: float,
        theta_d: np.ndarray,
        theta_dot_d: np.ndarray,
        fes_lo_nm: np.ndarray,
        fes_hi_nm: np.ndarray,
    ) -> np.ndarray:
        """A request as one float vector (what a solver's worker process is sent)."""
        return np.concatenate([[theta_rad, theta_dot_rad_s], theta_d, theta_dot_d, fes_lo_nm, fes_hi_nm])

    def solve_packed(self, request: np.ndarray) -> MPCResult:
        n1 = self._n + 1
        v = request
        return self.solve(
            float(v[0]), float(v[1]), v[2 : 2 + n1], v[2 + n1 : 2 + 2 * n1],
            v[2 + 2 * n1 : 1 + 3 * n1], v[1 + 3 * n1 :],
        )  # fmt: skip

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
        self._e = s.forgetting_factor * self._e + s.sample_time_s * (theta_rad - float(theta_d[0]))
        shift = self._shift.update(theta_rad - float(theta_d[0]))
        r_exo = s.r_m_exo * (1.0 - shift) + s.r_m_fes * shift if self.with_fes else 0.0
        w = np.empty(self._nw)
        w[0:6] = theta_rad, theta_dot_rad_s, self._e, self._u_prev[0], self._u_prev[1], r_exo
        w[6 : 7 + n], w[7 + n : 8 + 2 * n] = theta_d, theta_dot_d
        w[8 + 2 * n : 8 + 3 * n], w[8 + 3 * n : 8 + 4 * n] = fes_lo_nm, fes_hi_nm
        w[8 + 4 * n :] = 0.0 if self._warm is None else self._warm
        out = self._step(w)
        u0, self._warm, violation = out[0:_NU], out[_NU : _NU + self._nz], out[-1]
        success, self._u_prev, self._warm = read_solution(out, u0, self._warm, violation)
        return MPCResult(float(u0[0]), float(u0[1]), time.perf_counter() - start, success, cost_shift=shift)
