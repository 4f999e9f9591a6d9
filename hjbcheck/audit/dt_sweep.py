"""Return of a policy against the optimal return, for each decision interval dt of a grid.

Each rollout starts from the audit's initial states and holds every action for one decision
interval (zero-order hold), in the task's simulator (exact for linear-quadratic tasks). The
return over [0, H] is

    J = sum_k e^{-rho t_k} integral_0^{dt_k} e^{-rho s} r(x(t_k + s), u_k) ds,

with H = T_episode + the time after which the discounted optimal trajectory weighs < 1e-3, so
J is comparable with the infinite-horizon optimum V*(x0) (the continuous-time optimal return,
which no sampled-data policy exceeds but by the truncated tail). The gap is
(mean V*(x0) - mean J) / |mean V*(x0)|.

The audit's dt_sweep section (`sweep_section`) has these per grid dt for the audited policy, the
compared ones and, on linear-quadratic tasks, the LQR law under the same hold (what sampling
alone costs an optimal feedback).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from analytic.problem import LinearQuadraticProblem, Problem
from hjbcheck.audit.callables import Audited
from hjbcheck.audit.metrics import finite_or_none
from hjbcheck.audit.records import Sampled, Skipped
from hjbcheck.audit.reference import Reference
from hjbcheck.audit.sections import (
    AUDITED,
    PRIMARY,
    AuditSettings,
    DtSweepSection,
    PolicySection,
    RandomDtReturn,
    SweepCurve,
)
from hjbcheck.tasks import Simulator

__all__ = ["policy_return", "policy_returns", "return_gap", "rollout_starts", "sweep_section"]


def policy_return(task, act, x0: np.ndarray, horizon: float, dt: float | None, seed: int = 0
                  ) -> np.ndarray:
    """Discounted return over [0, horizon] of each initial state under `act`.

    Parameters
    ----------
    task : Problem
    act : callable
        act(x (M, n), dt (M,)) -> u (M, m), numpy.
    x0 : ndarray (M, n)
    horizon : float
    dt : float or None
        Fixed decision interval, or None to draw one per step from task.dt_range.
    seed : int
        Seeds the dt draws.

    Returns
    -------
    ndarray (M,)
    """
    sim = Simulator(task, fixed_dt=dt, seed=seed)
    x = np.array(x0, dtype=float)
    count = x.shape[0]
    t = np.zeros(count)
    total = np.zeros(count)
    while np.any(t < horizon):
        step_dt = sim.draw_dt(count)
        u = act(x, step_dt)
        with np.errstate(over="ignore", invalid="ignore"):
            step = sim.step(x, u, step_dt)
            gain = np.exp(-task.rho * t) * step.discounted_reward
        live = t < horizon
        # A diverging rollout has return -inf; it stops there.
        bad = live & ~(np.isfinite(gain) & np.all(np.isfinite(step.x_next), axis=1))
        total = np.where(live & ~bad, total + gain, total)
        total[bad] = -np.inf
        t = np.where(bad, horizon, t + step_dt)
        x = np.where(bad[:, None], 0.0, step.x_next)
    return total


def policy_returns(task, acts: list, x0: np.ndarray, horizon: float, dt: float, seed: int = 0
                   ) -> list[np.ndarray]:
    """policy_return of several policies at one fixed dt, in one batched rollout.

    Every policy acts on its own copy of x0; the simulator steps them together (its cost is
    per step, not per row). Only for a fixed dt: a random dt is drawn per row, so the copies
    would see different draws.
    """
    count = x0.shape[0]

    def act(x, step_dt):
        return np.concatenate([np.asarray(a(x[k * count:(k + 1) * count],
                                            step_dt[k * count:(k + 1) * count]), dtype=float)
                               .reshape(count, -1) for k, a in enumerate(acts)])

    total = policy_return(task, act, np.concatenate([x0] * len(acts)), horizon, dt, seed)
    return [total[k * count:(k + 1) * count] for k in range(len(acts))]


def return_gap(returns: np.ndarray, optimal: np.ndarray) -> float | None:
    """(mean V* - mean J) / |mean V*|: the relative shortfall of the mean return."""
    opt = float(np.mean(optimal))
    if opt == 0.0:
        return None
    return finite_or_none((opt - float(np.mean(returns))) / abs(opt))


def rollout_starts(ref: Reference) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rollouts' initial states: the rows of the primary distribution's initial states with
    valid ground truth, those states (M, n) and their optimal values V*(x0) (M,)."""
    primary = ref.distributions[PRIMARY]
    rows = ref.initial_rows
    rows = rows[primary.valid[rows]]
    return rows, primary.states[rows], primary.value[rows]


def sweep_section(task: Problem, ref: Reference, fns: Audited, cfg: AuditSettings,
                  policy: PolicySection | Skipped) -> DtSweepSection | Skipped:
    """The audited and compared policies' returns per grid dt (and under random dt).

    Parameters
    ----------
    task, ref, fns, cfg : Problem, Reference, Audited, AuditSettings
        A section builder's arguments (hjbcheck.audit.core).
    policy : PolicySection or Skipped
        The policy section, whose random-dt rollout the audited policy's curve reuses.
    """
    pol, compare_fns = fns.policy, fns.compare
    if pol is None and not compare_fns:
        return Skipped("no policy given")
    rows, x0, opt = rollout_starts(ref)

    labelled = ([] if pol is None else [(AUDITED, pol)]) + list(compare_fns.items())
    acts: list[Callable] = [act for _, act in labelled]
    if isinstance(task, LinearQuadraticProblem):
        # The LQR law under the same hold: what sampling alone costs an optimal feedback.
        from analytic import lqr

        solution = lqr.solve_problem(task)
        acts.append(lambda x, dt: task.clip_action(solution.control(x)))
    # One batched rollout per dt for all policies: the simulator's cost is per step.
    fixed = [policy_returns(task, acts, x0, cfg.horizon, dt, cfg.seed) for dt in cfg.dt_grid]

    def curve(k: int, random_dt: RandomDtReturn | None = None) -> SweepCurve:
        if random_dt is None:
            r = policy_return(task, acts[k], x0, cfg.horizon, None, cfg.seed)
            random_dt = RandomDtReturn(mean_return=finite_or_none(np.mean(r)),
                                       return_gap=return_gap(r, opt))
        ret = [per_dt[k] for per_dt in fixed]
        return SweepCurve(mean_return=[finite_or_none(np.mean(r)) for r in ret],
                          return_gap=[return_gap(r, opt) for r in ret],
                          random_dt=random_dt)

    curves = {}
    for k, (label, _) in enumerate(labelled):
        # the policy section ran the audited policy's random-dt rollout (same seed, states)
        curves[label] = curve(k, RandomDtReturn(mean_return=policy.return_,
                                                return_gap=policy.return_gap)
                              if label == AUDITED and isinstance(policy, PolicySection)
                              else None)
    lqr_law: SweepCurve | Skipped = (curve(len(labelled)) if len(acts) > len(labelled)
                                     else Skipped("not a linear-quadratic task"))
    return DtSweepSection(
        dt_grid=list(cfg.dt_grid),
        mean_optimal_return=finite_or_none(np.mean(opt)),
        policies=curves,
        lqr_law=lqr_law,
        random_dt_range=list(task.dt_range),
        **Sampled.how(f"initial states of the {PRIMARY} distribution", rows.size, cfg.seed,
                      "simulated rollouts, zero-order hold, fixed dt per rollout"),
        horizon=cfg.horizon,
    )
