"""`audit_critic`: the whole audit of a critic (and optionally its policy and models) as one call.

The command `hjbcheck audit RUN.pt` is this function applied to a loaded run; users call it on
critics that hjbcheck did not train. This module only orchestrates: it checks the arguments
(`AuditOptions`), tries the user's functions (hjbcheck.audit.callables.Audited), builds the
reference (hjbcheck.audit.reference), runs each section's builder, which lives beside its maths
(hjbcheck/audit/__init__.py lists them), and the verdict.

A section builder takes (task, ref, fns, cfg): the task (a Problem), its reference data
(hjbcheck.audit.reference.Reference), what is audited (hjbcheck.audit.callables.Audited) and the
audit's settings (hjbcheck.audit.sections.AuditSettings, audit.json's settings section); it
returns its typed section, or Skipped where what it measures was not given.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from analytic.problem import Problem, ProblemError
from hjbcheck import groundtruth, tasks
from hjbcheck.audit import accuracy, contraction, dt_sweep, residual_map
from hjbcheck.audit.callables import Audited
from hjbcheck.audit.reference import (
    Reference,
    ReferenceSettings,
    apply_override,
    build_reference,
    default_slice_dims,
    ground_truth_section,
)
from hjbcheck.audit.result import AuditResult
from hjbcheck.audit.sections import (
    Audit,
    AuditSettings,
    CriticSection,
    RunSource,
    TaskSection,
    Verdict,
)
from hjbcheck.audit.verdict import evaluate, resolve_thresholds
from hjbcheck.support import provenance
from hjbcheck.support.errors import UserError

__all__ = ["DEFAULT_DT_GRID", "AuditOptions", "audit_critic"]

DEFAULT_DT_GRID = (0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3)
_MIN_STATES = 16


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
                        "(hjbcheck.audit.environment.monte_carlo)")
    return task


@dataclass(frozen=True, kw_only=True)
class AuditOptions:
    """How to audit: audit_critic's settings, checked against the task (`checked`).

    Attributes
    ----------
    states, seed, slice_resolution, cache_dir, cache, device, timings, processes
        As audit_critic takes them.
    limits : dict
        {check key: threshold}: the defaults with audit_critic's `thresholds` applied.
    dt_grid : tuple of float
        The dt grid, sorted and without repeats.
    slice_dims : (int, int)
        The slice's coordinates (the task's default where none were given).
    ground_truth_options : dict
        The trajectory-optimisation options, checked (hjbcheck.groundtruth.check_options).
    """

    states: int
    seed: int
    limits: dict
    dt_grid: tuple[float, ...]
    slice_dims: tuple[int, int]
    slice_resolution: int
    cache_dir: Any
    cache: bool
    device: Any
    timings: bool
    processes: int
    ground_truth_options: dict

    @classmethod
    def checked(cls, task: Problem, *, states, seed, thresholds, dt_grid, slice_dims,
                slice_resolution, cache_dir, cache, device, timings, processes,
                ground_truth_options) -> AuditOptions:
        """The options of an audit of `task`; a UserError (one line) for a bad one.

        Parameters
        ----------
        task : Problem
            The audited task (its state dimension bounds the slice's coordinates).
        states, seed, thresholds, dt_grid, slice_dims, slice_resolution
            audit_critic's arguments of these names.
        cache_dir, cache, device, timings, processes, ground_truth_options
            audit_critic's arguments of these names.
        """
        if int(states) < _MIN_STATES:
            raise UserError(f"states must be >= {_MIN_STATES}, got {states}")
        grid = tuple(sorted({float(d) for d in (DEFAULT_DT_GRID if dt_grid is None
                                                else dt_grid)}))
        if not grid or any(not (np.isfinite(d) and d > 0) for d in grid):
            raise UserError(f"the dt grid must be positive numbers, got {list(dt_grid)}")
        dims = (default_slice_dims(task) if slice_dims is None
                else tuple(int(d) for d in slice_dims))
        if len(dims) != 2 or dims[0] == dims[1] or not all(0 <= d < task.state_dim
                                                           for d in dims):
            raise UserError(
                f"slice dims must be two different coordinates in 0..{task.state_dim - 1}, "
                f"got {list(slice_dims)}"
            )
        limits = resolve_thresholds(thresholds)
        if int(slice_resolution) < 3:
            raise UserError(f"slice resolution must be >= 3, got {slice_resolution}")
        return cls(states=int(states), seed=int(seed), limits=limits, dt_grid=grid,
                   slice_dims=(dims[0], dims[1]), slice_resolution=int(slice_resolution),
                   cache_dir=cache_dir, cache=bool(cache), device=device,
                   timings=bool(timings), processes=processes,
                   ground_truth_options=groundtruth.check_options(ground_truth_options))

    def reference_settings(self) -> ReferenceSettings:
        """What the reference data (and their cache entry) depend on."""
        return ReferenceSettings(
            states=self.states, seed=self.seed, slice_dims=self.slice_dims,
            slice_resolution=self.slice_resolution, dt_grid=self.dt_grid,
            trajopt_options=tuple(sorted(self.ground_truth_options.items())))

    def settings(self, task: Problem, ref: Reference) -> AuditSettings:
        """audit.json's settings section, which every section builder reads."""
        return AuditSettings(states=self.states, seed=self.seed, dt_grid=self.dt_grid,
                             slice_dims=self.slice_dims,
                             slice_resolution=self.slice_resolution,
                             policy_dt=float(np.mean(task.dt_range)), device=str(self.device),
                             cache=self.cache, horizon=ref.horizon,
                             episode_time=ref.episode_time)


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
        task = _check_task(task)
        options = AuditOptions.checked(
            task, states=states, seed=seed, thresholds=thresholds, dt_grid=dt_grid,
            slice_dims=slice_dims, slice_resolution=slice_resolution, cache_dir=cache_dir,
            cache=cache, device=device, timings=timings, processes=processes,
            ground_truth_options=ground_truth_options)
        # The user's functions are tried on two initial states before any ground truth is
        # computed, so that a critic, policy or model that cannot run fails at once.
        fns = Audited.probe(task, critic, policy, models, compare, device, options.seed)
        return _audit(task, fns, options, ground_truth=ground_truth,
                      critic=CriticSection.of(source, critic, fns.critic))


def _audit(task: Problem, fns: Audited, options: AuditOptions, *, ground_truth,
           critic: CriticSection) -> AuditResult:
    timer = _Timer()
    t_start = time.perf_counter()
    with timer.part("ground_truth"):
        try:
            ref = build_reference(task, options.reference_settings(), cache=options.cache,
                                  cache_dir=options.cache_dir, processes=options.processes)
        except ProblemError as exc:
            raise UserError(f"no ground truth for task {task.name!r}: {exc}") from None
        if ground_truth is not None:
            ref = apply_override(ref, ground_truth)
    if not ref.distributions["trajectory"].valid.any():
        raise UserError("no trajectory state has valid ground truth; nothing to compare with")

    with timer.part("ground_truth_check"):
        self_check = residual_map.self_check(task, ref)
    cfg = options.settings(task, ref)

    with timer.part("value_gradient"):
        value, gradient = accuracy.value_gradient_sections(ref, fns, cfg)

    with timer.part("policy"):
        policy = accuracy.policy_section(task, ref, fns, cfg)

    with timer.part("hjb_residual"):
        residual, maps = residual_map.residual_section(task, ref, fns, cfg)

    with timer.part("model"):
        model = accuracy.model_section(task, ref, fns, cfg)

    with timer.part("vgi_contraction"):
        vgi = contraction.contraction_section(task, ref, fns, cfg)

    with timer.part("dt_sweep"):
        sweep = dt_sweep.sweep_section(task, ref, fns, cfg, policy)

    audit = Audit(
        hjbcheck_version=_version(),
        hjbcheck_source=provenance.source_commit(),
        task=TaskSection.of(task),
        critic=critic,
        settings=cfg, ground_truth=ground_truth_section(task, ref, self_check), value=value,
        gradient=gradient, policy=policy, hjb_residual=residual, model=model,
        vgi_contraction=vgi, dt_sweep=sweep,
        verdict=Verdict(passed=False, failed=[], checks=[], thresholds=options.limits),
    )
    audit.verdict = evaluate(audit, options.limits)  # the checks read the sections built above
    timer.seconds["total"] = time.perf_counter() - t_start
    if options.timings:
        audit.timings = {k: round(v, 4) for k, v in timer.seconds.items()}
    return AuditResult(audit, maps)


def _version() -> str:
    import importlib.metadata

    try:
        return importlib.metadata.version("hjbcheck")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"
