"""`audit_critic`: the whole audit of a critic (and optionally its policy and models) as one call.

The command `hjbcheck audit RUN.pt` is this function applied to a loaded run; users call it on
critics that hjbcheck did not train. See hjbcheck/audit/__init__.py for what each part measures.
"""

from __future__ import annotations

import dataclasses
import time
from contextlib import contextmanager

import numpy as np
from threadpoolctl import threadpool_limits

from analytic.problem import LinearQuadraticProblem, Problem, ProblemError
from hjbcheck import groundtruth, tasks
from hjbcheck.audit import contraction as vgi
from hjbcheck.audit import dt_sweep, metrics
from hjbcheck.audit.callables import BatchFunction, accepts_dt, require_finite
from hjbcheck.audit.records import Skipped
from hjbcheck.audit.reference import (
    ReferenceSettings,
    apply_override,
    build_reference,
    default_slice_dims,
)
from hjbcheck.audit.residual_map import hjb_residual, residual_summary, slice_grid
from hjbcheck.audit.result import AuditResult
from hjbcheck.audit.sections import (
    AUDITED,
    PRIMARY,
    Audit,
    AuditSettings,
    ContractionSection,
    CriticSection,
    DtSweepSection,
    FixedPointRow,
    FixedPointSection,
    GradientMetrics,
    GradientSection,
    GroundTruthSection,
    LearnedResidualSection,
    LogNorm,
    ModelMetrics,
    ModelSection,
    ModulusCurve,
    PolicyMetrics,
    PolicySection,
    RandomDtReturn,
    ResidualSection,
    ResidualStats,
    RolloutHow,
    RunSource,
    SelfCheck,
    SliceMaps,
    SliceSummary,
    SweepCurve,
    TaskSection,
    TruthCoverage,
    ValueMetrics,
    ValueSection,
    Verdict,
    coordinate_names,
)
from hjbcheck.audit.verdict import evaluate, resolve_thresholds
from hjbcheck.groundtruth import GroundTruth
from hjbcheck.support import provenance
from hjbcheck.support.errors import UserError

__all__ = ["DEFAULT_DT_GRID", "audit_critic"]

DEFAULT_DT_GRID = (0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3)
_MIN_STATES = 16
# States per call of a critic, policy, model or the true model. Autograd keeps a call's graph
# (every layer's activations, every RK substep of the true model) for all of its rows until the
# backward pass, so one call on all states made an audit's memory grow with --states; rows are
# independent (hjbcheck.audit.callables), so calls on chunks give the same numbers.
CHUNK_STATES = 4096


class _Timer:
    """Wall seconds per audit part."""

    def __init__(self):
        self.seconds = {}

    @contextmanager
    def part(self, name):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0


def _in_chunks(fn, args):
    """fn(*args) evaluated CHUNK_STATES rows at a time, the outputs (arrays, or tuples or dicts
    of arrays) concatenated along the rows."""
    count = np.shape(args[0])[0]
    if count <= CHUNK_STATES:
        return fn(*args)
    parts = [fn(*(np.asarray(a)[lo:lo + CHUNK_STATES] for a in args))
             for lo in range(0, count, CHUNK_STATES)]
    if isinstance(parts[0], tuple):
        return tuple(np.concatenate(p) for p in zip(*parts))
    if isinstance(parts[0], dict):
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return np.concatenate(parts)


def _jacobians(task, X, U) -> dict:
    """task.jacobians in chunks (CasADi's outputs pass through a Python list of floats)."""
    return _in_chunks(task.jacobians, (X, U))


class _Chunked:
    """A BatchFunction (`__call__`, `value_and_jacobian`) called on chunks of CHUNK_STATES rows:
    memory bounded by the chunk, not the batch."""

    def __init__(self, fn: BatchFunction):
        self.fn = fn
        self.kind = fn.kind
        self.differentiation = fn.differentiation

    def __call__(self, *args) -> np.ndarray:
        return _in_chunks(self.fn, args)

    def value_and_jacobian(self, *args) -> tuple[np.ndarray, np.ndarray]:
        return _in_chunks(self.fn.value_and_jacobian, args)


class _Models:
    """The learned models behind one interface: next_state, rate, reward (BatchFunctions)."""

    def __init__(self, models, probe_x, probe_u, probe_dt, device):
        if isinstance(models, (tuple, list)) and len(models) == 2:
            dynamics, reward = models
        else:
            dynamics = reward = models
        for obj, attr in ((dynamics, "next_state"), (dynamics, "rate"), (reward, "reward")):
            if not callable(getattr(obj, attr, None)):
                raise UserError(
                    f"models must have next_state(x, u, dt), rate(x, u, dt) and reward(x, u) "
                    f"(or be a (dynamics, reward) pair); {type(obj).__name__} has no {attr}()"
                )
        dt = np.full(probe_x.shape[0], probe_dt)
        n = probe_x.shape[1]
        self.next_state = _Chunked(BatchFunction(dynamics.next_state, "dynamics model",
                                                 (probe_x, probe_u, dt), device, outputs=n))
        self.rate = _Chunked(BatchFunction(dynamics.rate, "dynamics model rate",
                                           (probe_x, probe_u, dt), device, outputs=n))
        self.reward = _Chunked(BatchFunction(reward.reward, "reward model", (probe_x, probe_u),
                                             device, outputs=1))

    @property
    def differentiation(self) -> str:
        return self.next_state.differentiation


