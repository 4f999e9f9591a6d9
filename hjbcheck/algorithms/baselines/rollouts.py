"""The time structure of an on-policy rollout (Requirements.on_policy): chains and segments.

The trainer hands an on-policy method the transitions (x, u, r, R, x', dt) of its rollout in
collection order. A row j continues row i where x_j equals x'_i exactly (the trainer passes the
next state on unchanged), so the rows form chains, one per episode of each parallel copy; a
chain ends at an episode's time limit (the state restarts) or at the rollout's end.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["rollout_successors", "segments"]


def rollout_successors(x: torch.Tensor, x_next: torch.Tensor) -> np.ndarray:
    """Per row i, the first later row j with x_j == x'_i exactly (the trajectory goes on
    there), or -1 (its chain ends)."""
    first: dict[bytes, int] = {}
    rows = x.detach().cpu().numpy()
    for j in range(len(rows) - 1, -1, -1):
        first[rows[j].tobytes()] = j
    successors = np.full(len(rows), -1)
    nexts = x_next.detach().cpu().numpy()
    for i in range(len(rows)):
        j = first.get(nexts[i].tobytes(), -1)
        # The first occurrence may precede i when a state repeats; later ones are not indexed.
        successors[i] = j if j > i else -1
    return successors


def segments(R: torch.Tensor, discount: torch.Tensor, x_next: torch.Tensor,
             successors: np.ndarray, steps: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Trajectory segments of up to `steps` transitions from every row, along its chain.

    Returns, per row i, the discounted reward integral over the segment
    sum_k (prod_{l<k} discount_l) R_k, the segment's discount prod_k discount_k = e^{-rho T}
    and its end state; a segment that reaches its chain's end is shorter.
    """
    total, factor, end = R.clone(), discount.clone(), x_next.clone()
    current = np.arange(len(R))
    alive = np.ones(len(R), dtype=bool)
    for _ in range(steps - 1):
        nxt = successors[current]
        alive &= nxt >= 0
        if not alive.any():
            break
        rows = torch.as_tensor(np.flatnonzero(alive), device=R.device)
        j = torch.as_tensor(nxt[alive], device=R.device)
        total[rows] = total[rows] + factor[rows] * R[j]
        factor[rows] = factor[rows] * discount[j]
        end[rows] = x_next[j]
        current = np.where(alive, nxt, current)
    return total, factor, end
