"""The pathwise (forward-sensitivity) gradient of a policy's return: a gradient reference that
does not difference returns.

Along a trajectory of the policy u_k = clip(pi(x_k, dt_k)) recorded by the rollout engine
(hjbcheck.tasks.rollout, record=True), with x_{k+1} = F_k(x_k, u_k) and R_k(x_k, u_k) the
step's discounted reward at the step's own dt and random draws, the return's gradient is

    grad V(x0) = sum_k e^{-rho t_k} (dR_k/dx_k + dR_k/du_k dpi/dx_k) Phi_k,
    Phi_{k+1} = (dF_k/dx + dF_k/du dpi/dx_k) Phi_k,    Phi_0 = I,

with the step Jacobians from the task (EnvironmentTask.step_jacobian: central differences of
the replayed step, common random numbers; the MuJoCo tasks frame by frame in the tangent
space) and the policy's Jacobian from the policy itself (`policy_jacobian_of`: torch autograd,
zero rows where the clip to the action box binds). The dt of each step is drawn by the law
independently of the state, so only R_k's dependence on (x, u) at that dt enters. The
reference process is the one the critic learned: the task's own dt law (`TASK_LAW`) by
default, the gradient averaged over `repeats` rollouts per state (side by side in one
recorded rollout), or "auto": as many as bring the stated uncertainty to a target, spent at
the states that hold it (hjbcheck.audit.environment.repeats).

Per state and coordinate, three errors are stated (`PathwiseGradient`):

- the Jacobians': the whole sum computed twice, with the step Jacobians' estimate and with
  their coarser one (StepDerivatives.coarse: the step doubled, or one-sided differences), and
  the difference taken: the Jacobians' errors propagated through the products to leading order;
- truncation: e^{-rho T} c / rho with c the largest |(dR_k/dx + dR_k/du dpi/dx) Phi_k| / dt_k
  met in the second half of the horizon, t_k >= T / 2 (the contribution's rate per unit time,
  undiscounted; empirical, as the value's bound: it holds where that rate does not grow after
  the horizon T beyond what it reached over [T / 2, T]; the first half is left out because a
  start far from equilibrium has rates there that say nothing about the tail);
- sampling: the standard error of the mean over the repeats (0 with one repeat: a meaningful
  0 only for a deterministic process, a fixed dt and no random transitions).

A copy that reaches a terminal state within the horizon has an exit time that moves with its
start: the return's gradient then has a boundary term the chain leaves out, so such states are
marked (`terminated`) and left out of every comparison, with their count reported.

The cost is one recorded rollout per state and repeat, and per step the task's step Jacobian
(4 (n + m) + 1 replayed steps of the batch by default; 1 + 2 (2 nv + nu) frames per frame on
MuJoCo): for the ant's 29 coordinates a fraction of the finite differences' 6 n rollouts.
`compare_pathwise` turns the estimate and the critic's grad V into the gradient section's
numbers; `agreement` sets it beside the finite differences
(hjbcheck.audit.environment.monte_carlo.finite_difference_gradient).
"""

from __future__ import annotations

import functools
import inspect
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from hjbcheck.audit.environment.repeats import (
    GRADIENT_MAX_REPEATS,
    GRADIENT_REPEATS,
    GRADIENT_TARGET,
    RepeatPlan,
    auto_repeats,
)
from hjbcheck.audit.environment.return_differences import GradientReference, repeat_counts
from hjbcheck.audit.environment.sections import (
    GradientAgreement,
    GroupGradient,
    PathwiseComparison,
)
from hjbcheck.audit.records import Skipped
from hjbcheck.support.errors import UserError
from hjbcheck.tasks.protocol import EnvironmentTask
from hjbcheck.tasks.rollout import TASK_LAW, DtLaw, Policy, rollout

__all__ = ["AGREEMENT_CRITERION", "PATHWISE_STATES", "PATHWISE_TAIL", "PathwiseGradient",
           "PolicyJacobian", "agreement", "compare_pathwise", "pathwise_gradient",
           "pathwise_section", "policy_jacobian_of"]