class _Policy:
    """act(x, dt) -> clipped joint action (numpy), for policies with or without a dt input."""

    def __init__(self, policy, task, probe_x, device):
        self.takes_dt = accepts_dt(policy)
        dt = np.full(probe_x.shape[0], float(np.mean(task.dt_range)))
        probe = (probe_x, dt) if self.takes_dt else (probe_x,)
        self.fn = _Chunked(BatchFunction(policy, "policy", probe, device,
                                         outputs=task.action_dim))
        self.task = task

    def __call__(self, x, dt):
        dt = np.broadcast_to(np.asarray(dt, dtype=float), (x.shape[0],))
        u = self.fn(x, dt) if self.takes_dt else self.fn(x)
        return self.task.clip_action(np.asarray(u, dtype=float).reshape(x.shape[0], -1))


@contextmanager
def _one_thread():
    """BLAS and torch on one CPU thread for the duration of the audit (restored afterwards).

    Every matrix of an audit is small (states of a few dozen dimensions, networks of width
    ~128, batches of a few thousand): extra threads only add synchronisation, and on a loaded
    machine that makes scipy's expm and torch's linear layers 25 to 100 times slower.
    """
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        torch.set_num_threads(previous)


def _check_task(task) -> Problem:
    if isinstance(task, str):
        task = tasks.make(task)
    if not isinstance(task, tasks.Task):
        raise UserError(f"task must be an hjbcheck task (a Problem) or a task name, got "
                        f"{type(task).__name__}")
    if not task.capabilities.ground_truth or not isinstance(task, Problem):
        raise UserError(f"no analytic ground truth for environment task {task.name!r}; "
                        "`hjbcheck audit RUN.pt` gives its Monte-Carlo audit "
                        "(hjbcheck.audit.monte_carlo)")
    return task


def _check_settings(task, states, dt_grid, slice_dims):
    if int(states) < _MIN_STATES:
        raise UserError(f"states must be >= {_MIN_STATES}, got {states}")
    grid = tuple(sorted({float(d) for d in (DEFAULT_DT_GRID if dt_grid is None else dt_grid)}))
    if not grid or any(not (np.isfinite(d) and d > 0) for d in grid):
        raise UserError(f"the dt grid must be positive numbers, got {list(dt_grid)}")
    dims = default_slice_dims(task) if slice_dims is None else tuple(int(d) for d in slice_dims)
    if len(dims) != 2 or dims[0] == dims[1] or not all(0 <= d < task.state_dim for d in dims):
        raise UserError(
            f"slice dims must be two different coordinates in 0..{task.state_dim - 1}, got "
            f"{list(slice_dims)}"
        )
    return grid, dims


def _how(distribution, count, seed, method) -> dict:
    """The Sampled fields: over which states, how many, seed, method."""
    return {"distribution": distribution, "count": int(count), "seed": int(seed),
            "method": method}


def _valid_methods(truth: GroundTruth) -> dict:
    """{ground-truth method: valid states}: the states a metric over `truth` is measured on."""
    names, counts = np.unique(np.asarray(truth.method[truth.valid], dtype=str),
                              return_counts=True)
    return {str(k): int(c) for k, c in zip(names, counts)}


def _valid_how(name, truth: GroundTruth, seed) -> dict:
    """The Sampled fields of a metric over the valid states of a distribution: their count and
    methods, and how many states were excluded."""
    valid = int(truth.valid.sum())
    return {**_how(name, valid, seed, _valid_methods(truth)), "excluded": len(truth) - valid}


def _true_jacobians(true_next, X, U, dt):
    """dx'/dx of the exact one-step map at (X, U, dt): (M, n, n)."""
    dts = np.broadcast_to(np.asarray(dt, float), (X.shape[0],))
    return true_next.value_and_jacobian(X, U, dts)[1]


def _residual_stats(residual, reward, **how) -> ResidualStats:
    return ResidualStats(**residual_summary(residual, reward), **how)


