"""MADDPG at a fixed dt: the discrete-time Bellman target, decentralised dt-blind actors, the
shared interface, training through hjbcheck.training.loop and the run-file round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from analytic.problem import LinearQuadraticProblem
from hjbcheck import tasks
from hjbcheck.algorithms.baselines import MADDPG, MADDPGConfig
from hjbcheck.support.errors import UserError
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import train
from hjbcheck.training.runfile import load_run

torch.set_num_threads(1)

SMALL = {"critic_hidden": (16, 16), "actor_hidden": (8,), "batch_size": 16, "replay_size": 200}


def _algo(task=None, seed=0, **kw):
    return MADDPG(task or tasks.make("oscillator"), MADDPGConfig(**{**SMALL, **kw}), seed=seed)


def _batch(algo, count=16, dt=None):
    task = algo.task
    sim = tasks.Simulator(task, seed=1)
    x = task.sample_box(np.random.default_rng(2), count)
    dt = algo.config.train_dt if dt is None else dt
    u = algo.act(torch.as_tensor(x, dtype=torch.float32), None, 0, explore=True).numpy()
    s = sim.step(x, u, dt)
    raw = {"x": x, "u": u, "r": s.reward_rate, "R": s.discounted_reward, "x_next": s.x_next,
           "dt": s.dt}
    return {k: torch.as_tensor(np.asarray(v), dtype=torch.float32) for k, v in raw.items()}


def test_config_validation():
    with pytest.raises(UserError, match="train_dt"):
        MADDPGConfig(train_dt=0.0)
    with pytest.raises(UserError, match="tau"):
        MADDPGConfig(tau=2.0)
    with pytest.raises(UserError, match="observation"):
        MADDPGConfig(observation="telepathy")
    assert math.isclose(_algo(train_dt=0.1).gamma, math.exp(-0.95 * 0.1))


def test_critic_loss_is_the_fixed_dt_bellman_error():
    """The reported critic loss is mean (Q(x,u) - R - gamma Q'(x', pi'(x')))^2, written out."""
    algo = _algo(train_dt=0.07)
    batch = _batch(algo)
    with torch.no_grad():
        q = algo.critics[0](torch.cat([batch["x"], batch["u"] / algo.u_scale], 1))[:, 0]
        u_next = algo._joint_action(algo.target_actors, batch["x_next"])
        q_next = algo.target_critics[0](torch.cat([batch["x_next"], u_next / algo.u_scale], 1))[:, 0]
        expected = ((q - batch["R"] - math.exp(-0.95 * 0.07) * q_next) ** 2).mean()
    losses = algo.update(batch, step=0)
    assert losses["critic"] == pytest.approx(expected.item(), rel=1e-5)
    assert algo.updates == 1


def test_update_refuses_batches_at_another_dt():
    algo = _algo()
    with pytest.raises(ValueError, match="fixed dt"):
        algo.update(_batch(algo, dt=0.02), step=0)


def test_actors_ignore_dt_and_respect_bounds():
    algo = _algo()
    x = torch.randn(32, 4) * 3
    a = algo.policy(x, torch.full((32,), 0.01))
    assert torch.equal(a, algo.policy(x, torch.full((32,), 0.5)))
    assert torch.equal(algo.act(x, None, 0, explore=False), a)
    noisy = algo.act(x, None, 0, explore=True)
    assert not torch.equal(noisy, a)
    assert noisy.abs().max() <= 10.0 and a.shape == (32, 2)


def test_each_actor_sets_only_its_own_inputs():
    # Agent 0 drives input 1 and agent 1 input 0: the joint action must keep that order.
    task = LinearQuadraticProblem(np.eye(2) * -1, np.eye(2), np.eye(2), np.eye(2), rho=0.5,
                                  agent_actions=[[1], [0]])
    algo = _algo(task)
    x = torch.randn(5, 2)
    before = algo.policy(x)
    with torch.no_grad():
        algo.actors[0][-1].bias += 1.0
    after = algo.policy(x)
    assert torch.equal(before[:, 0], after[:, 0]) and not torch.equal(before[:, 1], after[:, 1])


def test_value_grad_matches_finite_differences():
    algo = _algo(activation="tanh")
    x = torch.randn(4, 4, dtype=torch.float32)
    g = algo.value_grad(x)
    eps = 1e-3
    for i in range(4):
        e = torch.zeros(4)
        e[i] = eps
        fd = (algo.value(x + e) - algo.value(x - e)) / (2 * eps)
        np.testing.assert_allclose(g[:, i].numpy(), fd.detach().numpy(), rtol=2e-2, atol=2e-4)


def test_per_agent_critics_train():
    algo = _algo(shared_critic=False)
    assert len(algo.critics) == 2
    losses = algo.update(_batch(algo), step=0)
    assert set(losses) == {"critic", "actor"} and all(math.isfinite(v) for v in losses.values())


def test_maddpg_trains_at_its_fixed_dt_and_round_trips(tmp_path):
    config = RunConfig(train=TrainConfig(n_envs=4, log_every=10, checkpoint_every=20,
                                         probe_states=16),
                       algo=MADDPGConfig(**SMALL, train_dt=0.04))
    out = tmp_path / "m.pt"
    run = train(tasks.make("oscillator"), "maddpg", config, seed=4, steps=30, out=out,
                progress=False)
    assert run.algo.updates == 30 - 16 // 4 + 1  # updates start once a minibatch is stored
    replay = load_run(out).resume["replay"]["data"]
    assert torch.allclose(replay["dt"], torch.tensor(0.04))
    loaded = load_run(out)
    x = torch.randn(6, 4)
    assert torch.equal(loaded.algo.value(x), run.algo.value(x))
    assert torch.equal(loaded.algo.policy(x), run.algo.policy(x))
    assert loaded.algo.updates == run.algo.updates
    assert math.isfinite(loaded.curves["grad_rel_l2_lqr"][-1])
    # Resuming continues exactly as an uninterrupted run would.
    full = train(tasks.make("oscillator"), "maddpg", config, seed=4, steps=45,
                 out=tmp_path / "full.pt", progress=False)
    resumed = train(tasks.make("oscillator"), "maddpg", config, seed=4, steps=45, out=out,
                    resume=True, progress=False)
    for k in ("actors", "critics", "target_critics"):
        a, b = full.algo.state_dict()[k], resumed.algo.state_dict()[k]
        assert all(torch.equal(a[n], b[n]) for n in a)
