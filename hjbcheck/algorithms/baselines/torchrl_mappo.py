"""MAPPO on torchrl's ClipPPOLoss and GAE: the paper's discrete-time on-policy comparison.

Yu et al. (2022), multi-agent PPO with a centralised value function: decentralised Gaussian
policies pi_i(a_i | o_i) = N(mu_i(o_i), sigma^2) (hjbcheck.algorithms.baselines.torchrl_common; actions
normalised by u_max) and one critic V(x) on the global state. It is trained at one fixed
decision interval dt_fixed (`train_dt`) on the rollout its policies just collected
(Requirements.on_policy; one `update` per rollout), with the per-step discount
gamma = e^{-rho dt_fixed} on the reward R = integral_0^dt e^{-rho s} r ds of the step:

    A_t       = GAE(gamma, lambda) of delta_t = R_t + gamma (1 - terminated) V(x_{t+1}) - V(x_t)
                along each chain of the rollout (torchrl's GAE), cut where the chain ends
    V_target  = V(x_t) + A_t
    ratio_i   = pi_i(a_i | o_i) / pi_i,old(a_i | o_i)                per agent
    L_pi      = -mean_{t, i} min(ratio_i A_t, clip(ratio_i, 1 - eps, 1 + eps) A_t)   ClipPPOLoss
    L_V       = mean (V(x_t) - V_target)^2

with the advantages normalised over the rollout, `epochs` passes of minibatches of
batch_size. Each agent's ratio is clipped on its own with the shared advantage (MAPPO's
per-agent objective): the policy's log density is summed within each agent's action block,
and torchrl's loss broadcasts the advantage over the agents. A rollout's rows form chains
(hjbcheck.algorithms.baselines.rollouts); a chain that ends without a terminal flag (a time limit, or the
rollout's end) bootstraps from V(x') and cuts the advantage there, torchrl's "done but not
terminated".

As for hjbcheck's HJBPPO, sigma follows the exploration schedule every method shares
(hjbcheck.algorithms.exploration), held over each rollout at its value at the update that began it,
instead of PPO's learned log-std, and a clipped action is scored by the density at the
clipped value. Critic for the audit: V(x), the PPO critic on the global state, with grad V by
autograd.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, cast

import numpy as np
import torch
from torch import nn

from hjbcheck.algorithms.baselines.rollouts import rollout_successors
from hjbcheck.algorithms.baselines.torchrl_common import (
    CentralCritic,
    DecentralisedActors,
    action_scale,
    check_fixed_dt,
    library,
    transitions,
)
from hjbcheck.algorithms.exploration import check_exploration, exploration_std
from hjbcheck.algorithms.protocol import (
    TERMINAL_KEY,
    Requirements,
    check_requirements,
    observation_indices,
)
from hjbcheck.support.errors import UserError
from hjbcheck.tasks.protocol import Task

__all__ = ["MAPPO", "MAPPOConfig", "chain_order"]


@dataclass
class MAPPOConfig:
    """Settings of MAPPO (PPO's usual values, hjbcheck's HJBPPO's where they are shared)."""

    train_dt: float = 0.05
    """The fixed decision interval it is trained at (the DT-MARL comparison's dt_fixed)."""

    critic_hidden: tuple[int, ...] = (128, 128)
    """Hidden widths of the centralised value network V(x)."""

    activation: Literal["tanh", "relu"] = "tanh"
    """Activation of the value network."""

    actor_hidden: tuple[int, ...] = (128, 128, 64)
    """Hidden widths of each agent's policy mean."""

    actor_activation: Literal["relu", "tanh"] = "relu"
    """Activation of the policy networks."""

    lr_critic: float = 1e-3
    """Adam learning rate of the value network."""

    lr_actor: float = 3e-4
    """Adam learning rate of the policies (PPO's usual 3e-4)."""

    clip: float = 0.2
    """PPO's clip range eps."""

    gae_lambda: float = 0.95
    """GAE's lambda per decision step (0: one-step TD advantages)."""

    epochs: int = 10
    """Passes over each rollout."""

    batch_size: int = 100
    """Minibatch size of each gradient step within an epoch."""

    replay_size: int = 400
    """Transitions per rollout, the data of one update (a multiple of train.n_envs)."""

    exploration_steps: int = 1000
    """Environment steps during which the policies' std stays at exploration_std (the
    schedule every algorithm shares, hjbcheck.algorithms.exploration)."""

    exploration_std: float = 0.3
    """The policies' std during the first exploration_steps, as a fraction of u_max (in action
    units for unbounded inputs)."""

    exploration_std_final: float = 0.05
    """The level the std decays to, same units."""

    exploration_decay_steps: float = 2000.0
    """Time constant (environment steps) of the std's exponential decay."""

    observation: Literal["full", "local"] = "full"
    """What each actor sees (never dt): "full", the whole state; "local", the task's local
    observation."""

    def __post_init__(self):
        self.critic_hidden = tuple(int(h) for h in self.critic_hidden)
        self.actor_hidden = tuple(int(h) for h in self.actor_hidden)
        if not (math.isfinite(self.train_dt) and self.train_dt > 0):
            raise UserError(f"algo.train_dt must be positive, got {self.train_dt}")
        choices = {"activation": ("tanh", "relu"), "actor_activation": ("relu", "tanh"),
                   "observation": ("full", "local")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise UserError(f"algo.{name} must be one of {', '.join(allowed)}, "
                                f"got {getattr(self, name)!r}")
        for name in ("lr_critic", "lr_actor", "clip"):
            if not getattr(self, name) > 0:
                raise UserError(f"algo.{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.gae_lambda <= 1:
            raise UserError(f"algo.gae_lambda must be in [0, 1], got {self.gae_lambda}")
        for name in ("epochs", "batch_size", "replay_size"):
            if getattr(self, name) < 1:
                raise UserError(f"algo.{name} must be >= 1, got {getattr(self, name)}")
        check_exploration(self)
        for name in ("critic_hidden", "actor_hidden"):
            if not getattr(self, name) or min(getattr(self, name)) < 1:
                raise UserError(f"algo.{name} needs at least one positive width")


def chain_order(successors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rollout's rows chain after chain (each in time order), and per position whether its
    chain ends there: one time series that GAE may run over with `ends` as its done flags."""
    continues = np.zeros(len(successors), dtype=bool)
    continues[successors[successors >= 0]] = True
    seen = np.zeros(len(successors), dtype=bool)
    order: list[int] = []
    ends: list[bool] = []
    for start in [*np.flatnonzero(~continues), *range(len(successors))]:
        i = int(start)
        while i >= 0 and not seen[i]:
            seen[i] = True
            order.append(i)
            i = int(successors[i])
            ends.append(i < 0 or bool(seen[i]))
    return np.asarray(order), np.asarray(ends)


class _AgentNormal(torch.distributions.Normal):
    """Independent normals whose log density is summed within each agent's action block:
    log_prob gives (..., agents), one PPO ratio per agent."""

    def __init__(self, loc, scale, blocks: Sequence[Sequence[int]], validate_args=None):
        super().__init__(loc, scale, validate_args=False)
        self.blocks = [list(b) for b in blocks]

    def log_prob(self, value):
        density = super().log_prob(value)
        return torch.stack([density[..., b].sum(-1) for b in self.blocks], dim=-1)


class _GaussianHead(nn.Module):
    """The policies' mean (normalised) and their std `std`, a fraction of u_max."""

    def __init__(self, actors: DecentralisedActors, std: float):
        super().__init__()
        self.actors, self.std = actors, std

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = self.actors(x)
        return loc, torch.full_like(loc, self.std)


class MAPPO:
    """MAPPO on torchrl's losses; implements hjbcheck.algorithms.protocol.Algorithm (module docstring).

    Parameters
    ----------
    task : Task
    config : MAPPOConfig
    seed : int
        Seeds the network initialisation, the exploration and the minibatch order.
    device : str or torch.device
    """

    name = "mappo"
    critic_description = "V(x), the PPO critic on the global state, with grad V by autograd"
    models = None  # model-free

    def __init__(self, task: Task, config: MAPPOConfig, seed: int = 0, device="cpu"):
        self.lib = lib = library(self.name)
        self.task, self.config = task, config
        self.requirements = Requirements(local_observations=config.observation == "local",
                                         training_dt=config.train_dt, on_policy=True,
                                         terminations=True)
        check_requirements(self.name, self.requirements, task)
        self.device = torch.device(device)
        self.gamma = math.exp(-task.rho * config.train_dt)
        self.scale = action_scale(task, self.device)
        init = torch.Generator(device=self.device).manual_seed(int(seed))
        self.actors = DecentralisedActors(task, observation_indices(task, config.observation),
                                          config.actor_hidden, config.actor_activation, init,
                                          self.device)
        with torch.no_grad():  # a near-zero initial mean, as VIP's and HJBPPO's actors
            for actor in self.actors.actors:
                last = cast(nn.Sequential, actor)[-1]
                assert isinstance(last, nn.Linear)
                last.weight.mul_(0.01)
                last.bias.zero_()
        self.critic = CentralCritic(task.state_dim, config.critic_hidden, config.activation,
                                    init, self.device)
        self.rollout_std = exploration_std(config, 0)
        self.head = _GaussianHead(self.actors, self.rollout_std)
        self.actor = lib.ProbabilisticActor(
            lib.TensorDictModule(self.head, in_keys=["observation"], out_keys=["loc", "scale"]),
            in_keys=["loc", "scale"], out_keys=["action"], distribution_class=_AgentNormal,
            distribution_kwargs={"blocks": [list(a) for a in task.agent_actions]})
        value = lib.ValueOperator(self.critic, in_keys=["observation"])
        # functional=False: the loss trains the modules' own parameters, which GAE reads.
        self.loss = lib.ClipPPOLoss(self.actor, value, clip_epsilon=config.clip,
                                    entropy_bonus=False, critic_coeff=1.0,
                                    loss_critic_type="l2", normalize_advantage=False,
                                    log_explained_variance=False, functional=False)
        self.loss.set_keys(sample_log_prob="sample_log_prob")
        self.gae = lib.GAE(gamma=self.gamma, lmbda=config.gae_lambda, value_network=value,
                           average_gae=False)
        self.actor_opt = torch.optim.Adam(self.actors.parameters(), lr=config.lr_actor)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.lr_critic)
        self.generator = torch.Generator(device=self.device).manual_seed(int(seed) + 1)
        self.updates = 0

    # -- policies -------------------------------------------------------------------------
    def _tensor(self, v) -> torch.Tensor:
        return torch.as_tensor(v, dtype=torch.get_default_dtype(), device=self.device)

    @torch.no_grad()
    def policy(self, x, dt=None) -> torch.Tensor:
        """The policies' means: (M, m). dt is not an input of a DT policy."""
        return self.scale * self.actors(self._tensor(x))

    @torch.no_grad()
    def act(self, x, dt, step: int, explore: bool) -> torch.Tensor:
        """Exploring: a draw of the policies with the rollout's std (the shared schedule held
        over the rollout); otherwise the mean; clipped to u_max."""
        u = self.policy(x)
        if explore:
            eps = torch.randn(u.shape, generator=self.generator, device=self.device,
                              dtype=u.dtype)
            u = u + self.rollout_std * self.scale * eps
        return self.task.clip_action(u)

    # -- values ---------------------------------------------------------------------------
    def value(self, x) -> torch.Tensor:
        """V(x): (M,), differentiable with respect to a tensor x that requires grad."""
        return self.critic(self._tensor(x))[:, 0]

    def value_grad(self, x) -> torch.Tensor:
        """grad V(x) by autograd: (M, n), detached."""
        with torch.enable_grad():
            x = self._tensor(x).detach().requires_grad_(True)
            (g,) = torch.autograd.grad(self.value(x).sum(), x)
        return g.detach()

    # -- learning -------------------------------------------------------------------------
    def rollout(self, batch: Mapping[str, Any]) -> Any:
        """The rollout as a torchrl TensorDict in chain order, with GAE's advantage (normalised
        over the rollout), value_target and the behaviour policy's log densities per agent."""
        td = transitions(self.lib, batch, self.scale, self.device)
        order, ends = chain_order(rollout_successors(td["observation"],
                                                     td["next", "observation"]))
        td = td[torch.as_tensor(order, device=self.device)]
        td["next", "done"] = td["next", "terminated"] | torch.as_tensor(
            ends, device=self.device)[:, None]
        with torch.no_grad():
            self.gae(td)
            A = td["advantage"]
            td["advantage"] = (A - A.mean()) / A.std(unbiased=False).clamp_min(1e-8)
            td["sample_log_prob"] = self.actor.get_dist(td).log_prob(td["action"])
        return td

    def update(self, batch: Mapping[str, Any], step: int) -> dict[str, float]:
        """One PPO update on the rollout `batch` (the transitions since the last update, in
        order), then the std of the next rollout from the schedule at `step`."""
        check_fixed_dt(self.name, self._tensor(batch["dt"]), self.config.train_dt,
                       batch.get(TERMINAL_KEY))
        td = self.rollout(batch)
        c, M = self.config, td.batch_size[0]
        sums = {"critic": 0.0, "actor": 0.0, "clip_fraction": 0.0}
        count = 0
        for _ in range(c.epochs):
            order = torch.randperm(M, generator=self.generator, device=self.device)
            for start in range(0, M, c.batch_size):
                out = self.loss(td[order[start:start + c.batch_size]])
                self.actor_opt.zero_grad(set_to_none=True)
                self.critic_opt.zero_grad(set_to_none=True)
                (out["loss_objective"] + out["loss_critic"]).backward()
                self.actor_opt.step()
                self.critic_opt.step()
                sums["critic"] += out["loss_critic"].item()
                sums["actor"] += out["loss_objective"].item()
                sums["clip_fraction"] += out["clip_fraction"].item()
                count += 1
        self.rollout_std = self.head.std = exploration_std(c, int(step))
        self.updates += 1
        result = {k: v / count for k, v in sums.items()}
        result["exploration_std"] = self.rollout_std
        return result

    # -- persistence ----------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything an exact resume needs, as tensors and plain python."""
        return {"actors": self.actors.state_dict(), "critic": self.critic.state_dict(),
                "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(), "rollout_std": self.rollout_std,
                "generator": self.generator.get_state(), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.actors.load_state_dict(state["actors"])
        self.critic.load_state_dict(state["critic"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.rollout_std = self.head.std = float(state["rollout_std"])
        self.generator.set_state(state["generator"].cpu())
        self.updates = int(state["updates"])
