"""hjbcheck.testing: the strategies produce what they promise; the assertions pass and fail."""

import re
import textwrap

import numpy as np
import pytest
import scipy.linalg
import torch
from hypothesis import find, given, settings
from hypothesis import strategies as st
from hypothesis.errors import NoSuchExample

import hjbcheck.testing as ht
from analytic import lqr
from analytic.closed_form import CoupledDuffing
from hjbcheck import groundtruth
from hjbcheck.algorithms.networks import TrueModel
from hjbcheck.support.errors import UserError
from hjbcheck.tasks import LinearQuadraticTask, Oscillator, make
from hjbcheck.testing import (
    actions,
    assert_gradient_close,
    assert_hjb_residual_small,
    assert_value_close,
    assert_vgi_contraction,
    assert_vgi_fixed_point,
    contraction_modulus,
    critic_value_grad,
    dt_values,
    lq_problems,
    oscillator_chains,
    quantities,
    states,
)

torch.set_num_threads(1)
FEW = settings(max_examples=15, deadline=None)


class QuadraticCritic(torch.nn.Module):
    """V(x) = -x'Px, the exact LQR critic when P is the CARE solution."""

    def __init__(self, P):
        super().__init__()
        self.register_buffer("P", torch.as_tensor(np.asarray(P), dtype=torch.float64))

    def forward(self, x):
        return -torch.einsum("mi,ij,mj->m", x, self.P, x)


def exact_critic(task):
    return QuadraticCritic(lqr.solve_problem(task).P)


def unit_states(n):
    """The unit vectors and their negatives: every quadratic-form defect shows on them."""
    return np.vstack([np.eye(n), -np.eye(n)])


# -- strategies --------------------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(lq_problems(bounded=True))
def test_lq_problems_are_stabilisable_and_well_posed(p):
    assert isinstance(p, LinearQuadraticTask)
    n, m = p.state_dim, p.action_dim
    assert 1 <= n <= 4 and 1 <= m <= 3 and 0 <= p.rho <= 2
    assert p.u_max is not None and p.u_max.shape == (m,) and np.all(p.u_max >= 0.5)
    np.testing.assert_allclose(p.Q, p.Q.T)
    np.testing.assert_allclose(p.R, p.R.T)
    assert np.linalg.eigvalsh(p.Q).min() > 0 and np.linalg.eigvalsh(p.R).min() > 0
    A_s = p.A - 0.5 * p.rho * np.eye(n)
    # PBH: every mode of the shifted pair with Re >= 0 is reachable.
    for lam in np.linalg.eigvals(A_s):
        if lam.real >= 0:
            assert np.linalg.svd(np.hstack([A_s - lam * np.eye(n), p.B]), compute_uv=False)[-1] > 0
    with np.errstate(invalid="ignore"):  # scipy's balancing warns on extreme draws
        P = scipy.linalg.solve_continuous_are(A_s, p.B, p.Q, p.R)
    K = np.linalg.solve(p.R, p.B.T @ P)
    assert np.linalg.eigvals(A_s - p.B @ K).real.max() < 0
    res = A_s.T @ P + P @ A_s - P @ p.B @ K + p.Q
    assert np.linalg.norm(res) <= 1e-10 * (np.linalg.norm(P) ** 2 + 5 * np.linalg.norm(P) + 1)
    assert lqr.solve_problem(p).care_residual < 1e-10


@settings(max_examples=30, deadline=None)
@given(lq_problems(max_state_dim=2, max_action_dim=1, rho=0.5))
def test_lq_problems_respect_dimensions_and_fixed_rho(p):
    assert p.state_dim <= 2 and p.action_dim == 1 and p.rho == 0.5 and p.u_max is None


@settings(max_examples=6, deadline=None)
@given(oscillator_chains(min_agents=2, max_agents=6), st.data())
def test_oscillator_chain_states_are_those_where_lqr_holds(task, data):
    assert isinstance(task, Oscillator) and 2 <= task.n_agents <= 6
    assert ht.PAPER_RHO - 0.5 <= task.rho <= ht.PAPER_RHO + 0.5
    for distribution in ("initial", "box"):
        x = data.draw(states(task, distribution))
        assert lqr.bound_validity(lqr.solve_problem(task), x, task.u_max).valid.all()
        assert assert_gradient_close(exact_critic(task), task, x, rtol=1e-8) < 1e-8


