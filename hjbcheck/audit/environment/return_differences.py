"""The gradient of a policy's value by finite differences of its returns, with common random
numbers, under the task's own law.

grad_x V(x) is estimated by central differences of Monte-Carlo returns (hjbcheck.audit
.environment.monte_carlo.repeated_returns, the one rollout engine),

    g_i(h) = mean over repeats of (G(x + h e_i) - G(x - h e_i)) / (2 h),

where G is one rollout's return under the task's law (the process the critic learned). Common
random numbers: every +-h shift of the states' batch is stepped in a call of its own with the
same seed and the same row count, so row m of every call meets the same dt, noise and other
agents' draws (the engine guarantees it), and the difference is that of the return given the
draws, not of two independent samples. The gradient is taken at h and at h / 2; what is stated
per state and coordinate (`FiniteDifferenceGradient`):

- step error |g(h) - g(h / 2)|: O(h^2) for a return smooth in the start state; for a return
  that jumps with it (an indicator reward sampled at integrator stages) it grows like 1 / h,
  and the estimate says so;
- sampling: the standard error over the repeats of the paired differences at h / 2;
- truncation: e^{-rho T} d / (2 h rho) with d a bound on |r(x + h e_i) - r(x - h e_i)| after
  the horizon (twice reward_bound when given, else the largest difference met along the two
  rollouts: empirical, it holds where the trajectories do not drift apart).

uncertainty = step error + 2 standard errors + truncation. Where the stated uncertainty is above
MAX_RELATIVE_UNCERTAINTY of ||grad V||, the comparison is no measurement and `gradient_section`
reports it Skipped with the reason: never a number without meaning.

A gradient reference is anything with `grad`, `uncertainty`, `method`, `reference` and `law`
(`GradientReference`): `compare_gradient` and `gradient_section` take any, so that a second
estimator (the pathwise gradient) is compared and reported by the same code.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from hjbcheck.audit.environment import baselines
from hjbcheck.audit.environment.monte_carlo import (
    TASK_LAW_REFERENCE,
    horizon_of,
    repeated_returns,
)
from hjbcheck.audit.environment.repeats import (
    GRADIENT_MAX_REPEATS,
    GRADIENT_TARGET,
    RepeatPlan,
    auto_repeats,
)
from hjbcheck.audit.records import Skipped
from hjbcheck.support.errors import UserError
from hjbcheck.tasks.protocol import EnvironmentTask
from hjbcheck.tasks.rollout import TASK_LAW, DtLaw, Policy

__all__ = [
    "MAX_RELATIVE_UNCERTAINTY",
    "FiniteDifferenceGradient",
    "GradientReference",
    "compare_gradient",
    "finite_difference_gradient",
    "gradient_section",
    "repeat_counts",
]

# Above this stated uncertainty ||u|| / ||g_ref|| a gradient comparison means nothing.
MAX_RELATIVE_UNCERTAINTY = 0.5


class GradientReference(Protocol):
    """What a gradient reference offers the comparison (finite differences, pathwise)."""

    grad: np.ndarray  # (M, n)
    method: str  # audit.json's method
    reference: str  # the process: "task_law", ...
    law: str  # the dt law, in words
    standard_error: np.ndarray  # (M, n), of the mean over the repeats
    repeats: np.ndarray  # (M,), rollouts per state

    @property
    def bound(self) -> np.ndarray:  # (M, n): the error bounds repeats do not reduce
        ...

    @property
    def uncertainty(self) -> np.ndarray:  # (M, n): bound + 2 standard errors
        ...


@dataclass
class FiniteDifferenceGradient:
    """Central differences of Monte-Carlo returns (all (M, n) but the settings).

    Attributes
    ----------
    grad : ndarray (M, n)
        At the step h / 2, the mean over the repeats.
    step_error : ndarray (M, n)
        |g(h) - g(h / 2)|.
    standard_error : ndarray (M, n)
        Of g(h / 2) over the repeats (0 with one repeat).
    truncation_error : ndarray (M, n)
        The bound on the differenced tails, divided by 2 h.
    step : float
        h.
    repeats : ndarray (M,) int
        Rollouts per state (all alike for a fixed count; "auto" spends them where needed).
    reference, law : str
        The process differenced ("task_law" or "fixed_dt") and its dt law in words.
    method : str
        "finite_difference".
    """

    grad: np.ndarray
    step_error: np.ndarray
    standard_error: np.ndarray
    truncation_error: np.ndarray
    step: float
    repeats: np.ndarray
    reference: str
    law: str
    method: str = "finite_difference"

    @property
    def bound(self) -> np.ndarray:
        """The part of the uncertainty repeats do not reduce: step error + truncation."""
        return self.step_error + self.truncation_error

    @property
    def uncertainty(self) -> np.ndarray:
        """Per state and coordinate: step error + 2 standard errors + truncation."""
        return self.bound + 2.0 * self.standard_error


def _padded(rates: np.ndarray, K: int) -> np.ndarray:
    return np.concatenate([rates, np.zeros((K - len(rates), *rates.shape[1:]))])


def _central(env, policy, states, h, law, horizon, repeats, seed, reward_bound, tick):
    """Per repeat the central differences (R, M, n) and the bound on their tails (M, n)."""
    M, n = states.shape
    diffs = np.zeros((repeats, M, n))
    spread = np.zeros((M, n))
    for i in range(n):
        shift = np.zeros(n)
        shift[i] = h
        # +h and -h each in a call of its own, one seed, one row count: row m meets the same
        # draws in both (common random numbers)
        plus, r_plus = repeated_returns(env, policy, states + shift, repeats=repeats, law=law,
                                        horizon=horizon, seed=seed)
        minus, r_minus = repeated_returns(env, policy, states - shift, repeats=repeats, law=law,
                                          horizon=horizon, seed=seed)
        diffs[:, :, i] = (plus - minus) / (2 * h)
        # the largest |r(x + h e_i) - r(x - h e_i)| met, step by step (the same dt draws;
        # a copy stopped earlier in one of them has r = 0 there): empirical
        K = max(len(r_plus), len(r_minus))
        gap = _padded(r_plus, K) - _padded(r_minus, K)
        spread[:, i] = np.max(np.abs(gap), axis=(0, 1)) if K else 0.0
        if tick is not None:
            tick()
    if reward_bound is not None:
        spread = np.full((M, n), 2.0 * float(reward_bound))
    return diffs, math.exp(-env.rho * horizon) * spread / env.rho / (2 * h)


def _summary(samples: list[list]):
    """(grad, step error, standard error, truncation) from every state's samples (the
    differences at h and h / 2 (b, n) and the tail's bound (n,) of each batch)."""
    fine = [np.concatenate([p[1] for p in parts]) for parts in samples]
    grad = np.stack([f.mean(axis=0) for f in fine])
    coarse = np.stack([np.concatenate([p[0] for p in parts]).mean(axis=0) for parts in samples])
    se = np.stack([f.std(axis=0, ddof=1) / math.sqrt(len(f)) if len(f) > 1
                   else np.zeros(f.shape[1]) for f in fine])
    tail = np.stack([np.max([p[2] for p in parts], axis=0) for parts in samples])
    return grad, np.abs(coarse - grad), se, tail


