"""hjbcheck.algorithms.vip: every loss against a per-sample reference, the LQR fixed points, the interface."""

import io
import itertools
import math

import numpy as np
import pytest
import scipy.linalg
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hjbcheck import tasks
from hjbcheck.algorithms.config import learning_rate_factor
from hjbcheck.algorithms.exploration import exploration_std
from hjbcheck.algorithms.hjb import hjb_residual, instantaneous_advantage, value_and_grad
from hjbcheck.algorithms.networks import DynamicsModel, RewardModel, TrueModel, ValueNetwork
from hjbcheck.algorithms.vip import (
    VIP,
    GaussianActor,
    VIPConfig,
    anchor_target,
    critic_loss,
    vgi_target,
)
from hjbcheck.support.errors import UserError

torch.set_num_threads(1)
F64 = torch.float64
# The paper's form of the residual and the VGI target: the replay data's actions, left-point reward.
PAPER_ACTIONS = {"residual_action": "data", "vgi_action": "data", "vgi_quadrature": "left",
                 "state_jitter": 0.0}


def _generator(seed=0):
    return torch.Generator().manual_seed(seed)


def _lqr(task):
    n = task.state_dim
    P = scipy.linalg.solve_continuous_are(task.A - 0.5 * task.rho * np.eye(n), task.B, task.Q, task.R)
    return P, np.linalg.solve(task.R, task.B.T @ P)


class ExactValue(torch.nn.Module):
    """V*(x) = -x'Px as a torch module."""

    def __init__(self, P, dtype=F64):
        super().__init__()
        self.register_buffer("P", torch.as_tensor(P, dtype=dtype))

    def forward(self, x):
        return -((x @ self.P) * x).sum(dim=1)


@pytest.fixture(scope="module")
def oscillator():
    return tasks.make("oscillator")


def _random_batch(task, count, seed=0, dtype=F64):
    rng = np.random.default_rng(seed)
    x = task.sample_box(rng, count)
    u = rng.uniform(-10, 10, (count, task.action_dim))
    s = tasks.Simulator(task, seed=seed).step(x, u)
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=dtype)
    return {"x": t(x), "u": t(u), "r": t(s.reward_rate), "R": t(s.discounted_reward), "x_next": t(s.x_next),
            "dt": t(s.dt)}


def _learned(task, seed=0, dtype=F64):
    g = _generator(seed)
    value = ValueNetwork(task.state_dim, (32, 32), "tanh", g).to(dtype)
    dyn = DynamicsModel(task.state_dim, task.action_dim, (32, 32), "relu", g).to(dtype)
    rew = RewardModel(task.state_dim, task.action_dim, (32, 32), "relu", g).to(dtype)
    return value, dyn, rew


def _fitted(task, count):
    """`_learned` networks and a random batch that has set the models' standardisation."""
    value, dyn, rew = _learned(task)
    b = _random_batch(task, count)
    dyn.fit_normalisation(b["x"], b["u"], b["dt"], b["x_next"])
    rew.fit_normalisation(b["x"], b["u"], b["r"])
    return value, dyn, rew, b


def _grad(fn, x):
    """Per-sample gradient of a scalar function of one state (the slow reference)."""
    x = x.detach().clone().requires_grad_(True)
    (g,) = torch.autograd.grad(fn(x), x)
    return g


# --------------------------------------------------------------------------------------------
# The losses against per-sample references
# --------------------------------------------------------------------------------------------


def test_hjb_residual_matches_a_per_sample_loop(oscillator):
    value, _dyn, _rew = _learned(oscillator)
    b = _random_batch(oscillator, 32)
    f = oscillator.dynamics(b["x"], b["u"])
    res = hjb_residual(value, b["x"], f, b["r"], oscillator.rho)
    for k in range(32):
        gk = _grad(lambda z: value(z[None])[0], b["x"][k])
        ref = -oscillator.rho * value(b["x"][k:k + 1])[0] + gk @ f[k] + b["r"][k]
        assert torch.allclose(res[k], ref, rtol=1e-12, atol=1e-14)
    # create_graph: the residual trains the weights, like the per-sample one does
    res.abs().mean().backward()
    batched = [p.grad.clone() for p in value.parameters()]
    value.zero_grad()
    total = 0
    for k in range(32):
        xk = b["x"][k:k + 1].clone().requires_grad_(True)
        vk = value(xk)
        (gk,) = torch.autograd.grad(vk.sum(), xk, create_graph=True)
        total = total + (-oscillator.rho * vk[0] + gk[0] @ f[k] + b["r"][k]).abs() / 32
    total.backward()
    for p, ref in zip(value.parameters(), batched):
        assert torch.allclose(p.grad, ref, rtol=1e-10, atol=1e-13)
    assert not hjb_residual(value, b["x"], f, b["r"], oscillator.rho, create_graph=False).requires_grad


