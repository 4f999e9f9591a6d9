"""analytic.closed_form: the closed-form value solves the HJB equation and is the optimal return."""

import casadi as ca
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from analytic.closed_form import CoupledDuffing
from analytic.problem import ProblemError
from hjbcheck.tasks import TASKS, Simulator, from_params, make

torch.set_num_threads(1)


@st.composite
def duffing_problems(draw):
    """Coupled Duffing chains with coefficients drawn around the defaults."""
    return CoupledDuffing(
        n_agents=draw(st.integers(2, 4)),
        k=draw(st.floats(0.1, 3.0)),
        kappa=draw(st.floats(0.0, 2.0)),
        b=draw(st.floats(0.0, 1.0)),
        lambda_c=draw(st.floats(0.0, 3.0)),
        gamma=draw(st.floats(0.0, 2.0)),
        beta=draw(st.floats(0.01, 1.0)),
        value_scale=draw(st.floats(0.05, 2.0)),
        rho=draw(st.floats(0.05, 2.0)),
    )


def _states(draw, problem, count=16, scale=3.0):
    return draw(
        hnp.arrays(np.float64, (count, problem.state_dim), elements=st.floats(-scale, scale))
    )


def _hamiltonian(problem, x, u):
    """grad V' f(x, u) + r(x, u), the quantity u* maximises."""
    return np.sum(problem.grad(x) * problem.dynamics(x, u), axis=1) + problem.reward(x, u)


@settings(max_examples=40, deadline=None)
@given(problem=duffing_problems(), data=st.data())
def test_hjb_identity_holds_at_the_closed_form(problem, data):
    x = _states(data.draw, problem)
    u = problem.control(x)
    residual = -problem.rho * problem.value(x) + _hamiltonian(problem, x, u)
    # Terms are up to ~1e3 here (quartic springs at |p| = 3); the residual is rounding.
    scale = 1.0 + np.abs(problem.state_penalty(x)) + np.abs(problem.value(x))
    np.testing.assert_array_less(np.abs(residual), 1e-12 * scale)
    assert np.max(np.abs(residual)) < 1e-10 * np.max(scale)


@settings(max_examples=40, deadline=None)
@given(problem=duffing_problems(), data=st.data())
def test_control_maximises_the_hamiltonian(problem, data):
    x = _states(data.draw, problem)
    delta = data.draw(
        hnp.arrays(np.float64, (x.shape[0], problem.action_dim), elements=st.floats(-2, 2))
    )
    u = problem.control(x)
    drop = _hamiltonian(problem, x, u) - _hamiltonian(problem, x, u + delta)
    # Control-affine f and R = beta I: the Hamiltonian is concave quadratic in u, so moving away
    # from the maximiser by delta lowers it by exactly beta |delta|^2.
    expected = problem.beta * np.sum(delta**2, axis=1)
    np.testing.assert_allclose(drop, expected, rtol=1e-9, atol=1e-9)
    assert np.all(drop[np.sum(delta**2, axis=1) > 1e-6] > 0)


def test_control_is_half_r_inverse_g_transpose_grad_v():
    """u* from the true input Jacobian f_u = G(x) of the definition, not from the formula."""
    problem = CoupledDuffing(n_agents=3)
    x = problem.sample_box(np.random.default_rng(1), 32)
    f_u = problem.jacobians(x, np.zeros((32, problem.action_dim)))["f_u"]
    expected = np.einsum("mnj,mn->mj", f_u, problem.grad(x)) / (2.0 * problem.beta)
    np.testing.assert_allclose(problem.control(x), expected, rtol=1e-12, atol=1e-14)


@settings(max_examples=20, deadline=None)
@given(problem=duffing_problems(), data=st.data())
def test_gradient_equals_central_differences_of_value(problem, data):
    x = _states(data.draw, problem, count=8, scale=2.0)
    h = 1e-6
    fd = np.empty_like(x)
    for j in range(problem.state_dim):
        e = np.zeros(problem.state_dim)
        e[j] = h
        fd[:, j] = (problem.value(x + e) - problem.value(x - e)) / (2 * h)
    grad = problem.grad(x)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6 * (1 + np.abs(grad).max()))