def _gt_self_check(task, ref) -> SelfCheck:
    """Does the ground truth solve the task's own HJB equation? Plus the solvers' own figures."""
    by_dist = {}
    for name, truth in {**ref.distributions, "slice": ref.slice_truth}.items():
        v = truth.valid
        X, U = truth.states[v], truth.control[v]
        r = np.asarray(task.reward(X, U), dtype=float)
        f = np.asarray(task.dynamics(X, U), dtype=float)
        res = hjb_residual(task.rho, truth.value[v], truth.grad[v], f, r)
        by_dist[name] = _residual_stats(res, r)
    # The check reads the worst distribution: every ground truth the audit uses must hold.
    worst = max(by_dist, key=lambda k: _nan_low(by_dist[k].rel_mean_abs))
    care: float | None | Skipped = Skipped("not a linear-quadratic task")
    if isinstance(task, LinearQuadraticProblem):
        from analytic import lqr

        care = metrics.finite_or_none(lqr.solve_problem(task).care_residual)
    methods = np.concatenate([t.method for t in ref.distributions.values()])
    valid = np.concatenate([t.valid for t in ref.distributions.values()])
    is_to = methods == "trajopt"
    return SelfCheck(
        by_distribution=by_dist,
        hjb_residual=dataclasses.replace(by_dist[worst], distribution=worst),
        care_residual=care,
        trajopt_states=int(is_to.sum()),
        trajopt_ok_fraction=(metrics.finite_or_none(valid[is_to].mean())
                             if is_to.any() else None),
    )


def _nan_low(x):
    """Sort key: None (not finite) above every number."""
    return np.inf if x is None else x


def _ground_truth_section(task, ref, self_check) -> GroundTruthSection:
    dists = {}
    for name, truth in {**ref.distributions, "slice": ref.slice_truth}.items():
        dists[name] = TruthCoverage(n_states=len(truth),
                                    valid_fraction=metrics.finite_or_none(truth.valid.mean()),
                                    method=truth.method_counts(),
                                    valid_by_method=_valid_methods(truth))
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
        self_check=self_check,
        cache=ref.meta.get("cache"),
        uncached_cost_s=ref.meta.get("cost_s"),
        all_states_method=ref.meta.get("ground_truth_methods"),
    )


def _critic_on(critic, X, states: str) -> tuple[np.ndarray, np.ndarray]:
    """The critic's V (M,) and grad V (M, n) at X, both finite (else one line saying where)."""
    V, G = critic.value_and_jacobian(X)
    V, G = V.reshape(-1), G.reshape(X.shape)
    require_finite(V, "critic", states, X)
    require_finite(G, "critic's gradient", states, X)
    return V, G


def _value_gradient(critic, ref, seed) -> tuple[ValueSection, GradientSection]:
    values, gradients = {}, {}
    for name, truth in ref.distributions.items():
        v = truth.valid
        V, G = _critic_on(critic, truth.states[v], f"{name} states")
        how = _valid_how(name, truth, seed)
        values[name] = ValueMetrics(**metrics.value_errors(V, truth.value[v]), **how)
        gradients[name] = GradientMetrics(**metrics.gradient_errors(G, truth.grad[v]), **how,
                                          differentiation=critic.differentiation)
    return (ValueSection(by_distribution=values, primary=PRIMARY),
            GradientSection(by_distribution=gradients, primary=PRIMARY))


def audit_critic(critic, task, policy=None, models=None, *, states: int = 512, seed: int = 0,
                 thresholds: dict | None = None, dt_grid=None, slice_dims=None,
                 slice_resolution: int = 31, cache_dir=None, cache: bool = True,
                 device="cpu", timings: bool = True, ground_truth=None,
                 compare: dict | None = None, processes: int = 1,
                 source: str | RunSource | None = None,
                 ground_truth_options: dict | None = None) -> AuditResult:
    """Audit a critic against ground truth: value, gradient, policy, HJB residual, models, VGI.

    Parameters
    ----------
    critic : torch.nn.Module or callable
        V on a state batch (M, n) -> (M,) or (M, 1), numpy or torch. Torch outputs connected to
        the input are differentiated by autograd, others by central differences.
    task : Problem or str
        The task (or a registered task name).
    policy : callable, optional
        The deterministic joint action, policy(x, dt) -> u (M, m) (or policy(x)). Without it
        the policy errors and the dt sweep are skipped, and the residual uses u*.
    models : object or (dynamics, reward) pair, optional
        Learned models with next_state(x, u, dt), rate(x, u, dt) and reward(x, u). Without
        them only the true-model parts are audited.
    states : int
        States per distribution ("trajectory" and "box").
    seed : int
        Seeds the states, the dt draws and the rollouts.
    thresholds : dict, optional
        {check key: number}, replacing defaults (hjbcheck.audit.verdict.CHECKS lists the keys).
    dt_grid : sequence of float, optional
        Decision intervals of the contraction table, the fixed-point check and the dt sweep
        (default 0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3).
    slice_dims : (int, int), optional
        Coordinates of the 2-D maps (default: the first two positions, velocities at 0).
    slice_resolution : int
        Grid points per slice axis.
    cache_dir : path, optional
        Ground-truth cache directory (default $HJBCHECK_CACHE or ~/.cache/hjbcheck).
    cache : bool
        Read and write the ground-truth cache.
    device : str
        Torch device for inputs of callables that are not modules with parameters.
    timings : bool
        Record wall seconds per part in the result.
    ground_truth : object, optional
        Replace the ground-truth numbers by this solution's value(X), grad(X), control(X) (e.g.
        an analytic.lqr.LQRSolution); the self-check judges it like any ground truth.
    compare : dict, optional
        {label: policy} of other policies for the dt sweep (e.g. a MADDPG baseline).
    processes : int
        Worker processes for trajectory optimisation.
    source : str or RunSource, optional
        Where the critic came from, for the report: a description, or the RunSource of the run
        file it was loaded from (hjbcheck.audit.sections.RunSource.of(path, run)), whose run,
        algorithm, seed and steps audit.json's critic section then names as keys of their own.
        Default: the critic's type name.
    ground_truth_options : dict, optional
        Options of the trajectory-optimisation ground truth (analytic.trajopt.solve): horizon,
        intervals, degree, tol, max_iter, terminal_share_max, max_horizon_factor, stretch,
        warm_start (hjbcheck.groundtruth.check_options; an unknown key is a UserError). They
        enter the ground-truth cache key.

    Returns
    -------
    AuditResult
    """
    with _one_thread():
        return _audit(critic, task, policy, models, states=states, seed=seed,
                      thresholds=thresholds, dt_grid=dt_grid, slice_dims=slice_dims,
                      slice_resolution=slice_resolution, cache_dir=cache_dir, cache=cache,
                      device=device, timings=timings, ground_truth=ground_truth,
                      compare=compare, processes=processes, source=source,
                      ground_truth_options=ground_truth_options)


