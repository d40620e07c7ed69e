"""The built-in controllers behind the controller interface: PD (with proportional FES) and the
linearized MPC (docs/method.md §5), each with or without FES as its condition says."""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from fesexo.control.delay_mpc import DelayAwareMPC, PlanRequest, delay_steps
from fesexo.control.fes_estimate import EstimatorSettings, FesGainEstimator
from fesexo.control.interface import Controller, Sample, TrialSetup
from fesexo.control.mpc import LinearMPC, MPCResult
from fesexo.control.pd import FesProportional, PDController
from fesexo.dynamics import Activation, force_velocity
from fesexo.errors import SafetyStop
from fesexo.protocol import MPCSettings
from fesexo.trial.solver import InlineSolver, LatencyModel, PlannerFactory, ProcessSolver, wait_ready

# consecutive failed plans for longer than this stop the trial; meanwhile the last good plan holds
SOLVER_FAILING_MAX_S = 0.1


class PD(Controller):
    """τ_exo by PD on the tracking error; with FES, τ_fes by a proportional law at each FES update."""

    def __init__(self, setup: TrialSetup) -> None:
        super().__init__(setup)
        c = setup.control
        self._pd = PDController(c.pd.kp, c.pd.kd, setup.exo_torque_max_nm)
        self._fes = FesProportional(c.kp_fes) if setup.condition.fes else None
        self._theta_d: list[float] = setup.reference.theta_d_rad.tolist()  # floats, not numpy scalars
        self._tau_fes = 0.0

    def command(self, sample: Sample) -> tuple[float, float]:
        theta_d = self._theta_d[sample.k]
        tau = self._pd(sample.theta_rad, sample.theta_dot_rad_s, theta_d)
        if self._fes is not None and sample.fes_tick:
            self._tau_fes = self._fes(sample.theta_rad, theta_d, sample.r_triceps_nm, sample.r_biceps_nm)
        return tau, self._tau_fes


class _Planned(Controller):
    """An MPC's scheduling: it solves every T_s and its solution takes effect only once its solve time
    has passed on the rig clock (in lockstep that many simulated periods later, on the wall clock when
    the worker process answers), so computation delay is part of the experiment; a tick that finds
    the solver busy is skipped and logged."""

    def __init__(self, setup: TrialSetup, factory: PlannerFactory, settings: MPCSettings) -> None:
        super().__init__(setup)
        c = setup.control
        dt = c.loop_period_s
        # wall clock: the solver runs in its own process so the loop never waits for it
        self._solver: InlineSolver | ProcessSolver = (
            ProcessSolver(factory)
            if setup.paced
            else InlineSolver(factory(), dt, LatencyModel(c.mpc_latency, setup.seed))
        )
        self._n = len(setup.reference.t_s)
        self._every = max(1, round(settings.sample_time_s / dt))
        self._ahead = np.arange(settings.horizon + 1) * self._every
        self._request: np.ndarray | None = None  # this sample's request, submitted after its command
        self._asked_k = 0
        self._failing_since: int | None = None  # the sample of the first of consecutive failed plans

    def wait_ready(self, hold: Callable[[], None]) -> None:
        if isinstance(self._solver, ProcessSolver):
            wait_ready(self._solver, hold)

    def plan(self, sample: Sample) -> MPCResult | None:
        """The result that takes effect at this sample, if one does; at an MPC tick, ask for the next."""
        k, log = sample.k, self.setup.log
        result = self._solver.poll(k)
        if result is not None:
            log.solve(self._asked_k, result.latency_s, result.solve_time_s, result.success)
            if result.success:
                self._failing_since = None
                log.cost_shift(k, result.cost_shift)
            else:
                self._failed(k)
                result = None
        if k % self._every == 0:
            if self._solver.busy():
                log.skipped(k)  # the previous solve is still running: skip this tick
            else:
                self._request = self.request(sample, np.minimum(k + self._ahead, self._n - 1))
                self._asked_k = k
        return result

    def _failed(self, k: int) -> None:
        """A plan that failed (not finite, or its constraints violated) is not applied: the last good
        plan's command holds; a solver that keeps failing stops the trial (the rig made safe)."""
        if self._failing_since is None:
            self._failing_since = k
        failing_s = (k - self._failing_since) * self.setup.control.loop_period_s
        if failing_s > SOLVER_FAILING_MAX_S:
            raise SafetyStop(
                f"the MPC's solver found no valid plan for {failing_s * 1e3:.0f} ms "
                f"(limit {SOLVER_FAILING_MAX_S * 1e3:.0f} ms)",
                hint="check the condition's weights and the protocol's solver, then rerun the trial",
            )

    def request(self, sample: Sample, ahead: np.ndarray) -> np.ndarray:
        """The packed request of this MPC tick; ``ahead``: the sample indices of the horizon."""
        raise NotImplementedError

    def after_command(self, k: int) -> None:
        """Once this sample's torque is out: hand the solver the request taken at its start."""
        if self._request is not None:
            request, self._request = self._request, None
            self._solver.submit(k, request)

    def close(self) -> None:
        self._solver.close()


