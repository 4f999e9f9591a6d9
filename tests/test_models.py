"""hjbcheck.algorithms.networks: seeded initialisation, the rate parametrisation, normalisation, TrueModel."""

import numpy as np
import pytest
import scipy.linalg
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hjbcheck import tasks
from hjbcheck.algorithms.networks import (
    DynamicsModel,
    RewardModel,
    Standardiser,
    TrueModel,
    ValueNetwork,
    mlp,
)

torch.set_num_threads(1)
DT = torch.float64


def _generator(seed=0):
    return torch.Generator().manual_seed(seed)


def test_mlp_seeded_by_its_generator_only():
    state = torch.get_rng_state()
    a = mlp(3, (8, 8), 2, "tanh", _generator(5))
    b = mlp(3, (8, 8), 2, "tanh", _generator(5))
    c = mlp(3, (8, 8), 2, "tanh", _generator(6))
    assert torch.equal(torch.get_rng_state(), state)  # the global RNG is untouched
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.equal(pa, pb)
    assert not torch.equal(a[0].weight, c[0].weight)
    # PyTorch's default Linear range U(-1/sqrt(fan_in), 1/sqrt(fan_in))
    assert a[0].weight.abs().max() <= 1 / np.sqrt(3) and a[2].weight.abs().max() <= 1 / np.sqrt(8)
    assert [type(m).__name__ for m in a] == ["Linear", "Tanh", "Linear", "Tanh", "Linear"]
    with pytest.raises(ValueError, match="activation"):
        mlp(3, (8,), 2, "sigmoid")


def test_standardiser_fit_and_constant_feature():
    s = Standardiser(3)
    v = torch.randn(200, 3, generator=_generator()) * torch.tensor([2.0, 0.5, 0.0]) + 1.0
    s.fit(v)
    z = s(v)
    assert torch.allclose(z[:, :2].mean(0), torch.zeros(2), atol=1e-5)
    assert torch.allclose(z[:, :2].std(0, unbiased=False), torch.ones(2), atol=1e-5)
    assert s.std[2] == 1.0 and torch.allclose(z[:, 2], torch.zeros(200))  # constant: shifted only
    assert torch.allclose(s.inverse(z), v, atol=1e-6)
    assert bool(s.fitted)


def _oscillator_data(count=512, seed=0):
    task = tasks.make("oscillator")
    rng = np.random.default_rng(seed)
    sim = tasks.Simulator(task, seed=seed)
    x = task.sample_box(rng, count)
    u = rng.uniform(-10, 10, (count, task.action_dim))
    s = sim.step(x, u)
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)
    return task, t(x), t(u), t(s.dt), t(s.x_next), t(s.reward_rate)


def test_dynamics_model_is_x_plus_dt_rate_and_its_loss_is_scaled_eq_dyna():
    _, x, u, dt, x_next, _ = _oscillator_data()
    model = DynamicsModel(4, 2, generator=_generator())
    assert not model.fitted
    model.fit_normalisation(x, u, dt, x_next)
    assert model.fitted
    rate = model.rate(x, u, dt)
    assert rate.shape == (512, 4)
    assert torch.allclose(model.next_state(x, u, dt), x + dt[:, None] * rate)
    # loss = mean_k sum_j ((x'_pred - x')_j / (dt_k std_j))^2, eq. dyna rescaled per sample
    err = (model.next_state(x, u, dt) - x_next) / (dt[:, None] * model.rate_norm.std)
    assert torch.allclose(model.loss(x, u, dt, x_next), (err ** 2).sum(1).mean(), rtol=1e-4)


def test_dynamics_model_learns_the_instantaneous_rate():
    task, x, u, dt, x_next, _ = _oscillator_data(2048)
    model = DynamicsModel(4, 2, generator=_generator())
    model.fit_normalisation(x, u, dt, x_next)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    g = _generator(1)
    for _ in range(600):
        i = torch.randint(len(x), (256,), generator=g)
        loss = model.loss(x[i], u[i], dt[i], x_next[i])
        opt.zero_grad()
        loss.backward()
        opt.step()
    f = torch.as_tensor(task.dynamics(x.double().numpy(), u.double().numpy()), dtype=torch.float32)
    with torch.no_grad():
        err = (model.rate(x, u, torch.zeros_like(dt)) - f).norm() / f.norm()
    assert err < 0.05


def test_reward_model_shapes_normalisation_and_loss():
    _, x, u, _, _, r = _oscillator_data()
    model = RewardModel(4, 2, generator=_generator())
    model.fit_normalisation(x, u, r)
    pred = model.reward(x, u)
    assert pred.shape == (512,)
    z = (pred - r) / model.reward_norm.std
    assert torch.allclose(model.loss(x, u, r), (z ** 2).mean(), rtol=1e-4)


