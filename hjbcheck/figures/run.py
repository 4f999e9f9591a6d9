"""The per-run figures: learned critics and policies against the ground truth, side by side.

What `hjbcheck figures` draws for runs of one task, and what paper_figs/ regenerates the
paper's coupled-oscillator figures with:

- value contours: V and |grad_x V| over a 2-D slice of the state box (two coordinates, the
  others 0), the ground truth first and each run beside it, one colour scale per row;
- value differences: V - V* and |grad V - grad V*| on the same slice, one scale per row;
- gradient surfaces: dV/dx_i along one optimal trajectory, over (decision step, component);
- dt sweeps: mean discounted return against a fixed decision interval dt (rollouts of the
  runs' policies, or the dt_sweep sections of their audit.json files).

The ground truth is hjbcheck.groundtruth.compute's ("auto": LQR where the input bound stays
inactive along the optimal trajectory, trajectory optimisation elsewhere, a closed form where
the task has one; "lqr": blank where the bound is active). States where it is not valid stay
blank (NaN) and leave the errors.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from matplotlib.ticker import MaxNLocator

from analytic import lqr
from analytic.problem import LinearQuadraticProblem
from hjbcheck import groundtruth
from hjbcheck.audit import figures as audit_figures
from hjbcheck.audit.sections import AUDITED, DtSweepSection, SweepCurve, coordinate_names
from hjbcheck.support import plotting
from hjbcheck.support.errors import UserError
from hjbcheck.tasks import Simulator

__all__ = [
    "DT_GRID",
    "LQR_LAW",
    "ContourData",
    "DtSweep",
    "SurfaceData",
    "audits_of_one_task",
    "check_numbers",
    "check_same_task",
    "contour_data",
    "critic_on",
    "difference_figure",
    "dt_sweep_figure",
    "dt_sweep_from_audits",
    "dt_sweep_from_runs",
    "gradient_surface_figure",
    "optimal_trajectory",
    "policy_on",
    "rel_l2",
    "slice_states",
    "surface_data",
    "truth_at",
    "value_contours_figure",
]

LQR_LAW = "LQR law clip(-Kx), same hold"
DT_GRID = (0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.5)
LEVELS = 15  # contour levels per row
TRUTH_SOURCES = {"lqr": "LQR", "auto": "LQR + trajopt"}


# --------------------------------------------------------------------------------------------
# Runs, critics and the ground truth
# --------------------------------------------------------------------------------------------


def check_same_task(params: dict, where: dict) -> None:
    """UserError unless every {label: task params} is the same task (one figure compares
    critics of one task); `where` names each label's file."""
    first = next(iter(params))
    for label, p in params.items():
        if p != params[first]:
            raise UserError(f"{where[label]} is of another task (or other task parameters) than "
                            f"{where[first]}; runs drawn together must be of one task")


