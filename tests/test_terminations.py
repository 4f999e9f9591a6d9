"""Terminal states: the interface (Step.terminal, Capabilities/Requirements.terminations, the
batch's "terminal") and every algorithm's mask of its bootstrap and residual terms.

Each mask test uses a batch whose transitions all ended in a terminal state (or a mix), where
the target must be the step's reward integral alone, and fails without the mask."""

from __future__ import annotations

import math
import types

import numpy as np
import pytest
import torch

from analytic.capabilities import Capabilities
from hjbcheck import tasks
from hjbcheck.algorithms.baselines import ctmbrl as ctmbrl_module
from hjbcheck.algorithms.baselines import hjbppo as hjbppo_module
from hjbcheck.algorithms.protocol import Requirements, check_requirements, complete_batch
from hjbcheck.algorithms.registry import ALGORITHMS
from hjbcheck.algorithms.vip import anchor_target, critic_loss
from hjbcheck.support.errors import UserError
from hjbcheck.training.replay import ReplayBuffer

torch.set_num_threads(1)

NETWORKS = {"critic_hidden": (8,), "actor_hidden": (8,), "model_hidden": (8,), "batch_size": 8,
            "actor_delay_steps": 0}


@pytest.fixture(scope="module")
def task():
    return tasks.make("oscillator", episode_steps=6)


def _algo(name, task, **extra):
    spec = ALGORITHMS[name]
    fields = set(spec.config.__dataclass_fields__)
    config = spec.make_config({**{k: v for k, v in NETWORKS.items() if k in fields}, **extra})
    return spec.build(task, config, seed=0)


def _batch(task, count=12, dt=None, terminal=1.0, seed=0):
    """Transitions of the task's simulator, every one marked terminal (or as `terminal`)."""
    rng = np.random.default_rng(seed)
    x = task.sample_box(rng, count)
    u = task.clip_action(rng.normal(0.0, 1.0, size=(count, task.action_dim)))
    dt = rng.uniform(*task.dt_range, size=count) if dt is None else np.full(count, dt)
    s = tasks.Simulator(task).step(x, u, dt)
    t = torch.get_default_dtype()
    raw = {"x": x, "u": u, "r": s.reward_rate, "R": s.discounted_reward, "x_next": s.x_next,
           "dt": dt, "terminal": np.array(np.broadcast_to(terminal, (count,)))}
    return {k: torch.as_tensor(np.asarray(v), dtype=t) for k, v in raw.items()}


# -- the interface ---------------------------------------------------------------------------


def test_step_terminal_defaults_to_none_terminal():
    s = tasks.Step(x_next=np.zeros((3, 2)), reward_rate=np.zeros(3),
                   discounted_reward=np.zeros(3), dt=np.full(3, 0.1))
    assert s.terminal.dtype == bool and s.terminal.shape == (3,) and not s.terminal.any()
    assert not Capabilities(analytic_dynamics=False).terminations


def test_a_method_that_does_not_handle_terminations_is_refused_in_one_line():
    terminating = types.SimpleNamespace(
        name="robot", capabilities=Capabilities(analytic_dynamics=False, terminations=True))
    with pytest.raises(UserError, match="terminal states") as err:
        check_requirements("someone", Requirements(), terminating)
    assert "\n" not in str(err.value)
    check_requirements("someone", Requirements(terminations=True), terminating)


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_every_registered_method_handles_terminations(name, task):
    assert _algo(name, task).requirements.terminations


def test_complete_batch_and_old_replay_buffers_have_no_terminal_transitions():
    batch = {k: torch.ones(4) for k in ("x", "u", "r", "R", "x_next", "dt")}
    assert torch.equal(complete_batch(batch)["terminal"], torch.zeros(4))
    buffer = ReplayBuffer(8, 1, 1, seed=0)
    buffer.add(x=np.ones((3, 1)), u=np.ones((3, 1)), r=np.ones(3), R=np.ones(3),
               x_next=np.ones((3, 1)), dt=np.ones(3), terminal=np.ones(3))
    state = buffer.state_dict()
    del state["data"]["terminal"]  # a run file from before terminations
    again = ReplayBuffer(8, 1, 1, seed=0)
    again.load_state_dict(state)
    assert len(again) == 3 and torch.equal(again.data["terminal"][:3], torch.zeros(3))


# -- the masks, one algorithm at a time ------------------------------------------------------


