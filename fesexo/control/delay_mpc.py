"""Shared control that knows FES is slow: an MPC whose prediction carries each muscle's activation.

The paper's MPC+FES (fesexo.control.mpc) plans the FES torque as if the muscles answered at once;
they answer after their transport delay and then rise over their twitch time, so the exo meets FES
torque it did not plan for and fights it. Here the FES inputs are the muscles' commanded activations
α_bi, α_tri ∈ [0, 1]; the prediction runs each through its calibrated delay (D_m samples, the first
D_m of them the commands already in flight) and its ZOH-discretized H(s) = ω²/(s + ω)² from the
activation it has now, and the torque that reaches the joint is ĝ_m R_m(θ_d,i) a_m,i with ĝ_m the
online gain estimate (fesexo.control.fes_estimate), times the controller's force-velocity factor
where it has one. A torque the plant model is estimated to miss (``model_error_nm``) adds to the
dynamics at each step. The exo torque is planned knowing when the FES torque will arrive.

It stays one QP per MPC tick: the states are eliminated (condensed), the inputs are
[τ_exo,0…N−1, α_bi,0…N−1−D_bi, α_tri,0…N−1−D_tri] (activations that would land past the horizon are
not decided), box bounds only, solved by the protocol's solver; linearization, discretization,
bounds, the solve and the warm-start shift are one CasADi function of one vector (docs/mpc.md).
Costs: the paper's tracking terms, r_m,exo τ_exo² (shifted toward FES's cost when tracking gets
worse), per muscle r_m,fes (ĝ R α)² and r_Δ,fes (Δ ĝ R α)², r_Δ,exo Δτ_exo².
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from fesexo.control.mpc import (
    FUNCTION_OPTIONS,
    CostShift,
    MPCResult,
    VectorFunction,
    discretized_plant,
    read_solution,
    shared_step,
    solver_for,
)
from fesexo.dynamics import MuscleDynamics, PlantParams, activation_zoh
from fesexo.protocol import MPCSettings


def delay_steps(muscles: tuple[MuscleDynamics, MuscleDynamics], settings: MPCSettings) -> tuple[int, int]:
    """Each muscle's delay in MPC samples (at least one, less than the horizon)."""
    n, ts = settings.horizon, settings.sample_time_s
    bi, tri = (min(n - 1, max(1, round(m.delay_s / ts))) for m in muscles)
    return bi, tri


@dataclass(frozen=True)
class PlanRequest:
    """What a delay-aware plan starts from (SI), packed into one vector for the solver."""

    theta_rad: float
    theta_dot_rad_s: float
    theta_d_rad: np.ndarray  # N + 1 samples ahead
    theta_dot_d_rad_s: np.ndarray
    torque_per_activation_nm: tuple[np.ndarray, np.ndarray]  # ĝ_m R_m(θ_d) (× v_m) at the N samples ahead
    activation_state: tuple[float, float, float, float]  # a_bi, ȧ_bi, a_tri, ȧ_tri now
    in_flight: tuple[np.ndarray, np.ndarray]  # commands that reach each muscle in its first D_m samples
    commanded: tuple[float, float]  # the activations commanded last (the rate cost's start)
    model_error_nm: np.ndarray | None = None  # torque the plant model misses at the N samples ahead


