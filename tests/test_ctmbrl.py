"""CT-MBRL (hjbcheck.algorithms.baselines.ctmbrl): the ODE solver, the imagined return as the integral
Bellman target of the exact value, the ensemble's per-trajectory members, and the model's fit to
observed sequences against closed forms."""

import numpy as np
import pytest
import scipy.linalg
import torch

from analytic import lqr
from analytic.problem import LinearQuadraticProblem
from hjbcheck import tasks
from hjbcheck.algorithms.baselines.ctmbrl import (
    CTMBRL,
    CTMBRLConfig,
    NeuralODEEnsemble,
    flow,
    imagine,
    n_step_returns,
    rk4,
)
from hjbcheck.algorithms.networks import TrueModel
from hjbcheck.algorithms.protocol import SEQUENCE_KEY
from hjbcheck.support.errors import UserError

torch.set_num_threads(1)


def test_rk4_is_fourth_order_on_a_linear_ode():
    A = np.array([[0.0, 1.0], [-2.0, -0.3]])
    z0 = torch.tensor([[1.0, -0.5]], dtype=torch.float64)
    exact = scipy.linalg.expm(A * 1.0) @ z0[0].numpy()
    At = torch.as_tensor(A)
    errors = [np.abs(rk4(lambda z: z @ At.T, z0, torch.ones(1, dtype=torch.float64), steps)[0]
                     .numpy() - exact).max() for steps in (10, 20)]
    assert errors[0] / errors[1] == pytest.approx(16.0, rel=0.1)


def test_the_imagined_return_of_the_exact_model_and_the_lqr_policy_is_the_value():
    """V*(x) = J + e^{-rho H} V*(x_H) along the optimal closed loop (the integral Bellman
    equation), to RK4's accuracy: what the critic's target converges to with an exact model."""
    task = tasks.make("oscillator", u_max=None)
    solution = lqr.solve_problem(task)
    K = torch.as_tensor(solution.K)
    x0 = torch.as_tensor(task.sample_box(np.random.default_rng(0), 16))
    true = TrueModel(task)
    H = 0.5
    J, x = imagine(x0, lambda x: -x @ K.T, true.rate, true.reward, task.rho, H, 50)
    target = J[-1].numpy() + np.exp(-task.rho * H) * solution.value(x[-1].numpy())
    assert np.allclose(target, solution.value(x0.numpy()), rtol=1e-7, atol=1e-10)
    # ... and at every intermediate time t_k = k H / 50 of the path (the averaged target's).
    G = n_step_returns(J, x, lambda z: torch.as_tensor(solution.value(z.numpy())), task.rho,
                       H / 50)
    assert np.allclose(G.numpy(), solution.value(x0.numpy())[None], rtol=1e-7, atol=1e-10)


def test_each_imagined_trajectory_follows_one_member():
    task = tasks.make("oscillator")
    algo = CTMBRL(task, CTMBRLConfig(model_hidden=(8,), critic_hidden=(8,), actor_hidden=(8,)),
                  seed=0)
    x = torch.as_tensor(task.sample_box(np.random.default_rng(1), 64), dtype=torch.float32)
    u = torch.zeros(64, task.action_dim)
    rates = algo.ensemble.member_rates(x, u)  # (E, M, n)
    assert not torch.allclose(rates[0], rates[1])  # independently initialised members
    field = algo._sampled_field(64)
    picked = field(x, u)
    member = [int(torch.nonzero((rates[:, i] == picked[i]).all(dim=1))[0]) for i in range(64)]
    assert set(member) == {0, 1, 2}  # uniformly drawn, one per trajectory
    assert torch.allclose(algo.ensemble.rate(x, u), rates.mean(dim=0))


def _batch(task, count=32, seed=2):
    rng = np.random.default_rng(seed)
    x = task.sample_box(rng, count)
    u = rng.uniform(-1.0, 1.0, size=(count, task.action_dim))
    dt = rng.uniform(*task.dt_range, size=count)
    s = tasks.Simulator(task).step(x, u, dt)
    raw = {"x": x, "u": u, "r": s.reward_rate, "R": s.discounted_reward, "x_next": s.x_next,
           "dt": dt}
    return {k: torch.as_tensor(np.asarray(v), dtype=torch.float32) for k, v in raw.items()}


