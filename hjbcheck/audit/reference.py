"""The reference data of an audit: state distributions and the ground truth on them.

Two state distributions, each reported on its own:

- "trajectory": states of the optimal trajectories from the task's initial distribution, at
  t = 0 and at times uniform in [0, T_episode] (T_episode = episode_steps * mean dt), the
  states the task's episodes visit under the optimal policy;
- "box": states uniform in the task's state box.

Besides those, a 2-D "slice" grid (two chosen coordinates over the box, the others 0) for the
maps, and, for the VGI fixed-point check, optimal trajectories sampled at t_k = k dt for each dt
of the grid with the ground truth at a few points of each.

Ground truth at every state comes from hjbcheck.groundtruth.compute (LQR where valid, trajectory
optimisation where the input bound is active or the task is nonlinear, the closed form where
one exists), as hjbcheck.groundtruth.GroundTruth records with the method, validity and status
per state. Everything here is cached (see hjbcheck.audit.cache), keyed by the task's
fingerprint (hjbcheck.groundtruth.fingerprint: its class and its definition), its params()
where it has them, and these settings.

The audit's ground_truth section (`ground_truth_section`) says where the reference came from and
how much of it is valid, with its self-check (hjbcheck.audit.residual_map.self_check).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from analytic.problem import Problem
from hjbcheck import groundtruth
from hjbcheck.audit import cache as audit_cache
from hjbcheck.audit import metrics
from hjbcheck.audit.records import Sampled
from hjbcheck.audit.sections import PRIMARY, GroundTruthSection, SelfCheck, TruthCoverage
from hjbcheck.audit.trajectories import optimal_trajectories, tail_time
from hjbcheck.groundtruth import GroundTruth

__all__ = [
    "Reference",
    "ReferenceSettings",
    "apply_override",
    "build_reference",
    "default_slice_dims",
    "ground_truth_section",
    "valid_how",
    "valid_methods",
]

DISTRIBUTIONS = ("trajectory", "box")


def default_slice_dims(task: Problem) -> tuple[int, int]:
    """The first two position coordinates where the task names them, else coordinates 0 and 1."""
    positions = task.position_dims
    if positions is not None and len(positions) >= 2:
        return int(positions[0]), int(positions[1])
    return 0, min(1, task.state_dim - 1)


@dataclass(frozen=True)
class ReferenceSettings:
    """What the reference data depend on (besides the task); all of it enters the cache key.

    Attributes
    ----------
    states : int
        States per distribution ("trajectory" and "box").
    points_per_trajectory : int
        Trajectory states per initial state (t = 0 and uniform times in [0, T_episode]); the
        trajectory distribution has states // points_per_trajectory initial states.
    seed : int
        Seeds every draw (initial states, times, box states).
    slice_dims : (int, int)
        The two coordinates of the slice; the others are 0.
    slice_resolution : int
        Grid points per slice axis.
    dt_grid : tuple of float
        Decision intervals of the VGI fixed-point check (and of the audit's other dt grids).
    fixed_point_trajectories : int
        Optimal trajectories of the fixed-point check (the first ones of the distribution).
    fixed_point_points : int
        Points per fixed-point trajectory, in [0, T_episode], where it is compared with grad V*.
    method : str
        hjbcheck.groundtruth.compute's method ("auto" picks per state).
    trajopt_options : tuple of (str, value) pairs
        Options of analytic.trajopt.solve (hjbcheck.groundtruth.check_options), as sorted pairs
        (hashable); they reach both the ground truth and the optimal trajectories.
    """

    states: int = 512
    points_per_trajectory: int = 8
    seed: int = 0
    slice_dims: tuple = (0, 1)
    slice_resolution: int = 31
    dt_grid: tuple = (0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3)
    fixed_point_trajectories: int = 8
    fixed_point_points: int = 4
    method: str = "auto"
    trajopt_options: tuple = ()

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["slice_dims"] = list(self.slice_dims)
        d["dt_grid"] = list(self.dt_grid)
        d["trajopt_options"] = dict(self.trajopt_options)
        return d


@dataclass
class FixedPointPath:
    """Optimal trajectories sampled every dt, with the ground truth at the compared points."""

    dt: float
    states: np.ndarray  # (J, K, n) at t_k = k dt
    controls: np.ndarray  # (J, K, m)
    compare: np.ndarray  # (C,) step indices compared with grad V*
    truth: GroundTruth  # at states[:, compare], flattened (J * C, n)


@dataclass
class Reference:
    """All ground-truth data of an audit (see the module docstring)."""

    settings: ReferenceSettings
    distributions: dict  # name -> GroundTruth
    times: np.ndarray  # (M,) times of the trajectory states
    trajectory_id: np.ndarray  # (M,) which initial state each trajectory state came from
    slice_truth: GroundTruth
    slice_axes: np.ndarray  # (2, R)
    fixed_point: list  # of FixedPointPath, one per dt of the grid
    episode_time: float
    horizon: float
    meta: dict = field(default_factory=dict)  # trajectory methods, costs, cache
    override: str | None = None

    @property
    def initial_rows(self) -> np.ndarray:
        """Rows of the trajectory distribution at t = 0 (the initial states)."""
        return np.flatnonzero(self.times == 0.0)


def episode_time(task: Problem) -> float:
    """T_episode = episode_steps * mean dt: the time span of the task's episodes."""
    return float(task.episode_steps * 0.5 * (task.dt_range[0] + task.dt_range[1]))


def _compute(task: Problem, settings: ReferenceSettings, processes: int) -> tuple[dict, dict]:
    cost = {}
    rng = np.random.default_rng(settings.seed)
    t_ep = episode_time(task)
    horizon = t_ep + tail_time(task)
    per = max(1, int(settings.points_per_trajectory))
    n_traj = max(1, settings.states // per)

    t0 = time.perf_counter()
    X0 = task.sample_initial(rng, n_traj)
    trajopt_options = dict(settings.trajopt_options)
    trajs = optimal_trajectories(task, X0, horizon, trajopt_options or None, processes)
    times = np.concatenate([np.zeros((len(trajs), 1)),
                            rng.uniform(0.0, t_ep, size=(len(trajs), per - 1))], axis=1)
    Xt, _ = trajs.at(times)
    cost["trajectories"] = time.perf_counter() - t0

    arrays = {"trajectory.times": times.reshape(-1),
              "trajectory.id": np.repeat(np.arange(len(trajs)), per),
              "trajectory.states": Xt.reshape(-1, task.state_dim),
              "box.states": task.sample_box(rng, settings.states)}

    i, j = settings.slice_dims
    res = int(settings.slice_resolution)
    axes = np.stack([np.linspace(task.box_low[i], task.box_high[i], res),
                     np.linspace(task.box_low[j], task.box_high[j], res)])
    grid = np.zeros((res * res, task.state_dim))
    a, b = np.meshgrid(axes[0], axes[1], indexing="ij")  # grid row = ia * res + ib
    grid[:, i], grid[:, j] = a.ravel(), b.ravel()
    arrays["slice.states"] = grid
    arrays["slice.axes"] = axes

    t0 = time.perf_counter()
    rows = np.arange(min(settings.fixed_point_trajectories, len(trajs)))
    for k, dt in enumerate(settings.dt_grid):
        steps = int(np.floor(horizon / dt + 1e-9))
        Xp, Up = trajs.at(np.arange(steps + 1) * dt, rows)
        compare = np.unique(np.round(np.linspace(0.0, t_ep, settings.fixed_point_points) / dt)
                            ).astype(int)
        compare = compare[compare <= steps]
        arrays[f"fixed_point.{k}.states"] = Xp
        arrays[f"fixed_point.{k}.controls"] = Up
        arrays[f"fixed_point.{k}.compare"] = compare
        arrays[f"fixed_point.{k}.truth.states"] = Xp[:, compare].reshape(-1, task.state_dim)
    cost["trajectories"] += time.perf_counter() - t0

    # One ground-truth call for every state of the reference (one NLP build for trajopt).
    t0 = time.perf_counter()
    prefixes = ["trajectory", "box", "slice",
                *(f"fixed_point.{k}.truth" for k in range(len(settings.dt_grid)))]
    parts = [arrays[f"{p}.states"] for p in prefixes]
    truth = groundtruth.compute(task, np.concatenate(parts), method=settings.method,
                                trajopt_options=trajopt_options, processes=processes)
    edges = np.cumsum([0] + [x.shape[0] for x in parts])
    for p, lo, hi in zip(prefixes, edges[:-1], edges[1:]):
        arrays.update(truth.take(slice(lo, hi)).arrays(p))
    cost["ground_truth"] = time.perf_counter() - t0

    names, counts = np.unique(trajs.method, return_counts=True)
    meta = {
        "episode_time": t_ep,
        "horizon": horizon,
        "trajectories": {
            "initial_states": int(n_traj),
            "kept": len(trajs),
            "dropped": trajs.dropped,
            "method": {str(k): int(c) for k, c in zip(names, counts)},
        },
        "cost_s": cost,
        "ground_truth_methods": truth.method_counts(),
        "ground_truth_info": {k: v for k, v in truth.info.items() if k != "task"},
    }
    return arrays, meta


def _from_arrays(settings, arrays, meta) -> Reference:
    paths = []
    for k, dt in enumerate(settings.dt_grid):
        paths.append(FixedPointPath(
            dt=float(dt),
            states=arrays[f"fixed_point.{k}.states"],
            controls=arrays[f"fixed_point.{k}.controls"],
            compare=arrays[f"fixed_point.{k}.compare"],
            truth=GroundTruth.from_arrays(arrays, f"fixed_point.{k}.truth"),
        ))
    return Reference(
        settings=settings,
        distributions={name: GroundTruth.from_arrays(arrays, name) for name in DISTRIBUTIONS},
        times=arrays["trajectory.times"],
        trajectory_id=arrays["trajectory.id"],
        slice_truth=GroundTruth.from_arrays(arrays, "slice"),
        slice_axes=arrays["slice.axes"],
        fixed_point=paths,
        episode_time=float(meta["episode_time"]),
        horizon=float(meta["horizon"]),
        meta=meta,
    )


def build_reference(task: Problem, settings: ReferenceSettings, cache: bool = True,
                    cache_dir=None, processes: int = 1) -> Reference:
    """The reference data, from the cache when an entry for these settings exists.

    Returns a Reference whose meta["cache"] says "hit", "miss" (computed and written) or
    "off", with the entry's key and path, what the key is built from ("keyed_by": the task's
    class and definition fingerprint, plus "params" where the task has params()), and
    meta["cost_s"] what computing it took.
    """
    identity = groundtruth.fingerprint(task)  # also checks the task's definition (UserError)
    params = groundtruth.task_params(task)
    key_settings = {"task": {**identity, "params": params}, "reference": settings.to_dict()}
    key = audit_cache.cache_key(key_settings)
    root = audit_cache.cache_root(cache_dir)
    keyed_by = ("class, definition fingerprint and params()" if params is not None else
                "class and definition fingerprint (the task has no params())")
    about = {"key": key, "keyed_by": keyed_by, "task_class": identity["class"],
             "fingerprint": identity["definition_sha256"][:16],
             "ground_truth_options": dict(settings.trajopt_options)}
    if cache:
        entry = audit_cache.load(root, key)
        if entry is not None:
            arrays, meta = entry
            ref = _from_arrays(settings, arrays, meta)
            ref.meta["cache"] = {"status": "hit", **about, "dir": str(root)}
            return ref
    arrays, meta = _compute(task, settings, processes)
    if cache:
        audit_cache.save(root, key, arrays, {**meta, "settings": key_settings})
    ref = _from_arrays(settings, arrays, meta)
    ref.meta["cache"] = {"status": "miss" if cache else "off", **about,
                         "dir": str(root) if cache else None}
    return ref


def _override_truth(truth: GroundTruth, ground_truth) -> GroundTruth:
    return groundtruth.from_solution(ground_truth, truth.states, "override", "given by the caller")


def apply_override(ref: Reference, ground_truth) -> Reference:
    """The reference with its ground-truth numbers replaced by a caller's solution.

    `ground_truth` has value(X) (M,), grad(X) (M, n) and control(X) (M, m), e.g. an
    analytic.lqr.LQRSolution. The states stay those of the task's own optimal trajectories;
    only the numbers compared against change, and the audit's ground-truth self-check (the HJB
    residual of the ground truth under the task's dynamics, reward and rho) judges them.
    """
    paths = [FixedPointPath(p.dt, p.states, p.controls, p.compare,
                            _override_truth(p.truth, ground_truth)) for p in ref.fixed_point]
    return Reference(
        settings=ref.settings,
        distributions={k: _override_truth(v, ground_truth) for k, v in ref.distributions.items()},
        times=ref.times, trajectory_id=ref.trajectory_id,
        slice_truth=_override_truth(ref.slice_truth, ground_truth), slice_axes=ref.slice_axes,
        fixed_point=paths, episode_time=ref.episode_time, horizon=ref.horizon,
        meta=dict(ref.meta), override=type(ground_truth).__name__,
    )


def valid_methods(truth: GroundTruth) -> dict:
    """{ground-truth method: valid states}: the states a metric over `truth` is measured on."""
    names, counts = np.unique(np.asarray(truth.method[truth.valid], dtype=str),
                              return_counts=True)
    return {str(k): int(c) for k, c in zip(names, counts)}


def valid_how(name: str, truth: GroundTruth, seed: int) -> dict:
    """The Sampled fields of a metric over the valid states of a distribution: their count and
    methods, and how many states were excluded.

    Parameters
    ----------
    name : str
        The distribution's name.
    truth : GroundTruth
        The ground truth on its states.
    seed : int
        The audit's seed.
    """
    valid = int(truth.valid.sum())
    return {**Sampled.how(name, valid, seed, valid_methods(truth)),
            "excluded": len(truth) - valid}


def ground_truth_section(task: Problem, ref: Reference, check: SelfCheck
                         ) -> GroundTruthSection:
    """Where the reference came from, how much of it is valid per distribution, its check.

    Parameters
    ----------
    task : Problem
        The audited task.
    ref : Reference
        The reference data.
    check : SelfCheck
        The ground truth's own HJB residual (hjbcheck.audit.residual_map.self_check).
    """
    dists = {}
    for name, truth in {**ref.distributions, "slice": ref.slice_truth}.items():
        dists[name] = TruthCoverage(n_states=len(truth),
                                    valid_fraction=metrics.finite_or_none(truth.valid.mean()),
                                    method=truth.method_counts(),
                                    valid_by_method=valid_methods(truth))
    settings = ref.settings
    return GroundTruthSection(
        method=("override:" + ref.override) if ref.override else "auto",
        by_distribution=dists,
        primary=PRIMARY,
        state_distributions={
            "trajectory": (f"optimal trajectories from {ref.meta['trajectories']['kept']} initial "
                           f"states of the task's initial box, at t = 0 and "
                           f"{settings.points_per_trajectory - 1} uniform times in "
                           f"[0, {ref.episode_time:.4g}]"),
            "box": f"uniform in the state box {task.box_low.tolist()}..{task.box_high.tolist()}",
        },
        trajectories=ref.meta["trajectories"],
        seed=settings.seed,
        self_check=check,
        cache=ref.meta.get("cache"),
        uncached_cost_s=ref.meta.get("cost_s"),
        all_states_method=ref.meta.get("ground_truth_methods"),
    )
