"""HJBPPO (hjbcheck.algorithms.baselines.hjbppo): the clipped objective, the PINN residual, GAE chains and
a tiny on-policy run through the trainer."""

import numpy as np
import pytest
import torch

from hjbcheck import tasks
from hjbcheck.algorithms.baselines.hjbppo import (
    HJBPPO,
    HJBPPOConfig,
    generalised_advantages,
    ppo_clip_objective,
)
from hjbcheck.algorithms.baselines.rollouts import rollout_successors
from hjbcheck.algorithms.exploration import exploration_std
from hjbcheck.algorithms.hjb import hjb_residual
from hjbcheck.algorithms.networks import TrueModel
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import train

torch.set_num_threads(1)


def _clip_gradient(ratio: float, advantage: float, clip: float = 0.2) -> float:
    logp = torch.tensor([np.log(ratio)], requires_grad=True)
    objective = ppo_clip_objective(logp, torch.zeros(1), torch.tensor([advantage]), clip)
    (g,) = torch.autograd.grad(objective, logp)
    return float(g)


@pytest.mark.parametrize("ratio, advantage", [(1.5, 1.0), (1.21, 2.0), (0.5, -1.0), (0.79, -3.0)])
def test_the_clipped_objective_gives_no_gradient_outside_the_clip_range(ratio, advantage):
    assert _clip_gradient(ratio, advantage) == 0.0


@pytest.mark.parametrize("ratio, advantage", [(1.1, 1.0), (0.9, -1.0), (1.5, -1.0), (0.5, 1.0)])
def test_inside_the_range_or_against_the_advantage_the_gradient_is_ratio_times_a(ratio, advantage):
    """d/dlogp of ratio A is ratio A: inside the range, and outside it where the unclipped
    term is the smaller (PPO's pessimistic bound keeps correcting a move against A)."""
    assert _clip_gradient(ratio, advantage) == pytest.approx(ratio * advantage, rel=1e-5)


def _transitions(task, dt, count=64, seed=0):
    rng = np.random.default_rng(seed)
    x = task.sample_box(rng, count)
    u = rng.uniform(-1.0, 1.0, size=(count, task.action_dim))
    s = tasks.Simulator(task).step(x, u, np.full(count, dt))
    raw = {"x": x, "u": u, "r": s.reward_rate, "R": s.discounted_reward, "x_next": s.x_next,
           "dt": np.full(count, dt)}
    return {k: torch.as_tensor(np.asarray(v), dtype=torch.float64) for k, v in raw.items()}


def test_the_critics_residual_is_vips_hjb_residual_with_the_observed_rate():
    task = tasks.make("oscillator")
    torch.set_default_dtype(torch.float64)
    try:
        algo = HJBPPO(task, HJBPPOConfig(critic_hidden=(16, 16), actor_hidden=(8,)), seed=0)
        errors = []
        for dt in (0.02, 0.01):
            b = _transitions(task, dt)
            observed = (b["x_next"] - b["x"]) / b["dt"][:, None]
            mine = algo.hjb_residual(b)
            assert torch.equal(mine, hjb_residual(algo.critic, b["x"], observed, b["r"], task.rho))
            exact = hjb_residual(algo.critic, b["x"], TrueModel(task).rate(b["x"], b["u"]), b["r"],
                                 task.rho)
            errors.append(float((mine - exact).abs().max().detach()))
        # The observed mean rate is f + O(dt): halving dt halves the residual's difference.
        assert errors[1] / errors[0] == pytest.approx(0.5, abs=0.05)
    finally:
        torch.set_default_dtype(torch.float32)


def test_gae_follows_the_chains_of_the_rollout():
    # Two copies side by side for three steps (rows step * 2 + copy), copy 1 restarted at step 2.
    x = torch.tensor([[0.0], [10.0], [1.0], [11.0], [2.0], [20.0]])
    x_next = torch.tensor([[1.0], [11.0], [2.0], [12.0], [3.0], [21.0]])
    successors = rollout_successors(x, x_next)
    assert successors.tolist() == [2, 3, 4, -1, -1, -1]
    delta = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    discount = torch.full((6,), 0.9)
    assert torch.equal(generalised_advantages(delta, discount, successors, 0.0), delta)
    A = generalised_advantages(delta, discount, successors, 0.5)
    assert A[0] == pytest.approx(1.0 + 0.45 * (3.0 + 0.45 * 5.0))
    assert A[1] == pytest.approx(2.0 + 0.45 * 4.0) and A[3] == 4.0 and A[5] == 6.0


def test_a_tiny_run_updates_once_per_rollout_with_the_std_held_over_it(tmp_path):
    task = tasks.make("oscillator", episode_steps=5)
    config = HJBPPOConfig(critic_hidden=(8,), actor_hidden=(8,), replay_size=6, batch_size=4,
                          epochs=2, exploration_steps=2, exploration_decay_steps=3.0)
    run_config = RunConfig(train=TrainConfig(n_envs=2, log_every=5, checkpoint_every=5,
                                             probe_states=8), algo=config)
    run = train(task, "hjbppo", run_config, seed=0, steps=7, out=tmp_path / "run.pt",
                progress=False)
    algo = run.algo
    assert isinstance(algo, HJBPPO) and algo.updates == 2  # at steps 2 and 5
    assert algo.rollout_std == exploration_std(config, 5) < config.exploration_std
    losses = run.curves["loss/critic_hjb"]
    assert np.isfinite(losses[-1])
