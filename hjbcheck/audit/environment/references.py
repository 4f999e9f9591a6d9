"""Which references judge a run's critic on an environment task, and the comparison with them.

`audit_run(run)` compares a trained run's critic, at states along its own deterministic
policy's trajectories (monte_carlo.sample_states), with

- the primary value reference: Monte-Carlo returns under the task's own law, `repeats` per
  state (monte_carlo.monte_carlo_value), the process the critic learned;
- the continuous-time limit (monte_carlo.continuous_time_value), a second, labelled reference,
  where it means something (`continuous_time_reason` is None): neither the task's per-step
  randomness (EnvironmentTask.dt_dependent_randomness) nor the policy depends on dt. Whether
  the policy reads dt is found at the audit's states (`reads_dt`): its clipped actions at
  several dt (the continuous reference's two and the task's range's ends) differ;
- the gradient reference: finite differences of the task-law returns with common random
  numbers (return_differences.finite_difference_gradient), or Skipped with the reason where
  its stated uncertainty leaves the comparison no meaning (return_differences.gradient_section).

It returns audit.json's value and gradient sections as plain dicts (typed:
hjbcheck.audit.environment.sections.ValueComparison and GradientComparison).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from hjbcheck.algorithms.protocol import policy_of
from hjbcheck.audit.environment.monte_carlo import (
    Policy,
    compare_value,
    continuous_time_value,
    coordinate_groups,
    critic_of,
    monte_carlo_value,
    sample_states,
)
from hjbcheck.audit.environment.return_differences import (
    finite_difference_gradient,
    gradient_section,
)
from hjbcheck.audit.records import Skipped
from hjbcheck.tasks.protocol import EnvironmentTask

__all__ = ["FIXED_REPEATS", "audit_run", "continuous_time_reason", "reads_dt"]

# Rollouts per state of the continuous-time reference where the value's repeats are "auto"
# (None), and of the finite differences by default: the continuous-time reference applies only
# where no randomness depends on dt, and the gradient's own count is its setting
# (docs/reliability.md, "How many Monte-Carlo repeats" and "How many gradient repeats").
FIXED_REPEATS = 16


def reads_dt(env: EnvironmentTask, policy: Policy, states: np.ndarray,
             dts: Sequence[float]) -> bool:
    """Whether `policy`'s clipped actions at `states` change with the dt it is given.

    Parameters
    ----------
    env : EnvironmentTask
        Its action bounds.
    policy : callable (x (M, n), dt (M,)) -> u (M, m)
    states : ndarray (M, n)
        Where to look (the audit's states).
    dts : sequence of float
        The decision intervals compared, at least two.
    """
    count = len(states)
    actions = [env.clip_action(np.asarray(policy(states, np.full(count, float(dt))),
                                          dtype=float)) for dt in dts]
    scale = 1.0 + max(float(np.max(np.abs(a), initial=0.0)) for a in actions)
    return any(float(np.max(np.abs(a - actions[0]), initial=0.0)) > 1e-9 * scale
               for a in actions[1:])


def continuous_time_reason(env: EnvironmentTask, policy: Policy, states: np.ndarray,
                           dt: float) -> str | None:
    """Why the continuous-time limit is no reference for this policy on this task, or None
    where it is one.

    Parameters
    ----------
    env : EnvironmentTask
    policy : callable (x (M, n), dt (M,)) -> u (M, m)
    states : ndarray (M, n)
        The audit's states (where the policy is asked whether it reads dt).
    dt : float
        The continuous-time reference's dt (and 2 dt).
    """
    if env.dt_dependent_randomness:
        return (f"{env.name} draws its randomness per decision step (noise of a per-step "
                "variance or agents' random actions redrawn every step): its dt -> 0 limit is "
                "another process than the one the critic learned")
    lo, hi = env.dt_range
    if reads_dt(env, policy, states, [dt, 2 * dt, lo, hi]):
        return (f"the policy reads dt (its actions at the audit's states differ between dt "
                f"{dt:g}, {2 * dt:g}, {lo:g} and {hi:g}): its dt -> 0 limit is not the policy "
                "the critic learned")
    return None


def audit_run(run, count: int = 32, dt: float = 0.01, seed: int = 0,
              repeats: int | None = None, gradient: bool = True, step: float = 1e-3,
              states: np.ndarray | None = None, tick: Callable[[str], None] | None = None,
              estimates: dict | None = None, gradient_repeats: int | None = FIXED_REPEATS
              ) -> dict:
    """The value and gradient references of a trained run (hjbcheck.training.runfile.Run, any
    task: an analytic task is stepped through its adapter) and the critic against them.

    Parameters
    ----------
    run : hjbcheck.training.runfile.Run
        The trained run: its task, and its algorithm's policy and critic.
    count : int
        States, sampled along the run's deterministic policy (`sample_states`).
    dt : float
        The continuous-time reference's decision interval (and 2 dt).
    seed : int
        Seeds the states' sampling and the rollouts.
    repeats : int or None
        Monte-Carlo rollouts per state of the value references; None ("auto"): the primary
        one's until its stated uncertainty is at most 2% (monte_carlo_value), FIXED_REPEATS
        for the continuous-time reference.
    gradient : bool
        Also the finite-difference gradient (4 n rollouts of count x repeats rows).
    step : float
        The finite-difference step h (checked at h / 2).
    states : ndarray (M, n), optional
        The states to audit at instead of `count` sampled ones.
    tick : callable, optional
        Called with a section's name once it is done ("value", "continuous_time", and per
        coordinate "gradient"): progress.
    estimates : dict, optional
        Filled with the finite differences' estimate under "finite_differences" (a
        return_differences.FiniteDifferenceGradient) where they are taken, for a second
        gradient reference to be compared with (the pathwise agreement).
    gradient_repeats : int or None
        Rollouts per state and shift of the finite differences; None ("auto"): until their
        stated uncertainty is at most 10% of ||grad V|| (repeats.auto_repeats).

    Returns
    -------
    dict
        {"value": ValueComparison's dict (with "continuous_time"), "gradient":
        GradientComparison's dict or {"skipped": reason} (when asked)}, the gradient grouped
        into positions and the other coordinates where the task names them.
    """
    from hjbcheck import tasks

    env = tasks.environment(run.task, seed)
    policy = policy_of(run.algo)
    if states is None:
        states = sample_states(env, policy, count, seed)
    v, g = critic_of(run.algo)(states)

    def done(what: str) -> None:
        if tick is not None:
            tick(what)

    fixed = FIXED_REPEATS if repeats is None else int(repeats)
    value = compare_value(monte_carlo_value(env, policy, states, repeats=repeats, seed=seed), v)
    done("value")
    reason = continuous_time_reason(env, policy, states, dt)
    if reason is None:
        value["continuous_time"] = compare_value(
            continuous_time_value(env, policy, states, dt=dt, repeats=fixed, seed=seed), v)
        done("continuous_time")
    else:
        value["continuous_time"] = Skipped(reason).to_json()
    out = {"value": value}
    if gradient:
        fd = finite_difference_gradient(env, policy, states, step=step,
                                        repeats=gradient_repeats, seed=seed,
                                        tick=lambda: done("gradient"))
        if estimates is not None:
            estimates["finite_differences"] = fd
        section = gradient_section(fd, g, coordinate_groups(run.task))
        out["gradient"] = section.to_json() if isinstance(section, Skipped) else section
    return out