def test_anchor_target_matches_its_formula(oscillator):
    value, _, _ = _learned(oscillator)
    b = _random_batch(oscillator, 16)
    target = anchor_target(value, b["x_next"], b["R"], b["dt"], oscillator.rho)
    for k in range(16):
        ref = b["R"][k] + math.exp(-oscillator.rho * b["dt"][k].item()) * value(b["x_next"][k:k + 1])[0]
        assert torch.allclose(target[k], ref.detach())
    assert not target.requires_grad


@pytest.mark.parametrize("jacobian", ["one_step", "rate"])
@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("observed_next", [True, False])
def test_vgi_target_matches_a_per_sample_jacobian_loop(oscillator, jacobian, sign, observed_next):
    value, dyn, rew, b = _fitted(oscillator, 24)
    g = vgi_target(value, dyn.next_state, rew.reward, b["x"], b["u"], b["dt"], oscillator.rho,
                   x_next=b["x_next"] if observed_next else None, jacobian=jacobian,
                   reward_sign=sign)
    assert g.shape == (24, 4) and not g.requires_grad
    for k in range(24):
        uk, dtk = b["u"][k:k + 1], b["dt"][k:k + 1]

        def one_step(z, uk=uk, dtk=dtk):
            return dyn.next_state(z[None], uk, dtk)[0]

        J = torch.autograd.functional.jacobian(one_step, b["x"][k])
        if jacobian == "rate":
            J = (J - torch.eye(4, dtype=F64)) / dtk
        x_next = b["x_next"][k] if observed_next else one_step(b["x"][k]).detach()
        grad_v = _grad(lambda z: value(z[None])[0], x_next)
        grad_r = _grad(lambda z, uk=uk: rew.reward(z[None], uk)[0], b["x"][k])
        ref = sign * grad_r * dtk + torch.exp(-oscillator.rho * dtk) * (J.T @ grad_v)
        assert torch.allclose(g[k], ref, rtol=1e-9, atol=1e-12)


def test_critic_loss_matches_its_terms(oscillator):
    value, dyn, rew, b = _fitted(oscillator, 20)
    target, _, _ = _learned(oscillator, seed=1)
    rho = oscillator.rho
    for scale in ("relative", "paper"):
        config = VIPConfig(loss_scale=scale, lambda_anchor=0.7, lambda_g=3.0, **PAPER_ACTIONS)
        loss, parts = critic_loss(value, target, dyn, rew, b, rho, config)
        res, anc, vgi, r_abs, tv2, g2 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        g = vgi_target(value, dyn.next_state, rew.reward, b["x"], b["u"], b["dt"], rho,
                       x_next=b["x_next"])
        for k in range(20):
            xk, uk = b["x"][k:k + 1], b["u"][k:k + 1]
            vk, gk = value(xk)[0], _grad(lambda z: value(z[None])[0], b["x"][k])
            fk = dyn.rate(xk, uk, torch.zeros(1, dtype=F64))[0]
            res += abs((-rho * vk + gk @ fk + b["r"][k]).item()) / 20
            tk = b["R"][k] + math.exp(-rho * b["dt"][k].item()) * target(b["x_next"][k:k + 1])[0]
            anc += ((vk - tk) ** 2).item() / 20
            vgi += ((gk - g[k]) ** 2).sum().item() / 20
            r_abs += abs(b["r"][k].item()) / 20
            tv2 += tk.item() ** 2 / 20
            g2 += (g[k] ** 2).sum().item() / 20
        assert parts["res"] == pytest.approx(res, rel=1e-9)
        assert parts["anchor"] == pytest.approx(anc, rel=1e-9)
        assert parts["vgi"] == pytest.approx(vgi, rel=1e-9)
        if scale == "paper":
            expected = res + 0.7 * anc + 3.0 * vgi
        else:
            s_r = r_abs + rho * math.sqrt(tv2)
            expected = res / s_r + 0.7 * anc / tv2 + 3.0 * math.sqrt(vgi / g2)
        assert loss.item() == pytest.approx(expected, rel=1e-9)


def test_novgi_computes_no_vgi_target(oscillator, monkeypatch):
    from hjbcheck.algorithms.vip import losses

    def refuse(*args, **kwargs):
        raise AssertionError("vip-novgi computed a VGI target")

    monkeypatch.setattr(losses, "policy_backup", refuse)  # critic_loss computes g through it
    value, dyn, rew = _learned(oscillator)
    b = _random_batch(oscillator, 8)
    _, parts = critic_loss(value, value, dyn, rew, b, oscillator.rho,
                           VIPConfig(variant="vip-novgi", **PAPER_ACTIONS))
    assert "vgi" not in parts
    with pytest.raises(AssertionError, match="VGI"):
        critic_loss(value, value, dyn, rew, b, oscillator.rho, VIPConfig(**PAPER_ACTIONS))


# --------------------------------------------------------------------------------------------
# Fixed points with the exact model and the LQR value
# --------------------------------------------------------------------------------------------