@pytest.mark.parametrize("reward", ["exact", "learned"])
def test_the_actors_wait_for_the_model_and_the_reward_is_the_configured_one(reward):
    task = tasks.make("oscillator")
    config = CTMBRLConfig(model_hidden=(8,), critic_hidden=(8,), actor_hidden=(8,),
                          horizon_steps=3, actor_delay_steps=10, reward=reward)
    algo = CTMBRL(task, config, seed=0)
    assert isinstance(algo.models[1], TrueModel) == (reward == "exact")
    before = [p.clone() for p in algo.actors.parameters()]
    losses = algo.update(_batch(task), step=9)
    assert "actor" not in losses and ("model_reward" in losses) == (reward == "learned")
    assert all(torch.equal(a, b) for a, b in zip(before, algo.actors.parameters()))
    assert "actor" in algo.update(_batch(task), step=10)
    assert not all(torch.equal(a, b) for a, b in zip(before, algo.actors.parameters()))


# -- the model's fit to observed sequences ----------------------------------------------------

LQ = LinearQuadraticProblem(np.array([[0.0, 1.0], [-1.0, -0.5]]), np.eye(2), np.eye(2),
                            0.5 * np.eye(2), rho=0.5, name="lq2", agent_actions=[[0], [1]])
PERTURBATION = np.array([[0.0, 0.0], [0.3, -0.2]])  # A' = A + this: a wrong model


def _sequences(count=16, length=4, seed=0):
    """`count` observed sequences of `length` transitions of the LQ task (its exact simulator),
    a fresh random action and dt per interval: x0 (M, n), u (M, L, m), dt (M, L), x (M, L, n)."""
    rng = np.random.default_rng(seed)
    sim = tasks.Simulator(LQ, seed=seed)
    x = x0 = LQ.sample_box(rng, count)
    us, dts, xs = [], [], []
    for _ in range(length):
        u = rng.uniform(-2.0, 2.0, (count, 2))
        dt = rng.uniform(*LQ.dt_range, count)
        x = sim.step(x, u, dt).x_next
        us.append(u), dts.append(dt), xs.append(x)
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)
    return t(x0), t(np.stack(us, 1)), t(np.stack(dts, 1)), t(np.stack(xs, 1))


def _linear_field(A):
    At, Bt = torch.as_tensor(A), torch.as_tensor(LQ.B)
    return lambda x, u: x @ At.T + u @ Bt.T


def _closed_form_flow(A, x0, u, dt):
    """x' = A x + B u_j solved exactly through the intervals (expm of [[A, B u_j], [0, 0]])."""
    x0, u, dt = (v.numpy() for v in (x0, u, dt))
    n = len(A)
    out = np.zeros((*dt.shape, n))
    for i in range(dt.shape[0]):
        x = x0[i]
        for j in range(dt.shape[1]):
            M = np.zeros((n + 1, n + 1))
            M[:n, :n], M[:n, n] = A, LQ.B @ u[i, j]
            x = (scipy.linalg.expm(M * dt[i, j]) @ np.append(x, 1.0))[:n]
            out[i, j] = x
    return out


def test_the_flow_solves_through_every_interval_as_the_closed_form():
    """The exact field's flow reproduces the observed states (the simulator's Van Loan
    integral) and a wrong field's flow its own closed form, to RK4's accuracy, without
    restarting at an observed state."""
    x0, u, dt, x = _sequences()
    exact = flow(_linear_field(LQ.A), x0, u, dt, 2)
    assert torch.allclose(exact, x, rtol=0, atol=1e-7)  # measured 1.5e-8 (h <= 0.05)
    wrong = flow(_linear_field(LQ.A + PERTURBATION), x0, u, dt, 2).numpy()
    assert np.allclose(wrong, _closed_form_flow(LQ.A + PERTURBATION, x0, u, dt), atol=1e-7)
    assert np.abs(wrong - x.numpy())[:, -1].max() > 1e-3  # the wrong model is seen


