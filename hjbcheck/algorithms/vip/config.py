"""VIP's settings: `VIPConfig` (the [algo] table of vip and vip-novgi) and the planted defects
of published implementations, `DefectsConfig` ([algo.defects]).

Each field's docstring says what it does and the paper's value; where the default departs from
the paper, docs/algorithms/vip.md gives the measured reason, and ``hjbcheck train --preset
paper`` (hjbcheck.training.config.PRESETS) sets it back.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

from hjbcheck.algorithms.config import (
    TuningConfig,
    as_widths,
    check_at_least_one,
    check_choices,
    check_positive,
    check_widths,
)
from hjbcheck.support.errors import UserError

__all__ = ["DefectsConfig", "VIPConfig"]


@dataclass
class DefectsConfig:
    """Defects of published implementations of VIP, planted on purpose so that negative tests
    can show the audit catches them (docs/architecture.md, "Known pitfalls in published implementations"). The defaults are the correct
    method; a run with any other value is a deliberately broken run."""

    vgi_jacobian: Literal["one_step", "rate"] = "one_step"
    """Jacobian in the VGI target: "one_step", dx'/dx of the one-step map (correct); "rate",
    the Jacobian of (x' - x)/dt, without the identity (the published code's defect)."""

    vgi_reward_sign: float = 1.0
    """Sign of the reward gradient in the VGI target: +1 (correct); -1 the wrong-sign defect."""

    def __post_init__(self):
        check_choices(self, {"vgi_jacobian": ("one_step", "rate")}, "algo.defects")
        if self.vgi_reward_sign not in (1.0, -1.0):
            raise UserError("algo.defects.vgi_reward_sign must be 1 or -1, "
                            f"got {self.vgi_reward_sign}")


@dataclass
class VIPConfig(TuningConfig):
    """VIP's settings. Each docstring says what the setting does and the paper's value; where
    the default differs, docs/algorithms/vip.md gives the measured reason,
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

    model_huber: float | None = None
    """None: the dynamics and reward models fit the squared error (paper eqs. dyna and reward).
    A number delta > 0: the Huber loss of each standardised error, quadratic within delta
    standard deviations (hjbcheck.algorithms.networks.robust_square), so that rare transitions
    far out (MPE's stiff contacts) do not hold the rest of the fit at their error floor."""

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

    actor_gradient: Literal["score", "pathwise"] = "score"
    """How the actors' gradient of the expected advantage E[A(x, u)], u ~ pi, is estimated.
    "score" (paper eq. agent_i_loss): -A(x, u) log pi_i(u_i | o_i), one sampled action per
    state. "pathwise": u = mu(o, dt) + sigma eps and the gradient of A(x, u) through u (the
    models' rate and reward are differentiable in u): the same expected gradient wherever A
    is differentiable in u, without the score function's variance; actor_baseline and
    advantage_normalisation do not apply to it (a baseline that does not depend on u adds
    nothing to a pathwise gradient)."""

    actor_lookahead: int = 0
    """With actor_gradient "pathwise": the actors' objective looks this many steps ahead
    through the learned models, J = sum_{j<k} e^{-rho t_j} c(dt) r(x_j, u_j) + e^{-rho t_k}
    V(x_k), x_{j+1} the model's step at the sample's dt, u_0 = mu + sigma eps and u_j = mu(x_j)
    after, c(dt) = (1 - e^{-rho dt}) / rho; its gradient through the actions, the model steps
    and V. 0 (paper): the instantaneous advantage, whose dependence on u is grad V' f(x, u)
    alone. Where the actions are forces (MPE, MuJoCo) that term reads only grad_v V, a few
    per cent of grad V on mpe-spread (docs/algorithms/vip.md, "The plateau on mpe-spread"); a
    lookahead of k steps lets u reach the positions through the model. The models predict no
    terminal state, so a lookahead runs on through one (tasks with terminations)."""

    advantage_normalisation: Literal["rms", "none"] = "rms"
    """"rms" (ours): each agent's advantage divided by its batch RMS; "none": as it is (eq.
    agent_i_loss)."""

    lr_final_fraction: float = 0.1
    """All learning rates (critic, actors, dynamics and reward models) decay towards this
    fraction of their lr_* after exploration_steps, exponentially with time constant
    lr_decay_steps (environment steps; the schedule every method shares,
    hjbcheck.algorithms.config.TuningConfig). Paper: 1, constant rates (hyper-parameter
    table)."""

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
        "actor_gradient": "score", "actor_lookahead": 0,
        "model_huber": None,
    }
    # Keys that moved: run files written before the move are read at the new place
    # (hjbcheck.support.config.from_dict); a config or --set that uses the old key is refused.
    MOVED_KEYS: ClassVar[dict] = {
        "vgi_jacobian": "defects.vgi_jacobian", "vgi_reward_sign": "defects.vgi_reward_sign",
    }

    def __post_init__(self):
        as_widths(self, ("critic_hidden", "model_hidden", "actor_hidden"))
        check_choices(self, {
            "variant": ("vip", "vip-novgi"), "loss_scale": ("relative", "paper"),
            "activation": ("tanh", "relu"), "model_activation": ("relu", "tanh", "silu"),
            "actor_activation": ("relu", "tanh"), "observation": ("full", "local"),
            "vgi_action": ("data", "policy"), "residual_action": ("data", "policy"),
            "vgi_quadrature": ("left", "trapezoid"), "anchor_reward": ("exact", "left"),
            "actor_baseline": ("counterfactual", "none"),
            "actor_gradient": ("score", "pathwise"),
            "advantage_normalisation": ("rms", "none"),
        })
        if not isinstance(self.defects, DefectsConfig):
            raise UserError("algo.defects must be a table of DefectsConfig keys "
                            "(algo.defects.vgi_jacobian, algo.defects.vgi_reward_sign)")
        super().__post_init__()
        check_positive(self, ("lr_critic", "lr_actor", "lr_dynamics", "lr_reward"))
        for name in ("lambda_anchor", "lambda_g"):
            if not getattr(self, name) >= 0:
                raise UserError(f"algo.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.tau <= 1:
            raise UserError(f"algo.tau must be in (0, 1], got {self.tau}")
        check_at_least_one(self, ("batch_size", "replay_size"))
        if not self.state_jitter >= 0:
            raise UserError(f"algo.state_jitter must be >= 0, got {self.state_jitter}")
        if self.state_jitter > 0 and "data" in (self.residual_action, self.vgi_action):
            raise UserError("algo.state_jitter > 0 needs residual_action = vgi_action = policy "
                            "(a data action belongs to its replay state only); set "
                            "algo.state_jitter = 0 for the data actions")
        if self.model_huber is not None and not (
                isinstance(self.model_huber, (int, float)) and not isinstance(self.model_huber, bool)
                and self.model_huber > 0):
            raise UserError(f"algo.model_huber must be a positive number or absent, got "
                            f"{self.model_huber!r}")
        if not (isinstance(self.actor_lookahead, int) and not isinstance(self.actor_lookahead, bool)
                and self.actor_lookahead >= 0):
            raise UserError(f"algo.actor_lookahead must be an integer >= 0, got "
                            f"{self.actor_lookahead!r}")
        if self.actor_lookahead > 0 and self.actor_gradient != "pathwise":
            raise UserError('algo.actor_lookahead > 0 needs actor_gradient = "pathwise" (the '
                            'score-function actor uses the instantaneous advantage)')
        if self.variant == "vip" and self.lambda_g == 0:
            raise UserError("algo.lambda_g = 0 turns VGI off: use the variant vip-novgi instead")
        check_widths(self, ("critic_hidden", "model_hidden", "actor_hidden"))

    @property
    def use_vgi(self) -> bool:
        return self.variant == "vip"