def _audit(critic, task, policy, models, *, states, seed, thresholds, dt_grid, slice_dims,
           slice_resolution, cache_dir, cache, device, timings, ground_truth, compare,
           processes, source, ground_truth_options) -> AuditResult:
    timer = _Timer()
    t_start = time.perf_counter()
    task = _check_task(task)
    grid, dims = _check_settings(task, states, dt_grid, slice_dims)
    limits = resolve_thresholds(thresholds)
    if int(slice_resolution) < 3:
        raise UserError(f"slice resolution must be >= 3, got {slice_resolution}")
    gt_options = groundtruth.check_options(ground_truth_options)
    settings = ReferenceSettings(states=int(states), seed=int(seed), slice_dims=dims,
                                 slice_resolution=int(slice_resolution), dt_grid=grid,
                                 trajopt_options=tuple(sorted(gt_options.items())))
    # The user's functions are tried on two initial states before any ground truth is computed,
    # so that a critic, policy or model that cannot run fails at once.
    probe_x = task.sample_initial(np.random.default_rng(seed), 2)
    probe_u = np.zeros((2, task.action_dim))
    dt_policy = float(np.mean(task.dt_range))
    true_next = _Chunked(BatchFunction(_true_model(task).next_state, "true model",
                                       (probe_x, probe_u, np.full(2, dt_policy)), "cpu"))
    critic_fn = _Chunked(BatchFunction(critic, "critic", (probe_x,), device, outputs=1))
    pol = None if policy is None else _Policy(policy, task, probe_x, device)
    mod = None if models is None else _Models(models, probe_x, probe_u, dt_policy, device)
    compare_fns = {label: _Policy(p, task, probe_x, device)
                   for label, p in dict(compare or {}).items()}

    with timer.part("ground_truth"):
        try:
            ref = build_reference(task, settings, cache=cache, cache_dir=cache_dir,
                                  processes=processes)
        except ProblemError as exc:
            raise UserError(f"no ground truth for task {task.name!r}: {exc}") from None
        if ground_truth is not None:
            ref = apply_override(ref, ground_truth)
    traj = ref.distributions["trajectory"]
    if not traj.valid.any():
        raise UserError("no trajectory state has valid ground truth; nothing to compare with")

    with timer.part("ground_truth_check"):
        self_check = _gt_self_check(task, ref)
    cfg = AuditSettings(states=int(states), seed=int(seed), dt_grid=grid, slice_dims=dims,
                        slice_resolution=int(slice_resolution), policy_dt=dt_policy,
                        device=str(device), cache=bool(cache), horizon=ref.horizon,
                        episode_time=ref.episode_time)
    ground = _ground_truth_section(task, ref, self_check)

    with timer.part("value_gradient"):
        value, gradient = _value_gradient(critic_fn, ref, cfg.seed)

    with timer.part("policy"):
        policy_section = _policy_section(task, ref, pol, cfg)

    with timer.part("hjb_residual"):
        residual, maps = _residual_section(task, ref, critic_fn, pol, mod, cfg)

    with timer.part("model"):
        model = _model_section(task, ref, pol, mod, true_next, cfg.seed)

    with timer.part("vgi_contraction"):
        contraction = _contraction_section(task, ref, pol, mod, true_next, cfg)

    with timer.part("dt_sweep"):
        sweep = _sweep_section(task, ref, pol, compare_fns, cfg, policy_section)

    audit = Audit(
        hjbcheck_version=_version(),
        hjbcheck_source=provenance.source_commit(),
        task=_task_section(task),
        critic=_critic_section(critic, critic_fn, source),
        settings=cfg, ground_truth=ground, value=value, gradient=gradient,
        policy=policy_section, hjb_residual=residual, model=model,
        vgi_contraction=contraction, dt_sweep=sweep,
        verdict=Verdict(passed=False, failed=[], checks=[], thresholds=limits),
    )
    audit.verdict = evaluate(audit, limits)  # the checks read the sections built above
    timer.seconds["total"] = time.perf_counter() - t_start
    if timings:
        audit.timings = {k: round(v, 4) for k, v in timer.seconds.items()}
    return AuditResult(audit, maps)