def _ensemble_with_field(field, members=2):
    ensemble = NeuralODEEnsemble(2, 2, members, (4,), "silu", 2)
    ensemble.member_rate = lambda k, x, u: field(x, u)  # every member the given field
    return ensemble


def test_the_sequence_loss_is_zero_at_the_exact_model_and_the_closed_form_for_a_wrong_one():
    """mean ||(x_hat_j - x_j) / (t_j sigma)||^2 over rows and the 4 observations, summed
    over the 2 members: 0 with the exact field (to RK4's error), the closed form's value with
    A' = A + PERTURBATION; sequences of length 1 are the transition fit."""
    x0, u, dt, x = _sequences()
    exact = _ensemble_with_field(_linear_field(LQ.A))
    exact.fit_normalisation(x0, u[:, 0], dt[:, 0], x[:, 0])
    sigma = exact.rate_norm.std.double().numpy()
    wrong = _ensemble_with_field(_linear_field(LQ.A + PERTURBATION))
    wrong.load_state_dict(exact.state_dict())
    t = np.cumsum(dt.numpy(), axis=1)[:, :, None]
    closed = _closed_form_flow(LQ.A + PERTURBATION, x0, u, dt)
    expected = 2 * (((closed - x.numpy()) / (t * sigma)) ** 2).sum(axis=2).mean()
    assert float(wrong.loss(x0, u, dt, x)) == pytest.approx(expected, rel=1e-6)
    assert float(exact.loss(x0, u, dt, x)) < 1e-8 * expected
    # One transition: the error of one interval from the observed state, as before sequences.
    one = _closed_form_flow(LQ.A + PERTURBATION, x0, u[:, :1], dt[:, :1])[:, 0]
    first = 2 * (((one - x[:, 0].numpy()) / (dt[:, :1].numpy() * sigma)) ** 2).sum(1).mean()
    assert float(wrong.loss(x0, u[:, :1], dt[:, :1], x[:, :1])) == pytest.approx(first, rel=1e-6)


def test_a_sequence_fitted_update_fits_the_sequences_and_needs_them():
    task = tasks.make("oscillator")
    config = CTMBRLConfig(model_hidden=(8,), critic_hidden=(8,), actor_hidden=(8,),
                          horizon_steps=2, model_fit="sequence", sequence_length=3,
                          batch_size=32)
    algo = CTMBRL(task, config, seed=0)
    assert algo.requirements.sequence_length == 3 and algo.requirements.sequence_batch == 10
    batch = _batch(task)
    with pytest.raises(UserError, match="model_fit"):
        algo.update(batch, step=0)
    rng = np.random.default_rng(4)
    sim = tasks.Simulator(task, seed=4)
    x = task.sample_box(rng, 10)
    rows = []
    for _ in range(3):
        u = rng.uniform(-1.0, 1.0, (10, task.action_dim))
        dt = rng.uniform(*task.dt_range, 10)
        s = sim.step(x, u, dt)
        rows.append({"x": x, "u": u, "dt": dt, "x_next": s.x_next})
        x = s.x_next
    seq = {k: torch.as_tensor(np.stack([r[k] for r in rows], 1), dtype=torch.float32)
           for k in rows[0]}
    fresh = CTMBRL(task, config, seed=0)
    losses = fresh.update({**batch, SEQUENCE_KEY: seq}, step=0)
    again = CTMBRL(task, config, seed=0)
    again.ensemble.fit_normalisation(batch["x"], batch["u"], batch["dt"], batch["x_next"])
    with torch.no_grad():
        expected = again.ensemble.loss(seq["x"][:, 0], seq["u"], seq["dt"], seq["x_next"])
    assert losses["model_dynamics"] == pytest.approx(expected.item(), rel=1e-6)