class MPC(_Planned):
    """The paper's linearized MPC (docs/method.md §5), with FES planned as an instantaneous torque."""

    def __init__(self, setup: TrialSetup) -> None:
        c = setup.control
        factory = functools.partial(LinearMPC, setup.plant, c.mpc, with_fes=setup.condition.fes)
        super().__init__(setup, factory, c.mpc)
        self._tau_exo, self._tau_fes = 0.0, 0.0

    def request(self, sample: Sample, ahead: np.ndarray) -> np.ndarray:
        ref = self.setup.reference
        return LinearMPC.pack(
            sample.theta_rad,
            sample.theta_dot_rad_s,
            ref.theta_d_rad[ahead],
            ref.theta_dot_d_rad_s[ahead],
            ref.r_triceps_nm[ahead[1:]],
            ref.r_biceps_nm[ahead[1:]],
        )

    def command(self, sample: Sample) -> tuple[float, float]:
        result = self.plan(sample)
        if result is not None:
            self._tau_exo, self._tau_fes = result.tau_exo_nm, result.tau_fes_nm
        return self._tau_exo, self._tau_fes


# the delay-aware MPC's own parameters ([conditions.NAME.params]); weights default to [control.mpc]
DELAY_AWARE_WEIGHTS = ("r_m_exo", "r_m_fes", "r_du_exo", "r_du_fes", "q_theta", "p_integral")
DELAY_AWARE_PARAMS = (
    *DELAY_AWARE_WEIGHTS,
    "horizon_ms",
    "sample_time_ms",
    "error_threshold_deg",
    "estimate_gain",
    "carry_gain",
    "gain_forgetting_s",
    "fes_margin",
    "max_shortening_rad_s",
    "hill_curvature",
    "model_error_forgetting_s",
)
HILL_CURVATURE = 0.25  # a/F0 of the nominal force-velocity relation (Hill 1938: 0.2-0.3 for most muscles)