# The audit's defaults: the first 8 of its states (a MuJoCo state costs 1 + 2 (2 nv + nu)
# frames per frame of its rollout) and a horizon with e^{-rho T} = 1e-3, the value's (the
# tail is bounded and reported: at 1e-2 it was 9% of ||grad V|| on mpe-spread under the PD law,
# too much for a 10% target; the finite differences need 1e-6 because theirs is divided by
# 2 h). The repeats are the audit's --gradient-repeats (hjbcheck.audit.environment.repeats).
PATHWISE_STATES = 8
PATHWISE_TAIL = 1e-3

# (x (M, n), dt (M,)) -> d clip(pi(x, dt)) / dx (M, m, n), numpy in and out.
PolicyJacobian = Callable[[np.ndarray, np.ndarray], np.ndarray]


def policy_jacobian_of(algo, u_max: np.ndarray | None) -> PolicyJacobian:
    """The Jacobian of a trained algorithm's clipped deterministic policy by torch autograd.

    Parameters
    ----------
    algo : hjbcheck.algorithms.protocol.Algorithm
        A trained algorithm (``run.algo``): its ``policy(x, dt)`` on torch tensors, on
        ``algo.device``; a row of its output depends on that row of x only. The method's
        ``torch.no_grad`` decorator is unwrapped (inspect.unwrap) so that autograd sees it.
    u_max : ndarray (m,) or None
        The action box; a row of the Jacobian is zero where |pi_j| >= u_max_j (the clip
        binds).

    Returns
    -------
    callable
        (x (M, n), dt (M,)) -> (M, m, n), float64 numpy.
    """
    import torch

    dtype = torch.get_default_dtype()
    method = getattr(type(algo), "policy", None)
    policy = (functools.partial(inspect.unwrap(method), algo) if method is not None
              else algo.policy)

    def jacobian(x: np.ndarray, dt: np.ndarray) -> np.ndarray:
        xt = torch.as_tensor(x, dtype=dtype, device=algo.device).requires_grad_(True)
        dtt = torch.as_tensor(dt, dtype=dtype, device=algo.device)
        with torch.enable_grad():
            u = policy(xt, dtt)
            if not u.requires_grad:
                raise UserError(f"{type(algo).__name__}.policy detaches its output: no "
                                "Jacobian for the pathwise gradient")
            rows = [torch.autograd.grad(u[:, j].sum(), xt, retain_graph=True)[0]
                    for j in range(u.shape[1])]  # one backward pass per action coordinate
        jac = torch.stack(rows, dim=1).detach().cpu().double().numpy()
        if u_max is not None:
            free = np.abs(u.detach().cpu().double().numpy()) < np.asarray(u_max)
            jac = jac * free[:, :, None]
        return jac

    return jacobian


@dataclass
class PathwiseGradient:
    """The pathwise gradient of the policy's return (all (M, n) but the scalars and masks).

    Attributes
    ----------
    states : ndarray (M, n)
    grad : ndarray (M, n)
        The mean over the repeats.
    jacobian_error : ndarray (M, n)
        |g(coarse Jacobians) - g|: the Jacobians' errors propagated.
    truncation_error : ndarray (M, n)
        e^{-rho T} c / rho (module docstring).
    standard_error : ndarray (M, n)
        Over the repeats (0 with one).
    terminated : ndarray (M,) bool
        A rollout from the state reached a terminal state before the horizon: its gradient
        misses the exit time's term and is not compared.
    law : str
        The dt law (DtLaw.describe).
    horizon : float
    repeats : ndarray (M,) int
        Rollouts per state (all alike for a fixed count; "auto" spends them where needed).
    scheme : str
        How the step Jacobians were estimated.
    """

    states: np.ndarray
    grad: np.ndarray
    jacobian_error: np.ndarray
    truncation_error: np.ndarray
    standard_error: np.ndarray
    terminated: np.ndarray
    law: str
    horizon: float
    repeats: np.ndarray
    scheme: str

    @property
    def bound(self) -> np.ndarray:
        """The part of the uncertainty repeats do not reduce: Jacobians' error + truncation."""
        return self.jacobian_error + self.truncation_error

    @property
    def uncertainty(self) -> np.ndarray:
        """Per state and coordinate: Jacobians' error + truncation + 2 standard errors."""
        return self.bound + 2.0 * self.standard_error


