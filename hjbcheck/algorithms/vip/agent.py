"""VIP's agent: the decentralised Gaussian actors (`GaussianActor`, paper Section 3.2.2) and the
algorithm `VIP` (Algorithm 1), which fits the models, steps the critic on
hjbcheck.algorithms.vip.losses.critic_loss and the actors on eq. agent_i_loss.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from analytic.problem import Problem
from hjbcheck.algorithms.base import ValueCriticBase
from hjbcheck.algorithms.exploration import exploration_std
from hjbcheck.algorithms.hjb import instantaneous_advantage, value_and_grad
from hjbcheck.algorithms.networks import (
    DynamicsModel,
    RewardModel,
    TrueModel,
    ValueNetwork,
    mlp,
    near_zero_output,
    soft_update,
)
from hjbcheck.algorithms.protocol import Requirements, complete_batch
from hjbcheck.algorithms.vip.config import VIPConfig
from hjbcheck.algorithms.vip.losses import critic_loss
from hjbcheck.tasks.protocol import Task

__all__ = ["VIP", "GaussianActor", "gaussian_log_prob"]


class GaussianActor(nn.Module):
    """One agent's policy pi_i(u_i | o_i, dt) = N(mu_i(o_i, dt), sigma^2 I).

    mu is FC 128 - FC 128 - FC 64 - FC a with ReLU (paper architecture table; its appendix
    "ReLU vs Tanh" also trains tanh) on the observation and dt / dt_scale, squashed by u_max
    tanh when the input is bounded. sigma is state-independent and given by the caller (the
    exploration schedule). The last layer starts scaled by 0.01, a near-zero initial mean (the
    paper does not state its initialisation; docs/algorithms/vip.md, "The policies' near-zero
    initial mean", has why).

    Parameters
    ----------
    obs_dim, action_dim : int
    u_max : array (action_dim,) or None
    dt_scale : float
        dt enters as dt / dt_scale (VIP uses the task's largest training dt): an O(1) input
        that stays proportional to dt when the policy is run at other dt.
    hidden : sequence of int
    generator : torch.Generator, optional
    device : optional
    activation : "relu" or "tanh"
        The hidden layers' activation (VIPConfig.actor_activation).
    """

    u_max: torch.Tensor

    def __init__(self, obs_dim: int, action_dim: int, u_max=None, dt_scale: float = 1.0,
                 hidden: Sequence[int] = (128, 128, 64), generator=None, device=None,
                 activation: str = "relu"):
        super().__init__()
        self.net = mlp(obs_dim + 1, hidden, action_dim, activation, generator, device)
        near_zero_output(self.net)
        self.dt_scale = float(dt_scale)
        self.bounded = u_max is not None
        if self.bounded:
            self.register_buffer("u_max", torch.as_tensor(np.asarray(u_max, dtype=float),
                                                          dtype=torch.get_default_dtype(),
                                                          device=device))

    def forward(self, obs, dt) -> torch.Tensor:
        """The mean action mu(o, dt): (M, action_dim)."""
        z = self.net(torch.cat([obs, (dt / self.dt_scale)[:, None]], dim=1))
        return self.u_max * torch.tanh(z) if self.bounded else z

    def log_prob(self, obs, dt, u, std) -> torch.Tensor:
        """log pi(u | o, dt) for std (action_dim,): (M,)."""
        return gaussian_log_prob(u, self(obs, dt), std)


def gaussian_log_prob(u, mean, std) -> torch.Tensor:
    """log N(u; mean, diag(std^2)) of each row: u, mean (M, k), std (k,) -> (M,)."""
    z = (u - mean) / std
    return (-0.5 * z ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(dim=1)


# --------------------------------------------------------------------------------------------
# The algorithm
# --------------------------------------------------------------------------------------------


def _adam(params, lr: float) -> torch.optim.Adam:
    """Adam with its fused kernel: one call per step for all parameters, where the default
    loops over them in Python (on CPU 0.14 ms against 0.40 ms per step of a 128-wide model
    network, one thread). Its numbers equal the loop's to rounding (tests/test_vip_fused.py)."""
    return torch.optim.Adam(params, lr=lr, fused=True)


class VIP(ValueCriticBase):
    """VIP on a task: learned (or exact) models, an HJB critic with anchor and VGI, one
    decentralised Gaussian actor per agent (Algorithm 1).

    Implements hjbcheck.algorithms.protocol.Algorithm (the set-up, acting and values:
    hjbcheck.algorithms.base.ValueCriticBase).

    Parameters
    ----------
    task : Task
        An analytic task, or (with learned models) an environment task.
    config : VIPConfig, optional
    seed : int
        Seeds the one torch.Generator that all of VIP's randomness comes from (initial weights,
        exploration noise, the actor update's samples).
    device : str or torch.device

    Attributes
    ----------
    name : "vip" or "vip-novgi"
    device : torch.device
    requirements : Requirements
        The exact model in oracle mode; the local observations with observation "local".
    env_step : int
        The environment step of the latest `update` (its schedules' clock).
    critic, critic_target : ValueNetwork
    actors : nn.ModuleList of GaussianActor, one per agent
    models : (dynamics, reward)
        Objects with next_state(x, u, dt), rate(x, u, dt) and reward(x, u): the learned
        DynamicsModel and RewardModel, or the task's TrueModel twice in oracle mode.
    """

    def __init__(self, task: Task, config: VIPConfig | None = None, seed: int = 0,
                 device="cpu"):
        config = config if config is not None else VIPConfig()
        self.name = config.variant
        super().__init__(task, config,
                         Requirements(analytic_dynamics=config.oracle,
                                      local_observations=config.observation == "local",
                                      terminations=True), seed, device)
        n, m = task.state_dim, task.action_dim
        g, dev = self.generator, self.device

        self.critic = ValueNetwork(n, config.critic_hidden, config.activation, g, dev)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)

        self.actors = nn.ModuleList(
            GaussianActor(len(obs), len(acts),
                          None if task.u_max is None else np.asarray(task.u_max)[list(acts)],
                          task.dt_range[1], config.actor_hidden, g, dev, config.actor_activation)
            for obs, acts in zip(self.observations, task.agent_actions)
        )

        self.dynamics: DynamicsModel | TrueModel
        self.reward_model: RewardModel | TrueModel
        # The learned models, None in oracle mode (nothing to fit, store or restore).
        self._learned: tuple[DynamicsModel, RewardModel] | None = None
        self._model_optim: dict[str, torch.optim.Optimizer] = {}
        if config.oracle:
            assert isinstance(task, Problem)  # check_requirements: analytic dynamics
            true = TrueModel(task)
            self.dynamics, self.reward_model = true, true
        else:
            dynamics = DynamicsModel(n, m, config.model_hidden, config.model_activation, g, dev)
            reward_model = RewardModel(n, m, config.model_hidden, config.model_activation, g, dev)
            self.dynamics, self.reward_model = dynamics, reward_model
            self._learned = (dynamics, reward_model)
            self._model_optim = {
                "dynamics": _adam(dynamics.parameters(), config.lr_dynamics),
                "reward": _adam(reward_model.parameters(), config.lr_reward),
            }
        self.critic_optim = _adam(self.critic.parameters(), config.lr_critic)
        # One Adam over all actors: its steps are per parameter, so this is the same as one
        # optimiser per agent on the sum of the agents' losses.
        self.actor_optim = _adam(self.actors.parameters(), config.lr_actor)
        self.updates = 0
        self.env_step = 0

    # -- acting (AlgorithmBase.act: the means plus the schedule's noise) -----------------------
    def _mean_action(self, x, dt) -> torch.Tensor:
        """The joint mean action (M, m), each agent's block in its input positions."""
        u = x.new_zeros(x.shape[0], self.task.action_dim)
        for actor, obs, acts in zip(self.actors, self._obs_index, self._act_index):
            u = u.index_copy(1, acts, actor(x.index_select(1, obs), dt))
        return u

    def _std(self, step: int) -> torch.Tensor:
        return exploration_std(self.config, step) * self.u_scale

    # -- the interface ---------------------------------------------------------------------
    @property
    def models(self):
        return self.dynamics, self.reward_model

    @torch.no_grad()
    def policy(self, x, dt) -> torch.Tensor:
        """The deterministic joint action, the policies' means: (M, m)."""
        return self._mean_action(self._tensor(x), self._tensor(dt))

    def update(self, batch: Mapping[str, Any], step: int) -> dict:
        """One update at environment step `step` of the models, the critic (and its target)
        and the actors, in Algorithm 1's order, on a batch with keys x, u, r, R, x_next, dt;
        the actors only from environment step config.actor_delay_steps on. Every learning
        rate is set from the schedule (`schedule_learning_rates`) at `step` first, and the actor
        update explores with the schedule's standard deviation at `step`.

        Returns the losses and diagnostics as floats.
        """
        self.env_step = int(step)
        batch = {k: self._tensor(v) for k, v in complete_batch(batch).items()}
        self.schedule_learning_rates(self.env_step)
        out = self.update_models(batch)
        out.update(self.update_critic(batch))
        if self.actors_active(self.env_step):
            out.update(self.update_actor(batch))
        self.updates += 1
        return out

    def learning_rates(self):
        """(optimiser, learning rate before the decay) of every network that is trained."""
        c = self.config
        pairs = [(self.critic_optim, c.lr_critic), (self.actor_optim, c.lr_actor)]
        if not c.oracle:
            pairs += [(self._model_optim["dynamics"], c.lr_dynamics),
                      (self._model_optim["reward"], c.lr_reward)]
        return pairs

    def update_models(self, batch: dict) -> dict:
        """Fit the dynamics (paper eq. dyna) and reward (eq. reward) models: one step each.

        The first batch sets the models' input and output standardisation.
        """
        if self._learned is None:
            return {}
        dynamics, reward_model = self._learned
        x, u, r, x_next, dt = (batch[k] for k in ("x", "u", "r", "x_next", "dt"))
        if not dynamics.fitted:
            dynamics.fit_normalisation(x, u, dt, x_next)
            reward_model.fit_normalisation(x, u, r)
        huber = self.config.model_huber
        losses = {"dynamics": dynamics.loss(x, u, dt, x_next, huber),
                  "reward": reward_model.loss(x, u, r, huber)}
        # One backward of the sum: the two models share no parameter, so each gets its own
        # loss's gradient.
        for optim in self._model_optim.values():
            optim.zero_grad(set_to_none=True)
        (losses["dynamics"] + losses["reward"]).backward()
        for optim in self._model_optim.values():
            optim.step()
        return {f"model_{k}": v.item() for k, v in losses.items()}

    def update_critic(self, batch: dict) -> dict:
        """One critic step on eq. critic_loss, then the soft target update (rate tau)."""
        loss, parts = critic_loss(self.critic, self.critic_target, self.dynamics,
                                  self.reward_model, batch, self.rho, self.config,
                                  policy=self._mean_action, generator=self.generator)
        self.critic_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_optim.step()
        soft_update(self.critic_target, self.critic, self.config.tau)
        out = {f"critic_{k}": v for k, v in parts.items()}
        out["critic"] = loss.item()
        return out

    def update_actor(self, batch: dict) -> dict:
        """One step of every agent's eq. agent_i_loss at on-policy joint actions, with the
        advantage measured and scaled as config.actor_baseline and
        config.advantage_normalisation say."""
        x, dt = batch["x"], batch["dt"]
        B = x.shape[0]
        V, grad_V = value_and_grad(self.critic, x)
        std = self._std(self.env_step)
        mean = self._mean_action(x, dt)
        if self.config.actor_gradient == "pathwise":
            return self._pathwise_actor_step(x, dt, V, grad_V, mean, std)
        with torch.no_grad():
            u = mean + std * torch.randn(mean.shape, generator=self.generator,
                                         device=self.device, dtype=self.dtype)
            taken = self.task.clip_action(u)
            # The joint action and, for the counterfactual baseline, the joint action with
            # agent i's part replaced by its mean, for every i.
            candidates = [taken]
            if self.config.actor_baseline == "counterfactual":
                clipped_mean = self.task.clip_action(mean)
                for acts in self._act_index:
                    cf = taken.clone()
                    cf[:, acts] = clipped_mean[:, acts]
                    candidates.append(cf)
            U = torch.cat(candidates)
            X = x.repeat(len(candidates), 1)
            f = self.dynamics.rate(X, U, X.new_zeros(X.shape[0]))
            A = instantaneous_advantage(V.repeat(len(candidates)), grad_V.repeat(len(candidates), 1),
                                        f, self.reward_model.reward(X, U), self.rho).view(-1, B)
            n_agents = len(self._act_index)
            adv = A[0] - A[1:] if len(candidates) > 1 else A[0].expand(n_agents, B)  # (agents, B)
            if self.config.advantage_normalisation == "rms":
                adv = adv / adv.pow(2).mean(dim=1, keepdim=True).sqrt().clamp_min(1e-12)
        loss = x.new_zeros(())
        for i, acts in enumerate(self._act_index):
            # log pi_i at the mean already computed (with its graph): no second forward pass.
            logp = gaussian_log_prob(u[:, acts], mean[:, acts], std[acts])
            loss = loss - (adv[i] * logp).mean()                        # eq. agent_i_loss
        self.actor_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.actor_optim.step()
        return {"actor": loss.item(), "advantage_mean": A[0].mean().item(),
                "exploration_std": exploration_std(self.config, self.env_step)}

    def _pathwise_actor_step(self, x, dt, V, grad_V, mean, std) -> dict:
        """One step of every actor on -E[A(x, mu + sigma eps)], differentiated through the
        action (config.actor_gradient "pathwise"), or with config.actor_lookahead k > 0 on
        -E[J] with J the k-step model return plus the discounted V(x_k) (VIPConfig). Agent i's
        weights reach the objective only through u_i (and, looking ahead, through its later
        actions), so the one joint loss gives every agent its own decentralised gradient; only
        the actors' weights receive it (the models and the critic are held)."""
        eps = torch.randn(mean.shape, generator=self.generator, device=self.device,
                          dtype=self.dtype)
        u = self.task.clip_action(mean + std * eps)
        k = self.config.actor_lookahead
        if k == 0:
            f = self.dynamics.rate(x, u, x.new_zeros(x.shape[0]))
            A = instantaneous_advantage(V, grad_V, f, self.reward_model.reward(x, u),
                                        self.rho)
        else:
            # J - V(x): the same gradient as J (V(x) holds no actor weight), reported on the
            # advantage's scale.
            discount = torch.exp(-self.rho * dt)
            weight = (1.0 - discount) / self.rho  # integral_0^dt e^{-rho s} ds
            J, x_j, u_j, scale = x.new_zeros(x.shape[0]), x, u, x.new_ones(x.shape[0])
            for j in range(k):
                if j > 0:
                    u_j = self.task.clip_action(self._mean_action(x_j, dt))
                J = J + scale * weight * self.reward_model.reward(x_j, u_j)
                x_j = self.dynamics.next_state(x_j, u_j, dt)
                scale = scale * discount
            A = J + scale * self.critic(x_j) - V
        loss = -A.mean()
        self.actor_optim.zero_grad(set_to_none=True)
        loss.backward(inputs=list(self.actors.parameters()))
        self.actor_optim.step()
        return {"actor": loss.item(), "advantage_mean": A.mean().item(),
                "exploration_std": exploration_std(self.config, self.env_step)}

    # -- persistence -------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything an exact resume needs, as tensors and plain python (weights_only-safe)."""
        state = {
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actors": self.actors.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "actor_optim": self.actor_optim.state_dict(),
            "updates": self.updates,
            "env_step": self.env_step,
            "generator": self.generator.get_state(),
        }
        if self._learned is not None:
            state["dynamics"] = self._learned[0].state_dict()
            state["reward"] = self._learned[1].state_dict()
            state["model_optim"] = {k: o.state_dict() for k, o in self._model_optim.items()}
        return state

    def load_state_dict(self, state: dict) -> None:
        """Restore a `state_dict`; missing or ill-fitting entries raise KeyError/RuntimeError."""
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actors.load_state_dict(state["actors"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        if self._learned is not None:
            self._learned[0].load_state_dict(state["dynamics"])
            self._learned[1].load_state_dict(state["reward"])
            for k, o in self._model_optim.items():
                o.load_state_dict(state["model_optim"][k])
        self.updates = int(state["updates"])
        self.env_step = int(state["env_step"])
        self.generator.set_state(state["generator"].cpu())
