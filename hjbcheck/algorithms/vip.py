"""VIP, Value Iteration via PINN (paper Section 3 and Algorithm 1), equation by equation.

Rewards, not costs: V(x) = max integral e^{-rho t} r dt, rho the task's. A batch holds
transitions (x, u, r, R, x', dt): r the reward rate at the step's start, R the discounted
reward integral over the step (hjbcheck.tasks.Simulator).

The critic (Sections 3.2.1, 3.3 and 3.4.2)
    R_theta(x) = -rho V(x) + grad V(x)' f(x, u) + r(x, u)                     HJB residual
    L_res      = mean |R_theta(x)|                                        L_res = ||R_theta||_1
    R_t        = r(x, u) dt + e^{-rho dt} V_target(x')                        one-step return
    L_anchor   = mean (V(x) - R_t)^2                                          eq. anchor_loss
    g          = grad_x r(x, u) dt + e^{-rho dt} (dx'/dx)' grad V(x')         eq. vgi_eq
    L_vgi      = mean ||grad V(x) - g||^2                          eq. vgi_consistency_loss
    L          = L_res + lambda_anchor L_anchor + lambda_g L_vgi              eq. critic_loss
The models (Section 3.4.1): the one-step map x' = F_psi(x, u, dt) (eq. dyna) and the reward
rate r_phi(x, u) (eq. reward), hjbcheck.algorithms.networks; f is the model's rate and g differentiates
both models (dx'/dx contains the identity). V_target is the soft-updated copy (rate tau).
The actors (Section 3.2.2)
    A(x, u)    = -rho V(x) + grad V(x)' f(x, u) + r(x, u)     Lemma "Instantaneous Advantage"
    L_pi_i     = -mean A(x, u) log pi_i(u_i | o_i, dt)                        eq. agent_i_loss
with u = (u_i, u_-i) drawn afresh from the current policies at the batch states.

Terminal states (tasks with capabilities.terminations; DESIGN.md, "Terminal states"): after
one no reward accrues and V = 0, so a transition that ended in one (terminal = 1) has
R_t = R (the bootstrap is masked by 1 - terminal) and is left out of L_res and L_vgi, whose
ODE ends inside its step.

The defaults depart from these equations where hjbcheck measured a reason; each departure is a
VIPConfig field whose docstring gives the paper's form, and ``hjbcheck train --preset paper``
sets all of them back (hjbcheck.training.config.PRESETS). They are: u = pi(x) in the residual and in
g, with the policy Jacobian and the trapezoid step reward (residual_action, vgi_action,
vgi_quadrature), at jittered states (state_jitter); the exact step integral R for r dt in R_t
(anchor_reward); every critic term a relative error (loss_scale, lambda_anchor); A minus agent
i's counterfactual, over its RMS (actor_baseline, advantage_normalisation); SiLU models
(model_activation); decaying learning rates (lr_final_fraction); actors from step 500
(actor_delay_steps). The measurements behind each: DESIGN.md, "The paper's settings and ours".
Known defects of published code are planted only through VIPConfig.defects (negative tests).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, cast

import numpy as np
import torch
from torch import nn
from torch.func import vjp

from analytic.problem import Problem
from hjbcheck.algorithms.exploration import exploration_std
from hjbcheck.algorithms.hjb import instantaneous_advantage, value_and_grad
from hjbcheck.algorithms.networks import DynamicsModel, RewardModel, TrueModel, ValueNetwork, mlp
from hjbcheck.algorithms.protocol import (
    Requirements,
    check_requirements,
    complete_batch,
    observation_indices,
)
from hjbcheck.support.errors import UserError
from hjbcheck.tasks.protocol import Task

__all__ = [
    "VIP",
    "DefectsConfig",
    "GaussianActor",
    "VIPConfig",
    "anchor_target",
    "critic_loss",
    "learning_rate_factor",
    "vgi_target",
]


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


def _check_choices(section: str, config, choices: dict) -> None:
    for name, allowed in choices.items():
        if getattr(config, name) not in allowed:
            raise UserError(f"{section}.{name} must be one of {', '.join(allowed)}, "
                            f"got {getattr(config, name)!r}")


@dataclass
class DefectsConfig:
    """Defects of published implementations of VIP, planted on purpose so that negative tests
    can show the audit catches them (DESIGN.md, "Known pitfalls"). The defaults are the correct
    method; a run with any other value is a deliberately broken run."""

    vgi_jacobian: Literal["one_step", "rate"] = "one_step"
    """Jacobian in the VGI target: "one_step", dx'/dx of the one-step map (correct); "rate",
    the Jacobian of (x' - x)/dt, without the identity (the published code's defect)."""

    vgi_reward_sign: float = 1.0
    """Sign of the reward gradient in the VGI target: +1 (correct); -1 the wrong-sign defect."""

    def __post_init__(self):
        _check_choices("algo.defects", self, {"vgi_jacobian": ("one_step", "rate")})
        if self.vgi_reward_sign not in (1.0, -1.0):
            raise UserError("algo.defects.vgi_reward_sign must be 1 or -1, "
                            f"got {self.vgi_reward_sign}")


@dataclass
class VIPConfig:
    """VIP's settings. Each docstring says what the setting does and the paper's value; where
    the default differs, DESIGN.md "The paper's settings and ours" gives the measured reason,
    and ``--preset paper`` (hjbcheck.training.config.PRESETS) restores the paper's value."""

    variant: Literal["vip", "vip-novgi"] = "vip"
    """"vip": the full critic loss; "vip-novgi": the paper's ablation without VGI (no VGI target
    is computed at all, whatever lambda_g says)."""

    lambda_anchor: float = 0.01
    """Weight of the TD anchor loss (eq. critic_loss). Paper: no number; its best setting
    "balanced weights for all loss terms" (Fig. "different weight settings"), read as 1 with
    loss_scale "paper". Ours, 0.01 with loss_scale "relative": a weak tie-breaker."""

    lambda_g: float = 1.0
    """Weight of the VGI consistency loss (eq. critic_loss); > 0 for variant "vip". Paper: no
    number, "balanced" (read as 1)."""

    loss_scale: Literal["relative", "paper"] = "relative"
    """"paper": eq. critic_loss as written, L_res + lambda_anchor L_anchor + lambda_g L_vgi.
    "relative" (ours): each term a dimensionless relative error, L_res / s_r + lambda_anchor
    L_anchor / s_V^2 + lambda_g sqrt(L_vgi / s_g^2), with s_V^2 = mean R_t^2, s_r = mean |r| +
    rho s_V and s_g^2 = mean ||g||^2 over the batch, without gradient."""

    activation: Literal["tanh", "relu"] = "tanh"
    """Activation of the value network. Paper: tanh (appendix "Hyper-parameters"; its ablation
    compares ReLU)."""

    critic_hidden: tuple[int, ...] = (128, 128)
    """Hidden widths of the value network (paper: FC 128 - FC 128 - FC 1)."""

    model_hidden: tuple[int, ...] = (128, 128)
    """Hidden widths of the dynamics and reward networks (paper: FC 128 - FC 128)."""

    model_activation: Literal["relu", "tanh", "silu"] = "silu"
    """Activation of the dynamics and reward networks. Paper: ReLU (architecture table). Ours:
    SiLU, because the VGI target differentiates both models and a ReLU network's derivatives
    are piecewise constant."""

    actor_hidden: tuple[int, ...] = (128, 128, 64)
    """Hidden widths of each agent's policy network (paper: FC 128 - FC 128 - FC 64)."""

    actor_activation: Literal["relu", "tanh"] = "relu"
    """Activation of the policy networks. Paper: ReLU (architecture table); its appendix
    "ReLU vs Tanh" also trains tanh policies."""

    lr_critic: float = 1e-3
    """Adam learning rate of the value network (paper: 0.001)."""

    lr_actor: float = 1e-4
    """Adam learning rate of the policy networks (paper: 0.0001)."""

    actor_delay_steps: int = 500
    """Environment steps before the first actor update; until then the actors keep their
    near-zero initial mean and the exploration noise collects the data. Paper: 0 (Algorithm 1
    updates the actors in every iteration)."""

    actor_baseline: Literal["counterfactual", "none"] = "counterfactual"
    """What agent i's advantage is measured against. "none": A(x, u) itself (eq.
    agent_i_loss). "counterfactual" (ours): A(x, u) - A(x, (mu_i, u_-i)), agent i's action
    replaced by its mean; it does not depend on u_i, so the expected gradient is unchanged,
    but it removes the spread of A that u_i does not cause."""

    advantage_normalisation: Literal["rms", "none"] = "rms"
    """"rms" (ours): each agent's advantage divided by its batch RMS; "none": as it is (eq.
    agent_i_loss)."""

    lr_final_fraction: float = 0.1
    """All learning rates (critic, actors, dynamics and reward models) decay towards this
    fraction of their lr_* after exploration_steps, exponentially with time constant
    lr_decay_steps (environment steps). Paper: 1, constant rates (hyper-parameter table)."""

    lr_decay_steps: float = 1000.0
    """Time constant (environment steps) of the learning-rate decay (see lr_final_fraction)."""

    lr_dynamics: float = 1e-3
    """Adam learning rate of the dynamics model (paper: 0.001)."""

    lr_reward: float = 1e-3
    """Adam learning rate of the reward model (paper: 0.001)."""

    tau: float = 0.001
    """Soft update rate of the target value network used by the anchor (paper: 0.001)."""

    anchor_reward: Literal["exact", "left"] = "exact"
    """The step's reward in the anchor's one-step return R_t. "left": r(x, u) dt, the reward
    rate at the step's start times dt (paper, before eq. anchor_loss). "exact" (ours): the
    simulator's discounted integral R = integral_0^dt e^{-rho s} r(x(s), u) ds, of which r dt is
    the left-point approximation."""

    batch_size: int = 256
    """Transitions per update, drawn by the trainer from the replay buffer (paper: not
    stated)."""

    replay_size: int = 10_000
    """Replay buffer capacity in transitions (paper: 1e4); read by the trainer."""

    exploration_steps: int = 1000
    """Environment steps during which the exploration noise stays at exploration_std (paper:
    1000); it decays afterwards."""

    exploration_std: float = 0.3
    """Standard deviation of the policies during the first exploration_steps, as a fraction
    of u_max (in action units for unbounded inputs)."""

    exploration_std_final: float = 0.05
    """The level the standard deviation decays to, same units."""

    exploration_decay_steps: float = 2000.0
    """Time constant (environment steps) of the exponential decay after exploration_steps."""

    oracle: bool = False
    """Use the task's exact model (TrueModel) instead of learned dynamics and reward models;
    no models are trained."""

    vgi_action: Literal["data", "policy"] = "policy"
    """Action in the VGI target. "data": the replay action held over the step and grad V at
    the observed next state (eq. vgi_eq). "policy" (ours): the current mean policy's own
    one-step backup through the model, with the policy Jacobian (see `vgi_target`)."""

    vgi_quadrature: Literal["left", "trapezoid"] = "trapezoid"
    """The step's reward in the VGI target. "left": r(x, u) dt (eq. vgi_eq). "trapezoid"
    (ours): dt/2 [r(x, u) + e^{-rho dt} r(x', u)], second order like the policy target."""

    residual_action: Literal["data", "policy"] = "policy"
    """Action in the HJB residual. "data": the replay action with the observed reward rate
    (eq. res applied to the stored (x_t, u_t)). "policy" (ours): the current mean policy's
    action with the models' rate and reward, the on-policy evaluation of Algorithm 1 at the
    replay states."""

    state_jitter: float = 0.3
    """The residual and the VGI target are evaluated at the replay states plus Gaussian noise
    of this many batch standard deviations per coordinate; the anchor stays at the replay
    states. Paper: 0 (the losses at the rollout's states). Needs residual_action = vgi_action
    = "policy" when > 0 (a data action belongs to its own state)."""

    observation: Literal["full", "local"] = "full"
    """What each actor sees besides dt: "full", the whole state (the oscillator's optimum
    couples the agents); "local", the task's `local_observations` (oscillator chain: agents
    i-1, i, i+1). Paper: the agent's observation o (MPE, MuJoCo); the oscillator's is not
    stated."""

    defects: DefectsConfig = field(default_factory=DefectsConfig)
    """Planted defects for negative tests (TOML table [algo.defects]); the defaults are
    correct."""

    # A run file stores its whole config; one written before a key existed lacks it, and was
    # trained with the behaviour before the key, not with today's default (hjbcheck.training.runfile).
    RUN_FILE_FALLBACKS: ClassVar[dict] = {
        "model_activation": "relu", "lr_final_fraction": 1.0, "actor_delay_steps": 0,
        "anchor_reward": "exact", "actor_activation": "relu",
        "actor_baseline": "counterfactual", "advantage_normalisation": "rms",
    }
    # Keys that moved: run files written before the move are read at the new place
    # (hjbcheck.support.config.from_dict); a config or --set that uses the old key is refused.
    MOVED_KEYS: ClassVar[dict] = {
        "vgi_jacobian": "defects.vgi_jacobian", "vgi_reward_sign": "defects.vgi_reward_sign",
    }

    def __post_init__(self):
        self.critic_hidden = tuple(int(h) for h in self.critic_hidden)
        self.model_hidden = tuple(int(h) for h in self.model_hidden)
        self.actor_hidden = tuple(int(h) for h in self.actor_hidden)
        _check_choices("algo", self, {
            "variant": ("vip", "vip-novgi"), "loss_scale": ("relative", "paper"),
            "activation": ("tanh", "relu"), "model_activation": ("relu", "tanh", "silu"),
            "actor_activation": ("relu", "tanh"), "observation": ("full", "local"),
            "vgi_action": ("data", "policy"), "residual_action": ("data", "policy"),
            "vgi_quadrature": ("left", "trapezoid"), "anchor_reward": ("exact", "left"),
            "actor_baseline": ("counterfactual", "none"),
            "advantage_normalisation": ("rms", "none"),
        })
        if not isinstance(self.defects, DefectsConfig):
            raise UserError("algo.defects must be a table of DefectsConfig keys "
                            "(algo.defects.vgi_jacobian, algo.defects.vgi_reward_sign)")
        for name in ("lr_critic", "lr_actor", "lr_dynamics", "lr_reward", "exploration_std",
                     "exploration_decay_steps", "lr_decay_steps"):
            if not getattr(self, name) > 0:
                raise UserError(f"algo.{name} must be > 0, got {getattr(self, name)}")
        for name in ("lambda_anchor", "lambda_g", "exploration_std_final"):
            if not getattr(self, name) >= 0:
                raise UserError(f"algo.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.lr_final_fraction <= 1:
            raise UserError(f"algo.lr_final_fraction must be in (0, 1], got {self.lr_final_fraction}")
        if not 0 < self.tau <= 1:
            raise UserError(f"algo.tau must be in (0, 1], got {self.tau}")
        for name in ("batch_size", "replay_size"):
            if getattr(self, name) < 1:
                raise UserError(f"algo.{name} must be >= 1, got {getattr(self, name)}")
        if self.actor_delay_steps < 0:
            raise UserError(f"algo.actor_delay_steps must be >= 0, got {self.actor_delay_steps}")
        if self.exploration_steps < 0:
            raise UserError(f"algo.exploration_steps must be >= 0, got {self.exploration_steps}")
        if not self.state_jitter >= 0:
            raise UserError(f"algo.state_jitter must be >= 0, got {self.state_jitter}")
        if self.state_jitter > 0 and "data" in (self.residual_action, self.vgi_action):
            raise UserError("algo.state_jitter > 0 needs residual_action = vgi_action = policy "
                            "(a data action belongs to its replay state only); set "
                            "algo.state_jitter = 0 for the data actions")
        if self.variant == "vip" and self.lambda_g == 0:
            raise UserError("algo.lambda_g = 0 turns VGI off: use the variant vip-novgi instead")
        for name in ("critic_hidden", "model_hidden", "actor_hidden"):
            if not getattr(self, name) or min(getattr(self, name)) < 1:
                raise UserError(f"algo.{name} needs at least one positive width")

    @property
    def use_vgi(self) -> bool:
        return self.variant == "vip"


# --------------------------------------------------------------------------------------------
# The anchor (Section 3.4.2)
# --------------------------------------------------------------------------------------------


@torch.no_grad()
def anchor_target(target_value_net, x_next, step_reward, dt, rho: float,
                  terminal=None) -> torch.Tensor:
    """The one-step return R_t = R + (1 - terminal) e^{-rho dt} V_target(x') (paper eq.
    anchor_loss; the mask is ours: the value of a terminal state is 0), detached.

    The paper writes the step's reward as r(x, u) dt (config.anchor_reward "left"), a
    left-point rule for the discounted reward over the step, R = integral_0^dt e^{-rho s}
    r(x(s), u) ds, with an O(dt^2) error per step: over a horizon an O(dt) bias of the anchor's
    fixed point that the HJB residual, a continuous-time equation, does not share. The
    simulator returns R exactly ("exact", the default); DESIGN.md has the measured size.

    Parameters
    ----------
    target_value_net : callable (M, n) -> (M,)
        The target network (a soft-updated copy of the critic, rate tau).
    x_next : (M, n)
    step_reward : (M,)
        The discounted reward over the step: R, or r dt in the paper's form.
    dt : (M,)
    rho : float
    terminal : (M,), optional
        1 where the transition ended in a terminal state (no bootstrap), 0 elsewhere; None:
        none did.
    """
    bootstrap = torch.exp(-rho * dt) * target_value_net(x_next)
    if terminal is not None:
        bootstrap = (1.0 - terminal) * bootstrap
    return step_reward + bootstrap


# --------------------------------------------------------------------------------------------
# Value Gradient Iteration (Section 3.3)
# --------------------------------------------------------------------------------------------


def vgi_target(value_net, one_step, reward_fn, x, u, dt, rho: float, x_next=None,
               jacobian: str = "one_step", reward_sign: float = 1.0,
               policy=None, quadrature: str = "left") -> torch.Tensor:
    """The VGI target g = grad_x r(x, u) dt + e^{-rho dt} J' grad V(x') (paper eq. vgi_eq).

    J = dx'/dx is the Jacobian of the one-step map x' = one_step(x, u, dt), so J = I + dt df/dx
    to first order; the identity is what makes the target propagate the gradient (paper proof
    of Theorem "Convergence of VGI", contraction modulus e^{-rho dt} ||J||). J' grad V(x') is a
    vector-Jacobian product: one `torch.func.vjp` of the whole batch gives it for every sample
    (one_step and reward_fn act on each row on its own), without forming J.

    With the exact model and the exact value the target misses grad V by O(dt^2) per step (the
    action is held over the step and the reward enters by the left-point rule), so the fixed
    point of the iteration along a trajectory is O(dt) from grad V (DESIGN.md, "VGI has an
    O(dt) floor"). That bounds what VGI alone can pin.

    Parameters
    ----------
    value_net : callable (M, n) -> (M,)
        The critic; g is a constant (no gradient flows into the critic or the models).
    one_step : callable (x, u, dt) -> x'
        The one-step map (learned `DynamicsModel.next_state` or `TrueModel.next_state`).
    reward_fn : callable (x, u) -> (M,)
        The reward rate model.
    x : (M, n)
    u : (M, m)
    dt : (M,)
    rho : float
    x_next : (M, n), optional
        The observed next states, where grad V is taken; by default the model's prediction.
    jacobian : "one_step" or "rate"
        "rate" uses the Jacobian of (x' - x)/dt (about df/dx, without the identity): the
        published code's defect (VIPConfig.defects), for negative tests.
    reward_sign : float
        +1; -1 plants the wrong-sign reward gradient defect (VIPConfig.defects).
    policy : callable (x, dt) -> u, optional
        The current deterministic policy. Given, the target is that of the policy's own
        backup, g = d/dx [r(x, pi(x)) dt + e^{-rho dt} V(F(x, pi(x), dt))] (see below): `u`
        and `x_next` are then ignored (grad V is taken at the model's F(x, pi(x), dt)).
    quadrature : "left" or "trapezoid"
        The step's discounted reward in the backup: "left", r(x, u) dt (paper eq. vgi_eq);
        "trapezoid", dt/2 [r(x, u) + e^{-rho dt} r(x', u)] with x' the model's prediction,
        differentiated through x' too.

    Returns
    -------
    (M, n) tensor, detached

    Notes
    -----
    The policy-Jacobian target (Fairbank's VGL differentiates the policy too)

        g = r_x dt + pi_x' r_u dt + e^{-rho dt} (F_x + F_u pi_x)' grad V(x')

    is the gradient of the policy's one-step backup, so its fixed point is the gradient of
    the sampled-data value of pi. The held-action target drops the pi_x terms; by the envelope
    theorem they vanish only where u is the continuous-time maximiser, and over a zero-order
    hold step they are O(||K|| dt) (DESIGN.md has the oscillator's fixed points). With
    pi the optimal feedback, the sampled-data value differs from V* at second order only,
    provided the step's reward is integrated to second order too: the left-point r dt is an
    O(dt^2) error per step, O(dt) over the horizon. The fixed points with the exact model and
    the LQR feedback on the oscillator, per quadrature: DESIGN.md (checked in tests/test_vip.py).
    """
    if jacobian not in ("one_step", "rate"):
        raise ValueError(f"jacobian must be 'one_step' or 'rate', got {jacobian!r}")
    if quadrature not in ("left", "trapezoid"):
        raise ValueError(f"quadrature must be 'left' or 'trapezoid', got {quadrature!r}")
    with torch.no_grad():
        dt = dt.detach()
        if policy is None:
            u = u.detach()
            action = lambda z: u
        else:
            x_next = None
            action = lambda z: policy(z, dt)
        step = lambda z: one_step(z, action(z), dt)

        def reward(z):
            # The step's discounted reward divided by dt.
            a = action(z)
            if quadrature == "left":
                return reward_fn(z, a)
            return 0.5 * (reward_fn(z, a) + torch.exp(-rho * dt) * reward_fn(one_step(z, a, dt), a))
        if jacobian == "one_step":
            x_pred, pullback = _vjp(step, x.detach())
        else:
            rate, pullback = _vjp(lambda z: (step(z) - z) / dt[:, None], x.detach())
            x_pred = x + dt[:, None] * rate
        where = x_pred if x_next is None else x_next.detach()
        _, value_pullback = _vjp(value_net, where)
        (grad_V_next,) = value_pullback(torch.ones_like(dt))
        _, reward_pullback = _vjp(reward, x.detach())
        (grad_r,) = reward_pullback(torch.ones_like(dt))
        (propagated,) = pullback(grad_V_next)
        return reward_sign * grad_r * dt[:, None] + torch.exp(-rho * dt)[:, None] * propagated


def _vjp(func, x: torch.Tensor) -> tuple[torch.Tensor, Callable[..., tuple[torch.Tensor, ...]]]:
    """torch.func.vjp of a one-input function without auxiliary outputs: (func(x), pullback)."""
    out, pullback = cast(tuple[torch.Tensor, Callable[..., tuple[torch.Tensor, ...]]],
                         vjp(func, x))
    return out, pullback


# --------------------------------------------------------------------------------------------
# The critic loss (paper eq. critic_loss)
# --------------------------------------------------------------------------------------------


def critic_loss(value_net, target_value_net, dynamics, reward_model, batch: dict, rho: float,
                config: VIPConfig, policy=None, generator=None):
    """L = L_res + lambda_anchor L_anchor + lambda_g L_vgi, scaled as config.loss_scale says.

    Parameters
    ----------
    value_net, target_value_net : ValueNetwork
    dynamics : object with rate(x, u, dt) and next_state(x, u, dt)
    reward_model : object with reward(x, u)
    batch : dict of tensors x, u, r, R, x_next, dt, terminal
        A transition that ended in a terminal state (terminal 1) enters the anchor with the
        terminal value 0 and is left out of the residual and VGI terms: the ODE ends inside
        its step, the state is within one step of the exit set, where V (0 beyond it) is in
        general not differentiable, and g's backup through x' would carry V(x') across it.
    rho : float
    config : VIPConfig
    policy : callable (x, dt) -> u, optional
        The current deterministic policy; needed where config.residual_action or
        config.vgi_action is "policy".
    generator : torch.Generator, optional
        Draws the state jitter (config.state_jitter).

    Returns
    -------
    loss : scalar tensor
    parts : dict of str -> float
        The raw terms (res, anchor, vgi) and their scales (s_r, s_V, s_g).
    """
    x, u, r, R, x_next, dt = (batch[k] for k in ("x", "u", "r", "R", "x_next", "dt"))
    terminal = batch.get("terminal")
    # The residual's and VGI's weights: 1 on transitions that did not terminate.
    alive = torch.ones_like(dt) if terminal is None else 1.0 - terminal
    alive_mean = lambda e: (alive * e).sum() / alive.sum().clamp_min(1.0)
    # The anchor's step reward: the exact integral R, or the paper's r dt at the data's r.
    step_reward = R if config.anchor_reward == "exact" else r * dt
    if policy is None and "policy" in (config.residual_action, config.vgi_action):
        raise ValueError("critic_loss needs the policy for residual_action or vgi_action 'policy'")
    # The states of the residual and VGI: the replay states, jittered (config.state_jitter).
    xs = x
    if config.state_jitter > 0:
        noise = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
        xs = x + config.state_jitter * x.std(dim=0) * noise
    V, grad_V = value_and_grad(value_net, xs, create_graph=True)
    with torch.no_grad():
        if config.residual_action == "policy":
            u_res = policy(xs, dt)
            r = reward_model.reward(xs, u_res)
        else:
            u_res = u
        f = dynamics.rate(xs, u_res, torch.zeros_like(dt))
    l_res = alive_mean(instantaneous_advantage(V, grad_V, f, r, rho).abs())         # eq. res
    R_t = anchor_target(target_value_net, x_next, step_reward, dt, rho, terminal)
    V_x = V if xs is x else value_net(x)
    l_anchor = ((V_x - R_t) ** 2).mean()                                            # eq. anchor_loss
    parts = {"res": l_res.item(), "anchor": l_anchor.item()}
    tiny = torch.finfo(V.dtype).tiny
    if config.loss_scale == "relative":
        s_V2 = (R_t ** 2).mean().clamp_min(tiny)
        s_r = (alive_mean(r.abs()) + rho * torch.sqrt(s_V2)).clamp_min(tiny)
        loss = l_res / s_r + config.lambda_anchor * l_anchor / s_V2
        parts.update(s_r=s_r.item(), s_V=math.sqrt(s_V2.item()))
    else:
        loss = l_res + config.lambda_anchor * l_anchor
    if config.use_vgi:
        g = vgi_target(value_net, dynamics.next_state, reward_model.reward, xs, u, dt, rho,
                       x_next=x_next, jacobian=config.defects.vgi_jacobian,
                       reward_sign=config.defects.vgi_reward_sign,
                       policy=policy if config.vgi_action == "policy" else None,
                       quadrature=config.vgi_quadrature)
        l_vgi = alive_mean(((grad_V - g) ** 2).sum(dim=1))              # eq. vgi_consistency_loss
        parts["vgi"] = l_vgi.item()
        if config.loss_scale == "relative":
            s_g2 = alive_mean((g ** 2).sum(dim=1)).clamp_min(tiny)
            loss = loss + config.lambda_g * torch.sqrt(l_vgi / s_g2 + tiny)
            parts["s_g"] = math.sqrt(s_g2.item())
        else:
            loss = loss + config.lambda_g * l_vgi
    return loss, parts


# --------------------------------------------------------------------------------------------
# Policies (Section 3.2.2)
# --------------------------------------------------------------------------------------------


def learning_rate_factor(config: VIPConfig, step: int) -> float:
    """The factor on every learning rate at environment step `step`: 1 for the first
    config.exploration_steps steps, then an exponential decay with time constant
    config.lr_decay_steps towards config.lr_final_fraction."""
    if step < config.exploration_steps:
        return 1.0
    decay = math.exp(-(step - config.exploration_steps) / config.lr_decay_steps)
    return config.lr_final_fraction + (1.0 - config.lr_final_fraction) * decay


class GaussianActor(nn.Module):
    """One agent's policy pi_i(u_i | o_i, dt) = N(mu_i(o_i, dt), sigma^2 I).

    mu is FC 128 - FC 128 - FC 64 - FC a with ReLU (paper architecture table; its appendix
    "ReLU vs Tanh" also trains tanh) on the observation and dt / dt_scale, squashed by u_max
    tanh when the input is bounded. sigma is state-independent and given by the caller (the
    exploration schedule). The last layer starts scaled by 0.01, a near-zero initial mean (the
    paper does not state its initialisation; DESIGN.md has why).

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
        # A near-zero initial mean: early rollouts explore around the uncontrolled system
        # instead of along a random constant force of a few u_max tenths.
        last = cast(nn.Linear, self.net[-1])
        with torch.no_grad():
            last.weight.mul_(0.01)
            last.bias.zero_()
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
        mean = self(obs, dt)
        z = (u - mean) / std
        return (-0.5 * z ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(dim=1)


# --------------------------------------------------------------------------------------------
# The algorithm
# --------------------------------------------------------------------------------------------


class VIP:
    """VIP on a task: learned (or exact) models, an HJB critic with anchor and VGI, one
    decentralised Gaussian actor per agent (Algorithm 1).

    Implements hjbcheck.algorithms.protocol.Algorithm.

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
        self.task = task
        self.config = config = config if config is not None else VIPConfig()
        self.name = config.variant
        self.requirements = Requirements(analytic_dynamics=config.oracle,
                                         local_observations=config.observation == "local",
                                         terminations=True)
        check_requirements(self.name, self.requirements, task)
        self.device = torch.device(device)
        self.rho = float(task.rho)
        self.dtype = torch.get_default_dtype()
        n, m = task.state_dim, task.action_dim
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(int(seed))
        g, dev = self.generator, self.device

        self.critic = ValueNetwork(n, config.critic_hidden, config.activation, g, dev)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)

        self.observations = observation_indices(task, config.observation)
        self._obs_index = [torch.tensor(o, device=dev) for o in self.observations]
        self._act_index = [torch.tensor(a, device=dev) for a in task.agent_actions]
        self.actors = nn.ModuleList(
            GaussianActor(len(obs), len(acts),
                          None if task.u_max is None else np.asarray(task.u_max)[list(acts)],
                          task.dt_range[1], config.actor_hidden, g, dev, config.actor_activation)
            for obs, acts in zip(self.observations, task.agent_actions)
        )
        self.u_scale = torch.as_tensor(np.ones(m) if task.u_max is None else task.u_max,
                                       dtype=self.dtype, device=dev)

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
                "dynamics": torch.optim.Adam(dynamics.parameters(), lr=config.lr_dynamics),
                "reward": torch.optim.Adam(reward_model.parameters(), lr=config.lr_reward),
            }
        self.critic_optim = torch.optim.Adam(self.critic.parameters(), lr=config.lr_critic)
        # One Adam over all actors: its steps are per parameter, so this is the same as one
        # optimiser per agent on the sum of the agents' losses.
        self.actor_optim = torch.optim.Adam(self.actors.parameters(), lr=config.lr_actor)
        self.updates = 0
        self.env_step = 0

    # -- observation --------------------------------------------------------------------------
    def _tensor(self, v) -> torch.Tensor:
        return torch.as_tensor(v, dtype=self.dtype, device=self.device)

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

    def value(self, x) -> torch.Tensor:
        """V(x): (M,), differentiable with respect to a tensor x that requires grad."""
        return self.critic(self._tensor(x))

    def value_grad(self, x) -> torch.Tensor:
        """grad V(x): (M, n), detached."""
        return value_and_grad(self.critic, self._tensor(x))[1]

    @torch.no_grad()
    def policy(self, x, dt) -> torch.Tensor:
        """The deterministic joint action, the policies' means: (M, m)."""
        return self._mean_action(self._tensor(x), self._tensor(dt))

    @torch.no_grad()
    def act(self, x, dt, step: int, explore: bool) -> torch.Tensor:
        """The joint action at environment step `step`: (M, m), clipped to u_max.

        Exploring: sampled from the policies with the exploration schedule's standard
        deviation at `step`; otherwise the mean.
        """
        mean = self._mean_action(self._tensor(x), self._tensor(dt))
        if not explore:
            return self.task.clip_action(mean)
        noise = torch.randn(mean.shape, generator=self.generator, device=self.device,
                            dtype=self.dtype)
        return self.task.clip_action(mean + self._std(int(step)) * noise)

    def update(self, batch: Mapping[str, Any], step: int) -> dict:
        """One update at environment step `step` of the models, the critic (and its target)
        and the actors, in Algorithm 1's order, on a batch with keys x, u, r, R, x_next, dt;
        the actors only from environment step config.actor_delay_steps on. Every learning
        rate is set from the schedule (`learning_rate_factor`) at `step` first, and the actor
        update explores with the schedule's standard deviation at `step`.

        Returns the losses and diagnostics as floats.
        """
        self.env_step = int(step)
        batch = {k: self._tensor(v) for k, v in complete_batch(batch).items()}
        factor = learning_rate_factor(self.config, self.env_step)
        for optim, lr in self._base_learning_rates():
            for group in optim.param_groups:
                group["lr"] = lr * factor
        out = self.update_models(batch)
        out.update(self.update_critic(batch))
        if self.env_step >= self.config.actor_delay_steps:
            out.update(self.update_actor(batch))
        self.updates += 1
        return out

    def _base_learning_rates(self):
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
        losses = {"dynamics": dynamics.loss(x, u, dt, x_next),
                  "reward": reward_model.loss(x, u, r)}
        for key, loss in losses.items():
            self._model_optim[key].zero_grad(set_to_none=True)
            loss.backward()
            self._model_optim[key].step()
        return {f"model_{k}": v.item() for k, v in losses.items()}

    def update_critic(self, batch: dict) -> dict:
        """One critic step on eq. critic_loss, then the soft target update (rate tau)."""
        loss, parts = critic_loss(self.critic, self.critic_target, self.dynamics,
                                  self.reward_model, batch, self.rho, self.config,
                                  policy=self._mean_action, generator=self.generator)
        self.critic_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_optim.step()
        with torch.no_grad():
            for p, q in zip(self.critic.parameters(), self.critic_target.parameters()):
                q.lerp_(p, self.config.tau)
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
        with torch.no_grad():
            u = mean + std * torch.randn(mean.shape, generator=self.generator,
                                         device=self.device, dtype=self.dtype)
            taken = self.task.clip_action(u)
            # The joint action and, for the counterfactual baseline, the joint action with
            # agent i's part replaced by its mean, for every i.
            candidates = [taken]
            if self.config.actor_baseline == "counterfactual":
                for acts in self._act_index:
                    cf = taken.clone()
                    cf[:, acts] = self.task.clip_action(mean)[:, acts]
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
        for i, (actor, obs, acts) in enumerate(zip(self.actors, self._obs_index,
                                                   self._act_index)):
            logp = cast(GaussianActor, actor).log_prob(x.index_select(1, obs), dt, u[:, acts],
                                                       std[acts])
            loss = loss - (adv[i] * logp).mean()                        # eq. agent_i_loss
        self.actor_optim.zero_grad(set_to_none=True)
        loss.backward()
        self.actor_optim.step()
        return {"actor": loss.item(), "advantage_mean": A[0].mean().item(),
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