def _one_rollout(env, policy, policy_jacobian, states, T, law, seed, step, tick=None):
    """(g, g from the coarse Jacobians, c, terminated, scheme) of one recorded rollout; `tick`
    is called with each decision step's live rows (progress)."""
    run = rollout(env, policy, states, seed=seed, horizon=T, law=law, record=True)
    tr = run.trajectory
    assert tr is not None
    M, n = states.shape
    phi = {"value": np.broadcast_to(np.eye(n), (M, n, n)).copy()}
    phi["coarse"] = phi["value"].copy()
    grad = {name: np.zeros((M, n)) for name in phi}
    rate = np.zeros((M, n))
    scheme = "no step"
    for k in range(run.steps):
        live = tr.live[k]
        if not live.any():
            break
        d = env.step_jacobian(tr.states[k], tr.actions[k], tr.dt[k], tr.random_states[k],
                              step=step, rows=live)
        if tick is not None:
            tick(int(live.sum()))
        scheme = d.scheme
        K = np.asarray(policy_jacobian(tr.states[k], tr.dt[k]), dtype=float) * live[:, None,
                                                                                 None]
        discount = np.where(live, np.exp(-env.rho * tr.times[k]), 0.0)[:, None]
        for name, jac in (("value", d.value), ("coarse", d.coarse)):
            G = jac.dR_dx + np.einsum("mj,mji->mi", jac.dR_du, K)
            term = np.einsum("mi,mij->mj", G, phi[name])
            grad[name] += discount * term
            if name == "value":  # the tail's rate: second half of the horizon only
                late = live & (tr.times[k] >= T / 2)
                rate = np.maximum(rate, np.where(late[:, None], np.abs(term), 0.0)
                                  / np.maximum(tr.dt[k], 1e-300)[:, None])
            phi[name] = np.einsum("mij,mjk->mik", jac.dF_dx + jac.dF_du @ K, phi[name])
    return grad["value"], grad["coarse"], rate, run.terminated, scheme


def _summary(samples: list[list], rho: float, T: float):
    """The estimate from every state's samples (grad, coarse, rate, terminated) so far."""
    fine = [np.concatenate([p[0] for p in parts]) for parts in samples]
    grad = np.stack([f.mean(axis=0) for f in fine])
    coarse = np.stack([np.concatenate([p[1] for p in parts]).mean(axis=0)
                       for parts in samples])
    rate = np.stack([np.concatenate([p[2] for p in parts]).max(axis=0) for parts in samples])
    se = np.stack([f.std(axis=0, ddof=1) / math.sqrt(len(f)) if len(f) > 1
                   else np.zeros(f.shape[1]) for f in fine])
    terminated = np.array([bool(np.concatenate([p[3] for p in parts]).any())
                           for parts in samples])
    return grad, np.abs(coarse - grad), math.exp(-rho * T) * rate / rho, se, terminated


