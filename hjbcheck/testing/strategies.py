"""Hypothesis strategies: linear-quadratic problems, oscillator chains, state, dt and action batches.

The draws are the ones a user's property test of a critic needs (hjbcheck.testing re-exports
them): problems where the ground truth holds, and states away from where a relative error is
undefined or LQR is not the constrained optimum.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from hypothesis import assume
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from analytic import lqr
from hjbcheck.support.errors import UserError
from hjbcheck.tasks import LinearQuadraticTask, Oscillator, Problem, make

# A drawn LQ problem must have its CARE solved to this relative residual by scipy; problems
# whose Riccati equation is that badly conditioned are not the ones users mean to test.
_CARE_RTOL = 1e-10
# PBH margin: sigma_min [A_s - lambda I, B] above this for every eigenvalue with Re >= -margin.
_PBH_MARGIN = 1e-2
# Discount rates are drawn around the paper's rho = 0.95 (its oscillator), +-0.5.
PAPER_RHO = 0.95
_DEFAULT_RHO = st.floats(PAPER_RHO - 0.5, PAPER_RHO + 0.5)
# States closer to the origin than this (relative to the box's size) are never drawn: the
# value and its gradient vanish there, and a relative error is undefined.
_ORIGIN_MARGIN = 1e-6


def _as_strategy(value):
    return value if isinstance(value, st.SearchStrategy) else st.just(value)


def _stabilisable(A: np.ndarray, B: np.ndarray, margin: float = _PBH_MARGIN) -> bool:
    """PBH test with a margin: every mode that is not clearly stable is clearly controllable."""
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        if lam.real >= -margin:
            pencil = np.hstack([A - lam * np.eye(n), B])
            if np.linalg.svd(pencil, compute_uv=False)[-1] < margin:
                return False
    return True


def _care_well_posed(A_s, B, Q, R) -> bool:
    """scipy solves the shifted CARE to _CARE_RTOL relative residual, with P symmetric PD."""
    try:
        with np.errstate(invalid="ignore"):  # scipy's balancing warns on extreme draws
            P = scipy.linalg.solve_continuous_are(A_s, B, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        return False
    if not np.all(np.isfinite(P)):
        return False
    res = A_s.T @ P + P @ A_s - P @ B @ np.linalg.solve(R, B.T @ P) + Q
    scale = np.linalg.norm(Q) + 2 * np.linalg.norm(A_s) * np.linalg.norm(P) + np.linalg.norm(P) ** 2
    return bool(
        np.linalg.norm(res) <= _CARE_RTOL * scale
        and np.min(np.linalg.eigvalsh(0.5 * (P + P.T))) > 0
    )


def _spd(draw, k: int, low: float) -> np.ndarray:
    """A symmetric matrix L L' + low I with L entries in [-1, 1]: eigenvalues in [low, k + low]."""
    L = np.array(draw(st.lists(st.floats(-1, 1), min_size=k * k, max_size=k * k))).reshape(k, k)
    return L @ L.T + low * np.eye(k)


@st.composite
def lq_problems(
    draw,
    max_state_dim: int = 4,
    max_action_dim: int = 3,
    rho=_DEFAULT_RHO,
    bounded: bool = False,
) -> LinearQuadraticTask:
    """Linear-quadratic tasks with a well-posed discounted CARE.

    Draws n in [1, max_state_dim], m in [1, max_action_dim], A and B with entries in [-2, 2],
    Q and R symmetric positive definite (eigenvalues in [0.1, k + 0.1]) and rho, keeping only
    problems whose shifted pair (A - rho/2 I, B) passes the PBH stabilisability test with a
    margin and whose CARE scipy solves to a relative residual of 1e-10.

    Parameters
    ----------
    max_state_dim, max_action_dim : int
    rho : float or hypothesis strategy of floats
        The discount rate (a strategy is drawn from); default uniform in [0.45, 1.45], around
        the paper's 0.95.
    bounded : bool
        If True, the task has input bounds u_max drawn per input from [0.5, 10].

    Returns
    -------
    hypothesis strategy of hjbcheck.tasks.LinearQuadraticTask
    """
    n = draw(st.integers(1, max_state_dim))
    m = draw(st.integers(1, max_action_dim))
    entries = st.floats(-2, 2, allow_nan=False, allow_infinity=False)
    A = np.array(draw(st.lists(entries, min_size=n * n, max_size=n * n))).reshape(n, n)
    B = np.array(draw(st.lists(entries, min_size=n * m, max_size=n * m))).reshape(n, m)
    Q = _spd(draw, n, 0.1)
    R = _spd(draw, m, 0.1)
    rho_value = float(draw(_as_strategy(rho)))
    A_s = A - 0.5 * rho_value * np.eye(n)
    assume(_stabilisable(A_s, B) and _care_well_posed(A_s, B, Q, R))
    u_max = None
    if bounded:
        u_max = draw(st.lists(st.floats(0.5, 10), min_size=m, max_size=m))
    return LinearQuadraticTask(A, B, Q, R, rho=rho_value, u_max=u_max)


