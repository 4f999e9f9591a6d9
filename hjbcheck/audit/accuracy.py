"""The learned quantities against the ground truth: the value, gradient, policy and model sections.

Each is measured per state distribution, over the states whose ground truth is valid (the
error measures are hjbcheck.audit.metrics):

- value and gradient: the critic's V and grad V against V* and grad V*;
- policy: the policy's joint action at the task's mean dt against u*, and its return under the
  task's random dt against the optimal return (rollouts as in hjbcheck.audit.dt_sweep);
- model: the learned next state, Jacobian, rate, reward and reward gradient against the task's
  exact ones, at the policy's actions (u* without a policy) and dt drawn from the task's range.
"""

from __future__ import annotations

import numpy as np

from analytic.problem import Problem
from hjbcheck.audit import callables, dt_sweep, metrics
from hjbcheck.audit.callables import Audited, critic_on, require_finite
from hjbcheck.audit.records import Sampled, Skipped
from hjbcheck.audit.reference import Reference, valid_how
from hjbcheck.audit.sections import (
    PRIMARY,
    AuditSettings,
    GradientMetrics,
    GradientSection,
    ModelMetrics,
    ModelSection,
    PolicyMetrics,
    PolicySection,
    RolloutHow,
    ValueMetrics,
    ValueSection,
)

__all__ = ["model_section", "policy_section", "value_gradient_sections"]


def value_gradient_sections(ref: Reference, fns: Audited, cfg: AuditSettings
                            ) -> tuple[ValueSection, GradientSection]:
    """The critic's V and grad V against V* and grad V*, per distribution.

    Parameters
    ----------
    ref, fns, cfg : Reference, Audited, AuditSettings
        A section builder's arguments (hjbcheck.audit.core).
    """
    values, gradients = {}, {}
    for name, truth in ref.distributions.items():
        v = truth.valid
        V, G = critic_on(fns.critic, truth.states[v], f"{name} states")
        how = valid_how(name, truth, cfg.seed)
        values[name] = ValueMetrics(**metrics.value_errors(V, truth.value[v]), **how)
        gradients[name] = GradientMetrics(**metrics.gradient_errors(G, truth.grad[v]), **how,
                                          differentiation=fns.critic.differentiation)
    return (ValueSection(by_distribution=values, primary=PRIMARY),
            GradientSection(by_distribution=gradients, primary=PRIMARY))


def policy_section(task: Problem, ref: Reference, fns: Audited, cfg: AuditSettings
                   ) -> PolicySection | Skipped:
    """The policy's action against u* per distribution, and its return under random dt.

    Parameters
    ----------
    task, ref, fns, cfg : Problem, Reference, Audited, AuditSettings
        A section builder's arguments (hjbcheck.audit.core).
    """
    pol = fns.policy
    if pol is None:
        return Skipped("no policy given")
    by_dist = {}
    for name, truth in ref.distributions.items():
        v = truth.valid
        U = pol(truth.states[v], cfg.policy_dt)
        require_finite(U, "policy", f"{name} states", truth.states[v])
        by_dist[name] = PolicyMetrics(**metrics.policy_errors(U, truth.control[v]),
                                      **valid_how(name, truth, cfg.seed))
    rows, x0, opt = dt_sweep.rollout_starts(ref)
    ret = dt_sweep.policy_return(task, pol, x0, cfg.horizon, None, cfg.seed)
    return PolicySection(
        by_distribution=by_dist, primary=PRIMARY, dt=cfg.policy_dt, takes_dt=pol.takes_dt,
        return_=metrics.finite_or_none(np.mean(ret)),
        optimal_return=metrics.finite_or_none(np.mean(opt)),
        return_gap=dt_sweep.return_gap(ret, opt),
        return_how=RolloutHow(
            **Sampled.how(f"initial states of the {PRIMARY} distribution", rows.size, cfg.seed,
                          "simulated rollouts, dt ~ U(task.dt_range) per step, zero-order hold"),
            horizon=cfg.horizon, optimal="mean V*(x0) (continuous-time optimum)"),
    )