def _lqr_states(task, count, seed):
    P, K = _lqr(task)
    rng = np.random.default_rng(seed)
    x = torch.as_tensor(task.sample_box(rng, count), dtype=F64)
    return P, K, x, x @ torch.as_tensor(-K.T)


def _vgi_error(task, dt, jacobian="one_step", sign=1.0, seed=0):
    P, _K, x, u = _lqr_states(task, 256, seed)
    model = TrueModel(task)
    dt = torch.full((256,), dt, dtype=F64)
    g = vgi_target(ExactValue(P), model.next_state, model.reward, x, u, dt, task.rho,
                   jacobian=jacobian, reward_sign=sign)
    true = -2 * x @ torch.as_tensor(P)
    return ((g - true).norm() / true.norm()).item()


def test_vgi_target_of_the_exact_value_is_the_true_gradient_to_second_order(oscillator):
    # The exact gradient is a fixed point of the VGI target up to O(dt^2) (left-point reward
    # gradient, action held over the step): the error shrinks 4x when dt halves.
    errors = [_vgi_error(oscillator, dt) for dt in (0.02, 0.01, 0.005)]
    assert errors[1] < 3e-3
    for coarse, fine in itertools.pairwise(errors):
        assert 3.3 < coarse / fine < 4.7
    # The planted defects do not have the true gradient as a fixed point.
    assert _vgi_error(oscillator, 0.01, jacobian="rate") > 0.5
    assert _vgi_error(oscillator, 0.01, sign=-1.0) > 0.05


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), n_agents=st.integers(2, 3), scale=st.floats(0.1, 3.0))
def test_advantage_of_the_exact_value_is_zero_at_the_lqr_action_and_negative_elsewhere(
        seed, n_agents, scale):
    task = tasks.make("oscillator", n_agents=n_agents)
    P, _K, x, u_star = _lqr_states(task, 32, seed)
    model = TrueModel(task)
    V, grad_V = value_and_grad(ExactValue(P), x)
    a_star = instantaneous_advantage(V, grad_V, model.rate(x, u_star), model.reward(x, u_star), task.rho)
    assert a_star.abs().max() < 1e-10 * (1 + V.abs().max())
    du = scale * torch.as_tensor(np.random.default_rng(seed + 1).standard_normal(u_star.shape))
    u = u_star + du
    a = instantaneous_advantage(V, grad_V, model.rate(x, u), model.reward(x, u), task.rho)
    # A(x, u) = -(u - u*)' R (u - u*) exactly
    expected = -((du @ torch.as_tensor(task.R)) * du).sum(1)
    assert torch.allclose(a, expected, rtol=1e-8, atol=1e-12)
    assert (a < 0).all()


# --------------------------------------------------------------------------------------------
# Config, exploration, actors
# --------------------------------------------------------------------------------------------


def test_config_defaults_follow_the_paper_and_bad_values_are_user_errors():
    c = VIPConfig()
    assert (c.replay_size, c.tau, c.lr_actor, c.lr_critic, c.lr_dynamics, c.lr_reward,
            c.exploration_steps) == (10_000, 0.001, 1e-4, 1e-3, 1e-3, 1e-3, 1000)
    assert c.critic_hidden == (128, 128) and c.actor_hidden == (128, 128, 64)
    assert c.activation == "tanh" and c.use_vgi and not VIPConfig(variant="vip-novgi").use_vgi
    assert (c.residual_action, c.vgi_action, c.vgi_quadrature) == ("policy", "policy", "trapezoid")
    assert c.state_jitter == 0.3
    # departures measured in docs/algorithms/vip.md ("The paper's settings and ours")
    assert (c.model_activation, c.lr_final_fraction, c.lr_decay_steps) == ("silu", 0.1, 1000.0)
    assert c.actor_delay_steps == 500
    for bad in ({"variant": "vipp"}, {"tau": 0.0}, {"lr_critic": -1.0}, {"lambda_g": 0.0},
                {"observation": "partial"}, {"batch_size": 0},
                {"critic_hidden": ()}, {"loss_scale": "auto"}, {"exploration_steps": -1},
                {"vgi_action": "mean"}, {"residual_action": "greedy"}, {"vgi_quadrature": "mid"},
                {"model_activation": "gelu"}, {"lr_decay_steps": 0.0}):
        with pytest.raises(UserError):
            VIPConfig(**bad)


def test_config_reads_from_a_dict_with_the_project_loader():
    from hjbcheck.support.config import from_dict, to_dict

    c = from_dict(VIPConfig, {"critic_hidden": [64, 64], "activation": "relu", "lambda_g": 300},
                  "algo")
    assert c.critic_hidden == (64, 64) and c.lambda_g == 300.0
    assert from_dict(VIPConfig, to_dict(c), "algo") == c
    with pytest.raises(UserError):
        from_dict(VIPConfig, {"lambda_gg": 1.0}, "algo")