def test_vip_anchor_is_the_reward_integral_and_residual_vgi_skip_terminal_rows(task):
    algo = _algo("vip", task)
    batch = _batch(task)
    R_t = anchor_target(algo.critic_target, batch["x_next"], batch["R"], batch["dt"], task.rho,
                        batch["terminal"])
    torch.testing.assert_close(R_t, batch["R"])
    _, parts = critic_loss(algo.critic, algo.critic_target, algo.dynamics, algo.reward_model,
                           batch, task.rho, algo.config, policy=algo._mean_action,
                           generator=algo.generator)
    with torch.no_grad():
        anchor = ((algo.critic(batch["x"]) - batch["R"]) ** 2).mean().item()
    assert parts["anchor"] == pytest.approx(anchor, rel=1e-6)
    assert parts["res"] == 0.0 and parts["vgi"] == 0.0
    # The same rows alive: a residual and a VGI error (what the mask removed).
    _, alive = critic_loss(algo.critic, algo.critic_target, algo.dynamics, algo.reward_model,
                           {**batch, "terminal": torch.zeros(12)}, task.rho, algo.config,
                           policy=algo._mean_action, generator=algo.generator)
    assert alive["res"] > 0 and alive["vgi"] > 0


def test_vip_masked_losses_are_those_of_the_alive_rows_alone(task):
    algo = _algo("vip", task, state_jitter=0.0)
    mixed = _batch(task, terminal=np.arange(12) % 2)
    alive = {k: v[0::2] for k, v in mixed.items()}  # terminal 0
    args = (algo.critic, algo.critic_target, algo.dynamics, algo.reward_model)
    _, a = critic_loss(*args, mixed, task.rho, algo.config, policy=algo._mean_action)
    _, b = critic_loss(*args, alive, task.rho, algo.config, policy=algo._mean_action)
    assert a["res"] == pytest.approx(b["res"], rel=1e-6)
    assert a["vgi"] == pytest.approx(b["vgi"], rel=1e-6)


def test_maddpg_target_is_the_reward_integral(task):
    algo = _algo("maddpg", task)
    batch = _batch(task, dt=algo.config.train_dt)
    with torch.no_grad():
        q = algo._q(algo.critics, batch["x"], batch["u"])
    expected = ((q - batch["R"]) ** 2).mean(dim=1).sum().item()
    assert algo.update(batch, 0)["critic"] == pytest.approx(expected, rel=1e-6)
    # A terminal transition's dt is the time until its terminal state, not train_dt.
    short = _batch(task, dt=0.5 * algo.config.train_dt)
    assert math.isfinite(algo.update(short, 1)["critic"])
    with pytest.raises(ValueError, match="fixed dt"):
        algo.update({**short, "terminal": torch.zeros(12)}, 2)


def test_dpi_residual_is_over_the_alive_rows(task):
    algo = _algo("dpi", task)
    mixed = algo._batch(_batch(task, terminal=np.arange(12) % 2))
    alive = {k: v[0::2] for k, v in mixed.items()}  # terminal 0
    torch.testing.assert_close(algo.evaluation_loss(mixed), algo.evaluation_loss(alive))
    assert algo.evaluation_loss({**mixed, "terminal": torch.ones(12)}).item() == 0.0


def test_ipi_segments_stop_at_a_terminal_state(task):
    algo = _algo("ipi", task, segment_steps=3)
    batch = _batch(task, count=3, terminal=np.array([1.0, 0.0, 0.0]))
    # One chain x0 -> x1 -> x2 whose first transition ended in a terminal state.
    batch["x"][1], batch["x"][2] = batch["x_next"][0], batch["x_next"][1]
    seg = algo.segment_batch(algo._batch(batch))
    assert seg["discount_T"][0].item() == 0.0
    torch.testing.assert_close(seg["R_T"][0], batch["R"][0])
    # Without the terminal flag the segment goes on along the chain.
    free = algo.segment_batch(algo._batch({**batch, "terminal": torch.zeros(3)}))
    assert free["discount_T"][0].item() > 0 and free["R_T"][0] != batch["R"][0]


def test_hjbppo_td_error_has_no_bootstrap_and_no_residual_at_terminal_rows(task, monkeypatch):
    algo = _algo("hjbppo", task, replay_size=12, epochs=1)
    batch = _batch(task)
    seen = {}
    original = hjbppo_module.generalised_advantages

    def spy(delta, discount, successors, lam):
        seen["delta"], seen["successors"] = delta.clone(), successors.copy()
        return original(delta, discount, successors, lam)

    monkeypatch.setattr(hjbppo_module, "generalised_advantages", spy)
    with torch.no_grad():
        V = algo.critic(batch["x"])
    out = algo.update(batch, 0)
    torch.testing.assert_close(seen["delta"], batch["R"] - V)
    assert (seen["successors"] == -1).all()
    assert out["critic_hjb"] == 0.0


def test_ctmbrl_critic_target_is_the_observed_reward_integral(task, monkeypatch):
    algo = _algo("ctmbrl", task, ensemble_size=2, horizon_steps=2)
    batch = _batch(task)
    seen = []
    original = ctmbrl_module.relative_square

    def spy(residual, scale, *rest):
        seen.append(residual.detach().clone())
        return original(residual, scale, *rest)

    monkeypatch.setattr(ctmbrl_module, "relative_square", spy)
    with torch.no_grad():
        V = algo.critic(batch["x"])
    out = algo.update(batch, 0)
    torch.testing.assert_close(seen[0], V - batch["R"])
    assert out["actor"] == 0.0  # no imagined return past an observed terminal state