def test_drawn_rho_lies_around_the_papers():
    low = find(oscillator_chains(), lambda t: t.rho < 0.9)
    high = find(oscillator_chains(), lambda t: t.rho > 1.0)
    assert ht.PAPER_RHO - 0.5 <= low.rho < 0.9 and 1.0 < high.rho <= ht.PAPER_RHO + 0.5
    assert find(lq_problems(), lambda p: p.rho > 1.0).rho <= ht.PAPER_RHO + 0.5


def test_failing_examples_show_the_drawn_tasks_parameters():
    @settings(max_examples=5, deadline=None, database=None)
    @given(oscillator_chains(max_agents=3))
    def check(task):
        raise AssertionError("planted failure")

    with pytest.raises(AssertionError, match="planted failure") as info:
        check()
    notes = "\n".join(getattr(info.value, "__notes__", []))
    assert re.search(r"task=Oscillator\(n_agents=2, .*rho=[0-9.]+", notes), notes
    assert "object at 0x" not in notes
    assert repr(make("oscillator", n_agents=3, rho=0.5)).startswith("Oscillator(n_agents=3, ")


def test_states_never_shrink_to_the_origin_or_to_saturated_states():
    # Draws shrink towards the box's lower corner; here that corner is the origin.
    corner = LinearQuadraticTask(-np.eye(2), np.eye(2), np.eye(2), np.eye(2), rho=0.95,
                                 box_low=0.0, box_high=1.0)
    with pytest.raises(NoSuchExample):
        find(states(corner, "box", max_size=4),
             lambda x: np.min(np.linalg.norm(x, axis=1)) <= 1e-6,
             settings=settings(max_examples=300, database=None))
    task = make("oscillator", rho=0.5)  # u_max = 10 is active from much of the box
    sol = lqr.solve_problem(task)
    valid = lambda x: lqr.bound_validity(sol, x, task.u_max).valid
    with pytest.raises(NoSuchExample):
        find(states(task, "box", max_size=4), lambda x: not valid(x).all(),
             settings=settings(max_examples=20, database=None))
    # Drawing them is still possible, for a test against trajopt ground truth.
    saturated = find(states(task, "box", max_size=4, lqr_valid=False),
                     lambda x: not valid(x).all(), settings=settings(database=None))
    truth = groundtruth.compute(task, saturated)
    assert "trajopt" in set(truth.method)


@FEW
@given(st.data())
def test_states_lie_in_the_requested_box(data):
    task = data.draw(st.one_of(oscillator_chains(max_agents=3), lq_problems()))
    for distribution, low, high in (
        ("box", task.box_low, task.box_high),
        ("initial", task.initial_low, task.initial_high),
    ):
        x = data.draw(states(task, distribution, min_size=3, max_size=9))
        assert x.shape[1] == task.state_dim and 3 <= x.shape[0] <= 9
        assert np.all((x >= low) & (x <= high))
    if isinstance(task, Oscillator):
        assert np.all(x[:, 1::2] == 0)  # the paper's episodes start at rest


@settings(max_examples=1)
@given(st.data())
def test_states_refuse_an_unknown_distribution(data):
    with pytest.raises(UserError, match="'box' or 'initial'"):
        data.draw(states(make("oscillator"), "trajectory"))


@FEW
@given(st.data())
def test_dt_values_and_actions_stay_in_range(data):
    task = data.draw(oscillator_chains(max_agents=3))
    dt = data.draw(dt_values(task))
    assert task.dt_range[0] <= dt <= task.dt_range[1]
    u = data.draw(actions(task, count=5))
    assert u.shape == (5, task.action_dim) and np.all(np.abs(u) <= task.u_max)
    lq = data.draw(lq_problems())
    u = data.draw(actions(lq, count=2, bound=0.3))
    assert u.shape == (2, lq.action_dim) and np.all(np.abs(u) <= 0.3)


@settings(max_examples=1)
@given(st.data())
def test_actions_need_a_bound_on_unbounded_tasks(data):
    with pytest.raises(UserError, match="no input bound"):
        data.draw(actions(make("oscillator", u_max=None)))


# -- critics -------------------------------------------------------------------------------------


@FEW
@given(lq_problems(), st.data())
def test_autograd_and_finite_differences_agree_with_the_closed_form(p, data):
    sol = lqr.solve_problem(p)
    x = data.draw(states(p, max_size=8))
    scale = 1.0 + np.abs(sol.grad(x)).max()
    v, g = critic_value_grad(QuadraticCritic(sol.P), x)
    np.testing.assert_allclose(v, sol.value(x), atol=1e-12 * scale)
    np.testing.assert_allclose(g, sol.grad(x), atol=1e-12 * scale)
    v, g = critic_value_grad(sol.value, x)  # numpy callable: central differences
    np.testing.assert_allclose(v, sol.value(x), atol=1e-12 * scale)
    np.testing.assert_allclose(g, sol.grad(x), atol=1e-7 * scale)