def test_learning_rate_schedule_is_fixed_then_decays_and_update_applies_it(oscillator):
    c = VIPConfig(exploration_steps=100, lr_final_fraction=0.1, lr_decay_steps=50.0)
    assert learning_rate_factor(c, 0) == learning_rate_factor(c, 99) == 1.0
    assert learning_rate_factor(c, 150) == pytest.approx(0.1 + 0.9 * math.exp(-1))
    assert learning_rate_factor(c, 10**6) == pytest.approx(0.1)
    assert learning_rate_factor(VIPConfig(lr_final_fraction=1.0), 10**6) == 1.0
    for bad in (0.0, 1.5):
        with pytest.raises(UserError):
            VIPConfig(lr_final_fraction=bad)
    agent = VIP(oscillator, VIPConfig(**{**SMALL, "exploration_steps": 100,
                                         "lr_final_fraction": 0.1, "lr_decay_steps": 50.0}))
    agent.update(_rollout_batch(oscillator, agent, seed=0, step=150), step=150)
    factor = 0.1 + 0.9 * math.exp(-1)
    assert agent.critic_optim.param_groups[0]["lr"] == pytest.approx(agent.config.lr_critic * factor)
    assert agent.actor_optim.param_groups[0]["lr"] == pytest.approx(agent.config.lr_actor * factor)
    assert agent._model_optim["dynamics"].param_groups[0]["lr"] == \
        pytest.approx(agent.config.lr_dynamics * factor)
    assert agent._model_optim["reward"].param_groups[0]["lr"] == \
        pytest.approx(agent.config.lr_reward * factor)


def test_update_reads_the_step_it_is_given_without_acting(oscillator):
    """A caller that never acts (critic-only studies, replayed data) still gets the schedules
    of the step it passes: the learning-rate decay and the actors' delay."""
    config = VIPConfig(**{**SMALL, "exploration_steps": 100, "lr_final_fraction": 0.1,
                          "lr_decay_steps": 50.0, "actor_delay_steps": 120})
    rng = np.random.default_rng(0)
    x = oscillator.sample_box(rng, 64)
    u = rng.uniform(-10.0, 10.0, size=(64, 2))  # no agent.act anywhere
    s = tasks.Simulator(oscillator, seed=0).step(x, u, 0.05)
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)
    batch = {"x": t(x), "u": t(u), "r": t(s.reward_rate), "R": t(s.discounted_reward),
             "x_next": t(s.x_next), "dt": t(s.dt)}
    early, late = VIP(oscillator, config, seed=0), VIP(oscillator, config, seed=0)
    out = early.update(batch, step=50)
    assert "actor" not in out and early.env_step == 50
    assert early.critic_optim.param_groups[0]["lr"] == config.lr_critic
    out = late.update(batch, step=150)
    assert "actor" in out and late.env_step == 150
    assert out["exploration_std"] == pytest.approx(exploration_std(config, 150))
    factor = 0.1 + 0.9 * math.exp(-1)
    assert late.critic_optim.param_groups[0]["lr"] == pytest.approx(config.lr_critic * factor)
    # The step survives a state_dict round trip (an exact resume).
    resumed = VIP(oscillator, config, seed=1)
    resumed.load_state_dict(_roundtrip(late.state_dict()))
    assert resumed.env_step == 150


def test_actors_are_not_updated_before_the_delay(oscillator):
    agent = VIP(oscillator, VIPConfig(**{**SMALL, "actor_delay_steps": 10}))
    x, dt = torch.randn(8, 4), torch.full((8,), 0.05)
    before = agent.policy(x, dt)
    out = agent.update(_rollout_batch(oscillator, agent, seed=0, step=9), step=9)
    assert "actor" not in out and torch.equal(agent.policy(x, dt), before)
    assert "critic" in out and "model_dynamics" in out
    out = agent.update(_rollout_batch(oscillator, agent, seed=1, step=10), step=10)
    assert "actor" in out and not torch.equal(agent.policy(x, dt), before)
    with pytest.raises(UserError):
        VIPConfig(actor_delay_steps=-1)


def test_gaussian_actor_log_prob_and_squashing():
    actor = GaussianActor(4, 2, u_max=np.array([10.0, 2.0]), dt_scale=0.1, hidden=(16, 16, 8),
                          generator=_generator())
    obs, dt = torch.randn(50, 4), torch.rand(50) * 0.1
    assert actor(obs, dt).abs().max() < 0.05 * 2.0  # near-zero initial mean
    with torch.no_grad():
        actor.net[-1].weight.mul_(1e4)
    mean = actor(obs * 100, dt)
    assert (mean.abs() <= torch.tensor([10.0, 2.0])).all() and mean.abs().max() > 1.0
    u, std = torch.randn(50, 2), torch.tensor([0.5, 0.2])
    ref = torch.distributions.Normal(mean, std).log_prob(u).sum(1)
    assert torch.allclose(actor.log_prob(obs * 100, dt, u, std), ref, atol=1e-5)


# --------------------------------------------------------------------------------------------
# The VIP interface
# --------------------------------------------------------------------------------------------


