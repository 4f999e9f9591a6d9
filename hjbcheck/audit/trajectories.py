"""Optimal trajectories x*(t), u*(t) from a batch of initial states, by the method that holds.

The method per initial state is hjbcheck.groundtruth.plan's, the same choice as the ground
truth's (the trajectories only need the whole path rather than the value at x0):

- "lqr" (a linear-quadratic problem, LQR valid along the whole trajectory): the exact optimal
  closed loop x(t) = exp((A - BK) t) x0, u = -Kx.
- "closed_form": the optimal closed loop x' = f(x, u*(x)) integrated with RK4 on a fine grid.
- "trajopt" (the input bound active or not excluded, or any other problem): the CasADi
  trajectory optimum (analytic.trajopt). The clipped law clip(-Kx) is not optimal there.

Trajectories whose solve failed are dropped (and counted), never used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from analytic import trajopt
from analytic.lqr import LQRSolution
from analytic.problem import Problem
from hjbcheck import groundtruth

__all__ = ["CHUNK_ROWS", "OptimalTrajectories", "optimal_trajectories", "tail_time"]

# Trajectories evaluated at once by OptimalTrajectories.at (memory bounded by a chunk).
CHUNK_ROWS = 2048

# RK4 step of the closed-form closed loop; linear interpolation between steps is then accurate
# to ~h^2 |x''| / 8 ~ 1e-6.
_CLOSED_FORM_STEP = 0.005


def tail_time(problem: Problem, tolerance: float = 1e-3) -> float:
    """Time after which the discounted optimal trajectory weighs less than `tolerance`.

    Along the (linearised) LQR closed loop the discounted gradient decays at least at the rate
    rho + decay rate of A - BK; ln(1/tolerance) over that rate.
    """
    rate = problem.rho + max(trajopt.linearised_lqr(problem).decay_rate, 0.0)
    return float(np.log(1.0 / tolerance) / rate)


@dataclass
class OptimalTrajectories:
    """Optimal trajectories of a batch of initial states, evaluable at any time in [0, horizon].

    Attributes
    ----------
    x0 : ndarray (J, n)
        Initial states of the kept trajectories.
    method : ndarray (J,) of str
        "lqr", "trajopt" or "closed_form".
    horizon : float
    dropped : int
        Initial states whose trajectory could not be obtained (failed trajectory optimisation).
    """

    x0: np.ndarray
    method: np.ndarray
    horizon: float
    dropped: int
    _lqr_rows: np.ndarray  # (J,) bool: the row's path is the LQR closed loop
    _grid_rows: np.ndarray  # (J,) int: the row's path in _grid, -1 if none
    _lqr: LQRSolution | None = None
    _grid: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # t (K,), x, u (J', K, .)

    def __len__(self):
        return self.x0.shape[0]

    def at(self, times: np.ndarray, rows=None) -> tuple[np.ndarray, np.ndarray]:
        """States (J', K, n) and controls (J', K, m) at times (K,) (or (J', K), one per row)."""
        rows = np.arange(len(self)) if rows is None else np.asarray(rows)
        times = np.asarray(times, dtype=float)
        times = np.broadcast_to(times, (rows.size, times.shape[-1]))
        if np.any(times < 0) or np.any(times > self.horizon * (1 + 1e-12)):
            raise ValueError(f"times must lie in [0, {self.horizon}]")
        n = self.x0.shape[1]
        k = times.shape[1]
        X = np.zeros((rows.size, k, n))
        m = self._control_dim
        U = np.zeros((rows.size, k, m))
        if self._lqr is not None:
            closed = self._lqr.A - self._lqr.B @ self._lqr.K
            lqr_rows = np.flatnonzero(self._lqr_rows[rows])
            # CHUNK_ROWS rows at a time: the exponentials of a chunk are (rows, K, n, n).
            for lo in range(0, lqr_rows.size, CHUNK_ROWS):
                sel = lqr_rows[lo:lo + CHUNK_ROWS]
                # exp(Acl t) once per distinct time (rows usually share their times), batched in
                # torch, whose matrix_exp is far faster on stacks than scipy's.
                t_unique, where = np.unique(times[sel], return_inverse=True)
                E = _expm_stack(t_unique[:, None, None] * closed)[where.reshape(sel.size, k)]
                X[sel] = np.einsum("jkab,jb->jka", E, self.x0[rows[sel]])
                U[sel] = -X[sel] @ self._lqr.K.T
        if self._grid is not None:
            t, grid_x, grid_u = self._grid
            sel = np.flatnonzero(self._grid_rows[rows] >= 0)
            for j in sel:  # one np.interp per (trajectory, coordinate): K points each
                g = self._grid_rows[rows[j]]
                X[j] = np.stack([np.interp(times[j], t, grid_x[g, :, i]) for i in range(n)], -1)
                U[j] = np.stack([np.interp(times[j], t, grid_u[g, :, i]) for i in range(m)], -1)
        return X, U

    @property
    def _control_dim(self) -> int:
        if self._lqr is not None:
            return int(self._lqr.K.shape[0])
        assert self._grid is not None
        return int(self._grid[2].shape[2])


def _expm_stack(M: np.ndarray) -> np.ndarray:
    """Matrix exponentials of a stack (K, n, n), float64."""
    import torch

    return torch.linalg.matrix_exp(torch.as_tensor(M, dtype=torch.float64)).numpy()


def _closed_form_loop(problem, X0, horizon):
    steps = int(np.ceil(horizon / _CLOSED_FORM_STEP))
    h = horizon / steps
    t = np.linspace(0.0, horizon, steps + 1)
    X = np.zeros((X0.shape[0], steps + 1, X0.shape[1]))
    X[:, 0] = X0

    def rhs(x):
        return problem.dynamics(x, problem.control(x))

    x = X0.copy()
    for s in range(steps):
        k1 = rhs(x)
        k2 = rhs(x + 0.5 * h * k1)
        k3 = rhs(x + 0.5 * h * k2)
        k4 = rhs(x + h * k3)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        X[:, s + 1] = x
    U = np.asarray(problem.control(X.reshape(-1, X0.shape[1]))).reshape(X0.shape[0], steps + 1, -1)
    return t, X, U


def optimal_trajectories(problem: Problem, X0: np.ndarray, horizon: float,
                         trajopt_options: dict | None = None,
                         processes: int = 1) -> OptimalTrajectories:
    """Optimal trajectories from X0 (J, n) over [0, horizon], method chosen per initial state.

    Parameters
    ----------
    problem : Problem
    X0 : ndarray (J, n)
    horizon : float
    trajopt_options : dict, optional
        Keyword options of analytic.trajopt.solve (its horizon is set to `horizon`).
    processes : int
        Worker processes for trajectory optimisation.
    """
    X0 = np.atleast_2d(np.asarray(X0, dtype=float))
    J = X0.shape[0]
    chosen = groundtruth.plan(problem, X0, "auto")
    method = chosen.method.astype("<U11")
    keep = np.ones(J, dtype=bool)
    lqr_rows = method == "lqr"
    grid_rows = np.full(J, -1)
    grid = None
    # plan gives every state the closed form or none (it is a property of the problem).
    closed = np.flatnonzero(method == "closed_form")
    rest = np.flatnonzero(method == "trajopt")
    if closed.size:
        grid = _closed_form_loop(problem, X0[closed], horizon)
        grid_rows[closed] = np.arange(closed.size)
    elif rest.size:
        options = groundtruth.check_options(trajopt_options)
        options["horizon"] = horizon
        groundtruth.check_problem(problem, casadi=True)
        # groundtruth.TRAJOPT_CHUNK initial states per solve: a solve holds its states' whole
        # solutions (and orders them by nearest neighbours, quadratic in its batch) until it
        # returns; the trajectories on the shared grid t are all that is kept of each chunk.
        xs, us = [], []
        for lo in range(0, rest.size, groundtruth.TRAJOPT_CHUNK):
            part = rest[lo:lo + groundtruth.TRAJOPT_CHUNK]
            res = trajopt.solve(problem, X0[part], processes=processes, **options)
            xs.append(res.x)
            us.append(res.u)
            keep[part[~res.ok]] = False
        grid = (res.t, np.concatenate(xs), np.concatenate(us))
        grid_rows[rest] = np.arange(rest.size)
    kept = np.flatnonzero(keep)
    return OptimalTrajectories(
        x0=X0[kept], method=method[kept], horizon=float(horizon), dropped=int(J - kept.size),
        _lqr_rows=lqr_rows[kept], _grid_rows=grid_rows[kept],
        _lqr=chosen.lqr if lqr_rows.any() else None, _grid=grid,
    )