def finite_difference_gradient(env: EnvironmentTask, policy: Policy, states: np.ndarray, *,
                               step: float = 1e-3, repeats: int | None = 1,
                               law: DtLaw = TASK_LAW, horizon: float | None = None,
                               tail_tolerance: float = 1e-6, seed: int = 0,
                               reward_bound: float | None = None,
                               tick: Callable[[], None] | None = None,
                               target: float = GRADIENT_TARGET,
                               max_repeats: int = GRADIENT_MAX_REPEATS
                               ) -> FiniteDifferenceGradient:
    """grad_x of `policy`'s value under `law` by central differences of its returns at h and
    h / 2, with common random numbers (see the module docstring).

    The cost is 4 n rollouts of M repeats rows.

    Parameters
    ----------
    env : EnvironmentTask
        Stepped in place; its state and seed are overwritten.
    policy : callable (x (M, n), dt (M,)) -> u (M, m)
        Deterministic given its inputs (`policy_of(algo)` for a trained run).
    states : ndarray (M, n)
        The states where the gradient is taken.
    step : float
        The finite-difference step h (the step's error is estimated at h / 2).
    repeats : int or None
        Rollouts per state and shift, side by side in one call per shift; None ("auto",
        hjbcheck.audit.environment.repeats.auto_repeats): GRADIENT_AUTO_START of them, then
        doubled at the states that need it, in further calls (seeds seed + 1, ...; every
        shift of a call with its seed: common random numbers kept), until the stated
        uncertainty ||u|| / ||g|| is at most `target` or `max_repeats` are spent at a state.
    law : DtLaw
        The decision intervals: the task's own law (default) or a fixed dt.
    horizon : float, optional
        Rollout length in time; default ln(1 / tail_tolerance) / rho.
    tail_tolerance : float
        The default horizon's bound on the truncated tail; in (0, 1). Smaller than the
        value's default: the tail's bound is divided by 2 h.
    seed : int
        The seed of the first call's rollouts, every shift alike (common random numbers).
    reward_bound : float, optional
        A bound on |r| for the tail's bound; default the largest |r| met along the two
        shifted rollouts.
    tick : callable, optional
        Called after each coordinate's pair of rollouts (progress).
    target : float
        With repeats None: the stated relative uncertainty to reach.
    max_repeats : int
        With repeats None: the most rollouts per state.

    Returns
    -------
    FiniteDifferenceGradient
        The gradient per state and coordinate with its error terms.
    """
    if not (math.isfinite(step) and step > 0):
        raise UserError(f"the finite-difference step must be positive, got {step}")
    plan = RepeatPlan(repeats, target, max_repeats=max_repeats)
    states = np.atleast_2d(np.asarray(states, dtype=float))
    T = horizon_of(env.rho, horizon, tail_tolerance)

    def draw(rows: np.ndarray, batch: int, call: int) -> list:
        x = states[rows]
        coarse, _ = _central(env, policy, x, step, law, T, batch, seed + call, reward_bound,
                             tick)
        fine, tail = _central(env, policy, x, step / 2, law, T, batch, seed + call,
                              reward_bound, tick)
        return [(coarse[:, i], fine[:, i], tail[i]) for i in range(len(rows))]

    def summarise(samples):
        grad, step_error, se, tail = _summary(samples)
        return grad, step_error + 2.0 * se + tail, se

    samples, counts = auto_repeats(draw, len(states), summarise, plan)
    grad, step_error, se, tail = _summary(samples)
    return FiniteDifferenceGradient(
        grad=grad, step_error=step_error, standard_error=se, truncation_error=tail,
        step=float(step), repeats=counts,
        reference=TASK_LAW_REFERENCE if law.fixed is None else "fixed_dt",
        law=law.describe())


