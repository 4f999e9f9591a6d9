"""The HJB residual of a critic (paper eq. "HJB residual"), over states and on a 2-D slice.

    R(x) = -rho V(x) + grad V(x)' f(x, u) + r(x, u)

with the task's true f and r ("true model"), or with the learned rate f_psi(x, u, 0) and reward
r_phi(x, u) ("learned model"). The action u is the policy's (the residual the critic was trained
to make zero along its own policy) or, without a policy, the optimal control u*(x) (the HJB
equation itself). The relative residual divides mean |R| by mean |r(x, u)|, the scale of the
terms that cancel in it.
"""

from __future__ import annotations

import numpy as np

from hjbcheck.audit.metrics import finite_or_none

__all__ = ["hjb_residual", "residual_summary", "slice_grid"]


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
