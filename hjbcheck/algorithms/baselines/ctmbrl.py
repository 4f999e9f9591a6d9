"""CT-MBRL (ODE): continuous-time model-based actor-critic with a neural-ODE model (the paper's
reference "oderl").

Documentation: docs/algorithms/ctmbrl.md (the source's settings and ours, and the measurements
behind each default).

C. Yildiz, M. Heinonen and H. Lahdesmaki, "Continuous-time model-based reinforcement
learning", ICML 2021, arXiv:2102.04764, and the authors' code (github.com/cagatayyildiz/oderl:
ctrl/utils.py `train_policy`, `train_dynamics`, `train_ode`; ctrl/ctrl.py; ctrl/policy.py;
runner.py): learn the vector field x' = f(x, u) with an ensemble of neural ODEs, then train a
policy and a value function on trajectories imagined by solving the learned ODE under the
policy in continuous time. What is implemented here:

    model       f_k(x, u), k = 1..E, one network each; x(t + dt) = ODESolve(f_k, x, u held
                over dt) by RK4 with `model_substeps` steps; each member fitted to observed
                sequences x_0, (u_j, dt_j, x_{j+1}) j < L: its ODE solved from x_0 through all
                L intervals (`flow`, never restarted at an observed state) and matched to
                every observed state, mean_j ||(x_hat_j - x_j) / (t_j sigma)||^2 (t_j the
                time elapsed, sigma the rates' std per coordinate); model_fit "transition":
                L = 1, single replay transitions; "sequence" (the authors'): L =
                sequence_length consecutive transitions of one copy's episode, crossing no
                episode end (the trainer's replay sequences, Requirements.sequence_length);
                the reward rate r(x, u) learned (VIP's RewardModel, algo.reward "learned",
                so that it trains on every task) or the task's ("exact": the source takes
                the reward function as given)
    imagine     from replay states x_0, one member k per trajectory (drawn uniformly), the
                closed loop x' = f_k(x, pi(x)) with the policy re-evaluated at every RK4 stage,
                K = horizon_steps steps of h = imagination_dt, with the discounted reward
                integral J_k = integral_0^{t_k} e^{-rho s} r(x(s), pi(x(s))) ds alongside,
                t_k = k h
    returns     G_k(V) = J_k + e^{-rho t_k} V(x_k), the k-step return; value_target
                "horizon": G = G_K, the full horizon's; "averaged" (the authors'): G = mean_k
                G_k over k = 1..K, the n-step returns averaged over the intermediate times
    critic      y = G(V_target) (no gradient), L_V = mean (V(x_0) - y)^2 / s^2,
                s = J_K / (1 - e^{-rho t_K}); V_target a soft-updated copy (target_update
                "soft", rate tau) or a hard copy every target_copy_every updates ("hard", the
                authors': 100)
    actor       L_pi = -mean G(V), back-propagated through the ODE solver and the model into
                every agent's deterministic policy pi_i(o_i), from environment step
                actor_delay_steps on (the model first fits the data)

The authors' policy and value are functions of the state alone (ctrl/policy.py takes t and
ignores it; the value network's input is the state), as here. Departures from the source,
each with its reason (docs/algorithms/ctmbrl.md has the table):

- The Bayesian and deep ensembles of the source (its `enode`, used in runner.py, is a deep
  ensemble of 5 members; ctrl.py's default n_ens is 10) become a deep ensemble of
  ensemble_size = 3 members trained on the same batches; each imagined trajectory still
  follows one member. 3 is hjbcheck's cost choice, not measured against 10; ensemble_size =
  10 is the source's.
- model_fit "transition" is the default (hjbcheck's numbers were measured with it; the
  measurement of the two: docs/algorithms/ctmbrl.md); "sequence" with sequence_length = 4 is
  the source's fit (train_ode: H = 5 dt, 5 observed states). Where "sequence" still departs:
  the source weights each observed state's squared error by a fixed observation noise
  (dynamics_loss: / sn^2), ours divides it by its elapsed time (so that L = 1 is the
  transition fit and every observation measures a mean rate error); the source draws 3
  sequences from each of its last 50 episodes per step (rep_buf = 50, nrep = 3), ours
  batch_size // sequence_length from the whole replay (as many transitions as the
  transition fit); it holds the actions piecewise constant as ours only on discrete-action
  data (its continuous actions are kernel-interpolated); its 1250 model iterations per round
  after an initial gradient-matching fit become one model step per environment step.
- A fixed-step RK4 (the source: dopri5), so that an update's cost is fixed.
- One critic step per update; the authors take 10 value steps per policy step and ramp the
  bootstrap's weight in from 0 over the first 5 rounds (V_const); the value's discount is the
  task's rho (the source's exp(-t / tau), tau = 5).
- value_target "horizon" and target_update "soft" are the defaults because they are the
  settings hjbcheck's numbers were measured with; "averaged" and "hard" with
  target_copy_every = 100 are the source's.
- The source's exploration and optimism schedules are replaced by the shared exploration
  schedule (hjbcheck.algorithms.exploration) like every method here.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any, Literal, cast

import numpy as np
import torch
from torch import nn

from analytic.problem import Problem
from hjbcheck.algorithms.base import StateFeedbackBase
from hjbcheck.algorithms.baselines.policy_iteration import relative_square
from hjbcheck.algorithms.config import (
    TuningConfig,
    as_widths,
    check_at_least_one,
    check_choices,
    check_positive,
    check_widths,
)
from hjbcheck.algorithms.networks import (
    RewardModel,
    Standardiser,
    TrueModel,
    ValueNetwork,
    mlp,
    soft_update,
)
from hjbcheck.algorithms.protocol import SEQUENCE_KEY, Requirements, complete_batch
from hjbcheck.support.errors import UserError
from hjbcheck.tasks.protocol import Task

__all__ = ["CTMBRL", "CTMBRLConfig", "NeuralODEEnsemble", "flow", "imagine", "n_step_returns",
           "rk4"]

Rate = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def rk4(rate: Callable[[torch.Tensor], torch.Tensor], z: torch.Tensor, h: torch.Tensor,
        steps: int) -> torch.Tensor:
    """`steps` classical RK4 steps of z' = rate(z) over a total time h per row (h (M,))."""
    k = (h / steps)[:, None]
    for _ in range(steps):
        k1 = rate(z)
        k2 = rate(z + 0.5 * k * k1)
        k3 = rate(z + 0.5 * k * k2)
        k4 = rate(z + k * k3)
        z = z + k / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return z