@st.composite
def oscillator_chains(
    draw, min_agents: int = 2, max_agents: int = 6, rho=_DEFAULT_RHO
) -> Oscillator:
    """The paper's coupled oscillator as chains of N agents, N in [min_agents, max_agents].

    Parameters
    ----------
    min_agents, max_agents : int
        Range of the number of agents (each owns one mass and one force), >= 2.
    rho : float or hypothesis strategy of floats
        The discount rate; default uniform in [0.45, 1.45], around the paper's 0.95. Below
        rho ~ 1 the input bound u_max = 10 becomes active along the optimal trajectories from
        some initial states of the longer chains: `states` leaves those out (LQR is not the
        ground truth there).

    Returns
    -------
    hypothesis strategy of hjbcheck.tasks.Oscillator (made by hjbcheck.tasks.make); a failing
    example prints it with its parameters, Oscillator(n_agents=..., rho=..., ...).
    """
    n_agents = draw(st.integers(min_agents, max_agents))
    task = make("oscillator", n_agents=n_agents, rho=float(draw(_as_strategy(rho))))
    assert isinstance(task, Oscillator)
    return task


@st.composite
def states(draw, task: Problem, distribution: str = "box", min_size: int = 1, max_size: int = 64,
           lqr_valid: bool | None = None):
    """State batches (M, n) inside the task's state box or initial box.

    Two kinds of state are never drawn (so hypothesis never shrinks to one): states within
    1e-6 (relative to the box's size) of the origin, where V* and grad V* vanish and a relative
    error is undefined; and, with `lqr_valid`, states from which the input bound becomes active
    along the optimal trajectory (analytic.lqr.bound_validity), where LQR, the assertions'
    default ground truth for linear-quadratic tasks, does not hold.

    Parameters
    ----------
    task : Problem
    distribution : {"box", "initial"}
        "box": task.box_low..box_high (audit states); "initial": task.initial_low..initial_high
        (where episodes start; coordinates whose interval is a point, such as the oscillator's
        initial velocities, are that point).
    min_size, max_size : int
        Range of the batch size M (after leaving states out).
    lqr_valid : bool, optional
        Keep only states where LQR is the constrained optimum. Default: True for a
        linear-quadratic task with input bounds, else False. Pass False to draw saturated
        states too, and give the assertions ground_truth=hjbcheck.groundtruth.compute(task, x)
        (trajopt where the bound is active).

    Returns
    -------
    hypothesis strategy of float arrays (M, task.state_dim)
    """
    if distribution == "box":
        low, high = task.box_low, task.box_high
    elif distribution == "initial":
        low, high = task.initial_low, task.initial_high
    else:
        raise UserError(f"distribution must be 'box' or 'initial', got {distribution!r}")
    if lqr_valid is None:
        lqr_valid = isinstance(task, LinearQuadraticTask) and task.u_max is not None
    count = draw(st.integers(min_size, max_size))
    unit = draw(hnp.arrays(np.float64, (count, task.state_dim), elements=st.floats(0, 1)))
    # An affine map of [0, 1] keeps every draw inside the box, corners included.
    x = np.clip(low + (high - low) * unit, low, high)
    scale = float(np.max(np.abs(np.concatenate([low, high]))))
    if scale == 0:
        raise UserError(f"the task's {distribution} box is the origin alone; there is nothing to draw")
    keep = np.linalg.norm(x, axis=1) > _ORIGIN_MARGIN * scale
    if lqr_valid and np.any(keep):
        if not isinstance(task, LinearQuadraticTask):
            raise UserError(f"lqr_valid=True needs a linear-quadratic task; {task.name!r} is not")
        if task.u_max is not None:
            keep[keep] = lqr.bound_validity(lqr.solve_problem(task), x[keep], task.u_max).valid
    assume(int(np.sum(keep)) >= min_size)
    return x[keep]


def dt_values(task: Problem) -> st.SearchStrategy:
    """Decision intervals dt, floats in task.dt_range (both ends included).

    Parameters
    ----------
    task : Problem

    Returns
    -------
    hypothesis strategy of floats
    """
    low, high = task.dt_range
    return st.floats(low, high)


@st.composite
def actions(draw, task: Problem, count: int = 1, bound=None):
    """Joint action batches (count, m) with |u_j| <= bound_j.

    Parameters
    ----------
    task : Problem
    count : int
        Batch size (pass len(states) to pair actions with a state batch).
    bound : float or array (m,), optional
        The box to draw from; default task.u_max. Tasks without input bounds need one.

    Returns
    -------
    hypothesis strategy of float arrays (count, task.action_dim)
    """
    if bound is None:
        if task.u_max is None:
            raise UserError(f"task {task.name!r} has no input bound u_max; pass actions(..., bound=...)")
        bound = task.u_max
    bound = np.broadcast_to(np.asarray(bound, dtype=float), (task.action_dim,))
    unit = draw(hnp.arrays(np.float64, (count, task.action_dim), elements=st.floats(-1, 1)))
    return unit * bound