def _version() -> str:
    import importlib.metadata

    try:
        return importlib.metadata.version("hjbcheck")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _true_model(task):
    from hjbcheck.algorithms.networks import TrueModel

    return TrueModel(task, substeps=16)


def _critic_section(critic, critic_fn, source) -> CriticSection:
    how = {"differentiation": critic_fn.differentiation, "input": critic_fn.kind}
    if isinstance(source, RunSource):
        return CriticSection(source=source.line, **how, **source.keys())
    return CriticSection(source=source or type(critic).__name__, **how)


def _task_section(task) -> TaskSection:
    return TaskSection(
        name=task.name,
        state_dim=task.state_dim,
        action_dims=list(task.action_dims),
        n_agents=task.n_agents,
        rho=task.rho,
        dt_range=list(task.dt_range),
        u_max=None if task.u_max is None else task.u_max.tolist(),
        params=groundtruth.task_params(task),
        coordinates=coordinate_names(task.state_dim, task.n_agents),
    )


def _policy_section(task, ref, pol, cfg: AuditSettings) -> PolicySection | Skipped:
    if pol is None:
        return Skipped("no policy given")
    by_dist = {}
    for name, truth in ref.distributions.items():
        v = truth.valid
        U = pol(truth.states[v], cfg.policy_dt)
        require_finite(U, "policy", f"{name} states", truth.states[v])
        by_dist[name] = PolicyMetrics(**metrics.policy_errors(U, truth.control[v]),
                                      **_valid_how(name, truth, cfg.seed))
    rows = _initial_rows(ref)
    x0 = ref.distributions[PRIMARY].states[rows]
    opt = ref.distributions[PRIMARY].value[rows]
    ret = dt_sweep.policy_return(task, pol, x0, cfg.horizon, None, cfg.seed)
    return PolicySection(
        by_distribution=by_dist, primary=PRIMARY, dt=cfg.policy_dt, takes_dt=pol.takes_dt,
        return_=metrics.finite_or_none(np.mean(ret)),
        optimal_return=metrics.finite_or_none(np.mean(opt)),
        return_gap=dt_sweep.return_gap(ret, opt),
        return_how=RolloutHow(
            **_how(f"initial states of the {PRIMARY} distribution", rows.size, cfg.seed,
                   "simulated rollouts, dt ~ U(task.dt_range) per step, zero-order hold"),
            horizon=cfg.horizon, optimal="mean V*(x0) (continuous-time optimum)"),
    )


def _initial_rows(ref):
    """Initial states with valid ground truth (the rollouts' starting points)."""
    rows = ref.initial_rows
    return rows[ref.distributions[PRIMARY].valid[rows]]