class NeuralODEEnsemble(nn.Module):
    """E neural vector fields f_k(x, u) (standardised inputs and outputs) and their ODE flows.

    Behind the learned models' interface (hjbcheck.algorithms.networks): `rate(x, u, dt)` is the ensemble
    mean of f_k (an ODE's rate does not depend on dt), `next_state(x, u, dt)` the flow of that
    mean over dt with u held.
    """

    def __init__(self, state_dim: int, action_dim: int, members: int, hidden: Sequence[int],
                 activation: str, substeps: int, generator=None, device=None):
        super().__init__()
        self.state_dim, self.action_dim, self.substeps = state_dim, action_dim, int(substeps)
        self.members = nn.ModuleList(mlp(state_dim + action_dim, hidden, state_dim, activation,
                                         generator, device) for _ in range(members))
        self.input_norm = Standardiser(state_dim + action_dim, device)
        self.rate_norm = Standardiser(state_dim, device)

    @property
    def fitted(self) -> bool:
        return bool(self.input_norm.fitted)

    def fit_normalisation(self, x, u, dt, x_next) -> None:
        self.input_norm.fit(torch.cat([x, u], dim=1))
        self.rate_norm.fit((x_next - x) / dt[:, None])

    def member_rate(self, k: int, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """f_k(x, u): (M, n)."""
        return self.rate_norm.inverse(self.members[k](self.input_norm(torch.cat([x, u], dim=1))))

    def member_rates(self, x, u) -> torch.Tensor:
        """f_k(x, u) for every member: (E, M, n)."""
        z = self.input_norm(torch.cat([x, u], dim=1))
        return torch.stack([self.rate_norm.inverse(net(z)) for net in self.members])

    def rate(self, x, u, dt=None) -> torch.Tensor:
        """The ensemble's mean vector field: (M, n)."""
        return self.member_rates(x, u).mean(dim=0)

    def next_state(self, x, u, dt) -> torch.Tensor:
        """The mean field's flow over dt with u held (RK4, `substeps` steps): (M, n)."""
        return rk4(lambda z: self.rate(z, u), x, dt, self.substeps)

    def loss(self, x, u, dt, x_next) -> torch.Tensor:
        """The fit to observed sequences from x (M, n) under the actions u (M, L, m) held over
        the intervals dt (M, L), observed states x_next (M, L, n) (L = 1: single transitions):
        the sum over members of mean_{rows, j} ||(x_hat_kj - x_j) / (t_j sigma)||^2, x_hat_k =
        `flow` of member k from x, t_j the time elapsed to observation j."""
        total = x.new_zeros(())
        scale = torch.cumsum(dt, dim=1)[:, :, None] * self.rate_norm.std
        for k in range(len(self.members)):
            pred = flow(partial(self.member_rate, k), x, u, dt, self.substeps)
            total = total + (((pred - x_next) / scale) ** 2).sum(dim=2).mean()
        return total


def flow(rate: Rate, x: torch.Tensor, u: torch.Tensor, dt: torch.Tensor,
         substeps: int) -> torch.Tensor:
    """The ODE x' = rate(x, u_j) solved from x (M, n) through the intervals dt (M, L), the
    action u_j (M, L, m) held over interval j, each by `substeps` RK4 steps, without restarting
    at an observed state: the states at the ends of the intervals, (M, L, n)."""
    out = []
    for j in range(dt.shape[1]):
        held = u[:, j]
        x = rk4(lambda z: rate(z, held), x, dt[:, j], substeps)  # noqa: B023  called at once
        out.append(x)
    return torch.stack(out, dim=1)


def imagine(x0: torch.Tensor, policy: Callable[[torch.Tensor], torch.Tensor],
            field: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
            reward: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], rho: float,
            horizon: float, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The closed loop x' = field(x, policy(x)) from x0 over `horizon`, in `steps` RK4 steps,
    with J' = e^{-rho s} r(x, policy(x)) alongside, differentiable: at the end of every step
    k = 1..steps, (J (steps, M), x (steps, M, n)); [-1] is the horizon's end."""
    n = x0.shape[1]

    def augmented(z):  # z = (x, J, s)
        x, s = z[:, :n], z[:, n + 1]
        u = policy(x)
        return torch.cat([field(x, u), (torch.exp(-rho * s) * reward(x, u))[:, None],
                          torch.ones_like(s)[:, None]], dim=1)

    z = torch.cat([x0, x0.new_zeros(len(x0), 2)], dim=1)
    h = x0.new_full((len(x0),), float(horizon)) / steps
    path = []
    for _ in range(steps):
        z = rk4(augmented, z, h, 1)
        path.append(z)
    Z = torch.stack(path)
    return Z[:, :, n], Z[:, :, :n]


def n_step_returns(J: torch.Tensor, x: torch.Tensor, value: Callable[[torch.Tensor], torch.Tensor],
                   rho: float, step: float) -> torch.Tensor:
    """G_k = J_k + e^{-rho t_k} value(x_k), t_k = k step, for the path of `imagine`
    (J (K, M), x (K, M, n)): (K, M), differentiable through value and the path."""
    K, M, n = x.shape
    t = step * torch.arange(1, K + 1, dtype=J.dtype, device=J.device)
    return J + torch.exp(-rho * t)[:, None] * value(x.reshape(K * M, n)).view(K, M)


@dataclass
class CTMBRLConfig(TuningConfig):
    """Settings of CT-MBRL (ODE) (module docstring: the source's values and ours), with the
    tuning settings every method has (TuningConfig)."""

    ensemble_size: int = 3
    """Neural-ODE members E (a deterministic ensemble; see the module docstring). Source: 10
    (ctrl/ctrl.py's default; its runner.py uses 5)."""

    model_hidden: tuple[int, ...] = (128, 128)
    """Hidden widths of each member's vector field and of the reward network."""

    model_activation: Literal["relu", "tanh", "silu"] = "silu"
    """Activation of the model networks (smooth: the actor differentiates through them)."""

    reward: Literal["learned", "exact"] = "learned"
    """The reward rate of the imagination: "learned", VIP's reward network fitted to the
    observed rates (every task; the actor climbs a learned reward, which it can exploit where
    the data are thin); "exact", the task's r(x, u), as the paper takes the reward function
    as given (analytic tasks only)."""

    actor_delay_steps: int = 500
    """Environment steps before the first actor update (VIP's default: 500): the policy acts
    on a model that has seen data. (The source trains the model for 1250 steps on random
    data before its first policy step.)"""

    model_substeps: int = 2
    """RK4 steps per transition when a member is fitted to the data."""

    model_fit: Literal["transition", "sequence"] = "transition"
    """What each member is fitted to: "transition", single replay transitions (one interval
    from an observed state); "sequence" (the source's), stretches of sequence_length
    consecutive transitions of one copy's episode, the member's ODE solved from the first
    state through all of them and matched to every observed state (module docstring)."""

    sequence_length: int = 4
    """Transitions per fitted sequence (model_fit "sequence"). Source: 4 (train_ode's H = 5 dt
    spans 5 observed states)."""

    critic_hidden: tuple[int, ...] = (128, 128)
    """Hidden widths of the value network (VIP's critic)."""

    activation: Literal["tanh", "relu"] = "tanh"
    """Activation of the value network."""

    actor_hidden: tuple[int, ...] = (128, 128, 64)
    """Hidden widths of each agent's policy network."""

    actor_activation: Literal["relu", "tanh"] = "relu"
    """Activation of the policy networks."""

    horizon_steps: int = 10
    """RK4 steps of each imagined trajectory."""

    imagination_dt: float = 0.05
    """Step of the imagined trajectories; the horizon is horizon_steps * imagination_dt."""

    lr_model: float = 1e-3
    """Adam learning rate of the ensemble and the reward network."""

    lr_critic: float = 1e-3
    """Adam learning rate of the value network."""

    lr_actor: float = 1e-4
    """Adam learning rate of the policies."""

    tau: float = 0.005
    """Soft update rate of the target value network (target_update "soft")."""

    target_update: Literal["soft", "hard"] = "soft"
    """How the target value network follows the critic: "soft", V_target <- tau V + (1 - tau)
    V_target after every update; "hard" (the source's), a copy of the critic every
    target_copy_every updates and no change in between."""

    target_copy_every: int = 100
    """Updates between the hard copies (target_update "hard"; the source: 100 policy
    iterations)."""

    value_target: Literal["horizon", "averaged"] = "horizon"
    """The return the critic regresses on and the actor ascends: "horizon", the full
    horizon's G_K = J_K + e^{-rho t_K} V(x_K); "averaged" (the source's), the k-step returns
    G_k averaged over k = 1..horizon_steps (module docstring)."""

    batch_size: int = 256
    """Replay transitions per update (the imagination's start states, and the model's data
    with model_fit "transition"; "sequence" fits batch_size // sequence_length sequences, as
    many transitions)."""

    replay_size: int = 10_000
    """Replay buffer capacity in transitions."""

    observation: Literal["full", "local"] = "full"
    """What each actor sees: "full", the whole state; "local", the task's local observation."""

    def __post_init__(self):
        as_widths(self, ("model_hidden", "critic_hidden", "actor_hidden"))
        check_widths(self, ("model_hidden", "critic_hidden", "actor_hidden"))
        super().__post_init__()
        check_choices(self, {"reward": ("learned", "exact"), "target_update": ("soft", "hard"),
                             "model_fit": ("transition", "sequence"),
                             "value_target": ("horizon", "averaged"),
                             "model_activation": ("relu", "tanh", "silu"),
                             "activation": ("tanh", "relu"), "actor_activation": ("relu", "tanh"),
                             "observation": ("full", "local")})
        check_at_least_one(self, ("ensemble_size", "model_substeps", "horizon_steps",
                                  "batch_size", "replay_size", "target_copy_every",
                                  "sequence_length"))
        check_positive(self, ("imagination_dt", "lr_model", "lr_critic", "lr_actor"))
        if not 0 < self.tau <= 1:
            raise UserError(f"algo.tau must be in (0, 1], got {self.tau}")


class CTMBRL(StateFeedbackBase):
    """CT-MBRL (ODE) on a task; implements hjbcheck.algorithms.protocol.Algorithm (acting and
    values: hjbcheck.algorithms.base.StateFeedbackBase).

    Parameters
    ----------
    task : Task
    config : CTMBRLConfig
    seed : int
        Seeds the one generator of all its randomness (weights, exploration, members drawn).
    device : str or torch.device
    """

    name = "ctmbrl"

    def __init__(self, task: Task, config: CTMBRLConfig, seed: int = 0, device="cpu"):
        sequences = config.model_fit == "sequence"
        super().__init__(task, config,
                         Requirements(analytic_dynamics=config.reward == "exact",
                                      local_observations=config.observation == "local",
                                      terminations=True,
                                      sequence_length=config.sequence_length if sequences
                                      else None,
                                      sequence_batch=max(1, config.batch_size //
                                                         config.sequence_length)
                                      if sequences else 0), seed, device)
        n, m = task.state_dim, task.action_dim
        g, dev = self.generator, self.device
        self.ensemble = NeuralODEEnsemble(n, m, config.ensemble_size, config.model_hidden,
                                          config.model_activation, config.model_substeps, g, dev)
        # The reward: the task's (its exact model, used for r only) or a learned network.
        self.reward_model: TrueModel | RewardModel
        self._learned_reward: RewardModel | None = None
        if config.reward == "exact":
            assert isinstance(task, Problem)  # check_requirements: an analytic task
            self.reward_model = TrueModel(task)
        else:
            self._learned_reward = RewardModel(n, m, config.model_hidden,
                                               config.model_activation, g, dev)
            self.reward_model = self._learned_reward
        self.critic = ValueNetwork(n, config.critic_hidden, config.activation, g, dev)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actors = self._feedback_actors(config.actor_hidden, config.actor_activation)
        learned = [*self.ensemble.parameters()]
        if self._learned_reward is not None:
            learned += [*self._learned_reward.parameters()]
        self.model_optim = torch.optim.Adam(learned, lr=config.lr_model)
        self.critic_optim = torch.optim.Adam(self.critic.parameters(), lr=config.lr_critic)
        self.actor_optim = torch.optim.Adam(self.actors.parameters(), lr=config.lr_actor)
        self.updates = 0

    @property
    def models(self):
        return self.ensemble, self.reward_model

    def learning_rates(self) -> list[tuple[torch.optim.Optimizer, float]]:
        """The model's, the critic's and the actors' optimisers and base rates."""
        c = self.config
        return [(self.model_optim, c.lr_model), (self.critic_optim, c.lr_critic),
                (self.actor_optim, c.lr_actor)]

    def _return(self, J: torch.Tensor, x: torch.Tensor, value) -> torch.Tensor:
        """The return G of config.value_target along the imagined path (module docstring)."""
        c = self.config
        if c.value_target == "averaged":
            return n_step_returns(J, x, value, self.rho, c.imagination_dt).mean(dim=0)
        # The horizon's return alone: V at the end state only.
        return J[-1] + float(np.exp(-self.rho * c.horizon_steps * c.imagination_dt)) * value(x[-1])

    # -- learning -----------------------------------------------------------------------------
    def _model_data(self, batch: Mapping[str, Any], data: dict) -> tuple[torch.Tensor, ...]:
        """(x (M, n), u (M, L, m), dt (M, L), x_next (M, L, n)) the members are fitted to:
        the transitions (L = 1) or the batch's sequences (config.model_fit)."""
        if self.config.model_fit == "transition":
            return data["x"], data["u"][:, None], data["dt"][:, None], data["x_next"][:, None]
        if SEQUENCE_KEY not in batch:
            raise UserError("ctmbrl with algo.model_fit = \"sequence\" needs batches with "
                            f"replay sequences ({SEQUENCE_KEY!r}), as `hjbcheck train` hands")
        seq = {k: self._tensor(batch[SEQUENCE_KEY][k]) for k in ("x", "u", "dt", "x_next")}
        return seq["x"][:, 0], seq["u"], seq["dt"], seq["x_next"]

    def _sampled_field(self, count: int) -> Rate:
        """A vector field that follows one uniformly drawn member per trajectory."""
        member = torch.randint(self.config.ensemble_size, (count,), generator=self.generator,
                               device=self.device)
        rows = torch.arange(count, device=self.device)
        return lambda x, u: self.ensemble.member_rates(x, u)[member, rows]

    def update(self, batch: Mapping[str, Any], step: int) -> dict[str, float]:
        """One model step, one critic step on imagined returns, one actor step through the
        imagined trajectories (from environment step actor_delay_steps on), then the target
        update (config.target_update); the learning rates follow the schedule at `step`."""
        self.schedule_learning_rates(step)
        data = {k: self._tensor(v) for k, v in complete_batch(batch).items()}
        x, u, r, x_next, dt = (data[k] for k in ("x", "u", "r", "x_next", "dt"))
        terminal = data["terminal"]
        c = self.config
        if not self.ensemble.fitted:
            self.ensemble.fit_normalisation(x, u, dt, x_next)
            if self._learned_reward is not None:
                self._learned_reward.fit_normalisation(x, u, r)
        model_losses = {"model_dynamics": self.ensemble.loss(*self._model_data(batch, data))}
        if self._learned_reward is not None:
            model_losses["model_reward"] = self._learned_reward.loss(x, u, r)
        self.model_optim.zero_grad(set_to_none=True)
        cast(torch.Tensor, sum(model_losses.values())).backward()
        self.model_optim.step()

        discount = float(np.exp(-self.rho * c.horizon_steps * c.imagination_dt))
        # Model and reward parameters receive gradients below but are stepped only by their
        # own loss: the optimisers of critic and actor hold their own parameters only.
        field = self._sampled_field(len(x))
        J, x_path = imagine(x, self._policy, field, self.reward_model.reward, self.rho,
                            c.horizon_steps * c.imagination_dt, c.horizon_steps)
        y = self._return(J, x_path.detach(), self.critic_target).detach()
        # The learned ODE knows no terminal states: a row whose observed transition ended in
        # one takes its observed return R (the value after it is 0) instead.
        y = torch.where(terminal > 0, data["R"], y)
        critic_loss = relative_square(self.critic(x) - y, J[-1] / (1.0 - discount))
        self.critic_optim.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optim.step()

        out = {k: v.item() for k, v in model_losses.items()}
        out["critic"] = critic_loss.item()
        if self.actors_active(step):
            # Not through imagined trajectories that run past an observed terminal state.
            alive = 1.0 - terminal
            actor_loss = -(alive * self._return(J, x_path, self.critic)).sum() / \
                alive.sum().clamp_min(1.0)
            self.actor_optim.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_optim.step()
            out["actor"] = actor_loss.item()
        self.updates += 1
        if c.target_update == "soft":
            soft_update(self.critic_target, self.critic, c.tau)
        elif self.updates % c.target_copy_every == 0:
            self.critic_target.load_state_dict(self.critic.state_dict())
        return out

    # -- persistence --------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything an exact resume needs, as tensors and plain python."""
        return {
            "ensemble": self.ensemble.state_dict(),
            "reward": None if self._learned_reward is None else self._learned_reward.state_dict(),
            "critic": self.critic.state_dict(), "critic_target": self.critic_target.state_dict(),
            "actors": self.actors.state_dict(), "model_optim": self.model_optim.state_dict(),
            "critic_optim": self.critic_optim.state_dict(),
            "actor_optim": self.actor_optim.state_dict(), "updates": self.updates,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.ensemble.load_state_dict(state["ensemble"])
        if self._learned_reward is not None:
            self._learned_reward.load_state_dict(state["reward"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actors.load_state_dict(state["actors"])
        self.model_optim.load_state_dict(state["model_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.updates = int(state["updates"])
        self.generator.set_state(state["generator"].cpu())