def test_gradient_and_control_agree_across_namespaces():
    """The torch and CasADi forms of the closed form equal numpy; autodiff of V equals grad."""
    problem = CoupledDuffing()
    x = problem.sample_box(np.random.default_rng(2), 16) * 2
    xt = torch.tensor(x, requires_grad=True)
    value_t = problem.value(xt)
    (autograd,) = torch.autograd.grad(value_t.sum(), xt)
    np.testing.assert_allclose(value_t.detach().numpy(), problem.value(x), rtol=1e-14)
    np.testing.assert_allclose(autograd.numpy(), problem.grad(x), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(problem.grad(xt).detach().numpy(), problem.grad(x), rtol=1e-14)
    np.testing.assert_allclose(problem.control(xt).detach().numpy(), problem.control(x), rtol=1e-14)

    xs = ca.SX.sym("x", problem.state_dim)
    value_grad = ca.Function("g", [xs], [ca.gradient(problem.value(xs.T), xs)])
    cas = np.asarray(value_grad.map(x.shape[0])(x.T)).T
    np.testing.assert_allclose(cas, problem.grad(x), rtol=1e-12, atol=1e-14)


@settings(max_examples=40, deadline=None)
@given(problem=duffing_problems(), data=st.data())
def test_signs_state_penalty_nonnegative_value_nonpositive(problem, data):
    x = _states(data.draw, problem, scale=10.0)
    assert np.all(problem.state_penalty(x) >= 0)
    assert np.all(problem.value(x) <= 0)
    u = data.draw(hnp.arrays(np.float64, (x.shape[0], problem.action_dim), elements=st.floats(-10, 10)))
    assert np.all(problem.reward(x, u) <= 0)
    # q dominates rho * c * energy: the bound the verification argument rests on.
    assert np.all(problem.state_penalty(x) >= problem.rho * problem.value_scale * problem.energy(x) * (1 - 1e-12))


def test_origin_is_the_equilibrium_with_zero_value():
    problem = CoupledDuffing(n_agents=3)
    zero_x = np.zeros((1, problem.state_dim))
    zero_u = np.zeros((1, problem.action_dim))
    np.testing.assert_array_equal(problem.dynamics(zero_x, zero_u), 0.0)
    assert problem.reward(zero_x, zero_u)[0] == 0.0
    assert problem.value(zero_x)[0] == 0.0
    np.testing.assert_array_equal(problem.grad(zero_x), 0.0)
    x = problem.sample_box(np.random.default_rng(3), 64)
    assert np.all(problem.value(x) < 0)  # negative definite


def _closed_loop_return(problem, x0, dt, horizon):
    """Discounted return of the ZOH closed loop u = u*(x) simulated with RK4, and the path."""
    sim = Simulator(problem, fixed_dt=dt, substeps=1)
    x, ret, discount = x0.copy(), np.zeros(x0.shape[0]), 1.0
    energies = [problem.energy(x)]
    for _ in range(round(horizon / dt)):
        step = sim.step(x, problem.control(x))
        ret += discount * step.discounted_reward
        discount *= np.exp(-problem.rho * dt)
        x = step.x_next
        energies.append(problem.energy(x))
    return ret, x, np.array(energies)


def test_value_equals_discounted_return_of_the_closed_loop():
    problem = make("coupled_duffing")
    x0 = problem.sample_box(np.random.default_rng(4), 32)
    # Horizon 15 leaves a tail below e^{-0.95 * 15} |V| ~ 1e-6 |V|; holding u* for dt = 0.01
    # loses beta * integral |u - u*(x)|^2 = O(dt^2) against the continuous optimum.
    ret, x_end, energies = _closed_loop_return(problem, x0, dt=0.01, horizon=15.0)
    value = problem.value(x0)
    np.testing.assert_allclose(ret, value, rtol=2e-4, atol=1e-5)
    # V is the maximum: no admissible (here sampled-data) policy beats it.
    assert np.all(ret <= value + 1e-9)
    # Asymptotic stability of the optimal closed loop: energy never rises and tends to 0.
    assert np.all(np.diff(energies, axis=0) <= 1e-12)
    assert np.max(np.abs(x_end)) < 1e-3


@pytest.mark.parametrize("policy", ["half_gain", "double_gain", "open_loop"])
def test_return_gap_of_other_policies_is_the_control_error(policy):
    """For any control, V(x0) - [J_T(u) + e^{-rho T} V(x_T)] = beta integral e^{-rho t} |u - u*(x)|^2.

    This follows from integrating d/dt[e^{-rho t} V(x)] = e^{-rho t}(-rho V + grad V' f) along the
    path and completing the square in u; V enters only at the two end points, so the identity
    checks V off the optimal closed loop, and shows that every other control does worse.
    """
    problem = make("coupled_duffing")
    x0 = problem.sample_box(np.random.default_rng(5), 16)
    dt, steps = 0.005, 600
    sim = Simulator(problem, fixed_dt=dt, substeps=1)
    x, ret, gap, discount = x0.copy(), np.zeros(16), np.zeros(16), 1.0
    for k in range(steps):
        if policy == "open_loop":
            u = np.sin(1.7 * k * dt + np.arange(problem.action_dim))[None, :] * np.ones((16, 1))
        else:
            u = {"half_gain": 0.5, "double_gain": 2.0}[policy] * problem.control(x)
        step = sim.step(x, u)
        # trapezoid over the step of e^{-rho s} beta |u - u*(x(s))|^2 (error O(dt^2), ~2e-4 here)
        start = np.sum((u - problem.control(x)) ** 2, axis=1)
        end = np.sum((u - problem.control(step.x_next)) ** 2, axis=1) * np.exp(-problem.rho * dt)
        gap += discount * problem.beta * 0.5 * dt * (start + end)
        ret += discount * step.discounted_reward
        discount *= np.exp(-problem.rho * dt)
        x = step.x_next
    shortfall = problem.value(x0) - (ret + discount * problem.value(x))
    np.testing.assert_allclose(shortfall, gap, rtol=1e-3, atol=1e-7)
    assert np.all(shortfall > 0)


def test_registered_and_round_trips():
    assert TASKS["coupled_duffing"] is CoupledDuffing
    problem = CoupledDuffing(n_agents=3, kappa=0.5, gamma=1.0, rho=0.5, initial_velocity=(0, 0))
    params = problem.params()
    assert params["kind"] == "coupled_duffing"
    rebuilt = from_params(params)
    assert isinstance(rebuilt, CoupledDuffing) and rebuilt.params() == params
    assert problem.closed_form is True and problem.u_max is None
    assert problem.agent_actions == ((0,), (1,), (2,))
    assert CoupledDuffing().agent_actions == ((0,), (1,))
    x = problem.sample_initial(np.random.default_rng(6), 8)
    np.testing.assert_array_equal(x[:, 1::2], 0.0)
    np.testing.assert_array_equal(rebuilt.value(x), problem.value(x))


@pytest.mark.parametrize(
    "bad",
    [
        {"n_agents": 1},
        {"rho": 0.0},
        {"rho": -1.0},
        {"beta": 0.0},
        {"k": 0.0},
        {"value_scale": -1.0},
        {"kappa": -0.1},
        {"b": -0.1},
        {"gamma": float("nan")},
        {"dt_range": (0.1, 0.01)},
    ],
)
def test_bad_parameters_raise_problem_error(bad):
    with pytest.raises(ProblemError):
        CoupledDuffing(**bad)


def test_trajectory_optimisation_recovers_the_closed_form():
    """A second, independent ground-truth method (CasADi collocation) agrees with V, grad V, u*."""
    from analytic import trajopt

    problem = make("coupled_duffing")
    x0 = problem.sample_box(np.random.default_rng(7), 3)
    result = trajopt.solve(problem, x0)
    assert np.all(result.ok), result.status
    value, grad = problem.value(x0), problem.grad(x0)
    # Measured: value and gradient agree to ~1e-6, the control (extrapolated to t = 0) to ~3e-5.
    np.testing.assert_allclose(result.value, value, rtol=1e-5)
    np.testing.assert_allclose(result.grad, grad, rtol=0, atol=1e-5 * np.abs(grad).max())
    control = problem.control(x0)
    np.testing.assert_allclose(result.control, control, rtol=0, atol=1e-3 * np.abs(control).max())