def _residual_section(task, ref, critic_fn, pol, mod, cfg: AuditSettings
                      ) -> tuple[ResidualSection, SliceMaps]:
    action = (f"policy(x, dt={cfg.policy_dt:g})" if pol is not None
              else "u*(x) (ground truth)")
    true_stats, learned_stats = {}, {}

    def residuals(truth: GroundTruth, name: str):
        v = truth.valid
        X = truth.states[v]
        U = truth.control[v] if pol is None else pol(X, cfg.policy_dt)
        V, G = _critic_on(critic_fn, X, f"{name} states")
        r = np.asarray(task.reward(X, U), dtype=float)
        res = hjb_residual(task.rho, V, G, np.asarray(task.dynamics(X, U), dtype=float), r)
        res_l = r_l = None
        if mod is not None:
            zero = np.zeros(X.shape[0])
            r_l = mod.reward(X, U).reshape(-1)
            res_l = hjb_residual(task.rho, V, G, mod.rate(X, U, zero).reshape(X.shape), r_l)
        return v, G, res, r, res_l, r_l

    for name, truth in ref.distributions.items():
        _, _, res, r, res_l, r_l = residuals(truth, name)
        true_stats[name] = _residual_stats(res, r, distribution=name, seed=cfg.seed,
                                           method="true f and r")
        if mod is not None:
            learned_stats[name] = _residual_stats(
                res_l, r_l, distribution=name, seed=cfg.seed,
                method="learned rate f(x, u, dt=0) and reward")
    learned: LearnedResidualSection | Skipped = (
        LearnedResidualSection(by_distribution=learned_stats, primary=PRIMARY)
        if mod is not None else Skipped("no models given"))

    # The slice maps: residual (true / learned model), the value and gradient errors.
    st = ref.slice_truth
    res_n = int(cfg.slice_resolution)
    v, G, res, r, res_l, _ = residuals(st, "slice")
    V = critic_fn(st.states[v]).reshape(-1)

    def on_grid(values):
        full = np.full(len(st), np.nan)
        full[v] = values
        return slice_grid(full, res_n)

    def rms(a):
        scale = float(np.sqrt(np.mean(np.sum(a.reshape(a.shape[0], -1) ** 2, axis=1))))
        return scale if scale > 0 else 1.0

    err = np.linalg.norm(G - st.grad[v], axis=1) / rms(st.grad[v])
    v_err = np.abs(V - st.value[v]) / rms(st.value[v])
    primary = ref.distributions[PRIMARY]
    maps = SliceMaps(axes=ref.slice_axes, dims=cfg.slice_dims, residual_true=on_grid(res),
                     residual_learned=None if res_l is None else on_grid(res_l),
                     gradient_error=on_grid(err), value_error=on_grid(v_err),
                     region=primary.states[primary.valid][:, list(cfg.slice_dims)])

    def largest(a):
        return metrics.finite_or_none(a[np.isfinite(a)].max()) if np.isfinite(a).any() else None

    summary = SliceSummary(
        dims=list(cfg.slice_dims),
        resolution=res_n,
        valid_fraction=metrics.finite_or_none(v.mean()),
        max_abs_true=metrics.finite_or_none(np.max(np.abs(res))),
        max_abs_learned=(metrics.finite_or_none(np.max(np.abs(res_l)))
                         if res_l is not None else None),
        gradient_error_max=largest(err),
        gradient_error_scale="|grad V - grad V*| / rms |grad V*| over the slice",
        other_coordinates=0.0,
        value_error_max=largest(v_err),
        value_error_scale="|V - V*| / rms |V*| over the slice",
    )
    return ResidualSection(by_distribution=true_stats, primary=PRIMARY, action=action,
                           learned_model=learned, slice=summary), maps


def _model_section(task, ref, pol, mod, true_next, seed) -> ModelSection | Skipped:
    if mod is None:
        return Skipped("no models given")
    by_dist = {}
    rng = np.random.default_rng(seed + 1)
    eye = np.eye(task.state_dim)[None]
    checked = ("dynamics model", "dynamics model's Jacobian", "reward model",
               "reward model's gradient", "dynamics model rate")
    errors = ("dynamics", "next_state", "rate", "jacobian", "reward", "reward_grad")

    def per_chunk(X, U, dt):
        """The squared norms of rel_l2 (they add over chunks) and each checked output's
        non-finite rows (NaN or inf per row, 0 where finite) of a chunk of states."""
        xn, Jt = true_next.value_and_jacobian(X, U, dt)
        xn = xn.reshape(X.shape)
        xn_l, Jl = mod.next_state.value_and_jacobian(X, U, dt)
        xn_l = xn_l.reshape(X.shape)
        r = np.asarray(task.reward(X, U), dtype=float)
        r_l, r_x_l = mod.reward.value_and_jacobian(X, U)
        r_l, r_x_l = r_l.reshape(-1), r_x_l.reshape(X.shape)
        r_x = np.asarray(task.jacobians(X, U)["r_x"], dtype=float).reshape(X.shape)
        f = np.asarray(task.dynamics(X, U), dtype=float)
        f_l = mod.rate(X, U, np.zeros(X.shape[0])).reshape(X.shape)
        out = {f"bad.{label}": _non_finite_rows(values)
               for label, values in zip(checked, (xn_l, Jl, r_l, r_x_l, f_l))}
        pairs = ((xn_l - X, xn - X), (xn_l, xn), (f_l, f), (Jl - eye, Jt - eye), (r_l, r),
                 (r_x_l, r_x))
        for key, (pred, true) in zip(errors, pairs):
            out[f"sq.{key}"] = metrics.squared_norms(pred, true)[None]
        return out

    for name, truth in ref.distributions.items():
        X = truth.states[truth.valid]
        dt = rng.uniform(task.dt_range[0], task.dt_range[1], size=X.shape[0])
        U = truth.control[truth.valid] if pol is None else pol(X, dt)
        parts = _in_chunks(per_chunk, (X, U, dt))
        for label in checked:
            require_finite(parts[f"bad.{label}"], label, f"{name} states", X)
        rel = {k: metrics.finite_or_none(metrics.rel_l2_from(parts[f"sq.{k}"].sum(axis=0)))
               for k in errors}
        by_dist[name] = ModelMetrics(
            dynamics_rel_l2=rel["dynamics"],
            next_state_rel_l2=rel["next_state"],
            rate_rel_l2=rel["rate"],
            jacobian_rel_l2=rel["jacobian"],
            reward_rel_l2=rel["reward"],
            reward_grad_rel_l2=rel["reward_grad"],
            **_how(name, X.shape[0], seed,
                   "policy actions (u* without a policy), dt ~ U(task.dt_range)"),
            excluded=len(truth) - X.shape[0],
        )
    return ModelSection(by_distribution=by_dist, primary=PRIMARY,
                        differentiation=mod.differentiation)