def pathwise_gradient(env: EnvironmentTask, policy: Policy, policy_jacobian: PolicyJacobian,
                      states: np.ndarray, *, law: DtLaw = TASK_LAW,
                      horizon: float | None = None, tail_tolerance: float = 1e-3,
                      repeats: int | None = 1, seed: int = 0, step: float | None = None,
                      target: float = GRADIENT_TARGET, max_repeats: int = GRADIENT_MAX_REPEATS,
                      tick: Callable[[int], None] | None = None) -> PathwiseGradient:
    """grad_x of the return of `policy` from `states` by forward sensitivities along recorded
    rollouts (see the module docstring).

    Parameters
    ----------
    env : EnvironmentTask
        Stepped in place; its state and seed are overwritten.
    policy : callable (x (M, n), dt (M,)) -> u (M, m)
        Deterministic given its inputs (`hjbcheck.algorithms.protocol.policy_of(algo)`).
    policy_jacobian : callable (x (M, n), dt (M,)) -> (M, m, n)
        The Jacobian of clip(pi) (`policy_jacobian_of(algo, u_max)`).
    states : ndarray (M, n)
        The states where the gradient is taken.
    law : DtLaw
        The decision intervals: the task's law (default: what the critic learned) or fixed.
    horizon : float, optional
        Rollout length in time; default ln(1 / tail_tolerance) / rho.
    tail_tolerance : float
        The default horizon's e^{-rho T}; in (0, 1).
    repeats : int or None
        Rollouts per state, side by side in one recorded rollout (rows r M + m start from
        states[m]; independent draws) with seed `seed`; None ("auto",
        hjbcheck.audit.environment.repeats.auto_repeats): GRADIENT_AUTO_START of them, then
        doubled at the states that need it, in further rollouts with seeds seed + 1, ...,
        until the stated uncertainty ||u|| / ||g|| over the states without a terminal state
        is at most `target` or `max_repeats` are spent at a state.
    seed : int
        The first rollout's seed.
    step : float, optional
        The step Jacobians' relative difference step; default the task's own
        (EnvironmentTask.step_jacobian).
    target : float
        With repeats None: the stated relative uncertainty to reach.
    max_repeats : int
        With repeats None: the most rollouts per state.
    tick : callable, optional
        Called with the rows of every decision step of every rollout as its step Jacobians
        are taken (progress, in rollout row-steps).

    Returns
    -------
    PathwiseGradient
    """
    plan = RepeatPlan(repeats, target, max_repeats=max_repeats)
    if step is not None and not (math.isfinite(step) and step > 0):
        raise UserError(f"the step Jacobians' difference step must be positive, got {step}")
    if not env.rho > 0:
        raise UserError(f"the pathwise gradient bounds its tail with the discount: it needs "
                        f"rho > 0, the task has {env.rho}")
    if horizon is None:
        if not 0 < tail_tolerance < 1:
            raise UserError(f"tail_tolerance must be in (0, 1), got {tail_tolerance}")
        horizon = math.log(1.0 / tail_tolerance) / env.rho
    elif not (math.isfinite(horizon) and horizon > 0):
        raise UserError(f"the pathwise gradient's horizon must be positive, got {horizon}")
    states = np.atleast_2d(np.asarray(states, dtype=float))
    schemes: list[str] = []

    def draw(rows: np.ndarray, batch: int, call: int) -> list:
        k, n = len(rows), states.shape[1]
        g, c, rate, term, scheme = _one_rollout(env, policy, policy_jacobian,
                                                np.tile(states[rows], (batch, 1)), horizon,
                                                law, seed + call, step, tick)
        schemes.append(scheme)
        g, c, rate = (a.reshape(batch, k, n) for a in (g, c, rate))
        term = np.asarray(term).reshape(batch, k)
        return [(g[:, i], c[:, i], rate[:, i], term[:, i]) for i in range(k)]

    def summarise(samples):
        grad, jac, tail, se, terminated = _summary(samples, env.rho, horizon)
        keep = ~terminated[:, None]
        return grad * keep, (jac + tail + 2.0 * se) * keep, se * keep

    samples, counts = auto_repeats(draw, len(states), summarise, plan)
    grad, jac, tail, se, terminated = _summary(samples, env.rho, horizon)
    return PathwiseGradient(
        states=states, grad=grad, jacobian_error=jac, truncation_error=tail,
        standard_error=se, terminated=terminated, law=law.describe(),
        horizon=float(horizon), repeats=counts, scheme=schemes[0])


def _cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=1) / np.maximum(np.linalg.norm(a, axis=1)
                                              * np.linalg.norm(b, axis=1), 1e-300)