def critic_on(run, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The run's learned V (M,) and grad V (M, n) at the states X (M, n), as numpy float64."""
    X = np.asarray(X, dtype=float)
    with torch.no_grad():
        value = run.algo.value(X)
    grad = run.algo.value_grad(X)
    return _numpy(value), _numpy(grad)


def policy_on(run):
    """The run's deterministic policy as act(x (M, n), dt (M,)) -> u (M, m), numpy float64."""

    def act(x, dt):
        with torch.no_grad():
            return _numpy(run.algo.policy(np.asarray(x, dtype=float), np.asarray(dt, dtype=float)))

    return act


def _numpy(t) -> np.ndarray:
    return t.detach().cpu().double().numpy()


def truth_at(task, X: np.ndarray, method: str = "auto", processes: int = 1):
    """Ground truth V* (M,), grad V* (M, n), u* (M, m) and validity (M,) at X; NaN where not
    valid (method "lqr": where the input bound is active along the optimal trajectory)."""
    if not task.capabilities.analytic_dynamics:
        raise UserError(f"task {task.name!r} has no analytic ground truth (an environment task)")
    if method not in TRUTH_SOURCES:
        raise UserError(f"ground truth {method!r}: choose lqr or auto")
    truth = groundtruth.compute(task, X, method=method, processes=processes)
    valid = np.asarray(truth.valid, dtype=bool)
    return (np.where(valid, truth.value, np.nan), np.where(valid[:, None], truth.grad, np.nan),
            np.where(valid[:, None], truth.control, np.nan), valid)


def rel_l2(estimate: np.ndarray, truth: np.ndarray, valid: np.ndarray) -> float:
    """||estimate - truth|| / ||truth|| over the valid rows (NaN when none is valid)."""
    if not np.any(valid):
        return float("nan")
    diff = np.asarray(estimate)[valid] - np.asarray(truth)[valid]
    return float(np.linalg.norm(diff) / np.linalg.norm(np.asarray(truth)[valid]))


def _names(task) -> list[str]:
    return coordinate_names(task.state_dim, task.n_agents)


# --------------------------------------------------------------------------------------------
# The slice: value contours and differences
# --------------------------------------------------------------------------------------------


def slice_states(task, dims, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """The 2-D slice: coordinates dims over the task's box, all others 0.

    Returns axes (2, R) and the states (R * R, n), row ia * R + ib at (axes[0][ia], axes[1][ib])
    (the layout of the audit's slice).
    """
    i, j = (int(d) for d in dims)
    n = task.state_dim
    if not (0 <= i < n and 0 <= j < n and i != j):
        raise UserError(f"slice dims must be two different coordinates in 0..{n - 1}, got {dims}")
    if resolution < 2:
        raise UserError(f"the slice needs a resolution >= 2, got {resolution}")
    axes = np.stack([np.linspace(task.box_low[i], task.box_high[i], resolution),
                     np.linspace(task.box_low[j], task.box_high[j], resolution)])
    a, b = np.meshgrid(axes[0], axes[1], indexing="ij")
    X = np.zeros((resolution * resolution, n))
    X[:, i], X[:, j] = a.ravel(), b.ravel()
    return axes, X


@dataclass
class ContourData:
    """The slice maps of the ground truth and of each run, (R, R) each, NaN where not valid.

    Attributes
    ----------
    axes : ndarray (2, R)
    dims : (int, int)
    names : (str, str)
        The slice coordinates' names.
    fixed : str
        What the other coordinates are held at.
    source : str
        Where the ground truth came from ("LQR", "LQR + trajopt").
    valid_fraction : float
    valid_count : int
        Slice states with a valid ground truth (those the errors are over).
    value, grad_norm : dict
        {label: V map}, {label: |grad V| map}; the key "truth" is the ground truth.
    value_diff, grad_error : dict
        {label: V - V*}, {label: |grad V - grad V*|} of the runs.
    errors : dict
        {label: {"value_rel_l2", "gradient_rel_l2"}} over the valid slice states.
    """

    axes: np.ndarray
    dims: tuple
    names: tuple
    fixed: str
    source: str
    valid_fraction: float
    valid_count: int
    value: dict = field(default_factory=dict)
    grad_norm: dict = field(default_factory=dict)
    value_diff: dict = field(default_factory=dict)
    grad_error: dict = field(default_factory=dict)
    errors: dict = field(default_factory=dict)


def contour_data(runs: dict, resolution: int, dims=None, ground_truth: str = "auto",
                 processes: int = 1) -> ContourData:
    """The ground truth and the runs' critics ({label: Run}, one task) on the slice."""
    from hjbcheck.audit.reference import default_slice_dims

    task = next(iter(runs.values())).task
    dims = default_slice_dims(task) if dims is None else tuple(int(d) for d in dims)
    axes, X = slice_states(task, dims, resolution)
    value, grad, _, valid = truth_at(task, X, ground_truth, processes)
    shape = (resolution, resolution)
    names = _names(task)
    others = [n for k, n in enumerate(names) if k not in dims]
    data = ContourData(axes=axes, dims=dims, names=(names[dims[0]], names[dims[1]]),
                       fixed=" = ".join(others) + " = 0" if others else "",
                       source=TRUTH_SOURCES[ground_truth], valid_fraction=float(valid.mean()),
                       valid_count=int(valid.sum()))
    data.value["truth"] = value.reshape(shape)
    data.grad_norm["truth"] = np.linalg.norm(grad, axis=1).reshape(shape)
    for label, run in runs.items():
        v, g = critic_on(run, X)
        data.value[label] = v.reshape(shape)
        data.grad_norm[label] = np.linalg.norm(g, axis=1).reshape(shape)
        data.value_diff[label] = (v - value).reshape(shape)
        data.grad_error[label] = np.linalg.norm(g - grad, axis=1).reshape(shape)
        data.errors[label] = {"value_rel_l2": rel_l2(v, value, valid),
                              "gradient_rel_l2": rel_l2(g, grad, valid)}
    return data


def _finite_range(maps) -> tuple[float, float]:
    finite = np.concatenate([np.asarray(m)[np.isfinite(m)] for m in maps])
    if not finite.size:
        return 0.0, 1.0
    lo, hi = float(finite.min()), float(finite.max())
    return (lo, hi) if lo < hi else (lo - 0.5, hi + 0.5)


def _title(ax, text: str, colour) -> None:
    ax.set_title(text, fontsize=9, color=colour)


def _slice_axes(ax, data: ContourData) -> None:
    ax.set_xlabel(data.names[0])
    ax.set_ylabel(data.names[1])
    ax.set_aspect("equal")
    ax.locator_params(nbins=5)


def value_contours_figure(data: ContourData, colours: dict, title: str = ""):
    """Row 1 V, row 2 |grad V|: the ground truth, then each run, one colour scale per row.

    Filled contours on levels shared by the row (the union of the panels' ranges), so a
    critic's scale compares on sight; blank where the ground truth is not valid.
    """
    labels = list(data.value)
    fig = plotting.new_figure(3.6 * len(labels) + 1.0, 6.8)
    grid = fig.subplots(2, len(labels), squeeze=False)
    for row, (quantity, maps) in enumerate((("V", data.value), ("|∇V|", data.grad_norm))):
        levels = np.linspace(*_finite_range(maps.values()), LEVELS)
        for col, label in enumerate(labels):
            ax = grid[row, col]
            values = np.ma.masked_invalid(np.asarray(maps[label], dtype=float)).T
            cs = ax.contourf(data.axes[0], data.axes[1], values, levels=levels, cmap="viridis")
            ax.contour(data.axes[0], data.axes[1], values, levels=levels, colors="k",
                       linewidths=0.3)
            if label == "truth":
                note = (f"ground truth ({data.source})\nvalid on "
                        f"{100 * data.valid_fraction:.0f}% of the slice")
                colour = plotting.TRUTH_COLOUR
            else:
                key = "value_rel_l2" if row == 0 else "gradient_rel_l2"
                note = f"{label}\nrel. L2 error {data.errors[label][key]:.3g}"
                colour = colours[label]
            _title(ax, f"{quantity}: {note}", colour)
            _slice_axes(ax, data)
        bar = fig.colorbar(cs, ax=list(grid[row]), label=quantity, shrink=0.85)
        bar.locator = MaxNLocator(6)
        bar.update_ticks()
    fig.suptitle(_slice_title(data, title), fontsize=9)
    return fig


def difference_figure(data: ContourData, colours: dict, title: str = ""):
    """Row 1 V - V* (diverging, centred at 0), row 2 |grad V - grad V*|, one scale per row."""
    labels = list(data.value_diff)
    fig = plotting.new_figure(3.6 * len(labels) + 1.2, 6.8)
    grid = fig.subplots(2, len(labels), squeeze=False)
    rows = (("V − V*", data.value_diff, True, "value_rel_l2"),
            ("|∇V − ∇V*|", data.grad_error, False, "gradient_rel_l2"))
    for row, (quantity, maps, diverging, key) in enumerate(rows):
        limit = audit_figures.shared_limit(list(maps.values()))
        meshes = []
        for col, label in enumerate(labels):
            ax = grid[row, col]
            meshes.append(audit_figures.slice_map(
                ax, data.axes, maps[label], data.names, "", diverging=diverging, limit=limit))
            _title(ax, f"{quantity}: {label}\nrel. L2 error {data.errors[label][key]:.3g}",
                   colours[label])
        fig.colorbar(meshes[0], ax=list(grid[row]), label=quantity, shrink=0.85)
    fig.suptitle(_slice_title(data, title) + "; blank where the ground truth is not valid",
                 fontsize=9)
    return fig


def _slice_title(data: ContourData, title: str) -> str:
    where = f"slice over {data.names[0]}, {data.names[1]}" + (f"; {data.fixed}" if data.fixed
                                                              else "")
    return f"{title}\n{where}" if title else where


# --------------------------------------------------------------------------------------------
# The gradient along an optimal trajectory
# --------------------------------------------------------------------------------------------


def optimal_trajectory(task, seed: int, steps: int | None = None, ground_truth: str = "auto"
                       ) -> tuple[np.ndarray, np.ndarray]:
    """States (K, n) of one episode under the optimal control u*(x_k) held over each decision
    interval (the simulator's dt draws), from a seeded initial state, and grad V* (K, n) there.

    u* and grad V* are the ground truth's at each state (for a linear-quadratic task with the
    bound inactive, u* = -K x); a state without a valid ground truth is a UserError. One state
    at a time, in this process (a worker pool per state would cost more than it saves).
    """
    steps = task.episode_steps if steps is None else int(steps)
    if steps < 2:
        raise UserError(f"the trajectory needs >= 2 steps, got {steps}")
    sim = Simulator(task, seed=seed)
    x = sim.reset(1)
    states, grads = [], []
    for k in range(steps):
        _, grad, control, valid = truth_at(task, x, ground_truth)
        if not valid[0]:
            raise UserError(f"no valid ground truth ({TRUTH_SOURCES[ground_truth]}) at step {k} "
                            f"of the optimal trajectory from seed {seed}; choose another seed"
                            + (" or the auto ground truth" if ground_truth == "lqr" else ""))
        states.append(x[0])
        grads.append(grad[0])
        if k < steps - 1:
            x = sim.step(x, control).x_next
    return np.array(states), np.array(grads)


@dataclass
class SurfaceData:
    """grad V along one optimal trajectory (K, n) of the ground truth and of each run.

    Attributes
    ----------
    states : ndarray (K, n)
    truth : ndarray (K, n)
    grads : dict
        {label: (K, n)}.
    max_abs_error : dict
        {label: max |grad V - grad V*|} over the steps and components.
    names : list of str
        The components' names.
    seed : int
    source : str
    """

    states: np.ndarray
    truth: np.ndarray
    grads: dict
    max_abs_error: dict
    names: list
    seed: int
    source: str


def surface_data(runs: dict, seed: int = 0, steps: int | None = None,
                 ground_truth: str = "auto") -> SurfaceData:
    """The optimal trajectory, its ground-truth gradient and the runs' gradients on it."""
    task = next(iter(runs.values())).task
    X, truth = optimal_trajectory(task, seed, steps, ground_truth)
    grads = {label: critic_on(run, X)[1] for label, run in runs.items()}
    return SurfaceData(states=X, truth=truth, grads=grads,
                       max_abs_error={k: float(np.max(np.abs(g - truth))) for k, g in grads.items()},
                       names=_names(task), seed=seed, source=TRUTH_SOURCES[ground_truth])


def gradient_surface_figure(data: SurfaceData, colours: dict, title: str = ""):
    """The ground truth's and each run's gradient as side-by-side 3-D surfaces.

    All panels share one z-range (errors show as heights) and one colour scale, the ground
    truth's range, so that its ridges stay visible beside a critic far off.
    """
    panels = {"truth": data.truth, **data.grads}
    fig = plotting.new_figure(5.0 * len(panels), 4.6)
    lo = min(float(np.min(g)) for g in panels.values())
    hi = max(float(np.max(g)) for g in panels.values())
    c_lo, c_hi = float(np.min(data.truth)), float(np.max(data.truth))
    for col, (label, g) in enumerate(panels.items()):
        ax = fig.add_subplot(1, len(panels), col + 1, projection="3d")
        steps, comps = np.meshgrid(np.arange(g.shape[0]), np.arange(g.shape[1]), indexing="ij")
        ax.plot_surface(steps, comps, g, cmap="viridis", vmin=c_lo, vmax=c_hi, linewidth=0.2,
                        edgecolor="k", antialiased=True)
        ax.set_zlim(lo, hi)
        ax.set_xlabel("decision step k")
        ax.set_ylabel("component i")
        ax.set_yticks(np.arange(g.shape[1]), list(data.names))
        ax.set_zlabel("dV/dx_i", labelpad=10)
        letter = "abcdefghijklmnopqrstuvwxyz"[col % 26]
        if label == "truth":
            _title(ax, f"({letter}) ground truth gradient ({data.source})", plotting.TRUTH_COLOUR)
        else:
            _title(ax, f"({letter}) {label} gradient\nmax |error| "
                       f"{data.max_abs_error[label]:.3g}", colours[label])
    where = f"along the optimal trajectory from seed {data.seed} ({len(data.states)} steps)"
    fig.suptitle(f"{title}\n{where}" if title else where, fontsize=9)
    return fig


# --------------------------------------------------------------------------------------------
# Return against the decision interval
# --------------------------------------------------------------------------------------------


@dataclass
class DtSweep:
    """Mean discounted returns per fixed dt, beside the optimum.

    Attributes
    ----------
    dt_grid : list of float
    returns : dict
        {label: mean return per dt (None: a diverged rollout)}.
    random_dt : dict
        {label: mean return under the task's random dt}.
    optimal : float or None
        Mean optimal return V*(x0) over the initial states.
    dt_range : (float, float)
        The task's dt range.
    reference : dict or None
        {label: mean return per dt} of the LQR law clip(-Kx) under the same hold.
    """

    dt_grid: list
    returns: dict
    random_dt: dict
    optimal: float | None
    dt_range: tuple
    reference: dict | None


def dt_sweep_from_runs(runs: dict, dt_grid, states: int, seed: int) -> DtSweep:
    """The sweep from the runs' policies ({label: Run}, one linear-quadratic task), rolled out
    from `states` initial states over the audit's horizon (hjbcheck.audit.dt_sweep)."""
    from hjbcheck.audit import dt_sweep
    from hjbcheck.audit.environment.model_sections import MAX_SWEEP_STEPS
    from hjbcheck.audit.reference import episode_time
    from hjbcheck.audit.trajectories import tail_time

    if states < 1 or any(not (dt > 0) for dt in dt_grid):
        raise UserError("the dt sweep needs >= 1 initial state and positive dt values")
    task = next(iter(runs.values())).task
    if not isinstance(task, LinearQuadraticProblem):
        raise UserError(f"a dt sweep from run files needs a linear-quadratic task (its optimum "
                        f"from LQR), got {task.name!r}; sweep the audit.json instead")
    x0 = task.sample_initial(np.random.default_rng(seed), states)
    optimal, _, _, valid = truth_at(task, x0, "lqr")
    if not valid.all():
        raise UserError(f"the input bound is active along the optimal trajectory of "
                        f"{int((~valid).sum())} initial states; LQR is not their optimal return")
    # The audit's horizon: the episode plus the time after which the optimal tail is negligible.
    horizon = episode_time(task) + tail_time(task)
    dt_grid = sorted(float(dt) for dt in dt_grid)
    if dt_grid[-1] > horizon or horizon / dt_grid[0] > MAX_SWEEP_STEPS:
        raise UserError(f"the dt sweep's dt values must lie in [{horizon / MAX_SWEEP_STEPS:.2g}, "
                        f"{horizon:.3g}] s (at most {MAX_SWEEP_STEPS} steps over the "
                        f"{horizon:.3g} s horizon), got {dt_grid[0]:g}..{dt_grid[-1]:g}")
    returns, random_dt = {}, {}
    for label, run in runs.items():
        act = policy_on(run)
        returns[label] = [float(np.mean(dt_sweep.policy_return(task, act, x0, horizon, dt, seed)))
                          for dt in dt_grid]
        random_dt[label] = float(np.mean(dt_sweep.policy_return(task, act, x0, horizon, None, seed)))
    solution = lqr.solve_problem(task)

    def law(x, dt):
        return task.clip_action(solution.control(x))

    reference = {LQR_LAW: [float(np.mean(dt_sweep.policy_return(task, law, x0, horizon, dt, seed)))
                           for dt in dt_grid]}
    return DtSweep(dt_grid=dt_grid, returns=returns, random_dt=random_dt,
                   optimal=float(np.mean(optimal)), dt_range=tuple(task.dt_range),
                   reference=reference)


def dt_sweep_from_audits(audits: dict, where: dict) -> DtSweep:
    """The sweep read from audits ({label: Audit} of one task, `where` their files): the
    audited policy's curve of each, on one dt grid and one set of initial states."""
    sweeps = {}
    for label, audit in audits.items():
        sweep = audit.dt_sweep
        if not isinstance(sweep, DtSweepSection) or sweep.mean_return is None:
            raise UserError(f"{where[label]}: no dt_sweep with a policy's returns in this "
                            "audit.json")
        grid = check_numbers(sweep.dt_grid, where[label], "dt_grid", none=False)
        returns = check_numbers(sweep.mean_return, where[label], "mean_return")
        if len(returns) != len(grid) or len(check_numbers(sweep.random_dt_range, where[label],
                                                     "random_dt_range", none=False)) != 2:
            raise UserError(f"{where[label]}: malformed dt_sweep (a curve's length is not the "
                            "dt grid's, or the dt range is not two numbers)")
        check_numbers([sweep.mean_optimal_return, sweep.policies[AUDITED].random_dt.mean_return],
                 where[label], "optimal and random-dt returns")
        sweeps[label] = sweep
    first = next(iter(sweeps.values()))
    if any(s.dt_grid != first.dt_grid for s in sweeps.values()):
        raise UserError("the audits swept different dt grids; audit the runs with the same grid")
    if any((s.count, s.seed, s.mean_optimal_return)
           != (first.count, first.seed, first.mean_optimal_return) for s in sweeps.values()):
        raise UserError("the audits swept from different initial states (--states, --seed); "
                        "audit the runs with the same settings")
    reference = None
    if isinstance(first.lqr_law, SweepCurve):
        reference = {LQR_LAW: check_numbers(first.lqr_law.mean_return, where[next(iter(sweeps))],
                                       "lqr_law")}
    return DtSweep(
        dt_grid=list(first.dt_grid),
        returns={label: list(s.mean_return or []) for label, s in sweeps.items()},
        random_dt={label: s.policies[AUDITED].random_dt.mean_return
                   for label, s in sweeps.items()},
        optimal=first.mean_optimal_return,
        dt_range=tuple(first.random_dt_range),
        reference=reference,
    )


def check_numbers(values, where, what: str, none: bool = True) -> list:
    """`values` if it is a list of numbers (None allowed where `none`: a diverged rollout in
    JSON), else a UserError naming the file and the entry."""
    ok = isinstance(values, list) and all((v is None and none) or _number(v) for v in values)
    if not ok:
        raise UserError(f"{where}: malformed dt_sweep ({what} is not a list of numbers)")
    return values


def _number(v) -> bool:
    """A JSON number that a float can hold (JSON's integers have no bound)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False
    try:
        float(v)
    except OverflowError:
        return False
    return True


def dt_sweep_figure(sweep: DtSweep, colours: dict | None = None, title: str | None = None):
    """The sweep drawn by hjbcheck.audit.figures.dt_sweep_figure (the audit's own dt figure)."""
    return audit_figures.dt_sweep_figure(sweep.dt_grid, sweep.returns, sweep.optimal, sweep.random_dt,
                                   sweep.dt_range, sweep.reference, title=title,
                                   colours=colours)


def audits_of_one_task(audits: dict, where: dict) -> None:
    """UserError unless the audits ({label: Audit}) are of one task."""
    check_same_task({label: a.task.params for label, a in audits.items()}, where)

