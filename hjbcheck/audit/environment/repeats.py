"""How many rollouts a gradient reference takes: a fixed count, or "auto" until its stated
uncertainty reaches a target.

Both gradient references of the environment audit (the finite differences of returns,
hjbcheck.audit.environment.return_differences, and the pathwise gradient,
hjbcheck.audit.environment.pathwise) are means over rollouts under the task's dt law, and the
return's gradient varies much more from one dt sequence to another than the return itself: on
mpe-spread under the fixed-assignment PD law one state's gradient was 78 +- 12.9 (standard
error over 8 repeats) beside others of size 0.3 (docs/reliability.md, "How many gradient
repeats"). An L2 norm over states is then dominated by the few states of large gradient, and
so is its uncertainty ||u|| / ||g||.

`auto_repeats` is the rule: `start` rollouts of every state, then, while the stated uncertainty
over the states, ||u||_2 / ||g||_2, is above `target`, the count is doubled at the states that
hold more than their share of it, ||u_m||^2 > target^2 ||g||^2 / M (where the total is above
target^2 ||g||^2 at least one state is; once none is, the target is met), and where more
rollouts can still lower it: the sampling part 2 ||s_m|| at least a tenth of ||u_m|| (below
that, doubling takes less than 3% off; a deterministic process, whose standard errors are 0
up to rounding, stops at the first batch), up to `max_repeats` per state. The states already within their share keep their
count: the cost goes where the uncertainty is. Every batch is one call of the estimator's own
rollouts, with seeds of its own, so the repeats of a state meet independent draws (and, in the
finite differences, the +h and -h shifts of one batch the same ones: common random numbers).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from hjbcheck.support.errors import UserError

__all__ = ["GRADIENT_AUTO_START", "GRADIENT_MAX_REPEATS", "GRADIENT_REPEATS", "GRADIENT_TARGET",
           "RepeatPlan", "auto_repeats"]

# A fixed count: the library's default for both gradient references (the audit's own default
# is hjbcheck.audit.environment.writer.DEFAULT_GRADIENT_REPEATS).
GRADIENT_REPEATS = 16

# repeats "auto" of a gradient reference: GRADIENT_AUTO_START rollouts per state, doubled where
# needed until the stated uncertainty is at most GRADIENT_TARGET of ||grad V|| (issue 18's
# target) or GRADIENT_MAX_REPEATS are spent at a state (docs/reliability.md, "How many gradient
# repeats", says what that costs on mpe-spread).
GRADIENT_AUTO_START = 8
GRADIENT_TARGET = 0.10
GRADIENT_MAX_REPEATS = 256
# A state whose sampling part 2 ||s_m|| is below this share of its uncertainty takes no more.
SAMPLING_SHARE = 0.1


@dataclass(frozen=True)
class RepeatPlan:
    """How an estimator chooses its rollouts per state.

    Attributes
    ----------
    repeats : int or None
        A fixed count per state, or None ("auto": `auto_repeats`).
    target : float
        With repeats None: the stated relative uncertainty ||u|| / ||g|| to reach.
    start : int
        With repeats None: the first batch per state, >= 2 (a standard error needs two).
    max_repeats : int
        With repeats None: the most rollouts per state, >= start.
    """

    repeats: int | None = 1
    target: float = GRADIENT_TARGET
    start: int = GRADIENT_AUTO_START
    max_repeats: int = GRADIENT_MAX_REPEATS

    def __post_init__(self):
        if self.repeats is not None and (isinstance(self.repeats, bool)
                                         or int(self.repeats) != self.repeats
                                         or self.repeats < 1):
            raise UserError(f"repeats must be an integer >= 1 or auto, got {self.repeats}")
        if self.repeats is None:
            if not self.target > 0:
                raise UserError(f"the gradient's target uncertainty must be positive, got "
                                f"{self.target}")
            if not 2 <= self.start <= self.max_repeats:
                raise UserError(f"auto repeats need 2 <= start <= max_repeats, got "
                                f"{self.start} and {self.max_repeats}")


# (rows (k,), batch, call) -> one sample per row: the estimator's rollouts of those states,
# `batch` each, with the call's own seeds; each sample's first axis is the batch.
Draw = Callable[[np.ndarray, int, int], Sequence]
# per state the list of its samples -> (grad (M, n), uncertainty (M, n), standard error (M, n))
Summary = Callable[[list[list]], tuple[np.ndarray, np.ndarray, np.ndarray]]


def auto_repeats(draw: Draw, count: int, summarise: Summary, plan: RepeatPlan
                 ) -> tuple[list[list], np.ndarray]:
    """Rollouts of `count` states by the plan (module docstring): the samples and the count
    per state.

    Parameters
    ----------
    draw : callable (rows, batch, call) -> sequence
        The estimator's rollouts of the states `rows`, `batch` each, in its call number
        `call` (0, 1, ...: the seeds it derives from it); one sample per row.
    count : int
        The states, M.
    summarise : callable (samples) -> (grad, uncertainty, standard_error)
        The estimate from every state's samples so far, each (M, n); a state the comparison
        leaves out (a terminal state reached) has uncertainty 0 there.
    plan : RepeatPlan

    Returns
    -------
    samples : list of lists
        Per state its samples, one per batch it took part in.
    repeats : ndarray (M,) int
        Rollouts per state.
    """
    samples: list[list] = [[] for _ in range(count)]
    repeats = np.zeros(count, dtype=int)
    first = plan.start if plan.repeats is None else int(plan.repeats)
    groups = [(np.arange(count), first)]
    call = 0
    while groups:
        for rows, batch in groups:
            for m, part in zip(rows, draw(rows, batch, call), strict=True):
                samples[m].append(part)
            repeats[rows] += batch
            call += 1
        if plan.repeats is not None:
            break
        grad, u, se = summarise(samples)
        norm2 = float(np.sum(grad ** 2))
        per_state = np.sum(u ** 2, axis=1)
        if norm2 == 0 or per_state.sum() <= plan.target ** 2 * norm2:
            break
        sampling = 4.0 * np.sum(se ** 2, axis=1)  # ||2 s_m||^2
        over = ((per_state > plan.target ** 2 * norm2 / count)
                & (sampling >= SAMPLING_SHARE ** 2 * per_state) & (repeats < plan.max_repeats))
        # double each selected state's count: one batch per distinct count
        groups = [(np.flatnonzero(over & (repeats == c)), int(min(c, plan.max_repeats - c)))
                  for c in np.unique(repeats[over])]
    return samples, repeats
