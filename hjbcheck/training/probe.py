"""The LQR probe: grad V's error against LQR on exact optimal trajectories, a column of the
training curves of a linear-quadratic task.

It is the training's cheap check, logged every row so that a run shows whether it is learning;
the audit (hjbcheck.audit) is the real check: its states, ground truth and numbers differ.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import torch

from analytic import lqr
from analytic.problem import LinearQuadraticProblem
from hjbcheck.tasks import Task

__all__ = ["PROBE_SEED", "LQRProbe", "lqr_probe"]

# The LQR probe states are the same for every run of a task, whatever the training seed.
PROBE_SEED = 0


class LQRProbe:
    """States on exact LQR trajectories where the learned value is compared with V* = -x'Px.

    Trajectories start from the task's initial distribution (seed PROBE_SEED, so every run of a
    task is probed at the same states); one state per trajectory is taken at a uniform time in
    [0, episode_steps * mean dt]. Only trajectories along which |K x(t)| stays inside u_max for
    all t (analytic.lqr.bound_validity) are kept, where LQR is the constrained optimum.

    Parameters
    ----------
    task : LinearQuadraticProblem
        The task whose LQR solution is the reference.
    count : int
        Trajectories drawn; those leaving the action bound are dropped.
    """

    def __init__(self, task: LinearQuadraticProblem, count: int):
        self.solution = lqr.solve_problem(task)
        rng = np.random.default_rng(PROBE_SEED)
        x0 = task.sample_initial(rng, count)
        horizon = task.episode_steps * float(np.mean(task.dt_range))
        t = rng.uniform(0.0, horizon, size=count)
        F = self.solution.A - self.solution.B @ self.solution.K
        X = np.einsum("mij,mj->mi", scipy.linalg.expm(t[:, None, None] * F[None]), x0)
        if task.u_max is None:
            keep = np.ones(count, dtype=bool)
        else:
            keep = lqr.bound_validity(self.solution, x0, task.u_max).valid
        self.states = X[keep]
        self.value = self.solution.value(self.states)
        self.grad = self.solution.grad(self.states)

    def errors(self, algo) -> dict:
        """Relative L2 errors of the learned value and gradient at the probe states, and their
        count (the trajectories on which LQR is the constrained optimum).

        Parameters
        ----------
        algo : Algorithm
            The algorithm whose `value` and `value_grad` are probed.
        """
        if len(self.states) == 0:
            return {"lqr_probe_states": 0}
        dtype = torch.get_default_dtype()
        device = getattr(algo, "device", "cpu")
        x = torch.as_tensor(self.states, dtype=dtype, device=device)
        with torch.no_grad():
            v = algo.value(x).detach().cpu().double().numpy()
        g = algo.value_grad(x).detach().cpu().double().numpy()
        return {
            "lqr_probe_states": len(self.states),
            "value_rel_l2_lqr": float(np.linalg.norm(v - self.value) / np.linalg.norm(self.value)),
            "grad_rel_l2_lqr": float(np.linalg.norm(g - self.grad) / np.linalg.norm(self.grad)),
        }


def lqr_probe(task: Task, count: int) -> LQRProbe | None:
    """The probe for a linear-quadratic task (capabilities.linear_quadratic), None otherwise.

    Parameters
    ----------
    task : Task
        The task being trained.
    count : int
        The probe's trajectories (train.probe_states).
    """
    if not task.capabilities.linear_quadratic:
        return None
    assert isinstance(task, LinearQuadraticProblem)  # what the capability declares
    return LQRProbe(task, count)
