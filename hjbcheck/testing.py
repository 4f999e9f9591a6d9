"""Hypothesis strategies and assertions for users' own property tests of HJB critics.

Example (a user's test file)::

    from hypothesis import given, strategies as st
    from hjbcheck.testing import oscillator_chains, states, assert_gradient_close

    @given(task=oscillator_chains(), data=st.data())
    def test_my_critic(task, data):
        assert_gradient_close(my_critic(task), task, data.draw(states(task, "initial")), rtol=0.05)
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
from hypothesis import assume
from hypothesis import strategies as st

from hjbcheck.tasks import LinearQuadraticTask

__all__ = ["lq_problems"]

# A drawn LQ problem must have its CARE solved to this relative residual by scipy; problems
# whose Riccati equation is that badly conditioned are not the ones users mean to test.
_CARE_RTOL = 1e-10
# PBH margin: sigma_min [A_s - lambda I, B] above this for every eigenvalue with Re >= -margin.
_PBH_MARGIN = 1e-2
_DEFAULT_RHO = st.floats(0, 2)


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
        The discount rate (a strategy is drawn from).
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