def test_float32_critics_and_unit_outputs_are_accepted():
    task = make("oscillator")
    P = torch.as_tensor(lqr.solve_problem(task).P, dtype=torch.float32)
    net = torch.nn.Linear(4, 1)  # a module of float32 parameters returning (M, 1)
    x = task.sample_box(np.random.default_rng(0), 5)
    v, g = critic_value_grad(net, x)
    assert v.shape == (5,) and g.shape == (5, 4)
    np.testing.assert_allclose(g, np.tile(net.weight.detach().double().numpy(), (5, 1)), rtol=1e-6)
    # A float32 closure fails on float64 tensors and is then called in the default dtype.
    v, g = critic_value_grad(lambda z: -torch.einsum("mi,ij,mj->m", z, P, z), x)
    np.testing.assert_allclose(g, lqr.solve_problem(task).grad(x), rtol=1e-5, atol=1e-7)


# -- assertions pass on the exact critic and fail on a perturbed one -----------------------------


@FEW
@given(lq_problems(), st.data())
def test_assertions_pass_on_the_exact_lqr_critic(p, data):
    x = data.draw(states(p))
    critic = exact_critic(p)
    assert assert_gradient_close(critic, p, x, rtol=1e-8) <= 1e-8
    assert assert_value_close(critic, p, x, rtol=1e-8) <= 1e-8
    scale = 1.0 + np.linalg.norm(lqr.solve_problem(p).P) ** 2
    assert_hjb_residual_small(critic, p, x, tol=1e-9 * scale)


@FEW
@given(lq_problems(), st.floats(0.02, 0.3))
def test_assertions_fail_on_a_perturbed_critic(p, eps):
    P = lqr.solve_problem(p).P
    critic = QuadraticCritic((1 + eps) * P)
    x = unit_states(p.state_dim)
    with pytest.raises(AssertionError, match=r"gradient relative L2 error .* exceeds rtol 0\.01 .*worst state x ="):
        assert_gradient_close(critic, p, x, rtol=0.01)
    with pytest.raises(AssertionError, match=r"value relative L2 error .* exceeds rtol 0\.01"):
        assert_value_close(critic, p, x, rtol=0.01)
    # The residual of V = -(1+eps) x'Px is x'(eps Q + (eps + eps^2) P B R^-1 B'P)x >= eps lambda_min(Q).
    tol = 0.5 * eps * np.linalg.eigvalsh(p.Q).min()
    with pytest.raises(AssertionError, match=r"HJB residual max \|R\| = .* exceeds tol .*worst state x ="):
        assert_hjb_residual_small(critic, p, x, tol=tol)


def test_failure_messages_carry_the_measured_number():
    task = make("oscillator")
    x = task.sample_initial(np.random.default_rng(1), 32)
    critic = QuadraticCritic(1.05 * lqr.solve_problem(task).P)
    with pytest.raises(AssertionError) as info:
        assert_gradient_close(critic, task, x, rtol=0.01)
    message = str(info.value)
    assert "relative L2 error 0.05 exceeds rtol 0.01 over 32 states (ground truth: lqr)" in message
    worst = [float(s) for s in re.search(r"worst state x = \[([^\]]*)\]", message).group(1).split(",")]
    assert any(np.allclose(worst, row, atol=1e-4) for row in x)


def test_lqr_ground_truth_is_refused_where_the_bound_is_active():
    task = make("oscillator")  # u_max = 10: a third of the box violates it (docs/tasks.md)
    x = task.sample_box(np.random.default_rng(0), 32)
    with pytest.raises(UserError, match="input bound u_max = .* is active"):
        assert_gradient_close(exact_critic(task), task, x)


def test_given_ground_truth_is_used_on_its_valid_states():
    task = make("oscillator")
    x = task.sample_box(np.random.default_rng(0), 16)
    sol = lqr.solve_problem(task)
    truth = {"value": sol.value(x), "grad": sol.grad(x), "valid": np.arange(16) < 8, "method": "lqr"}
    critic = exact_critic(task)
    assert assert_gradient_close(critic, task, x, ground_truth=truth, rtol=1e-10) < 1e-14
    truth["grad"] = truth["grad"].copy()
    truth["grad"][12:] *= 2  # invalid states are not compared
    assert assert_gradient_close(critic, task, x, ground_truth=truth, rtol=1e-10) < 1e-14
    truth["grad"][0] *= 2
    with pytest.raises(AssertionError, match="8 states without valid truth left out"):
        assert_gradient_close(critic, task, x, ground_truth=truth, rtol=1e-3)