def _rollout_batch(task, agent, count=64, seed=0, step=0):
    rng = np.random.default_rng(seed)
    sim = tasks.Simulator(task, seed=seed)
    x = task.sample_box(rng, count)
    dt = sim.draw_dt(count)
    u = agent.act(torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(dt, dtype=torch.float32),
                  step, explore=True).numpy()
    s = sim.step(x, u, dt)
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)
    return {"x": t(x), "u": t(u), "r": t(s.reward_rate), "R": t(s.discounted_reward),
            "x_next": t(s.x_next), "dt": t(dt)}


SMALL = {"critic_hidden": (32, 32), "model_hidden": (32, 32), "actor_hidden": (32, 32, 16)}


@pytest.mark.parametrize("oracle", [False, True])
def test_vip_interface_shapes_and_clipping(oscillator, oracle):
    agent = VIP(oscillator, VIPConfig(oracle=oracle, **SMALL), seed=3)
    assert agent.name == "vip" and agent.device == torch.device("cpu")
    assert VIP(oscillator, VIPConfig(variant="vip-novgi", **SMALL)).name == "vip-novgi"
    x, dt = torch.randn(10, 4) * 5, torch.full((10,), 0.05)
    u = agent.act(x, dt, 0, explore=True)
    assert u.shape == (10, 2) and (u.abs() <= 10).all()
    assert torch.equal(agent.act(x, dt, 0, explore=False), agent.policy(x, dt))
    assert agent.value(x).shape == (10,) and agent.value_grad(x).shape == (10, 4)
    dyn, rew = agent.models
    assert dyn.next_state(x, u, dt).shape == (10, 4) and rew.reward(x, u).shape == (10,)
    assert isinstance(dyn, TrueModel) == oracle
    delay = agent.config.actor_delay_steps
    out = agent.update(_rollout_batch(oscillator, agent, step=delay), step=delay)
    expected = {"critic", "critic_res", "critic_anchor", "critic_vgi", "actor"}
    expected |= set() if oracle else {"model_dynamics", "model_reward"}
    assert expected <= set(out) and all(math.isfinite(v) for v in out.values())


def test_value_is_differentiable_for_the_audit(oscillator):
    agent = VIP(oscillator, VIPConfig(**SMALL), seed=0)
    x = torch.randn(5, 4, requires_grad=True)
    (g,) = torch.autograd.grad(agent.value(x).sum(), x)
    assert torch.allclose(g, agent.value_grad(x.detach()))


def _params(agent):
    nets = [agent.critic, agent.critic_target, agent.actors]
    nets += [m for m in agent.models if isinstance(m, torch.nn.Module)]
    return torch.cat([p.detach().flatten() for m in nets for p in m.parameters()])


def test_same_seed_same_weights_and_updates(oscillator):
    a, b = (VIP(oscillator, VIPConfig(**SMALL), seed=11) for _ in range(2))
    c = VIP(oscillator, VIPConfig(**SMALL), seed=12)
    assert torch.equal(_params(a), _params(b)) and not torch.equal(_params(a), _params(c))
    for agent in (a, b):
        for k in range(3):
            agent.update(_rollout_batch(oscillator, agent, seed=k, step=k), step=k)
    assert torch.equal(_params(a), _params(b))


def _roundtrip(state):
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


@pytest.mark.parametrize("oracle", [False, True])
def test_state_dict_round_trip_and_resume_equals_an_uninterrupted_run(oscillator, oracle):
    config = VIPConfig(oracle=oracle, **SMALL)
    straight = VIP(oscillator, config, seed=5)
    for k in range(3):
        straight.update(_rollout_batch(oscillator, straight, seed=k, step=1000 + k), step=1000 + k)
    saved = _roundtrip(straight.state_dict())
    resumed = VIP(oscillator, config, seed=99)  # another seed: everything comes from the state
    resumed.load_state_dict(saved)
    x, dt = torch.randn(8, 4), torch.full((8,), 0.03)
    assert torch.equal(resumed.value(x), straight.value(x))
    assert torch.equal(resumed.policy(x, dt), straight.policy(x, dt))
    assert torch.equal(_params(resumed), _params(straight))
    for agent in (straight, resumed):
        for k in range(3, 5):
            agent.update(_rollout_batch(oscillator, agent, seed=k, step=1000 + k),
                         step=1000 + k)
    assert torch.equal(_params(resumed), _params(straight))
    assert torch.equal(resumed.act(x, dt, 2000, explore=True),
                       straight.act(x, dt, 2000, explore=True))


def test_local_observations(oscillator):
    chain = tasks.make("oscillator", n_agents=3)
    agent = VIP(chain, VIPConfig(observation="local", **SMALL), seed=0)
    assert agent.observations == ((0, 1, 2, 3), (0, 1, 2, 3, 4, 5), (2, 3, 4, 5))
    assert agent.actors[0].net[0].in_features == 5  # 4 states + dt
    x, dt = torch.randn(6, 6), torch.full((6,), 0.05)
    u = agent.policy(x, dt)
    x2 = x.clone()
    x2[:, 4:] += 1.0  # agent 0 does not see agent 2
    assert torch.equal(agent.policy(x2, dt)[:, 0], u[:, 0])
    lq = tasks.make("linear_quadratic", A=[[0.0]], B=[[1.0]], Q=[[1.0]], R=[[1.0]], rho=0.5)
    with pytest.raises(UserError, match="local observations"):
        VIP(lq, VIPConfig(observation="local", **SMALL))


