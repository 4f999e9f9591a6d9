"""What a task declares it offers, so that trainers and audits choose their paths without probing.

Every task, analytic (`analytic.problem.Problem`) or environment-backed (hjbcheck.tasks), has a
`capabilities` attribute of this type. A `Problem` derives its own from what it declares (its
class, `closed_form`, `local_observations`, `u_max`); an environment task states them.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Capabilities"]


@dataclass(frozen=True)
class Capabilities:
    """The declared capabilities of a task.

    Attributes
    ----------
    analytic_dynamics : bool
        f(x, u) and r(x, u) are known in closed form over an array namespace (a Problem): the
        exact model, true Jacobians and ground truth (LQR, trajectory optimisation) exist.
    linear_quadratic : bool
        x' = A x + B u with r = -(x'Qx + u'Ru): exact zero-order-hold steps and the discounted
        CARE solution.
    closed_form_value : bool
        The optimal value, its gradient and the optimal control are known in closed form
        (the task defines value(x), grad(x) and control(x)).
    settable_state : bool
        Any state can be set and stepped from (what a Monte-Carlo audit from sampled states
        needs).
    local_observations : bool
        The task defines each agent's local observation (besides the whole state).
    input_bounds : bool
        The inputs are bounded, |u_j| <= u_max_j.
    terminations : bool
        Some states are terminal (hjbcheck.tasks.Step.terminal): an episode ends there, no
        reward accrues after it and the value there is 0. The algorithm must handle terminal
        transitions (hjbcheck.algorithms.protocol.Requirements.terminations).
    """

    analytic_dynamics: bool
    linear_quadratic: bool = False
    closed_form_value: bool = False
    settable_state: bool = True
    local_observations: bool = False
    input_bounds: bool = False
    terminations: bool = False

    def __post_init__(self):
        if self.linear_quadratic and not self.analytic_dynamics:
            raise ValueError("a linear-quadratic task has analytic dynamics")
        if self.closed_form_value and not self.analytic_dynamics:
            raise ValueError("a closed-form value needs analytic dynamics")

    @property
    def ground_truth(self) -> bool:
        """Whether analytic ground truth (LQR, trajectory optimisation, closed form) applies."""
        return self.analytic_dynamics