@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_value_network_shape_and_seed(activation):
    a = ValueNetwork(4, (16, 16), activation, _generator(3))
    b = ValueNetwork(4, (16, 16), activation, _generator(3))
    x = torch.randn(7, 4)
    assert a(x).shape == (7,)
    assert torch.equal(a(x), b(x))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), n_agents=st.integers(2, 3))
def test_true_model_lq_step_matches_the_simulator_and_its_jacobian_is_expm(seed, n_agents):
    task = tasks.make("oscillator", n_agents=n_agents)
    rng = np.random.default_rng(seed)
    x = task.sample_box(rng, 6)
    u = rng.uniform(-5, 5, (6, task.action_dim))
    dt = rng.uniform(0.01, 0.5, 6)
    expected = tasks.Simulator(task).step(x, u, dt).x_next
    model = TrueModel(task)
    xt = torch.as_tensor(x, dtype=DT).requires_grad_(True)
    ut, dtt = torch.as_tensor(u, dtype=DT), torch.as_tensor(dt, dtype=DT)
    x_next = model.next_state(xt, ut, dtt)
    np.testing.assert_allclose(x_next.detach().numpy(), expected, rtol=1e-9, atol=1e-10)
    for k in range(6):
        def one_step(z, k=k):
            return model.next_state(z[None], ut[k:k + 1], dtt[k:k + 1])[0]

        J = torch.autograd.functional.jacobian(one_step, xt[k])
        np.testing.assert_allclose(J.numpy(), scipy.linalg.expm(task.A * dt[k]), rtol=1e-9,
                                   atol=1e-10)
    np.testing.assert_allclose(model.rate(xt, ut, dtt).detach().numpy(), task.dynamics(x, u))
    np.testing.assert_allclose(model.reward(xt, ut).detach().numpy(), task.reward(x, u))


def test_true_model_rk4_on_a_nonlinear_task_matches_the_simulator():
    task = tasks.make("coupled_duffing")
    rng = np.random.default_rng(0)
    x = task.sample_box(rng, 16)
    u = rng.uniform(-1, 1, (16, task.action_dim))
    dt = rng.uniform(*task.dt_range, 16)
    expected = tasks.Simulator(task, substeps=8).step(x, u, dt).x_next
    got = TrueModel(task, substeps=8).next_state(*(torch.as_tensor(a, dtype=DT) for a in (x, u, dt)))
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError):
        TrueModel(task, substeps=0)


def _fitted_model_derivative_errors(activation: str) -> tuple[float, float]:
    """Errors of dx'/dx (non-identity part) and grad_x r of models fitted to exact oscillator
    data, 600 Adam steps on box states, random actions and dt."""
    task = tasks.make("oscillator")
    true = TrueModel(task)
    rng = np.random.default_rng(0)

    def data(count=256):
        f = lambda a: torch.as_tensor(a, dtype=torch.float32)
        x, u = f(task.sample_box(rng, count)), f(rng.uniform(-5, 5, (count, 2)))
        dt = f(rng.uniform(0.01, 0.1, count))
        return x, u, dt, true.next_state(x, u, dt).float(), true.reward(x, u).float()

    g = _generator(0)
    dyn = DynamicsModel(4, 2, (64, 64), activation, g)
    rew = RewardModel(4, 2, (64, 64), activation, g)
    optim = torch.optim.Adam([*dyn.parameters(), *rew.parameters()], lr=1e-3)
    x, u, dt, x_next, r = data()
    dyn.fit_normalisation(x, u, dt, x_next)
    rew.fit_normalisation(x, u, r)
    for _ in range(600):
        x, u, dt, x_next, r = data()
        loss = dyn.loss(x, u, dt, x_next) + rew.loss(x, u, r)
        optim.zero_grad()
        loss.backward()
        optim.step()
    x, u, dt, _, _ = data()
    jac = lambda step: torch.func.vmap(torch.func.jacrev(
        lambda a, b, c: step(a[None], b[None], c[None])[0]))(x, u, dt).float()
    grad = lambda reward: torch.func.vmap(torch.func.grad(
        lambda a, b: reward(a[None], b[None])[0]))(x, u).float()
    J, J_true = jac(dyn.next_state).detach(), jac(true.next_state)
    r_x, r_x_true = grad(rew.reward).detach(), grad(true.reward)
    return (float((J - J_true).norm() / (J_true - torch.eye(4)).norm()),
            float((r_x - r_x_true).norm() / r_x_true.norm()))


def test_smooth_models_have_far_more_accurate_derivatives_than_relu_ones():
    # Why VIPConfig.model_activation defaults to silu: the VGI target is built from dx'/dx and
    # grad_x r, and a ReLU network's derivatives are piecewise constant (hjbcheck/algorithms/vip/).
    relu, silu = _fitted_model_derivative_errors("relu"), _fitted_model_derivative_errors("silu")
    assert silu[0] < 0.5 * relu[0] and silu[1] < 0.5 * relu[1], (relu, silu)
    assert silu[0] < 0.15 and silu[1] < 0.1, silu