def test_closed_form_tasks_use_their_closed_form():
    task = make("coupled_duffing")
    x = task.sample_initial(np.random.default_rng(0), 16)
    assert assert_gradient_close(task.value, task, x, rtol=1e-7) < 1e-7  # numpy: differences
    assert assert_value_close(task.value, task, x, rtol=1e-12) < 1e-12
    assert_hjb_residual_small(task.value, task, x, policy=task.control, tol=1e-8)
    with pytest.raises(AssertionError, match="ground truth: closed_form"):
        assert_gradient_close(lambda z: 1.1 * task.value(z), task, x, rtol=0.05)
    with pytest.raises(UserError, match="pass policy="):
        assert_hjb_residual_small(task.value, task, x)


class HiddenClosedForm(CoupledDuffing):
    """The closed-form task with its closed form hidden: ground truth must come from trajopt."""

    closed_form = False


def test_other_tasks_get_trajectory_optimisation_ground_truth():
    task = HiddenClosedForm()
    x = task.sample_initial(np.random.default_rng(0), 3)
    assert assert_gradient_close(task.value, task, x, rtol=1e-4) < 1e-4
    with pytest.raises(AssertionError, match="ground truth: trajopt"):
        assert_gradient_close(lambda z: 1.1 * task.value(z), task, x, rtol=0.05)


def test_lqr_critic_fails_against_the_constrained_optimum_where_the_bound_is_active():
    task = make("oscillator")
    x = np.array([[1.0, 0.0, -1.0, 0.0], [-1.0, -1.0, 1.0, 1.0]])  # |u*| > u_max = 10 here
    truth = groundtruth.compute(task, x)
    assert set(truth.method) == {"trajopt"} and truth.valid.all()
    with pytest.raises(AssertionError, match="ground truth: trajopt"):
        assert_gradient_close(exact_critic(task), task, x, rtol=0.01, ground_truth=truth)


# -- VGI ----------------------------------------------------------------------------------------


@settings(max_examples=8, deadline=None)
@given(oscillator_chains(max_agents=4), st.floats(1e-3, 1e-2), st.data())
def test_exact_value_is_a_vgi_fixed_point_and_a_perturbed_one_is_not(task, dt, data):
    x = data.draw(states(task, "initial", min_size=4))
    sol = lqr.solve_problem(task)
    # Holding u over dt costs O(dt^2): 2.8e-4 at dt = 0.01 on the paper's oscillator.
    assert assert_vgi_fixed_point(task, QuadraticCritic(sol.P), x, dt, rtol=5 * dt**2) <= 5 * dt**2
    with pytest.raises(AssertionError, match="VGI fixed point"):
        assert_vgi_fixed_point(task, QuadraticCritic(1.2 * sol.P), x, dt, rtol=5 * dt**2)


def test_vgi_fixed_point_refuses_numpy_critics():
    task = make("oscillator")
    sol = lqr.solve_problem(task)
    with pytest.raises(UserError, match="needs a torch critic"):
        assert_vgi_fixed_point(task, sol.value, task.sample_initial(np.random.default_rng(0), 4), 0.01)


def test_vgi_target_matches_a_per_state_reference():
    task = make("oscillator", n_agents=3)
    sol = lqr.solve_problem(task)
    rng = np.random.default_rng(3)
    x = task.sample_initial(rng, 5)
    u = rng.uniform(-1, 1, (5, 3))
    dt = rng.uniform(0.01, 0.1, 5)
    critic = QuadraticCritic(1.3 * sol.P)
    fast = quantities._true_vgi_target(critic, task, x, u, dt, "cpu")
    n = task.state_dim
    for k in range(5):
        # x' from the augmented exponential of (x, u)' = ([A B; 0 0] (x, u), 0).
        F = np.zeros((n + 3, n + 3))
        F[:n, :n], F[:n, n:] = task.A, task.B
        x_next = (scipy.linalg.expm(F * dt[k]) @ np.concatenate([x[k], u[k]]))[:n]
        grad_next = -2 * 1.3 * sol.P @ x_next
        slow = -2 * task.Q @ x[k] * dt[k] + np.exp(-task.rho * dt[k]) * (
            scipy.linalg.expm(task.A * dt[k]).T @ grad_next
        )
        np.testing.assert_allclose(fast[k], slow, rtol=1e-10, atol=1e-14)