# --------------------------------------------------------------------------------------------
# Learning
# --------------------------------------------------------------------------------------------


def _lqr_data(task, episodes, seed=0):
    _, K = _lqr(task)
    sim = tasks.Simulator(task, seed=seed)
    x = sim.reset(episodes)
    rows = []
    for _ in range(task.episode_steps):
        u = task.clip_action(-x @ K.T)
        s = sim.step(x, u)
        rows.append((x, u, s.reward_rate, s.discounted_reward, s.x_next, s.dt))
        x = s.x_next
    keys = ("x", "u", "r", "R", "x_next", "dt")
    return {k: torch.as_tensor(np.concatenate([row[i] for row in rows]), dtype=torch.float32)
            for i, k in enumerate(keys)}


def test_oracle_critic_updates_on_lqr_data_lower_the_gradient_error(oscillator):
    P, _ = _lqr(oscillator)
    data = _lqr_data(oscillator, 100)
    probe = data["x"][::5]
    true = -2 * probe @ torch.as_tensor(P, dtype=torch.float32)
    # The data's actions: the critic evaluates the LQR policy that made the data.
    agent = VIP(oscillator, VIPConfig(oracle=True, **PAPER_ACTIONS), seed=0)

    def error():
        return ((agent.value_grad(probe) - true).norm() / true.norm()).item()

    before = error()
    g = _generator(0)
    for _ in range(300):
        idx = torch.randint(len(data["x"]), (256,), generator=g)
        agent.update_critic({k: v[idx] for k, v in data.items()})
    assert error() < 0.5 * before


def test_actor_updates_with_the_exact_critic_move_the_policy_towards_lqr(oscillator):
    P, K = _lqr(oscillator)
    agent = VIP(oscillator, VIPConfig(oracle=True, lr_actor=1e-3, **SMALL), seed=0)
    agent.critic = ExactValue(P, torch.float32)
    rng = np.random.default_rng(0)
    x = torch.as_tensor(oscillator.sample_box(rng, 512) * 0.5, dtype=torch.float32)
    dt = torch.full((512,), 0.05)
    u_star = oscillator.clip_action(x @ torch.as_tensor(-K.T, dtype=torch.float32))

    def error():
        return ((agent.policy(x, dt) - u_star).norm() / u_star.norm()).item()

    before = error()
    batch = {"x": x, "dt": dt}
    for k in range(300):
        agent.update_actor(batch)
    assert error() < 0.5 * before


# --------------------------------------------------------------------------------------------
# The policy's own backup: the VGI target with the policy Jacobian, the on-policy residual
# --------------------------------------------------------------------------------------------


def _actor(task, seed=3):
    actor = GaussianActor(task.state_dim, task.action_dim, u_max=task.u_max, dt_scale=0.1,
                          hidden=(16, 16, 8), generator=_generator(seed)).to(F64)
    with torch.no_grad():  # away from the near-zero start, so that pi_x matters
        actor.net[-1].weight.mul_(100.0)
    return actor


def test_policy_vgi_target_matches_a_per_sample_backup_gradient(oscillator):
    value, dyn, rew, b = _fitted(oscillator, 16)
    actor = _actor(oscillator)
    rho = oscillator.rho
    g = vgi_target(value, dyn.next_state, rew.reward, b["x"], b["u"], b["dt"], rho,
                   x_next=b["x_next"], policy=actor)
    held = vgi_target(value, dyn.next_state, rew.reward, b["x"], b["u"], b["dt"], rho)
    assert g.shape == (16, 4) and not g.requires_grad
    assert not torch.allclose(g, held)
    for k in range(16):
        dtk = b["dt"][k:k + 1]

        def backup(z, dtk=dtk):
            # r(x, pi(x)) dt + e^{-rho dt} V(F(x, pi(x), dt)), differentiated whole.
            zb = z[None]
            u = actor(zb, dtk)
            return (rew.reward(zb, u) * dtk + torch.exp(-rho * dtk) * value(dyn.next_state(zb, u, dtk)))[0]

        assert torch.allclose(g[k], _grad(backup, b["x"][k]), rtol=1e-9, atol=1e-12)
    # The trapezoid rule: dt/2 [r(x, u) + e^{-rho dt} r(x', u)] in place of r(x, u) dt.
    g = vgi_target(value, dyn.next_state, rew.reward, b["x"], b["u"], b["dt"], rho,
                   policy=actor, quadrature="trapezoid")
    for k in range(16):
        dtk = b["dt"][k:k + 1]

        def backup(z, dtk=dtk):
            zb = z[None]
            u = actor(zb, dtk)
            zn = dyn.next_state(zb, u, dtk)
            c = torch.exp(-rho * dtk)
            return (dtk / 2 * (rew.reward(zb, u) + c * rew.reward(zn, u)) + c * value(zn))[0]

        assert torch.allclose(g[k], _grad(backup, b["x"][k]), rtol=1e-9, atol=1e-12)