class DelayAwareMPCController(_Planned):
    """Shared control that knows FES is slow (fesexo.control.delay_mpc): the prediction carries each
    muscle's calibrated delay and twitch response from the stimulation already commanded, and an
    online estimate of what FES delivers (fesexo.control.fes_estimate) scales the calibrated R(θ) in
    the plan and in the allocation. Weights default to [control.mpc]; ``params`` may set them
    (DELAY_AWARE_WEIGHTS), the error threshold of the cost shift, the estimator's memory
    (``gain_forgetting_s``) or turn the estimate off (``estimate_gain = false``), the FES margin
    (``fes_margin``), the muscles' nominal force-velocity relation (``max_shortening_rad_s``,
    ``hill_curvature``) and the estimate of the torque the arm model misses
    (``model_error_forgetting_s``); docs/controllers.md lists them."""

    def __init__(self, setup: TrialSetup) -> None:
        c, params = setup.control, setup.params
        changes: dict[str, Any] = {k: float(params[k]) for k in DELAY_AWARE_WEIGHTS if k in params}
        if "sample_time_ms" in params:
            changes["sample_time_s"] = float(params["sample_time_ms"]) / 1e3
        if "horizon_ms" in params:
            step_s = changes.get("sample_time_s", c.mpc.sample_time_s)
            changes["horizon"] = max(2, round(float(params["horizon_ms"]) / 1e3 / step_s))
        if "error_threshold_deg" in params:
            changes["error_threshold_rad"] = float(np.radians(params["error_threshold_deg"]))
        settings = c.mpc.model_copy(update=changes)
        dynamics = (setup.muscles["biceps"], setup.muscles["triceps"])
        # each planned activation held over one FES update (it is sent at most that often)
        block = max(1, round(c.fes_update_period_s / settings.sample_time_s))
        super().__init__(
            setup, functools.partial(DelayAwareMPC, setup.plant, settings, dynamics, block), settings
        )
        dt = c.loop_period_s
        self._models = tuple(Activation(d, dt) for d in dynamics)
        self._delays = delay_steps(dynamics, settings)
        forgetting = float(params.get("gain_forgetting_s", EstimatorSettings.forgetting_time_s))
        self._estimator = (
            FesGainEstimator(
                setup.plant,
                dt,
                EstimatorSettings(
                    forgetting_time_s=forgetting,
                    model_error_time_s=float(params.get("model_error_forgetting_s", 0.0)),
                ),
            )
            if params.get("estimate_gain", True)
            else None
        )
        carried = setup.carried_fes_gain if params.get("carry_gain", True) else None
        if self._estimator is not None and carried is not None:  # start where the last trial left off
            s = self._estimator.settings
            self._estimator.gains = [min(max(g, s.gain_min), s.gain_max) for g in carried]
        self._gains = (
            (1.0, 1.0) if self._estimator is None else (self._estimator.gains[0], self._estimator.gains[1])
        )
        # the plan counts on (1 + margin) x the FES torque expected, so the muscles deliver a little less
        # than the task needs and the exo tops up, rather than fighting a surplus
        self._plan_scale = 1.0 + float(params.get("fes_margin", 0.0))
        # a nominal force-velocity relation (docs/method.md §5.1): a shortening muscle gives less, a
        # lengthening one more; per muscle, its shortening velocity is +θ̇ (biceps) or −θ̇ (triceps)
        v_max = params.get("max_shortening_rad_s")
        self._hill = (
            None if v_max is None else (float(v_max), float(params.get("hill_curvature", HILL_CURVATURE)))
        )
        along = setup.reference.theta_dot_d_rad_s
        self._fv_planned = (self._velocity_factors(along), self._velocity_factors(-along))
        self._scale_now = (1.0, 1.0)  # what the allocation multiplies R(θ) by now: gain x velocity factor
        self._commanded = (0.0, 0.0)
        self._tau_exo, self._alpha = 0.0, (0.0, 0.0)

    @classmethod
    def check_params(cls, params: Mapping[str, Any]) -> None:
        unknown = sorted(set(params) - set(DELAY_AWARE_PARAMS))
        if unknown:
            raise ValueError(f"takes no parameter {unknown[0]!r} (known: {', '.join(DELAY_AWARE_PARAMS)})")
        for key, value in params.items():
            if key in ("estimate_gain", "carry_gain"):
                if not isinstance(value, bool):
                    raise ValueError(f"{key} must be true or false")
            elif key == "hill_curvature" and "max_shortening_rad_s" not in params:
                raise ValueError("hill_curvature needs max_shortening_rad_s (the force-velocity relation)")
            elif key == "fes_margin":
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
                    raise ValueError(f"{key} must be a fraction from 0 to 1 (given: {value!r})")
            elif isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ValueError(f"{key} must be a number above 0 (given: {value!r})")
            elif key == "sample_time_ms" and not 1.0 <= value <= 100.0:
                raise ValueError(f"sample_time_ms must be 1 to 100 (given: {value!r})")
            elif key == "horizon_ms" and not 20.0 <= value <= 2000.0:
                raise ValueError(f"horizon_ms must be 20 to 2000 (given: {value!r})")

    def _velocity_factors(self, shortening_rad_s: np.ndarray) -> np.ndarray:
        """The nominal force-velocity factor at each of these shortening velocities (1: none)."""
        if self._hill is None:
            return np.ones_like(shortening_rad_s)
        v_max, k = self._hill
        return np.array([force_velocity(float(v), v_max, k) for v in shortening_rad_s])

    def _velocity_factor_now(self, theta_dot_rad_s: float) -> tuple[float, float]:
        if self._hill is None:
            return 1.0, 1.0
        v_max, k = self._hill
        return force_velocity(theta_dot_rad_s, v_max, k), force_velocity(-theta_dot_rad_s, v_max, k)

    def _model_error(self, theta_rad: np.ndarray) -> np.ndarray | None:
        """The torque the arm model is estimated to miss at these angles (None: not estimated)."""
        est = self._estimator
        return (
            None if est is None or est.settings.model_error_time_s <= 0.0 else est.model_error_nm(theta_rad)
        )

    def fes_gain(self) -> tuple[float, float]:
        return self._scale_now

    def request(self, sample: Sample, ahead: np.ndarray) -> np.ndarray:
        ref, g = self.setup.reference, tuple(self._plan_scale * gain for gain in self._gains)
        every, now = self._every, ahead[:-1]
        bi, tri = self._models
        fv = self._fv_planned
        plan = PlanRequest(
            sample.theta_rad,
            sample.theta_dot_rad_s,
            ref.theta_d_rad[ahead],
            ref.theta_dot_d_rad_s[ahead],
            (g[0] * fv[0][now] * ref.r_biceps_nm[now], g[1] * fv[1][now] * ref.r_triceps_nm[now]),
            (bi.activation, bi.rate_per_s, tri.activation, tri.rate_per_s),
            (np.array(bi.in_flight(every, self._delays[0])), np.array(tri.in_flight(every, self._delays[1]))),
            self._commanded,
            self._model_error(ref.theta_d_rad[now]),
        )
        return DelayAwareMPC.pack(plan)

    def command(self, sample: Sample) -> tuple[float, float]:
        self._commanded = (sample.alpha_biceps, sample.alpha_triceps)
        a_bi = self._models[0].step(sample.alpha_biceps)
        a_tri = self._models[1].step(sample.alpha_triceps)
        fv = self._velocity_factor_now(sample.theta_dot_rad_s)
        est = self._estimator
        if est is not None:
            est.update(sample.theta_rad, sample.theta_dot_rad_s, sample.tau_exo_nm,
                       sample.r_biceps_nm * fv[0] * a_bi, sample.r_triceps_nm * fv[1] * a_tri)  # fmt: skip
            self._gains = (est.gains[0], est.gains[1])
            self.setup.log.fes_estimate(sample.k, est.delivered_nm, est.gains[0], est.gains[1])
        result = self.plan(sample)
        if result is not None:
            self._tau_exo = result.tau_exo_nm
            self._alpha = result.alpha if result.alpha is not None else (0.0, 0.0)
        g = self._scale_now = (self._gains[0] * fv[0], self._gains[1] * fv[1])
        demand = g[0] * sample.r_biceps_nm * self._alpha[0] + g[1] * sample.r_triceps_nm * self._alpha[1]
        return self._tau_exo, demand