def _non_finite_rows(values) -> np.ndarray:
    """Per row: NaN where a number of the row is NaN, inf where one is infinite, else 0 (what
    require_finite reads, for a check after the chunks)."""
    rows = np.asarray(values, dtype=float).reshape(np.shape(values)[0], -1)
    return np.where(np.isnan(rows).any(axis=1), np.nan,
                    np.where(np.isfinite(rows).all(axis=1), 0.0, np.inf))


def _contraction_states(ref, pol, dt_policy):
    X, U = [], []
    for truth in ref.distributions.values():
        v = truth.valid
        X.append(truth.states[v])
        U.append(truth.control[v] if pol is None else pol(truth.states[v], dt_policy))
    return np.concatenate(X), np.concatenate(U)


def _curve(grid, moduli, label: str) -> ModulusCurve:
    return ModulusCurve(**vgi.modulus_summary(grid, moduli), map=label)


def _contraction_section(task, ref, pol, mod, true_next, cfg: AuditSettings
                         ) -> ContractionSection:
    grid = cfg.dt_grid
    X, U = _contraction_states(ref, pol, cfg.policy_dt)
    eye = np.eye(task.state_dim)[None]

    def per_state(Xc, Uc):
        """||f_x||_2, mu_2(f_x) and the moduli per dt of a chunk: (M,) numbers only, so that no
        (M, n, n) Jacobian of all states is ever held."""
        f_x = task.jacobians(Xc, Uc)["f_x"]
        out = {"L_f": np.linalg.norm(f_x, ord=2, axis=(1, 2)), "mu": vgi.log_norm(f_x)}
        for k, dt in enumerate(grid):
            out[f"true.{k}"] = vgi.contraction_modulus(
                _true_jacobians(true_next, Xc, Uc, dt), task.rho, dt)
            out[f"first.{k}"] = vgi.contraction_modulus(eye + dt * f_x, task.rho, dt)
            if mod is not None:
                Jl = mod.next_state.value_and_jacobian(Xc, Uc, np.full(Xc.shape[0], dt))[1]
                out[f"learned.{k}"] = vgi.contraction_modulus(Jl, task.rho, dt)
        return out

    rows = _in_chunks(per_state, (X, U))
    L_f = float(np.max(rows["L_f"]))
    mu = rows["mu"]
    holds = bool(task.rho > mu.max())
    true_mod = [rows[f"true.{k}"] for k in range(len(grid))]
    first_mod = [rows[f"first.{k}"] for k in range(len(grid))]
    learned_mod = [rows[f"learned.{k}"] for k in range(len(grid))] if mod is not None else []
    learned: ModulusCurve | Skipped = (_curve(grid, learned_mod, "learned next_state")
                                       if mod is not None else Skipped("no models given"))
    in_range = [i for i, dt in enumerate(grid) if task.dt_range[0] <= dt <= task.dt_range[1]]
    learned_max: float | None | Skipped = Skipped("no models given")
    if isinstance(learned, ModulusCurve):
        in_range_max = [learned.max[i] for i in in_range]
        learned_max = (Skipped("no grid dt in the task's dt range") if not in_range_max
                       else None if None in in_range_max
                       else max(m for m in in_range_max if m is not None))
    return ContractionSection(
        dt_grid=list(grid),
        true=_curve(grid, true_mod, "exact one-step map"),
        first_order=_curve(grid, first_mod, "I + f_x dt"),
        learned=learned,
        paper_bound=[metrics.finite_or_none(b) for b in vgi.paper_bound(L_f, task.rho, grid)],
        lipschitz_f=L_f,
        log_norm=LogNorm(mu2_max=metrics.finite_or_none(mu.max()), rho=task.rho,
                         condition_holds=holds, meaning=vgi.log_norm_meaning(holds)),
        learned_max_in_dt_range=learned_max,
        fixed_point=_fixed_point(task, ref, mod, true_next, cfg.seed),
        **_how(" + ".join(ref.distributions), X.shape[0], cfg.seed,
               "spectral norm; actions: " + ("policy" if pol is not None else "u*")),
    )


