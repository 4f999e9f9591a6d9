"""The audit result as typed sections: one dataclass per audit.json section, with to_json/from_json.

`Audit` holds one section per key of audit.json (docs/audit-json.md); every section
writes itself with `to_json()` and reads itself back with `from_json()`, so audit.json is written
and read in one place (`read_audit` for files). The key paths of schema "hjbcheck.audit/1" are
kept as they were; sections only gained keys.

Sections measured on the state distributions ("trajectory", "box") keep one metrics record per
distribution in `by_distribution` and name their primary distribution explicitly (`primary`,
PRIMARY by default): the distribution the verdict checks and the summary lead with. In JSON the
primary distribution's metrics are also written at the section's top level (the /1 layout,
`value.rel_l2` beside `value.by_distribution.trajectory.rel_l2`); reading ignores that copy.

A section that was not measured (no policy, no models) is `Skipped(reason)`, {"skipped": reason}
in JSON. A scalar that a run may lack (the learned-model fixed point without models) is an
optional field: left out of the JSON while it holds its default, a Skipped. How records are
written and read (field order, optional fields, unions) is hjbcheck.audit.records.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from hjbcheck import groundtruth
from hjbcheck.audit.records import (
    OPTIONAL,
    Document,
    PerDistribution,
    Record,
    Sampled,
    Skipped,
    json_key,
)

__all__ = [
    "AUDITED",
    "PRIMARY",
    "SCHEMA",
    "Audit",
    "AuditSettings",
    "CheckOutcome",
    "ComparedRun",
    "ContractionSection",
    "CriticSection",
    "DtSweepSection",
    "FixedPointRow",
    "FixedPointSection",
    "GradientMetrics",
    "GradientSection",
    "GroundTruthSection",
    "LearnedResidualSection",
    "LogNorm",
    "ModelMetrics",
    "ModelSection",
    "ModulusCurve",
    "PolicyMetrics",
    "PolicySection",
    "RandomDtReturn",
    "ResidualSection",
    "ResidualStats",
    "RolloutHow",
    "RunSource",
    "SelfCheck",
    "SliceSummary",
    "SweepCurve",
    "TaskSection",
    "TruthCoverage",
    "ValueMetrics",
    "ValueSection",
    "Verdict",
    "coordinate_names",
    "read_audit",
]

SCHEMA = "hjbcheck.audit/1"
PRIMARY = "trajectory"  # the distribution that the checks read (the states episodes visit)
AUDITED = "audited"  # the dt sweep's label of the audited policy


def _primary() -> Any:
    return json_key("distribution", default=PRIMARY)


# --- per-distribution metrics -------------------------------------------------------------------

@dataclass(kw_only=True)
class ValueMetrics(Sampled):
    """V against V* over one distribution's states with valid ground truth."""

    rel_l2: float | None
    max_abs: float | None
    mean_abs: float | None


@dataclass(kw_only=True)
class GradientMetrics(Sampled):
    """grad V against grad V* (cosines over the states where grad V* is not 0)."""

    rel_l2: float | None
    cosine_mean: float | None
    cosine_min: float | None
    max_abs: float | None
    differentiation: str


@dataclass(kw_only=True)
class PolicyMetrics(Sampled):
    """The policy's joint action against u*."""

    rel_l2: float | None
    max_abs: float | None


@dataclass(kw_only=True)
class ModelMetrics(Sampled):
    """The learned models against the true ones (normalisations in ModelSection)."""

    dynamics_rel_l2: float | None
    next_state_rel_l2: float | None
    rate_rel_l2: float | None
    jacobian_rel_l2: float | None
    reward_rel_l2: float | None
    reward_grad_rel_l2: float | None


@dataclass(kw_only=True)
class ResidualStats(Record):
    """|HJB residual| over a batch: mean, max, p95, mean relative to mean |r|, and how."""

    mean_abs: float | None
    max_abs: float | None
    p95_abs: float | None
    rel_mean_abs: float | None
    count: int
    distribution: str | None = field(default=None, metadata=OPTIONAL)
    seed: int | None = field(default=None, metadata=OPTIONAL)
    method: str | None = field(default=None, metadata=OPTIONAL)