def model_section(task: Problem, ref: Reference, fns: Audited, cfg: AuditSettings
                  ) -> ModelSection | Skipped:
    """The learned models against the task's exact ones, per distribution.

    Parameters
    ----------
    task, ref, fns, cfg : Problem, Reference, Audited, AuditSettings
        A section builder's arguments (hjbcheck.audit.core).
    """
    pol, mod, true_next = fns.policy, fns.models, fns.true_next
    if mod is None:
        return Skipped("no models given")
    by_dist = {}
    rng = np.random.default_rng(cfg.seed + 1)
    eye = np.eye(task.state_dim)[None]
    checked = ("dynamics model", "dynamics model's Jacobian", "reward model",
               "reward model's gradient", "dynamics model rate")
    errors = ("dynamics", "next_state", "rate", "jacobian", "reward", "reward_grad")

    def per_chunk(X, U, dt):
        """The squared norms of rel_l2 (they add over chunks) and each checked output's
        non-finite rows (NaN or inf per row, 0 where finite) of a chunk of states."""
        xn, Jt = true_next.value_and_jacobian(X, U, dt)
        xn = xn.reshape(X.shape)
        xn_l, Jl = mod.next_state.value_and_jacobian(X, U, dt)
        xn_l = xn_l.reshape(X.shape)
        r = np.asarray(task.reward(X, U), dtype=float)
        r_l, r_x_l = mod.reward.value_and_jacobian(X, U)
        r_l, r_x_l = r_l.reshape(-1), r_x_l.reshape(X.shape)
        r_x = np.asarray(task.jacobians(X, U)["r_x"], dtype=float).reshape(X.shape)
        f = np.asarray(task.dynamics(X, U), dtype=float)
        f_l = mod.rate(X, U, np.zeros(X.shape[0])).reshape(X.shape)
        out = {f"bad.{label}": _non_finite_rows(values)
               for label, values in zip(checked, (xn_l, Jl, r_l, r_x_l, f_l))}
        pairs = ((xn_l - X, xn - X), (xn_l, xn), (f_l, f), (Jl - eye, Jt - eye), (r_l, r),
                 (r_x_l, r_x))
        for key, (pred, true) in zip(errors, pairs):
            out[f"sq.{key}"] = metrics.squared_norms(pred, true)[None]
        return out

    for name, truth in ref.distributions.items():
        X = truth.states[truth.valid]
        dt = rng.uniform(task.dt_range[0], task.dt_range[1], size=X.shape[0])
        U = truth.control[truth.valid] if pol is None else pol(X, dt)
        parts = callables.in_chunks(per_chunk, (X, U, dt))
        for label in checked:
            require_finite(parts[f"bad.{label}"], label, f"{name} states", X)
        rel = {k: metrics.finite_or_none(metrics.rel_l2_from(parts[f"sq.{k}"].sum(axis=0)))
               for k in errors}
        by_dist[name] = ModelMetrics(
            dynamics_rel_l2=rel["dynamics"],
            next_state_rel_l2=rel["next_state"],
            rate_rel_l2=rel["rate"],
            jacobian_rel_l2=rel["jacobian"],
            reward_rel_l2=rel["reward"],
            reward_grad_rel_l2=rel["reward_grad"],
            **Sampled.how(name, X.shape[0], cfg.seed,
                          "policy actions (u* without a policy), dt ~ U(task.dt_range)"),
            excluded=len(truth) - X.shape[0],
        )
    return ModelSection(by_distribution=by_dist, primary=PRIMARY,
                        differentiation=mod.differentiation)


def _non_finite_rows(values) -> np.ndarray:
    """Per row: NaN where a number of the row is NaN, inf where one is infinite, else 0 (what
    require_finite reads, for a check after the chunks)."""
    rows = np.asarray(values, dtype=float).reshape(np.shape(values)[0], -1)
    return np.where(np.isnan(rows).any(axis=1), np.nan,
                    np.where(np.isfinite(rows).all(axis=1), 0.0, np.inf))
