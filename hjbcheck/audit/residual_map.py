"""The HJB residual of a critic (paper eq. "HJB residual"), over states and on a 2-D slice.

    R(x) = -rho V(x) + grad V(x)' f(x, u) + r(x, u)

with the task's true f and r ("true model"), or with the learned rate f_psi(x, u, 0) and reward
r_phi(x, u) ("learned model"). The action u is the policy's (the residual the critic was trained
to make zero along its own policy) or, without a policy, the optimal control u*(x) (the HJB
equation itself). The relative residual divides mean |R| by mean |r(x, u)|, the scale of the
terms that cancel in it.

The audit's hjb_residual section (`residual_section`) is this residual over the state
distributions and on the slice, with the slice maps of the residual and of the value and
gradient errors behind its figures; `self_check` is the residual of the ground truth itself
(V*, grad V*, u*), which must be ~0 for the reference to be trusted.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from analytic.problem import LinearQuadraticProblem, Problem
from hjbcheck.audit.callables import Audited, critic_on
from hjbcheck.audit.metrics import finite_or_none
from hjbcheck.audit.records import Skipped
from hjbcheck.audit.reference import Reference
from hjbcheck.audit.sections import (
    PRIMARY,
    AuditSettings,
    LearnedResidualSection,
    ResidualSection,
    ResidualStats,
    SelfCheck,
    SliceSummary,
)
from hjbcheck.groundtruth import GroundTruth

__all__ = ["SliceMaps", "hjb_residual", "residual_section", "residual_stats", "residual_summary",
           "self_check", "slice_grid"]


@dataclass
class SliceMaps:
    """The slice maps behind the figures (not part of audit.json): (R, R) grids over `axes`."""

    axes: Any  # (2, R)
    dims: tuple[int, ...]
    residual_true: Any
    residual_learned: Any | None
    gradient_error: Any
    value_error: Any
    region: Any  # (K, 2): the primary distribution's valid states in the slice coordinates


def hjb_residual(rho: float, value: np.ndarray, grad: np.ndarray, rate: np.ndarray,
                 reward: np.ndarray) -> np.ndarray:
    """-rho V + grad V' f + r, batched: (M,), (M, n), (M, n), (M,) -> (M,)."""
    return -rho * value + np.einsum("mi,mi->m", grad, rate) + reward


def residual_summary(residual: np.ndarray, reward: np.ndarray) -> dict:
    """mean_abs, max_abs, rel_mean_abs (mean |R| / mean |r|), p95_abs of a residual batch."""
    a = np.abs(residual)
    scale = float(np.mean(np.abs(reward))) if reward.size else 0.0
    return {
        "mean_abs": finite_or_none(a.mean()) if a.size else None,
        "max_abs": finite_or_none(a.max()) if a.size else None,
        "p95_abs": finite_or_none(np.percentile(a, 95)) if a.size else None,
        "rel_mean_abs": finite_or_none(a.mean() / scale) if a.size and scale > 0 else None,
        "count": int(a.size),
    }


def slice_grid(values: np.ndarray, resolution: int) -> np.ndarray:
    """A slice batch (R*R,) back onto its grid (R, R), axis 0 the first slice coordinate."""
    return np.asarray(values, dtype=float).reshape(resolution, resolution)


def residual_stats(residual: np.ndarray, reward: np.ndarray, **how) -> ResidualStats:
    """residual_summary as the record of a section, with how it was measured (`how`: the
    distribution, seed and method fields)."""
    return ResidualStats(**residual_summary(residual, reward), **how)


def self_check(task: Problem, ref: Reference) -> SelfCheck:
    """Does the ground truth solve the task's own HJB equation? Plus the solvers' own figures."""
    by_dist = {}
    for name, truth in {**ref.distributions, "slice": ref.slice_truth}.items():
        v = truth.valid
        X, U = truth.states[v], truth.control[v]
        r = np.asarray(task.reward(X, U), dtype=float)
        f = np.asarray(task.dynamics(X, U), dtype=float)
        res = hjb_residual(task.rho, truth.value[v], truth.grad[v], f, r)
        by_dist[name] = residual_stats(res, r)
    # The check reads the worst distribution: every ground truth the audit uses must hold.
    worst = max(by_dist, key=lambda k: _nan_low(by_dist[k].rel_mean_abs))
    care: float | None | Skipped = Skipped("not a linear-quadratic task")
    if isinstance(task, LinearQuadraticProblem):
        from analytic import lqr

        care = finite_or_none(lqr.solve_problem(task).care_residual)
    methods = np.concatenate([t.method for t in ref.distributions.values()])
    valid = np.concatenate([t.valid for t in ref.distributions.values()])
    is_to = methods == "trajopt"
    return SelfCheck(
        by_distribution=by_dist,
        hjb_residual=dataclasses.replace(by_dist[worst], distribution=worst),
        care_residual=care,
        trajopt_states=int(is_to.sum()),
        trajopt_ok_fraction=(finite_or_none(valid[is_to].mean())
                             if is_to.any() else None),
    )