@dataclass(kw_only=True)
class TruthCoverage(Record):
    """One distribution's ground truth: states, share valid, states per method (all of them,
    and those valid: the ones every metric is over)."""

    n_states: int
    valid_fraction: float | None
    method: dict[str, int]
    valid_by_method: dict[str, int] | Skipped = field(
        default=Skipped("not in this audit.json"), metadata=OPTIONAL)


# --- sections -----------------------------------------------------------------------------------

@dataclass(kw_only=True)
class TaskSection(Record):
    name: str
    state_dim: int
    action_dims: list[int]
    n_agents: int
    rho: float
    dt_range: list[float]
    u_max: list[float] | None
    params: Any
    # 1-based names of the state coordinates (x1, v1, x2, v2, ... for chains of agents)
    coordinates: list[str] | Skipped = field(
        default=Skipped("not in this audit.json"), metadata=OPTIONAL)

    @classmethod
    def of(cls, task) -> TaskSection:
        """The section of a task (an hjbcheck Problem)."""
        return cls(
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

    def names(self) -> list[str]:
        """The coordinates' names (those of a /1 file without them made from the layout)."""
        if isinstance(self.coordinates, list):
            return self.coordinates
        return coordinate_names(self.state_dim, self.n_agents)


def coordinate_names(state_dim: int, n_agents: int) -> list[str]:
    """1-based names of the state coordinates: (x1, v1, x2, v2, ...) when every agent owns a
    position and a velocity (the README's layout), else s1, s2, ..."""
    if state_dim == 2 * n_agents:
        return [f"{q}{i + 1}" for i in range(n_agents) for q in ("x", "v")]
    return [f"s{k + 1}" for k in range(state_dim)]


@dataclass(frozen=True, kw_only=True)
class RunSource:
    """The run file a critic was loaded from, as audit.json's critic section names it.

    Attributes
    ----------
    run : str
        The run file's path, as given.
    algorithm : str
        The registered algorithm that trained it.
    seed, steps : int
        Its training seed and the environment steps done.
    critic : str or None
        Which critic a baseline offers (its ``critic_description``), None for the method's own.
    """

    run: str
    algorithm: str
    seed: int
    steps: int
    critic: str | None = None

    @classmethod
    def of(cls, path, run) -> RunSource:
        """The source of a loaded run file (hjbcheck.training.runfile.Run) read from `path`."""
        return cls(run=str(path), algorithm=run.algo_name, seed=int(run.seed),
                   steps=int(run.steps), critic=getattr(run.algo, "critic_description", None))

    @property
    def line(self) -> str:
        """The human-readable source: "PATH (ALGO, seed S, N steps)[; critic DESCRIPTION]"."""
        return (f"{self.run} ({self.algorithm}, seed {self.seed}, {self.steps} steps)"
                + (f"; critic {self.critic}" if self.critic else ""))

    def keys(self) -> dict:
        """The keys of its own that the critic section writes: run, algorithm, seed, steps."""
        return {"run": self.run, "algorithm": self.algorithm, "seed": self.seed,
                "steps": self.steps}


@dataclass(kw_only=True)
class CriticSection(Record):
    """Where the critic came from and how it was differentiated.

    `source` is the human-readable line; a critic from a run file also has the run's `run`
    (path), `algorithm`, `seed` and `steps` as keys of their own (RunSource.keys), absent for a
    user's own critic and in files written before them.
    """

    source: str
    differentiation: str
    input: str
    run: str | None = field(default=None, metadata=OPTIONAL)
    algorithm: str | None = field(default=None, metadata=OPTIONAL)
    seed: int | None = field(default=None, metadata=OPTIONAL)
    steps: int | None = field(default=None, metadata=OPTIONAL)

    @classmethod
    def of(cls, source: str | RunSource | None, critic, fn) -> CriticSection:
        """The section of a critic.

        Parameters
        ----------
        source : str, RunSource or None
            As audit_critic takes it (None: the critic's type name).
        critic : object
            The user's critic.
        fn : BatchFunction or Chunked
            The critic as the audit calls it (its `differentiation` and input `kind`).
        """
        how = {"differentiation": fn.differentiation, "input": fn.kind}
        if isinstance(source, RunSource):
            return cls(source=source.line, **how, **source.keys())
        return cls(source=source or type(critic).__name__, **how)


@dataclass(frozen=True, kw_only=True)
class AuditSettings(Record):
    """The audit's settings, built once by audit_critic and read by every part.

    Attributes
    ----------
    states : int
        States per distribution ("trajectory" and "box").
    seed : int
        Seeds the states, the dt draws and the rollouts.
    dt_grid : tuple of float
        Decision intervals of the contraction table, the fixed-point check and the dt sweep.
    slice_dims : tuple of int
        The two state coordinates of the maps (0-based; the others are 0 on the slice).
    slice_resolution : int
        Grid points per slice axis.
    policy_dt : float
        The dt at which the policy is compared with u* (the task's mean dt).
    device : str
        Torch device of inputs to callables that are not modules with parameters.
    cache : bool
        Whether the ground-truth cache was read and written.
    horizon : float
        Rollout horizon: the episode plus the time after which the optimal tail is negligible.
    episode_time : float
        The task's episode length in time.
    """

    states: int
    seed: int
    dt_grid: tuple[float, ...]
    slice_dims: tuple[int, ...]
    slice_resolution: int
    policy_dt: float
    device: str
    cache: bool
    horizon: float
    episode_time: float


@dataclass(kw_only=True)
class SelfCheck(Record):
    """Does the ground truth solve the task's own HJB equation (and the solvers' own figures)?"""

    by_distribution: dict[str, ResidualStats]
    hjb_residual: ResidualStats  # the worst distribution's; its `distribution` names it
    care_residual: float | None | Skipped = field(
        default=Skipped("not a linear-quadratic task"), metadata=OPTIONAL)
    trajopt_states: int
    trajopt_ok_fraction: float | None


@dataclass(kw_only=True)
class GroundTruthSection(PerDistribution):
    """Where the ground truth came from and how much of it is valid, per distribution."""

    method: str  # "auto" or "override:<class>"
    by_distribution: dict[str, TruthCoverage]
    primary: str = _primary()
    state_distributions: dict[str, str]
    trajectories: dict[str, Any]
    seed: int
    self_check: SelfCheck
    cache: Any
    uncached_cost_s: Any
    all_states_method: Any

    def to_json(self) -> dict:
        p = self.primary_metrics
        d = self._json_fields()
        return {"method": d.pop("method"), "methods": p.method, "n_states": p.n_states,
                "distribution": d.pop("distribution"), "valid_fraction": p.valid_fraction, **d}


@dataclass(kw_only=True)
class ValueSection(PerDistribution):
    by_distribution: dict[str, ValueMetrics]
    primary: str = _primary()


@dataclass(kw_only=True)
class GradientSection(PerDistribution):
    by_distribution: dict[str, GradientMetrics]
    primary: str = _primary()


@dataclass(kw_only=True)
class RolloutHow(Sampled):
    """How the policy's return was measured."""

    horizon: float
    optimal: str


@dataclass(kw_only=True)
class PolicySection(PerDistribution):
    """The policy against u*, and its return under the task's random dt."""

    by_distribution: dict[str, PolicyMetrics]
    primary: str = _primary()
    dt: float
    takes_dt: bool
    return_: float | None = json_key("return")
    optimal_return: float | None
    return_gap: float | None
    return_how: RolloutHow


@dataclass(kw_only=True)
class LearnedResidualSection(PerDistribution):
    """The critic's HJB residual with the learned rate and reward."""

    by_distribution: dict[str, ResidualStats]
    primary: str = _primary()


@dataclass(kw_only=True)
class SliceSummary(Record):
    """What the slice maps show, in numbers."""

    dims: list[int]
    resolution: int
    valid_fraction: float | None
    max_abs_true: float | None
    max_abs_learned: float | None
    gradient_error_max: float | None
    gradient_error_scale: str
    other_coordinates: float
    value_error_max: float | None | Skipped = field(
        default=Skipped("not in this audit.json"), metadata=OPTIONAL)
    value_error_scale: str | Skipped = field(
        default=Skipped("not in this audit.json"), metadata=OPTIONAL)


@dataclass(kw_only=True)
class ResidualSection(PerDistribution):
    """The critic's HJB residual with the true model, along its policy (or u*)."""

    by_distribution: dict[str, ResidualStats]
    primary: str = _primary()
    action: str
    learned_model: LearnedResidualSection | Skipped
    slice: SliceSummary


MODEL_NORMALISATION = {
    "dynamics_rel_l2": "||x'_model - x'|| / ||x' - x|| (relative to the true displacement)",
    "jacobian_rel_l2": "||J_model - J|| / ||J - I|| (relative to the non-identity part)",
    "rate_rel_l2": "rate(x, u, dt=0) against f(x, u)",
    "reward_grad_rel_l2": "grad_x r_model(x, u) against grad_x r(x, u) (the VGI target's "
                          "reward term)",
}


@dataclass(kw_only=True)
class ModelSection(PerDistribution):
    by_distribution: dict[str, ModelMetrics]
    primary: str = _primary()
    differentiation: str
    normalisation: dict[str, str] = field(default_factory=lambda: dict(MODEL_NORMALISATION))


@dataclass(kw_only=True)
class ModulusCurve(Record):
    """max and p95 of the contraction modulus per grid dt, and the largest contracting dt."""

    max: list[float | None]
    p95: list[float | None]
    largest_contracting_dt: float | None
    map: str


@dataclass(kw_only=True)
class LogNorm(Record):
    mu2_max: float | None
    rho: float
    condition_holds: bool
    meaning: str


@dataclass(kw_only=True)
class FixedPointRow(Record):
    dt: float
    steps: int
    trajectories: int
    true_rel_l2: float | None
    learned_rel_l2: float | None | Skipped = field(
        default=Skipped("no models given"), metadata=OPTIONAL)


@dataclass(kw_only=True)
class FixedPointSection(Sampled):
    """The VGI fixed point along optimal trajectories, per dt, against grad V*."""

    by_dt: list[FixedPointRow]
    horizon: float
    compared_in: list[float]
    task_dt: float | Skipped = field(default=Skipped("no grid dt"), metadata=OPTIONAL)
    true_rel_l2_at_task_dt: float | None | Skipped = field(
        default=Skipped("no grid dt"), metadata=OPTIONAL)
    learned_rel_l2_at_task_dt: float | None | Skipped = field(
        default=Skipped("no models given"), metadata=OPTIONAL)


@dataclass(kw_only=True)
class ContractionSection(Sampled):
    """The VGI contraction modulus per dt (true, first-order, learned maps) and the bounds."""

    dt_grid: list[float]
    true: ModulusCurve
    first_order: ModulusCurve
    learned: ModulusCurve | Skipped
    paper_bound: list[float | None]
    lipschitz_f: float
    log_norm: LogNorm
    learned_max_in_dt_range: float | None | Skipped = field(
        default=Skipped("no models given"), metadata=OPTIONAL)
    fixed_point: FixedPointSection

    def curves(self) -> dict[str, ModulusCurve]:
        """{label: curve} of the maps measured (the learned one only with models)."""
        out = {"true map": self.true, "first-order map": self.first_order}
        if isinstance(self.learned, ModulusCurve):
            out["learned model"] = self.learned
        return out


@dataclass(kw_only=True)
class RandomDtReturn(Record):
    mean_return: float | None
    return_gap: float | None


@dataclass(kw_only=True)
class SweepCurve(Record):
    """One policy's mean return and gap per grid dt, and under the task's random dt."""

    mean_return: list[float | None]
    return_gap: list[float | None]
    random_dt: RandomDtReturn


@dataclass(kw_only=True)
class DtSweepSection(Sampled):
    """Returns of the audited (and compared) policies per fixed dt against the optimum."""

    dt_grid: list[float]
    mean_optimal_return: float | None
    policies: dict[str, SweepCurve]
    random_dt_range: list[float]
    horizon: float
    # the LQR law clip(-K x) under the same hold (linear-quadratic tasks)
    lqr_law: SweepCurve | Skipped = field(
        default=Skipped("not a linear-quadratic task"), metadata=OPTIONAL)

    @property
    def mean_return(self) -> list[float | None] | None:
        """The audited policy's curve (None when only compared policies were swept)."""
        return self.policies[AUDITED].mean_return if AUDITED in self.policies else None

    def to_json(self) -> dict:
        d = super().to_json()
        keys = list(d)
        d["mean_return"] = self.mean_return
        # the /1 layout: mean_return right after policies
        at = keys.index("policies") + 1
        return {k: d[k] for k in keys[:at] + ["mean_return"] + keys[at:]}


@dataclass(kw_only=True)
class CheckOutcome(Record):
    name: str
    op: str
    threshold: float
    value: float | None
    doc: str
    status: str  # "pass", "fail" or "skipped"


@dataclass(kw_only=True)
class Verdict(Record):
    passed: bool = json_key("pass")
    failed: list[str]
    checks: list[CheckOutcome]
    thresholds: dict[str, float]


@dataclass(kw_only=True)
class ComparedRun(Record):
    """Another critic audited on the same states and ground truth (`hjbcheck audit --compare`).

    The numbers are its own audit's, on its primary distribution; `passed` and `failed` its
    verdict under the same thresholds.
    """

    source: str
    distribution: str
    value_rel_l2: float | None
    gradient_rel_l2: float | None
    gradient_cosine_mean: float | None
    policy_rel_l2: float | None | Skipped
    return_gap: float | None | Skipped
    residual_rel_mean_abs: float | None
    passed: bool = json_key("pass")
    failed: list[str]

    @classmethod
    def of(cls, audit: Audit) -> ComparedRun:
        """The comparison row of another run's audit."""
        p = audit.policy
        return cls(
            source=audit.critic.source,
            distribution=audit.value.primary,
            value_rel_l2=audit.value.primary_metrics.rel_l2,
            gradient_rel_l2=audit.gradient.primary_metrics.rel_l2,
            gradient_cosine_mean=audit.gradient.primary_metrics.cosine_mean,
            policy_rel_l2=p if isinstance(p, Skipped) else p.primary_metrics.rel_l2,
            return_gap=p if isinstance(p, Skipped) else p.return_gap,
            residual_rel_mean_abs=audit.hjb_residual.primary_metrics.rel_mean_abs,
            passed=audit.verdict.passed,
            failed=list(audit.verdict.failed),
        )


@dataclass(kw_only=True)
class Audit(Document):
    """The whole audit: audit.json as typed sections."""

    schema: str = SCHEMA
    hjbcheck_version: str
    hjbcheck_source: str | None = field(default=None, metadata=OPTIONAL)  # git commit or why not
    task: TaskSection
    critic: CriticSection
    settings: AuditSettings
    ground_truth: GroundTruthSection
    value: ValueSection
    gradient: GradientSection
    policy: PolicySection | Skipped
    hjb_residual: ResidualSection
    model: ModelSection | Skipped
    vgi_contraction: ContractionSection
    dt_sweep: DtSweepSection | Skipped
    verdict: Verdict
    compared: dict[str, ComparedRun] | Skipped = field(
        default=Skipped("no runs compared"), metadata=OPTIONAL)
    timings: dict[str, float] | Skipped = field(default=Skipped("timings off"), metadata=OPTIONAL)
    figures: dict[str, str] | Skipped = field(default=Skipped("not written"), metadata=OPTIONAL)

    READS: ClassVar[tuple[str, ...]] = (SCHEMA,)  # the schemas from_json reads


def read_audit(path) -> Audit:
    """An audit.json file as an Audit; UserError (one line) when it is not a readable audit."""
    return Audit.read(path)

