"""Controllers in isolation: PD signs and limits, FES clipping, allocation accuracy and saturation."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fesexo.control import mpc as mpc_module
from fesexo.control.allocation import FesAllocator
from fesexo.control.mpc import PARAMETERS_BEFORE_REFERENCE, LinearMPC, VectorFunction, condensed_qp
from fesexo.control.pd import FesProportional, PDController
from fesexo.dynamics import PlantParams
from fesexo.hardware.sim.physics import rk4_step
from fesexo.protocol import Protocol


def test_pd_pushes_toward_the_reference_and_saturates() -> None:
    pd = PDController(125.0, 1.75, 8.0)
    assert pd(0.0, 0.0, 0.01) == pytest.approx(1.25)
    assert pd(0.0, 1.0, 0.0) == pytest.approx(-1.75)
    assert pd(0.0, 0.0, 1.0) == 8.0 and pd(0.0, 0.0, -1.0) == -8.0


def test_fes_p_control_is_clipped_to_what_the_muscles_can_give() -> None:
    fes = FesProportional(40.0)
    assert fes(0.0, 0.01, -0.5, 2.0) == pytest.approx(0.4)
    assert fes(0.0, 1.0, -0.5, 2.0) == 2.0
    assert fes(0.0, -1.0, -0.5, 2.0) == -0.5


@settings(max_examples=200, deadline=None)
@given(r_bi=st.floats(0.3, 3.0), r_tri=st.floats(-2.0, -0.3), fraction=st.floats(-0.98, 0.98))
def test_allocation_reproduces_a_feasible_fes_torque_within_2_percent(
    r_bi: float, r_tri: float, fraction: float
) -> None:
    tau = fraction * (r_bi if fraction > 0 else -r_tri)
    alpha = FesAllocator(1.0, 1500.0, 5000.0)(r_bi, r_tri, tau)
    assert np.all((alpha >= 0) & (alpha <= 1))
    assert r_bi * alpha[0] + r_tri * alpha[1] == pytest.approx(tau, rel=0.02, abs=2e-3)


@pytest.mark.parametrize("tau", [5.0, -5.0])
def test_allocation_saturates_cleanly_when_infeasible(tau: float) -> None:
    alpha = FesAllocator(1.0, 1500.0, 5000.0)(2.0, -1.0, tau)
    assert alpha.tolist() == ([1.0, 0.0] if tau > 0 else [0.0, 1.0])


def test_allocation_warm_starts_from_the_last_activation() -> None:
    alloc = FesAllocator(1.0, 1500.0, 5000.0)
    first = alloc(2.0, -1.0, 1.0).copy()
    assert np.allclose(alloc.alpha, first)
    again = alloc(2.0, -1.0, 1.0)
    assert np.allclose(again, first, atol=1e-6)


@pytest.mark.parametrize("solver", ["daqp", "qrqp", "ipopt"])
def test_mpc_tracks_a_step_on_its_own_model_within_limits(protocol: Protocol, solver: str) -> None:

    plant = PlantParams(0.1, 2.5, -0.7, 0.18, 0.039)
    mpc = LinearMPC(plant, protocol.control.mpc.model_copy(update={"solver": solver}), with_fes=False)
    n = protocol.control.mpc.horizon
    theta, theta_dot, target = -0.7, 0.0, -0.4
    for _ in range(150):
        res = mpc.solve(theta, theta_dot, np.full(n + 1, target), np.zeros(n + 1), np.zeros(n), np.zeros(n))
        assert abs(res.tau_exo_nm) <= protocol.control.mpc.tau_exo_max_nm + 1e-6
        assert res.tau_fes_nm == pytest.approx(0.0, abs=1e-9)
        for _ in range(10):
            theta, theta_dot = rk4_step(theta, theta_dot, res.tau_exo_nm, 0.0, plant, 1e-3)
    assert theta == pytest.approx(target, abs=2e-3)


@pytest.mark.parametrize(("start", "target", "active"), [(-0.7, 0.0, "biceps"), (0.0, -1.0, "triceps")])
def test_mpc_fes_keeps_fes_within_the_torque_map_bounds(
    protocol: Protocol, start: float, target: float, active: str
) -> None:
    """A reference far above (below) the joint asks for all the flexion (extension) FES can give: the
    plan stops at R_bi(θ) (R_tri(θ), negative), never beyond."""
    plant = PlantParams(0.1, 2.5, -0.7, 0.18, 0.039)
    mpc = LinearMPC(plant, protocol.control.mpc, with_fes=True)
    n = protocol.control.mpc.horizon
    lo, hi = -0.4, 0.9
    for _ in range(5):  # past the Δu cost of the first ticks: the bound is what holds it
        res = mpc.solve(start, 0.0, np.full(n + 1, target), np.zeros(n + 1), np.full(n, lo), np.full(n, hi))
    assert lo - 1e-6 <= res.tau_fes_nm <= hi + 1e-6
    assert res.tau_fes_nm == pytest.approx(hi if active == "biceps" else lo, abs=1e-3)


@pytest.mark.parametrize("norm", [0.05, 0.5, 2.0])
def test_the_mpc_discretization_is_the_exact_matrix_exponential(norm: float) -> None:
    import casadi as ca
    from scipy.linalg import expm

    from fesexo.control.mpc import _expm

    m = np.random.default_rng(7).normal(size=(5, 5))
    m[2:] = 0.0  # the augmented [A B c; 0 0 0] shape of a zero-order hold
    m *= norm / np.linalg.norm(m, 2)
    sym = ca.SX.sym("m", 5, 5)
    ours = np.asarray(ca.Function("expm", [sym], [_expm(sym)])(m))
    assert np.allclose(ours, expm(m), rtol=1e-12, atol=1e-13)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6), min_size=3, max_size=3))
def test_a_buffered_casadi_function_gives_what_the_function_gives_in_a_new_array(x: list[float]) -> None:
    w = ca.MX.sym("w", 3)
    f = ca.Function("f", [w], [ca.vertcat(w[0] * w[1] - ca.sin(w[2]), ca.fmax(w[0], w[2]) / 3.0)])
    buffered = VectorFunction(f)
    first = buffered(np.asarray(x))
    np.testing.assert_array_equal(first, np.asarray(f(np.asarray(x))).ravel())
    second = buffered(np.asarray(x[::-1]))
    np.testing.assert_array_equal(first, np.asarray(f(np.asarray(x))).ravel())  # not overwritten
    np.testing.assert_array_equal(second, np.asarray(f(np.asarray(x[::-1]))).ravel())
    with pytest.raises(ValueError):
        buffered(np.zeros(4))  # an input of another size is refused, not truncated


def _requests(seed: int, horizon: int, count: int = 40) -> list[np.ndarray]:
    """MPC requests along a sine reference from noisy states (as a trial asks them)."""
    rng = np.random.default_rng(seed)
    ahead = np.arange(horizon + 1)
    return [
        LinearMPC.pack(
            0.3 * np.sin(i / 10) + rng.normal(0.0, 0.02),
            rng.normal(0.0, 0.1),
            0.3 * np.sin((i + ahead) / 10),
            0.03 * np.cos((i + ahead) / 10),
            -0.5 * np.ones(horizon),
            1.5 * np.ones(horizon),
        )
        for i in range(count)
    ]


def _horizon_cost(protocol: Protocol, u: ca.SX, p: ca.SX) -> ca.SX:
    """The MPC's cost over the horizon, the states simulated forward from the inputs (the reference
    the condensed QP must be the Hessian and gradient of)."""
    s, n = protocol.control.mpc, protocol.control.mpc.horizon
    x, e, u_prev = p[0:2], p[2], p[3:5]
    ad, bd, cd = ca.reshape(p[5:9], 2, 2), ca.reshape(p[9:13], 2, 2), p[13:15]
    th_d, thd_d, r_exo = p[15 : 16 + n], p[16 + n : 17 + 2 * n], p[17 + 2 * n]
    cost = ca.SX(0)
    for k in range(n):
        uk = u[2 * k : 2 * k + 2]
        x = ca.mtimes(ad, x) + ca.mtimes(bd, uk) + cd
        e = s.forgetting_factor * e + s.sample_time_s * (x[0] - th_d[k + 1])
        du = uk - (u_prev if k == 0 else u[2 * k - 2 : 2 * k])
        cost += s.q_theta * (x[0] - th_d[k + 1]) ** 2 + s.q_theta_dot * (x[1] - thd_d[k + 1]) ** 2
        cost += s.p_integral * e**2 + r_exo * uk[0] ** 2 + s.r_m_fes * uk[1] ** 2
        cost += s.r_du_exo * du[0] ** 2 + s.r_du_fes * du[1] ** 2
    return cost


def test_the_condensed_qp_is_the_hessian_and_gradient_of_the_horizon_cost(protocol: Protocol) -> None:
    """The default solver's QP is built from the prediction's structure, not by differentiating the cost:
    it must be the same QP (to rounding) for any linearization, reference and input cost."""
    n = protocol.control.mpc.horizon
    p = ca.SX.sym("p", PARAMETERS_BEFORE_REFERENCE + 2 * (n + 1) + 1)
    u = ca.SX.sym("u", 2 * n)
    h_ref, g_ref = ca.hessian(_horizon_cost(protocol, u, p), u)
    reference = ca.Function("reference", [p, u], [h_ref, g_ref])
    condensed = ca.Function("condensed", [p], list(condensed_qp(protocol.control.mpc, n, p)))
    rng = np.random.default_rng(7)
    for _ in range(20):
        values = rng.normal(0.0, 0.5, p.shape[0])
        values[5:9] = np.eye(2).ravel() + rng.normal(0.0, 0.05, 4)  # Ad near identity, as over 10 ms
        values[9:13] = rng.normal(0.0, 0.05, 4)
        values[-1] = rng.uniform(0.0, 10.0)  # r_exo, shifted or not
        h, g = (np.asarray(v) for v in reference(values, np.zeros(2 * n)))
        h_new, g_new = (np.asarray(v) for v in condensed(values))
        assert np.allclose(h_new, h, rtol=1e-10, atol=1e-10 * np.abs(h).max())
        assert np.allclose(g_new.ravel(), g.ravel(), rtol=1e-10, atol=1e-10 * np.abs(g).max())


def test_the_condensed_and_the_multiple_shooting_qp_plan_the_same_inputs(protocol: Protocol) -> None:
    """DAQP on the condensed QP and qrqp on the multiple-shooting QP solve one problem two ways."""
    plant = PlantParams(0.06, 3.0, -0.6, 0.05, 0.1)
    settings_ = protocol.control.mpc
    dense = LinearMPC(plant, settings_.model_copy(update={"solver": "daqp"}), with_fes=True)
    sparse = LinearMPC(plant, settings_.model_copy(update={"solver": "qrqp"}), with_fes=True)
    for request in _requests(3, settings_.horizon):
        a, b = dense.solve_packed(request), sparse.solve_packed(request)
        assert a.success and b.success
        assert a.tau_exo_nm == pytest.approx(b.tau_exo_nm, abs=1e-5)
        assert a.tau_fes_nm == pytest.approx(b.tau_fes_nm, abs=1e-5)


@pytest.mark.parametrize("solver", ["daqp", "qrqp", "osqp", "ipopt", "sqp"])
def test_a_trials_mpc_solves_do_not_depend_on_the_trials_the_process_ran_before(
    protocol: Protocol, solver: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A session's numbers must not depend on whether its trials ran in one process or one per command."""
    settings_ = protocol.control.mpc.model_copy(update={"solver": solver})
    plant = PlantParams(0.06, 3.0, -0.6, 0.05, 0.1)
    before = LinearMPC(plant, settings_, with_fes=True)
    for request in _requests(1, settings_.horizon):
        before.solve_packed(request)
    after = [
        LinearMPC(plant, settings_, with_fes=True).solve_packed(r) for r in _requests(2, settings_.horizon)
    ]
    monkeypatch.setattr(mpc_module, "_BUILT_STEPS", {})  # a process that has built nothing yet
    alone = [
        LinearMPC(plant, settings_, with_fes=True).solve_packed(r) for r in _requests(2, settings_.horizon)
    ]
    assert [(r.tau_exo_nm, r.tau_fes_nm, r.success) for r in after] == [
        (r.tau_exo_nm, r.tau_fes_nm, r.success) for r in alone
    ]


def test_a_schedules_mpc_is_built_once_per_condition(
    protocol: Protocol, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Building the horizon QP and its solver takes about 0.1 s, as long as a third of a trial's solves."""
    monkeypatch.setattr(mpc_module, "_BUILT_STEPS", {})
    builds: list[str] = []
    real = mpc_module.solver_for
    monkeypatch.setattr(mpc_module, "solver_for", lambda s, qp: builds.append(s.solver) or real(s, qp))
    plant = PlantParams(0.06, 3.0, -0.6, 0.05, 0.1)
    for _ in range(5):
        for fes in (False, True):
            LinearMPC(plant, protocol.control.mpc, with_fes=fes)
    assert len(builds) == 2
    LinearMPC(PlantParams(0.07, 3.0, -0.6, 0.05, 0.1), protocol.control.mpc, with_fes=True)  # another subject
    assert len(builds) == 3