@FEW
@given(oscillator_chains(max_agents=4, rho=st.floats(0.0, 2.0)), st.data())
def test_exact_oscillator_map_contracts_at_every_dt(task, data):
    x = data.draw(states(task))
    dt = data.draw(dt_values(task) | st.floats(0.1, 2.0))
    assert assert_vgi_contraction(task, dt, x) <= np.exp(-task.rho * dt) + 1e-12


def test_first_order_map_fails_to_contract_at_small_rho():
    task = make("oscillator", rho=0.05)
    x = task.sample_box(np.random.default_rng(0), 16)
    # docs/algorithms/vip.md: at rho 0.05 the first-order modulus exceeds 1 from dt 0.1.
    with pytest.raises(AssertionError, match=r"not a contraction: .* = 1\.\d+ >= 1 \(true model, euler map"):
        assert_vgi_contraction(task, 0.5, x, one_step="euler")
    paper = make("oscillator", rho=0.95)
    modulus = contraction_modulus(paper, 0.01, x, one_step="euler")
    assert 0.98 < modulus.max() < 1.0
    # 0.99 at dt 0.01 (docs/algorithms/vip.md, "VGI contraction on the oscillator")


def test_unstable_exact_map_fails_to_contract():
    task = LinearQuadraticTask([[1.0]], [[1.0]], [[1.0]], [[1.0]], rho=0.5)
    with pytest.raises(AssertionError, match="worst state x = \\[0.3\\] at dt = 0.2"):
        assert_vgi_contraction(task, 0.2, [[0.3]])


def test_learned_model_jacobian_by_autograd():
    task = make("oscillator")
    x = task.sample_box(np.random.default_rng(0), 6)
    phi = torch.as_tensor(scipy.linalg.expm(task.A * 0.05))

    def model(xt, ut, dt):  # an exact one-step model at dt = 0.05, written in torch
        return xt @ phi.T + torch.tanh(ut).sum(dim=1, keepdim=True)

    learned = contraction_modulus(task, 0.05, x, actions=np.zeros((6, 2)), model=model)
    np.testing.assert_allclose(learned, contraction_modulus(task, 0.05, x), rtol=1e-12)
    # An object with next_state (the learned models' interface) is used through that method.
    oracle = contraction_modulus(task, 0.05, x, model=TrueModel(task))
    np.testing.assert_allclose(oracle, contraction_modulus(task, 0.05, x), rtol=1e-12)


class _RippledModel(TrueModel):
    """The exact model plus small ripples: next states and rewards close, derivatives not."""

    def next_state(self, x, u, dt):
        return super().next_state(x, u, dt) + 1e-4 * torch.sin(300.0 * x)

    def reward(self, x, u):
        return super().reward(x, u) + 1e-3 * torch.sin(200.0 * x).sum(dim=1)


def test_model_derivatives_pass_for_the_exact_model_and_fail_for_a_rippled_one():
    task = make("oscillator")
    x = task.sample_box(np.random.default_rng(0), 32)
    u = np.random.default_rng(1).uniform(-5, 5, (32, 2))
    exact = ht.assert_model_derivatives_close(task, x, 0.05, TrueModel(task), TrueModel(task),
                                              actions=u, rtol=1e-6)
    assert exact["jacobian"] < 1e-8 and exact["reward_grad"] < 1e-8
    rippled = _RippledModel(task)
    with pytest.raises(AssertionError, match="model Jacobian .* exceeds rtol 0.1"):
        ht.assert_model_derivatives_close(task, x, 0.05, dynamics=rippled, actions=u)
    with pytest.raises(AssertionError, match="model reward gradient .* exceeds rtol 0.1"):
        ht.assert_model_derivatives_close(task, x, 0.05, reward=rippled, actions=u)
    # a numpy reward is differentiated by central differences
    numpy_reward = lambda x, u: task.reward(x, u)
    assert ht.assert_model_derivatives_close(task, x, 0.05, reward=numpy_reward,
                                             actions=u)["reward_grad"] < 1e-5
    with pytest.raises(UserError, match="dynamics=, reward="):
        ht.assert_model_derivatives_close(task, x, 0.05)


# -- the README example ---------------------------------------------------------------------------


def test_readme_example_runs():
    doc = ht.__doc__
    code = textwrap.dedent(doc[doc.index("    from hypothesis import given"):doc.index("\nA critic is")])
    namespace = {"my_critic": exact_critic}
    exec(code, namespace)  # noqa: S102 - the docstring's own example code
    settings(max_examples=8, deadline=None)(namespace["test_my_critic"])()