def _fixed_point(task, ref, mod, true_next, seed) -> FixedPointSection:
    """The VGI fixed point along optimal trajectories, per dt, against grad V*."""
    rows = []
    task_dt = float(np.mean(task.dt_range))
    for path in ref.fixed_point:
        J, K, n = path.states.shape
        X = path.states.reshape(-1, n)
        U = path.controls.reshape(J * K, -1)
        dts = np.full(X.shape[0], path.dt)
        decay = np.exp(-task.rho * path.dt)
        valid = path.truth.valid.reshape(J, -1)
        g_true = path.truth.grad.reshape(J, -1, n)
        models = [("true", true_next, lambda X, U: _jacobians(task, X, U)["r_x"])]
        if mod is not None:
            models.append(("learned", mod.next_state,
                           lambda X, U: mod.reward.value_and_jacobian(X, U)[1].reshape(X.shape)))
        errors = {}
        for label, step_fn, reward_grad in models:
            Jac = step_fn.value_and_jacobian(X, U, dts)[1].reshape(J, K, n, n)
            A = decay * np.swapaxes(Jac, 2, 3)
            b = reward_grad(X, U).reshape(J, K, n) * path.dt
            g = vgi.vgi_fixed_point(A, b)[:, path.compare]
            errors[f"{label}_rel_l2"] = metrics.finite_or_none(
                metrics.rel_l2(g[valid], g_true[valid]))
        rows.append(FixedPointRow(dt=path.dt, steps=K, trajectories=J, **errors))
    out = FixedPointSection(
        by_dt=rows,
        **_how(f"optimal trajectories (the first of the {PRIMARY} distribution)",
               sum(int(p.truth.valid.sum()) for p in ref.fixed_point), seed,
               "backward sweep g_k = r_x dt + e^{-rho dt} (dx'/dx)' g_{k+1}, g_K = 0"),
        horizon=ref.horizon,
        compared_in=[0.0, ref.episode_time])
    if rows:
        nearest = min(rows, key=lambda e: abs(e.dt - task_dt))
        out.task_dt = nearest.dt
        out.true_rel_l2_at_task_dt = nearest.true_rel_l2
        if mod is not None:
            out.learned_rel_l2_at_task_dt = nearest.learned_rel_l2
    return out


def _sweep_section(task, ref, pol, compare_fns, cfg: AuditSettings,
                   policy_section: PolicySection | Skipped) -> DtSweepSection | Skipped:
    if pol is None and not compare_fns:
        return Skipped("no policy given")
    rows = _initial_rows(ref)
    x0 = ref.distributions[PRIMARY].states[rows]
    opt = ref.distributions[PRIMARY].value[rows]

    labelled = ([] if pol is None else [(AUDITED, pol)]) + list(compare_fns.items())
    acts = [act for _, act in labelled]
    if isinstance(task, LinearQuadraticProblem):
        # The LQR law under the same hold: what sampling alone costs an optimal feedback.
        from analytic import lqr

        solution = lqr.solve_problem(task)
        acts.append(lambda x, dt: task.clip_action(solution.control(x)))
    # One batched rollout per dt for all policies: the simulator's cost is per step.
    fixed = [dt_sweep.policy_returns(task, acts, x0, cfg.horizon, dt, cfg.seed)
             for dt in cfg.dt_grid]

    def curve(k: int, random_dt: RandomDtReturn | None = None) -> SweepCurve:
        if random_dt is None:
            r = dt_sweep.policy_return(task, acts[k], x0, cfg.horizon, None, cfg.seed)
            random_dt = RandomDtReturn(mean_return=metrics.finite_or_none(np.mean(r)),
                                       return_gap=dt_sweep.return_gap(r, opt))
        ret = [per_dt[k] for per_dt in fixed]
        return SweepCurve(mean_return=[metrics.finite_or_none(np.mean(r)) for r in ret],
                          return_gap=[dt_sweep.return_gap(r, opt) for r in ret],
                          random_dt=random_dt)

    curves = {}
    for k, (label, _) in enumerate(labelled):
        # the policy section ran the audited policy's random-dt rollout (same seed, states)
        curves[label] = curve(k, RandomDtReturn(mean_return=policy_section.return_,
                                                return_gap=policy_section.return_gap)
                              if label == AUDITED and isinstance(policy_section, PolicySection)
                              else None)
    lqr_law: SweepCurve | Skipped = (curve(len(labelled)) if len(acts) > len(labelled)
                                     else Skipped("not a linear-quadratic task"))
    return DtSweepSection(
        dt_grid=list(cfg.dt_grid),
        mean_optimal_return=metrics.finite_or_none(np.mean(opt)),
        policies=curves,
        lqr_law=lqr_law,
        random_dt_range=list(task.dt_range),
        **_how(f"initial states of the {PRIMARY} distribution", rows.size, cfg.seed,
               "simulated rollouts, zero-order hold, fixed dt per rollout"),
        horizon=cfg.horizon,
    )