def compare_pathwise(estimate: PathwiseGradient, critic_grad: np.ndarray,
                     groups: Mapping[str, Sequence[int]] | None = None) -> dict:
    """grad V against the pathwise gradient at the states without a terminal state, over all
    coordinates and per group.

    Parameters
    ----------
    estimate : PathwiseGradient
        The reference (`pathwise_gradient`).
    critic_grad : ndarray (M, n)
        The critic's grad V at the estimate's states.
    groups : mapping of str to sequence of int, optional
        Coordinate groups compared apart besides "all" (monte_carlo.coordinate_groups).

    Returns
    -------
    dict
        method, law, horizon, repeats and repeats_mean (return_differences.repeat_counts),
        states, terminated (states left out), and per group
        the relative L2 error, the uncertainty ||u|| / ||g|| and the mean cosine (None where
        every state terminated).
    """
    g = np.asarray(critic_grad, dtype=float)
    if g.shape != estimate.grad.shape:
        raise UserError(f"critic gradients of shape {g.shape} for {estimate.grad.shape}")
    keep = ~estimate.terminated
    out: dict = {"method": "pathwise", "law": estimate.law, "horizon": estimate.horizon,
                 **repeat_counts(estimate.repeats), "states": int(keep.sum()),
                 "terminated": int(estimate.terminated.sum())}
    parts = {"all": list(range(g.shape[1])), **{k: list(v) for k, v in (groups or {}).items()}}
    for name, idx in parts.items():
        ref, got = estimate.grad[keep][:, idx], g[keep][:, idx]
        norm = float(np.linalg.norm(ref))
        if not keep.any() or norm == 0:
            out[name] = {"rel_l2": None, "uncertainty": None, "cosine_mean": None}
            continue
        out[name] = {"rel_l2": float(np.linalg.norm(got - ref) / norm),
                     "uncertainty": float(np.linalg.norm(estimate.uncertainty[keep][:, idx])
                                          / norm),
                     "cosine_mean": float(np.mean(_cosines(ref, got)))}
    return out


# How `agreement` reads "within their combined uncertainties", in audit.json and the report.
AGREEMENT_CRITERION = ("||g_pw - g_fd|| <= ||b_pw|| + ||b_fd|| + 2 sqrt(||s_pw||^2 + "
                       "||s_fd||^2) per state (L2 over its coordinates; b the error bounds, "
                       "s the standard errors)")


def agreement(pathwise: PathwiseGradient | GradientReference, finite: GradientReference
              ) -> dict:
    """Two gradient references at the same states (those where `pathwise` reached no terminal
    state): how often they agree within their combined stated uncertainty.

    State m agrees where

        ||g_pw,m - g_fd,m|| <= ||b_pw,m|| + ||b_fd,m|| + 2 sqrt(||s_pw,m||^2 + ||s_fd,m||^2),

    norms over the state's coordinates, b each estimator's error bounds (`bound`: the
    Jacobians' or the step's error and the truncation, which add) and s its standard errors
    (independent rollouts, so their variances add): the difference's bounded part plus two
    standard errors of its random part. It is never wider than ||u_pw|| + ||u_fd|| (u = b + 2
    s), and a state where the two differ by more than it is evidence that one of the stated
    uncertainties is too small.

    Parameters
    ----------
    pathwise : PathwiseGradient or GradientReference
        Its grad, bound and standard_error (M, n), and `terminated` (M,) where it has one.
    finite : GradientReference
        Its grad, bound and standard_error (M, n) at the same states, in the same order (the
        finite differences of return_differences).

    Returns
    -------
    dict
        states, within (the count that agree), fraction_within, criterion
        (AGREEMENT_CRITERION), rel_l2_difference ||g_pw - g_fd|| / ||g_fd|| over the states,
        the combined allowance's L2 relative to ||g_fd|| (uncertainty), and the mean cosine
        between the two.
    """
    if pathwise.grad.shape != finite.grad.shape:
        raise UserError(f"pathwise gradients of shape {pathwise.grad.shape} for finite "
                        f"differences of shape {finite.grad.shape}")
    keep = ~np.asarray(getattr(pathwise, "terminated", np.zeros(len(pathwise.grad), bool)))
    a, b = pathwise.grad[keep], finite.grad[keep]
    if not keep.any():
        return {"states": 0, "within": 0, "fraction_within": None,
                "criterion": AGREEMENT_CRITERION, "rel_l2_difference": None,
                "uncertainty": None, "cosine_mean": None}
    gap = np.linalg.norm(a - b, axis=1)
    allowance = (np.linalg.norm(pathwise.bound[keep], axis=1)
                 + np.linalg.norm(finite.bound[keep], axis=1)
                 + 2.0 * np.sqrt(np.sum(pathwise.standard_error[keep] ** 2
                                        + finite.standard_error[keep] ** 2, axis=1)))
    norm = float(np.linalg.norm(b))
    within = int(np.sum(gap <= allowance))
    return {"states": int(keep.sum()), "within": within,
            "fraction_within": within / int(keep.sum()), "criterion": AGREEMENT_CRITERION,
            "rel_l2_difference": float(np.linalg.norm(a - b) / norm) if norm > 0 else None,
            "uncertainty": float(np.linalg.norm(allowance) / norm) if norm > 0 else None,
            "cosine_mean": float(np.mean(_cosines(a, b)))}