def test_policy_vgi_fixed_point_is_near_the_lqr_gradient_and_the_held_action_one_is_not(oscillator):
    # Exact model, fixed dt, LQR feedback u = -Kx. With the policy Jacobian and the trapezoid
    # reward the target's fixed point is -2 P_d x, P_d the sampled-data value of the feedback
    # (a discrete Lyapunov equation); with the action held (left-point reward, the paper's
    # form) it is -2 M x, M = Q dt + c E' M Phi_K (not even a gradient field).
    task, dt = oscillator, 0.05
    n, m = task.state_dim, task.action_dim
    P, K = _lqr(task)
    c = math.exp(-task.rho * dt)
    F = np.zeros((n + m, n + m))
    F[:n, :n], F[:n, n:] = task.A, task.B
    Phi = scipy.linalg.expm(F * dt)
    E, closed = Phi[:n, :n], Phi[:n, :n] - Phi[:n, n:] @ K
    Q_K = task.Q + K.T @ task.R @ K
    P_d = scipy.linalg.solve_discrete_lyapunov(
        math.sqrt(c) * closed.T, dt / 2 * (Q_K + c * (closed.T @ task.Q @ closed + K.T @ task.R @ K)))
    M = np.linalg.solve(np.eye(n * n) - c * np.kron(closed.T, E.T), (task.Q * dt).reshape(-1, order="F"))
    M = M.reshape(n, n, order="F")
    Kt = torch.as_tensor(K)
    model = TrueModel(task)
    x = _lqr_states(task, 64, seed=5)[2]
    dts = torch.full((64,), dt, dtype=F64)
    g = vgi_target(ExactValue(P_d), model.next_state, model.reward, x, -x @ Kt.T, dts, task.rho,
                   policy=lambda z, _dt: -z @ Kt.T, quadrature="trapezoid")
    assert torch.allclose(g, -2 * x @ torch.as_tensor(P_d), rtol=1e-9, atol=1e-12)
    # The held-action target with V = -x'Sx is -2 (Q dt + c E' S Phi_K) x: M is its fixed point.
    S = (M + M.T) / 2
    held = vgi_target(ExactValue(S), model.next_state, model.reward, x, -x @ Kt.T, dts, task.rho)
    assert torch.allclose(held, -2 * x @ torch.as_tensor(task.Q * dt + c * E.T @ S @ closed).T,
                          rtol=1e-9, atol=1e-12)
    policy_gap = np.linalg.norm(P_d - P) / np.linalg.norm(P)
    held_gap = np.linalg.norm(M - P) / np.linalg.norm(P)
    assert policy_gap < 0.02 and policy_gap < held_gap / 3, (policy_gap, held_gap)
    with pytest.raises(ValueError, match="quadrature"):
        vgi_target(ExactValue(P), model.next_state, model.reward, x, x[:, :2], dts, task.rho,
                   quadrature="midpoint")


def test_critic_loss_with_policy_actions_uses_the_policy_in_residual_and_vgi(oscillator):
    value, dyn, rew, b = _fitted(oscillator, 20)
    target, _, _ = _learned(oscillator, seed=1)
    actor, rho = _actor(oscillator), oscillator.rho
    config = VIPConfig(residual_action="policy", vgi_action="policy", vgi_quadrature="trapezoid",
                       state_jitter=0.0)
    _, parts = critic_loss(value, target, dyn, rew, b, rho, config, policy=actor)
    u = actor(b["x"], b["dt"]).detach()
    with torch.no_grad():
        r_pi = rew.reward(b["x"], u)
    V, grad_V = value_and_grad(value, b["x"])
    res = instantaneous_advantage(V, grad_V, dyn.rate(b["x"], u, torch.zeros(20, dtype=F64)), r_pi,
                                  rho).abs().mean()
    g = vgi_target(value, dyn.next_state, rew.reward, b["x"], b["u"], b["dt"], rho, policy=actor,
                   quadrature="trapezoid")
    assert parts["res"] == pytest.approx(res.item(), rel=1e-9)
    assert parts["vgi"] == pytest.approx(((grad_V - g) ** 2).sum(1).mean().item(), rel=1e-9)
    with pytest.raises(ValueError, match="policy"):
        critic_loss(value, target, dyn, rew, b, rho, config)


