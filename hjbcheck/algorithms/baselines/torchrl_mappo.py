"""MAPPO on torchrl's ClipPPOLoss and GAE: the paper's discrete-time on-policy comparison.

Documentation: docs/algorithms/mappo.md (the paper's settings and ours, and the measurements
behind each default).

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
from typing import Any

import numpy as np
import torch
from torch import nn

from hjbcheck.algorithms.base import AlgorithmBase, seeded_generator
from hjbcheck.algorithms.baselines.hjbppo import PPOConfig
from hjbcheck.algorithms.baselines.rollouts import rollout_successors
from hjbcheck.algorithms.baselines.torchrl_common import (
    CentralCritic,
    DecentralisedActors,
    check_fixed_dt,
    library,
    transitions,
)
from hjbcheck.algorithms.config import FixedStepConfig
from hjbcheck.algorithms.exploration import exploration_std
from hjbcheck.algorithms.networks import near_zero_output
from hjbcheck.algorithms.protocol import TERMINAL_KEY, Requirements
from hjbcheck.tasks.protocol import Task

__all__ = ["MAPPO", "MAPPOConfig", "chain_order"]


@dataclass
class MAPPOConfig(PPOConfig, FixedStepConfig):
    """Settings of MAPPO: PPO-Clip's (hjbcheck's HJBPPO's) at a fixed step."""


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


class MAPPO(AlgorithmBase):
    """MAPPO on torchrl's losses; implements hjbcheck.algorithms.protocol.Algorithm (module
    docstring; acting and grad V: hjbcheck.algorithms.base.AlgorithmBase).

    Parameters
    ----------
    task : Task
    config : MAPPOConfig
    seed : int
        Seeds the network initialisation, and seed + 1 the exploration and the minibatch
        order.
    device : str or torch.device
    """

    name = "mappo"
    critic_description = "V(x), the PPO critic on the global state, with grad V by autograd"
    models = None  # model-free

    def __init__(self, task: Task, config: MAPPOConfig, seed: int = 0, device="cpu"):
        self.lib = lib = library(self.name)
        super().__init__(task, config,
                         Requirements(local_observations=config.observation == "local",
                                      training_dt=config.train_dt, on_policy=True,
                                      terminations=True), device)
        self.gamma = math.exp(-task.rho * config.train_dt)
        init = seeded_generator(seed, self.device)
        self.actors = DecentralisedActors(task, self.observations, config.actor_hidden,
                                          config.actor_activation, init, self.device)
        for actor in self.actors.actors:  # a near-zero initial mean, as VIP's and HJBPPO's
            near_zero_output(actor)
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
        # The exploration noise's and the minibatch order's draws, apart from the weights'.
        self.generator = seeded_generator(seed + 1, self.device)
        self.updates = 0

    # -- policies -------------------------------------------------------------------------
    @torch.no_grad()
    def policy(self, x, dt=None) -> torch.Tensor:
        """The policies' means: (M, m). dt is not an input of a DT policy."""
        return self.u_scale * self.actors(self._tensor(x))

    def _exploration_std(self, step: int) -> float:
        """The rollout's std: the shared schedule held over the rollout (module docstring)."""
        return self.rollout_std

    # -- values ---------------------------------------------------------------------------
    def value(self, x) -> torch.Tensor:
        """V(x): (M,), differentiable with respect to a tensor x that requires grad."""
        return self.critic(self._tensor(x))[:, 0]

    # -- learning -------------------------------------------------------------------------
    def rollout(self, batch: Mapping[str, Any]) -> Any:
        """The rollout as a torchrl TensorDict in chain order, with GAE's advantage (normalised
        over the rollout), value_target and the behaviour policy's log densities per agent."""
        td = transitions(self.lib, batch, self.u_scale, self.device)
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