def _nan_low(x):
    """Sort key: None (not finite) above every number."""
    return np.inf if x is None else x



def residual_section(task: Problem, ref: Reference, fns: Audited, cfg: AuditSettings
                     ) -> tuple[ResidualSection, SliceMaps]:
    """The critic's HJB residual along its policy (u* without one), true and learned model, over
    the distributions and on the slice; and the slice maps.

    Parameters
    ----------
    task, ref, fns, cfg : Problem, Reference, Audited, AuditSettings
        A section builder's arguments (hjbcheck.audit.core).
    """
    pol, mod = fns.policy, fns.models
    action = (f"policy(x, dt={cfg.policy_dt:g})" if pol is not None
              else "u*(x) (ground truth)")
    true_stats, learned_stats = {}, {}

    def residuals(truth: GroundTruth, name: str):
        v = truth.valid
        X = truth.states[v]
        U = truth.control[v] if pol is None else pol(X, cfg.policy_dt)
        V, G = critic_on(fns.critic, X, f"{name} states")
        r = np.asarray(task.reward(X, U), dtype=float)
        res = hjb_residual(task.rho, V, G, np.asarray(task.dynamics(X, U), dtype=float), r)
        res_l = r_l = None
        if mod is not None:
            zero = np.zeros(X.shape[0])
            r_l = mod.reward(X, U).reshape(-1)
            res_l = hjb_residual(task.rho, V, G, mod.rate(X, U, zero).reshape(X.shape), r_l)
        return v, G, res, r, res_l, r_l

    for name, truth in ref.distributions.items():
        _, _, res, r, res_l, r_l = residuals(truth, name)
        true_stats[name] = residual_stats(res, r, distribution=name, seed=cfg.seed,
                                          method="true f and r")
        if mod is not None:
            learned_stats[name] = residual_stats(
                res_l, r_l, distribution=name, seed=cfg.seed,
                method="learned rate f(x, u, dt=0) and reward")
    learned: LearnedResidualSection | Skipped = (
        LearnedResidualSection(by_distribution=learned_stats, primary=PRIMARY)
        if mod is not None else Skipped("no models given"))

    # The slice maps: residual (true / learned model), the value and gradient errors.
    st = ref.slice_truth
    res_n = int(cfg.slice_resolution)
    v, G, res, r, res_l, _ = residuals(st, "slice")
    V = fns.critic(st.states[v]).reshape(-1)

    def on_grid(values):
        full = np.full(len(st), np.nan)
        full[v] = values
        return slice_grid(full, res_n)

    def rms(a):
        scale = float(np.sqrt(np.mean(np.sum(a.reshape(a.shape[0], -1) ** 2, axis=1))))
        return scale if scale > 0 else 1.0

    err = np.linalg.norm(G - st.grad[v], axis=1) / rms(st.grad[v])
    v_err = np.abs(V - st.value[v]) / rms(st.value[v])
    primary = ref.distributions[PRIMARY]
    maps = SliceMaps(axes=ref.slice_axes, dims=cfg.slice_dims, residual_true=on_grid(res),
                     residual_learned=None if res_l is None else on_grid(res_l),
                     gradient_error=on_grid(err), value_error=on_grid(v_err),
                     region=primary.states[primary.valid][:, list(cfg.slice_dims)])

    def largest(a):
        return finite_or_none(a[np.isfinite(a)].max()) if np.isfinite(a).any() else None

    summary = SliceSummary(
        dims=list(cfg.slice_dims),
        resolution=res_n,
        valid_fraction=finite_or_none(v.mean()),
        max_abs_true=finite_or_none(np.max(np.abs(res))),
        max_abs_learned=(finite_or_none(np.max(np.abs(res_l)))
                         if res_l is not None else None),
        gradient_error_max=largest(err),
        gradient_error_scale="|grad V - grad V*| / rms |grad V*| over the slice",
        other_coordinates=0.0,
        value_error_max=largest(v_err),
        value_error_scale="|V - V*| / rms |V*| over the slice",
    )
    return ResidualSection(by_distribution=true_stats, primary=PRIMARY, action=action,
                           learned_model=learned, slice=summary), maps