class DelayAwareMPC:
    """One instance per trial: ``solve`` every T_s with a PlanRequest."""

    def __init__(
        self,
        plant: PlantParams,
        settings: MPCSettings,
        muscles: tuple[MuscleDynamics, MuscleDynamics],
        fes_block: int = 1,
    ) -> None:
        """``fes_block``: MPC samples each planned activation is held for (the FES update period's)."""
        self.plant, self.settings = plant, settings
        self.fes_block = max(1, fes_block)
        s, n = settings, settings.horizon
        self._n = n
        ts = s.sample_time_s
        self.delays = delay_steps(muscles, settings)
        self._zoh = tuple(activation_zoh(m.time_to_peak_s, ts) for m in muscles)
        self._nalpha = tuple(-(-(n - d) // self.fes_block) for d in self.delays)
        self._nz = n + sum(self._nalpha)
        self._shift = CostShift(s)
        self._e = 0.0
        self._u_prev = np.zeros(3)  # τ_exo, α_bi, α_tri of the last plan
        self._warm: np.ndarray | None = None
        self.plan_fes_nm = self.plan_exo_nm = np.zeros(n)
        # packed request: θ, θ̇, e, r_exo, τ_exo_prev, θ_d (n+1), θ̇_d (n+1), G_bi (n), G_tri (n),
        # model error (n), activation state (4), in flight (D_bi + D_tri), commanded (2), warm (nz)
        self._nw = 5 + 2 * (n + 1) + 3 * n + 4 + sum(self.delays) + 2 + self._nz
        key = ("delay-aware", plant, s, muscles, self.fes_block)
        self._step = shared_step(key, s.solver, self._build_step)

    def _build_step(self) -> VectorFunction:
        """The solve as one CasADi function of the packed request."""
        n = self._n
        qp, predicted = self._qp()
        solver = solver_for(self.settings, qp)
        w = ca.SX.sym("w", self._nw)
        p, lbz, ubz, z0 = self._prepare(w)
        prepare = ca.Function("delay_mpc_prepare", [w], [p, lbz, ubz, z0], FUNCTION_OPTIONS)
        w_mx = ca.MX.sym("w", self._nw)
        p_mx, lbz_mx, ubz_mx, z0_mx = prepare(w_mx)
        z = solver(x0=z0_mx, p=p_mx, lbx=lbz_mx, ubx=ubz_mx)["x"]
        # warm start: the exo torque one sample on, its last value repeated; the held activations as
        # they were (a block is longer than the sample the plan moves on by)
        blocks = [z[1:n], z[n - 1], z[n:]]
        violation = ca.fmax(ca.mmax(lbz_mx - z), ca.mmax(z - ubz_mx))
        first = ca.vertcat(z[0], z[n], z[n + self._nalpha[0]])
        outputs = ca.vertcat(first, *blocks, predicted(z, p_mx), z[0:n], violation)
        return VectorFunction(ca.Function("delay_mpc_step", [w_mx], [outputs], FUNCTION_OPTIONS))

    def _qp(self) -> tuple[dict[str, Any], ca.Function]:
        """The condensed QP, and the FES torque it predicts at each step as a function of (z, p)."""
        s, n, (d_bi, d_tri), block = self.settings, self._n, self.delays, self.fes_block
        z = ca.SX.sym("z", self._nz)
        tau = z[0:n]
        alpha = (z[n : n + self._nalpha[0]], z[n + self._nalpha[0] :])
        # parameters: x0 (2), e0, r_exo, τ_exo_prev, Ad (4), Bd (2), cd (2), θ_d (n+1), θ̇_d (n+1),
        # G_bi (n), G_tri (n), model error (n), activation state (4), in flight (D_bi + D_tri), commanded (2)
        npar = 5 + 8 + 2 * (n + 1) + 3 * n + 4 + d_bi + d_tri + 2
        p = ca.SX.sym("p", npar)
        x, e, r_exo, tau_prev = p[0:2], p[2], p[3], p[4]
        ad, bd, cd = ca.reshape(p[5:9], 2, 2), p[9:11], p[11:13]
        o = 13
        th_d, thd_d = p[o : o + n + 1], p[o + n + 1 : o + 2 * n + 2]
        o += 2 * n + 2
        gains = (p[o : o + n], p[o + n : o + 2 * n])
        model_error = p[o + 2 * n : o + 3 * n]
        o += 3 * n
        act = [p[o : o + 2], p[o + 2 : o + 4]]
        o += 4
        flight = (p[o : o + d_bi], p[o + d_bi : o + d_bi + d_tri])
        o += d_bi + d_tri
        commanded = (p[o], p[o + 1])
        lam, ts = s.forgetting_factor, s.sample_time_s
        cost: Any = 0
        predicted = []
        for k in range(n):
            delivered: Any = 0
            for m in (0, 1):
                d = self.delays[m]
                u = flight[m][k] if k < d else alpha[m][(k - d) // block]
                (a11, a12), (a21, a22) = self._zoh[m][0]
                b1, b2 = self._zoh[m][1]
                nxt = ca.vertcat(
                    a11 * act[m][0] + a12 * act[m][1] + b1 * u, a21 * act[m][0] + a22 * act[m][1] + b2 * u
                )
                # the torque over the step: the mean of its start and end activations
                delivered += gains[m][k] * 0.5 * (act[m][0] + nxt[0])
                act[m] = nxt
            predicted.append(delivered)
            x = ca.mtimes(ad, x) + bd * (tau[k] + delivered + model_error[k]) + cd
            e = lam * e + ts * (x[0] - th_d[k + 1])
            err, derr = x[0] - th_d[k + 1], x[1] - thd_d[k + 1]
            du = tau[k] - (tau_prev if k == 0 else tau[k - 1])
            cost += s.q_theta * err**2 + s.q_theta_dot * derr**2 + s.p_integral * e**2
            cost += r_exo * tau[k] ** 2 + s.r_du_exo * du**2
        for m in (0, 1):  # FES effort and its rate, as the torque each command will give where it lands
            d = self.delays[m]
            previous = commanded[m] * gains[m][d - 1]
            for j in range(self._nalpha[m]):  # (a held block costs its effort for each of its samples)
                held = min(block, n - d - j * block)
                torque = gains[m][d + j * block] * alpha[m][j]
                cost += held * s.r_m_fes * torque**2 + s.r_du_fes * (torque - previous) ** 2
                previous = torque
        return {"x": z, "p": p, "f": cost}, ca.Function("predicted", [z, p], [ca.vertcat(*predicted)])

    def _prepare(self, w: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
        s, n = self.settings, self._n
        x_now, e, r_exo, tau_prev = w[0:2], w[2], w[3], w[4]
        ad, bd, cd = discretized_plant(self.plant, x_now, ca.SX.zeros(2), s.sample_time_s)
        rest = w[5 : self._nw - self._nz]
        p = ca.vertcat(x_now, e, r_exo, tau_prev, ca.vec(ad), bd[:, 0], cd, rest)
        tau_max = s.tau_exo_max_nm
        na = sum(self._nalpha)
        lbz = ca.vertcat(-tau_max * ca.SX.ones(n), ca.SX.zeros(na))
        ubz = ca.vertcat(tau_max * ca.SX.ones(n), ca.SX.ones(na))
        return p, lbz, ubz, w[self._nw - self._nz :]

    def reset(self) -> None:
        self._e, self._u_prev, self._warm = 0.0, np.zeros(3), None
        self._shift.value = 0.0

    @staticmethod
    def pack(r: PlanRequest) -> np.ndarray:
        """The request as one float vector (what a solver's worker process is sent); the MPC's own
        state (leaky integral, cost shift, last exo torque) goes into its first slots at the solve."""
        return np.concatenate(
            [
                [r.theta_rad, r.theta_dot_rad_s, 0.0, 0.0, 0.0],
                r.theta_d_rad,
                r.theta_dot_d_rad_s,
                *r.torque_per_activation_nm,
                np.zeros(r.theta_d_rad.size - 1) if r.model_error_nm is None else r.model_error_nm,
                r.activation_state,
                *r.in_flight,
                r.commanded,
            ]
        )

    def solve(self, request: PlanRequest) -> MPCResult:
        return self.solve_packed(self.pack(request))

    def solve_packed(self, w: np.ndarray) -> MPCResult:
        """Inputs to apply now: τ_exo and the activations to command (``alpha``); ``tau_fes_nm`` is the
        torque those activations will give where they land."""
        start = time.perf_counter()
        s, n = self.settings, self._n
        w = np.concatenate([w, np.zeros(self._nz) if self._warm is None else self._warm])
        theta, theta_d0 = w[0], w[5]
        self._e = s.forgetting_factor * self._e + s.sample_time_s * (theta - theta_d0)
        shift = self._shift.update(theta - theta_d0)
        w[2], w[3], w[4] = self._e, s.r_m_exo * (1.0 - shift) + s.r_m_fes * shift, self._u_prev[0]
        out = self._step(w)
        u0, self._warm, violation = out[0:3], out[3 : 3 + self._nz], out[-1]
        predicted = out[3 + self._nz : 3 + self._nz + n]
        # the plan over the horizon: the FES torque it expects at the joint, and its exo torque
        self.plan_fes_nm, self.plan_exo_nm = predicted, out[3 + self._nz + n : 3 + self._nz + 2 * n]
        success, self._u_prev, self._warm = read_solution(out, u0, self._warm, violation)
        o = 5 + 2 * (n + 1)
        lands = [o + self.delays[0], o + n + self.delays[1]]
        tau_fes = float(w[lands[0]] * u0[1] + w[lands[1]] * u0[2])
        return MPCResult(
            float(u0[0]), tau_fes, time.perf_counter() - start, success, cost_shift=shift,
            alpha=(float(u0[1]), float(u0[2])),
        )  # fmt: skip