def repeat_counts(repeats: np.ndarray) -> dict:
    """audit.json's repeats of a gradient reference: the most any state took (`repeats`) and
    the mean over the states (`repeats_mean`; below `repeats` where "auto" spent them
    unevenly).

    Parameters
    ----------
    repeats : ndarray (M,) int
        Rollouts per state.
    """
    counts = np.asarray(repeats)
    return {"repeats": int(counts.max()), "repeats_mean": float(counts.mean())}


def compare_gradient(estimate: GradientReference, critic_grad: np.ndarray,
                     groups: Mapping[str, Sequence[int]] | None = None) -> dict:
    """grad V against a gradient reference, over all coordinates and per group.

    Parameters
    ----------
    estimate : GradientReference
        The reference (`finite_difference_gradient`, or another estimator's).
    critic_grad : ndarray (M, n)
        The critic's grad V at the estimate's states.
    groups : mapping of str to sequence of int, optional
        Coordinate groups compared apart besides "all" (`monte_carlo.coordinate_groups`).

    Returns
    -------
    dict
        method, reference, law, the estimator's settings (step where it has one, repeats:
        `repeat_counts`), and per group its relative L2 error, uncertainty ||u|| / ||g_ref|| and the mean
        cosine between the two per state.
    """
    g = np.asarray(critic_grad, dtype=float)
    if g.shape != estimate.grad.shape:
        raise UserError(f"critic gradients of shape {g.shape} for {estimate.grad.shape}")
    out: dict = {"method": estimate.method, "reference": estimate.reference,
                 "law": estimate.law}
    if hasattr(estimate, "step"):
        out["step"] = estimate.step
    out.update(repeat_counts(estimate.repeats))
    parts = {"all": list(range(g.shape[1])), **{k: list(v) for k, v in (groups or {}).items()}}
    unc = estimate.uncertainty
    for name, idx in parts.items():
        ref, got, u = estimate.grad[:, idx], g[:, idx], unc[:, idx]
        norm = float(np.linalg.norm(ref))
        cos = np.sum(ref * got, axis=1) / np.maximum(
            np.linalg.norm(ref, axis=1) * np.linalg.norm(got, axis=1), 1e-300)
        out[name] = {"rel_l2": float(np.linalg.norm(got - ref) / norm) if norm > 0 else None,
                     "uncertainty": float(np.linalg.norm(u) / norm) if norm > 0 else None,
                     "cosine_mean": float(np.mean(cos)),
                     "constant_critic": baselines.zero_gradient(ref, got).to_json()}
    return out


def gradient_section(estimate: GradientReference, critic_grad: np.ndarray,
                     groups: Mapping[str, Sequence[int]] | None = None,
                     max_uncertainty: float = MAX_RELATIVE_UNCERTAINTY) -> dict | Skipped:
    """`compare_gradient`'s comparison, or Skipped with the reason where the reference cannot
    judge: its stated uncertainty over all coordinates above `max_uncertainty` of ||g_ref||
    (noise the repeats do not average out, or a return that jumps with the start state).

    Parameters
    ----------
    estimate : GradientReference
    critic_grad : ndarray (M, n)
    groups : mapping of str to sequence of int, optional
    max_uncertainty : float
        The largest relative uncertainty a reported comparison may have.
    """
    out = compare_gradient(estimate, critic_grad, groups)
    u = out["all"]["uncertainty"]
    if u is None or not math.isfinite(u) or u > max_uncertainty:
        what = "a zero reference gradient" if u is None else f"{u:.3g} of ||grad V||"
        terms = ""
        if isinstance(estimate, FiniteDifferenceGradient):
            norm = float(np.linalg.norm(estimate.grad)) or 1.0
            terms = (f" (step error {np.linalg.norm(estimate.step_error) / norm:.3g}, "
                     f"2 standard errors {2 * np.linalg.norm(estimate.standard_error) / norm:.3g}"
                     f", truncation {np.linalg.norm(estimate.truncation_error) / norm:.3g})")
        spent = int(np.max(estimate.repeats))
        return Skipped(f"the {estimate.method} reference's stated uncertainty is {what}{terms} "
                       f"at up to {spent} rollouts per state, above {max_uncertainty:g}: no "
                       "comparison with meaning (a return that jumps with the start state, or "
                       "noise the repeats do not average out: --gradient-repeats auto adds "
                       "rollouts where they are needed)")
    return out