def pathwise_section(env: EnvironmentTask, policy: Policy, policy_jacobian: PolicyJacobian,
                     critic_grad: np.ndarray, states: np.ndarray,
                     groups: Mapping[str, Sequence[int]] | None, *, count: int = PATHWISE_STATES,
                     repeats: int | None = GRADIENT_REPEATS,
                     tail_tolerance: float = PATHWISE_TAIL, seed: int = 0,
                     finite: GradientReference | None = None,
                     max_repeats: int = GRADIENT_MAX_REPEATS,
                     tick: Callable[[int], None] | None = None) -> PathwiseComparison:
    """The audit's pathwise-gradient section: grad V against the pathwise gradient under the
    task's dt law at the first `count` states, and, where the finite differences were taken
    (under the same law: both estimate the gradient of the task-law value), the two side by
    side within their combined uncertainties (`agreement`).

    Parameters
    ----------
    env : EnvironmentTask
        Stepped in place; its state and seed are overwritten.
    policy : callable (x, dt) -> u
    policy_jacobian : callable (x, dt) -> (M, m, n)
    critic_grad : ndarray (M, n)
        The critic's grad V at `states`.
    states : ndarray (M, n)
    groups : mapping or None
        Coordinate groups (monte_carlo.coordinate_groups).
    count : int
        The states the pathwise gradient is taken at (the first `count`), >= 1.
    repeats : int or None
        Rollouts per state under the task's law, >= 2 (a standard error needs two); None
        ("auto"): until the stated uncertainty is at most GRADIENT_TARGET (`pathwise_gradient`).
    tail_tolerance : float
        The horizon's e^{-rho T}; the truncation is bounded and reported.
    seed : int
    finite : GradientReference, optional
        The finite differences at `states` under the task's law, for the agreement.
    max_repeats : int
        With repeats None: the most rollouts per state.
    tick : callable, optional
        Progress (`pathwise_gradient`).
    """
    if count < 1 or (repeats is not None and repeats < 2):
        raise UserError(f"the pathwise gradient needs at least one state and two repeats, got "
                        f"{count} and {repeats}")
    use = np.atleast_2d(states)[:count]
    estimate = pathwise_gradient(env, policy, policy_jacobian, use, repeats=repeats, seed=seed,
                                 tail_tolerance=tail_tolerance, max_repeats=max_repeats,
                                 tick=tick)
    numbers = compare_pathwise(estimate, np.asarray(critic_grad)[:count], groups)
    match: GradientAgreement | Skipped = Skipped("no finite differences at these states")
    if finite is not None:
        sub = SimpleNamespace(grad=np.asarray(finite.grad)[:count],
                              bound=np.asarray(finite.bound)[:count],
                              standard_error=np.asarray(finite.standard_error)[:count])
        match = GradientAgreement(law=estimate.law, **agreement(estimate, sub))
    head = {k: numbers.pop(k) for k in ("method", "law", "horizon", "repeats", "repeats_mean",
                                        "states", "terminated")}
    return PathwiseComparison(
        **head, jacobians=estimate.scheme,
        uncertainty_terms=("per state and coordinate: |g(coarse step Jacobians) - g| + "
                           "e^{-rho T} max rate over [T/2, T] / rho + 2 standard errors over "
                           "the repeats; states with a terminal state before T left out"),
        agreement=match,
        groups={k: GroupGradient(**v) for k, v in numbers.items()})