def test_state_jitter_moves_the_residual_and_vgi_states_but_not_the_anchor(oscillator):
    value, dyn, rew, b = _fitted(oscillator, 20)
    target, _, _ = _learned(oscillator, seed=1)
    actor, rho = _actor(oscillator), oscillator.rho
    config = VIPConfig(state_jitter=0.5)
    _, parts = critic_loss(value, target, dyn, rew, b, rho, config, policy=actor,
                           generator=_generator(7))
    xs = b["x"] + 0.5 * b["x"].std(dim=0) * torch.randn(b["x"].shape, generator=_generator(7),
                                                        dtype=F64)
    jittered = dict(b, x=xs)
    plain = VIPConfig(state_jitter=0.0)
    _, at_xs = critic_loss(value, target, dyn, rew, jittered, rho, plain, policy=actor)
    _, at_x = critic_loss(value, target, dyn, rew, b, rho, plain, policy=actor)
    assert parts["res"] == pytest.approx(at_xs["res"], rel=1e-9)
    assert parts["vgi"] == pytest.approx(at_xs["vgi"], rel=1e-9)
    assert parts["anchor"] == pytest.approx(at_x["anchor"], rel=1e-9)
    assert parts["res"] != pytest.approx(at_x["res"], rel=1e-3)
    for bad in ({"state_jitter": -0.1}, {"state_jitter": 0.1, "vgi_action": "data"},
                {"state_jitter": 0.1, "residual_action": "data"}):
        with pytest.raises(UserError):
            VIPConfig(**bad)


# --------------------------------------------------------------------------------------------
# The models' Huber fit and the actors' lookahead (docs/algorithms/vip.md, "Why the critic's
# velocity gradient is wrong")
# --------------------------------------------------------------------------------------------


def test_robust_square_is_the_square_within_delta_and_linear_beyond():
    from hjbcheck.algorithms.networks import robust_square

    e = torch.tensor([-3.0, -0.05, 0.0, 0.08, 0.5], dtype=F64)
    assert torch.equal(robust_square(e), e ** 2)
    got = robust_square(e, 0.1)
    want = torch.where(e.abs() <= 0.1, e ** 2, 2 * 0.1 * e.abs() - 0.1 ** 2)
    assert torch.allclose(got, want, rtol=1e-12, atol=0)


def test_model_huber_reaches_both_models_losses(oscillator, monkeypatch):
    """VIP's model step passes algo.model_huber to the dynamics and reward losses: an outlier
    transition costs its square without it and about 2 delta |error| with it."""
    b = {k: v.float() for k, v in _random_batch(oscillator, 64).items()}
    b["x_next"][0] += 100.0  # one transition far out
    b["r"][0] += 1e4
    seen = {}
    for huber in (None, 0.1):
        alg = VIP(oscillator, VIPConfig(model_huber=huber, critic_hidden=(8,), model_hidden=(8,),
                                        actor_hidden=(8,)), seed=0)
        out = alg.update_models(b)
        seen[huber] = (out["model_dynamics"], out["model_reward"])
    assert seen[0.1][0] < 0.1 * seen[None][0] and seen[0.1][1] < 0.1 * seen[None][1]
    for bad in (0.0, -1.0, "big"):
        with pytest.raises(UserError):
            VIPConfig(model_huber=bad)


def _actor_gradient(task, lookahead, dt):
    """The actors' parameter gradient of one pathwise actor step of an oracle VIP at fixed dt."""
    alg = VIP(task, VIPConfig(oracle=True, actor_gradient="pathwise", actor_lookahead=lookahead,
                              actor_delay_steps=0, critic_hidden=(16, 16),
                              actor_hidden=(16, 16)), seed=3)
    b = {k: v.float() for k, v in _random_batch(task, 128, seed=5).items()}
    b["dt"] = torch.full_like(b["dt"], dt)
    grads = []
    alg.actor_optim.step = lambda: grads.append(
        torch.cat([p.grad.reshape(-1) for p in alg.actors.parameters()]).clone())
    alg.env_step = 10**6  # the exploration schedule's end: the smallest std
    alg.update_actor({k: alg._tensor(v) for k, v in b.items()})
    return grads[0]


def test_a_one_step_lookahead_is_the_instantaneous_advantage_times_dt(oscillator):
    """J - V = c(dt) r + e^{-rho dt} V(x') - V(x) = A(x, u) dt + O(dt^2): at a small dt the
    one-step lookahead's actor gradient is dt times the instantaneous one (the same noise
    draws, the same network), to first order; at a large dt it is not."""
    g0 = _actor_gradient(oscillator, 0, 1e-3)
    g1 = _actor_gradient(oscillator, 1, 1e-3)
    cos = torch.dot(g0, g1) / (g0.norm() * g1.norm())
    assert cos > 0.999 and abs(g1.norm() / (1e-3 * g0.norm()) - 1) < 0.02
    g_big = _actor_gradient(oscillator, 1, 0.5)
    assert abs(g_big.norm() / (0.5 * _actor_gradient(oscillator, 0, 0.5).norm()) - 1) > 0.02
    with pytest.raises(UserError):
        VIPConfig(actor_lookahead=2)  # the score-function actor has no lookahead
    with pytest.raises(UserError):
        VIPConfig(actor_gradient="pathwise", actor_lookahead=-1)
