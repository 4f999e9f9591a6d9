"""The environment audit's audit.json as typed sections (schema MONTE_CARLO_SCHEMA).

One record per section of the Monte-Carlo audit.json, on the analytic audit's typed-record
engine (hjbcheck.audit.sections: `Record`, `Skipped`): each writes itself with `to_json()` and
reads itself back with `from_json()`, so that the file is written in one place and a report can
be rebuilt from the file alone (`MonteCarloAudit.from_json`). docs/audit-json.md says the
layout; the schema's version changes when a key's meaning does.

Two sections hold one entry per coordinate group ("all", then the task's "positions" and
"velocities") beside their own keys, in one JSON object (the gradient; a row of the model
section): `Grouped` keeps them apart in Python and writes them side by side.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

from hjbcheck.audit.records import OPTIONAL, Record, Skipped
from hjbcheck.audit.sections import ModulusCurve
from hjbcheck.support.errors import UserError
from hjbcheck.support.files import jsonable

__all__ = [
    "BEFORE_BASELINES",
    "MONTE_CARLO_SCHEMA",
    "ConstantCritic",
    "Contraction",
    "ContractionCurve",
    "DtSweep",
    "EnvironmentSections",
    "GradientAgreement",
    "GradientBaseline",
    "GradientComparison",
    "GroupGradient",
    "HJBResidual",
    "LearnedResidual",
    "ModelAccuracy",
    "ModelRow",
    "MonteCarloAudit",
    "MonteCarloCritic",
    "MonteCarloSettings",
    "PairedReturn",
    "PathwiseComparison",
    "RandomDtSweep",
    "RateError",
    "ResidualStatistics",
    "ReturnBaseline",
    "SimulatorContraction",
    "SimulatorResidual",
    "StepError",
    "SweepBaseline",
    "ValueComparison",
    "ValueEstimate",
]

# audit.json of an environment task: the Monte-Carlo sections instead of the analytic ones.
# /2: the value and the gradient are those of the task's own law (the process the critic
# learned), the continuous-time limit a labelled second reference; /1 compared with the
# continuous-time limit alone.
MONTE_CARLO_SCHEMA = "hjbcheck.audit.monte_carlo/2"


class Grouped(Record):
    """A record whose `groups` ({group: record}) are written beside its other keys."""

    groups: dict

    def to_json(self) -> dict:
        d = self._json_fields()
        groups = d.pop("groups")
        return {**d, **groups}

    @classmethod
    def from_json(cls, d: dict, where: str = ""):
        own = {f.metadata.get("key", f.name) for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        rest = {k: v for k, v in d.items() if k not in own}
        return super().from_json({**d, "groups": rest}, where)


# --- the baselines beside the numbers (hjbcheck.audit.environment.baselines) -------------------

# What a file written before the baselines existed reads back as, in place of each of them.
BEFORE_BASELINES = "not measured (written before the audit set baselines beside its numbers)"


@dataclass(kw_only=True)
class ConstantCritic(Record):
    """The best constant critic against the value's reference, and the critic's skill over it:
    c = mean of V_ref (it minimises ||V_ref - c||), rel_l2 = ||V_ref - c|| / ||V_ref||, skill
    = 1 - rel_l2(critic)^2 / rel_l2^2 (1: exact, 0: no better than c, < 0: worse; None where
    the constant is exact, one state or a flat reference)."""

    constant: float | None
    rel_l2: float | None
    skill: float | None


@dataclass(kw_only=True)
class GradientBaseline(Record):
    """The constant critic's gradient (zero) against the gradient reference of one group:
    rel_l2 = ||0 - g|| / ||g|| (1 wherever g is not 0), skill = 1 - rel_l2(critic)^2 /
    rel_l2^2."""

    rel_l2: float | None
    skill: float | None


@dataclass(kw_only=True)
class PairedReturn(Record):
    """A reference policy's mean return from the audited policy's own start states under the
    same seed (the same dt, noise and other agents' draws, row by row), its standard error,
    and the paired difference (audited policy - reference) with its standard error: the
    standard deviation of the per-start differences / sqrt(count) (None for one start)."""

    mean_return: float | None
    standard_error: float | None
    difference: float | None
    paired_standard_error: float | None


@dataclass(kw_only=True)
class ReturnBaseline(PairedReturn):
    """A PairedReturn with the reference policy named: "zero action" or the task's scripted
    law (hjbcheck.tasks.scripted), and the law in words."""

    policy: str
    law: str


@dataclass(kw_only=True)
class SweepBaseline(Record):
    """A reference policy on the dt sweep: one PairedReturn per grid dt and one under the
    task's random dt."""

    policy: str
    law: str
    fixed_dt: list[PairedReturn]
    random_dt: PairedReturn


# --- the Monte-Carlo value and gradient (monte_carlo, return_differences, references) ---------

@dataclass(kw_only=True)
class ValueEstimate(Record):
    """The critic's V against one Monte-Carlo reference (monte_carlo.compare_value): which
    process it follows (`reference`: "task_law", "fixed_dt" or "continuous_time", and `law`
    in words), its settings, the relative L2 error, its uncertainty and the largest error
    terms."""

    method: str
    reference: str
    law: str
    states: int
    dt: float | None
    horizon: float
    repeats: int
    rel_l2: float | None
    uncertainty: float | None
    max_truncation_bound: float | None
    max_interval_error: float | None
    max_standard_error: float | None
    reference_mean: float | None  # the reference value's mean over the states
    reference_std: float | None  # ... and standard deviation (None for one state)
    uncertainty_mean: float | None  # the mean per-state uncertainty


@dataclass(kw_only=True)
class ValueComparison(ValueEstimate):
    """The primary reference's comparison (the task's law: the process the critic learned),
    with the continuous-time limit beside it, or the reason it does not apply."""

    continuous_time: ValueEstimate | Skipped
    constant_critic: ConstantCritic | Skipped = field(default=Skipped(BEFORE_BASELINES),
                                                      metadata=OPTIONAL)


@dataclass(kw_only=True)
class GroupGradient(Record):
    """grad V against the finite-difference gradient over one coordinate group, with the
    constant critic's (zero) gradient against the same reference."""

    rel_l2: float | None
    uncertainty: float | None
    cosine_mean: float | None
    constant_critic: GradientBaseline | Skipped = field(default=Skipped(BEFORE_BASELINES),
                                                        metadata=OPTIONAL)


@dataclass(kw_only=True)
class GradientComparison(Grouped):
    """grad V against the finite differences of returns under the task's law, with common
    random numbers (return_differences.compare_gradient), per group."""

    method: str
    reference: str
    law: str
    step: float
    repeats: int  # the most rollouts any state took
    groups: dict[str, GroupGradient]
    repeats_mean: float | None = field(default=None, metadata=OPTIONAL)  # over the states


@dataclass(kw_only=True)
class GradientAgreement(Record):
    """The pathwise gradient beside the finite differences at the same states and process
    (pathwise.agreement): the share of states where they agree within their combined
    uncertainty (`criterion`, pathwise.AGREEMENT_CRITERION)."""

    law: str
    states: int
    fraction_within: float | None
    rel_l2_difference: float | None
    uncertainty: float | None
    cosine_mean: float | None
    within: int | None = field(default=None, metadata=OPTIONAL)  # the count that agree
    criterion: str | None = field(default=None, metadata=OPTIONAL)


@dataclass(kw_only=True)
class PathwiseComparison(Grouped):
    """grad V against the pathwise gradient (pathwise.compare_pathwise), per group, and its
    agreement with the finite differences."""

    method: str
    law: str
    horizon: float
    repeats: int  # the most rollouts any state took
    states: int
    terminated: int
    jacobians: str
    uncertainty_terms: str
    agreement: GradientAgreement | Skipped
    groups: dict[str, GroupGradient]
    repeats_mean: float | None = field(default=None, metadata=OPTIONAL)  # over the states


# --- the model-based sections (hjbcheck.audit.environment.model_sections) -----------------------

@dataclass(kw_only=True)
class ResidualStatistics(Record):
    """The HJB residual's mean, RMS, mean |R|, max |R| and quantiles, and each divided by the
    section's scale (the rel_ keys)."""

    mean: float | None
    rms: float | None
    mean_abs: float | None
    max_abs: float | None
    p05: float | None
    p25: float | None
    p50: float | None
    p75: float | None
    p95: float | None
    rel_mean: float | None
    rel_rms: float | None
    rel_mean_abs: float | None
    rel_max_abs: float | None
    rel_p05: float | None
    rel_p25: float | None
    rel_p50: float | None
    rel_p75: float | None
    rel_p95: float | None


@dataclass(kw_only=True)
class SimulatorResidual(ResidualStatistics):
    """The residual with the simulator's drift and reward rate, with the drift's uncertainty."""

    uncertainty_rms: float | None
    uncertainty_max: float | None
    rel_uncertainty_rms: float | None
    drift: str
    reward: str


@dataclass(kw_only=True)
class LearnedResidual(ResidualStatistics):
    """The residual with the learned rate and reward (evaluated exactly: no uncertainty)."""

    uncertainty_rms: float
    model: str


@dataclass(kw_only=True)
class HJBResidual(Record):
    method: str
    states: int
    action: str
    normalisation: str
    scale: float | None
    uncertainty: str
    simulator: SimulatorResidual
    learned_model: LearnedResidual | Skipped


@dataclass(kw_only=True)
class RateError(Record):
    """The learned rate f_hat(x, u, 0) against the simulator's drift over one group."""

    rate_rel_l2: float | None
    uncertainty: float | None


@dataclass(kw_only=True)
class StepError(Record):
    """The learned one-step map against the simulator's over one group, at one dt."""

    increment_rel_l2: float | None
    jacobian_rel_l2: float | None
    jacobian_uncertainty: float | None


@dataclass(kw_only=True)
class ModelRow(Grouped):
    dt: float
    groups: dict[str, StepError]


@dataclass(kw_only=True)
class ModelAccuracy(Record):
    method: str
    states: int
    reference: str
    uncertainty: str
    errors: str
    jacobian_step: float | None
    dt_zero: dict[str, RateError]
    by_dt: list[ModelRow]
    reward_rel_l2: float | None


@dataclass(kw_only=True)
class ContractionCurve(ModulusCurve):
    """The modulus's max, p95 and largest contracting dt (the analytic audit's curve), and the
    share of states where it is < 1, per grid dt."""

    fraction_below_1: list[float | None]


@dataclass(kw_only=True)
class SimulatorContraction(ContractionCurve):
    """The simulator's curve, with the bound on each dt's max from the Jacobian's error."""

    uncertainty_max: list[float | None]


@dataclass(kw_only=True)
class Contraction(Record):
    method: str
    states: int
    dt_grid: list[float]
    dt_range: list[float]
    modulus: str
    uncertainty: str
    simulator: SimulatorContraction
    learned: ContractionCurve | Skipped
    learned_max_in_dt_range: float | None | Skipped = field(
        default=Skipped("no learned models"), metadata=OPTIONAL)


@dataclass(kw_only=True)
class RandomDtSweep(Record):
    mean_return: float | None
    standard_error: float | None
    dt_range: list[float]


@dataclass(kw_only=True)
class DtSweep(Record):
    method: str
    states: int
    horizon: float
    dt_grid: list[float]
    initial_states: str
    uncertainty: str
    mean_return: list[float | None]
    standard_error: list[float | None]
    truncation_bound: list[float | None]
    random_dt: RandomDtSweep
    # {"zero_action": ..., "scripted": ... where the task has a scripted law}
    baselines: dict[str, SweepBaseline] | Skipped = field(default=Skipped(BEFORE_BASELINES),
                                                          metadata=OPTIONAL)


# --- the whole audit ----------------------------------------------------------------------------

@dataclass(kw_only=True)
class EnvironmentSections(Record):
    """What audit_environment measures: the Monte-Carlo value, the finite-difference and the
    pathwise gradient and the four model-based sections, at the same states."""

    value: ValueComparison
    gradient: GradientComparison | Skipped = field(
        default=Skipped("not asked for"), metadata=OPTIONAL)
    pathwise_gradient: PathwiseComparison | Skipped = field(
        default=Skipped("not asked for"), metadata=OPTIONAL)
    hjb_residual: HJBResidual
    model: ModelAccuracy | Skipped
    vgi_contraction: Contraction
    dt_sweep: DtSweep


@dataclass(kw_only=True)
class MonteCarloCritic(Record):
    """The audited run, as the analytic audit.json's critic section names a run file's."""

    source: str
    run: str
    algorithm: str
    seed: int
    steps: int


@dataclass(kw_only=True)
class MonteCarloSettings(Record):
    """The audit's settings: states, Monte-Carlo repeats per state, the continuous-time
    reference's dt, the seed, and the two dt grids."""

    states: int
    repeats: int | str  # --mc-repeats: a count, or "auto" (the value section says how many)
    dt: float
    seed: int
    model_dts: list[float]
    sweep_dts: list[float]
    # --gradient-repeats: a count or "auto" (the gradient sections say how many); None in a
    # file written before the option
    gradient_repeats: int | str | None = field(default=None, metadata=OPTIONAL)


@dataclass(kw_only=True)
class MonteCarloAudit(Record):
    """The whole Monte-Carlo audit.json: the run and settings, then the sections at its top
    level (written side by side)."""

    schema: str = MONTE_CARLO_SCHEMA
    task: Any  # the task's parameters (Task.params())
    source: str  # the /1 layout's; the same line as critic.source
    critic: MonteCarloCritic
    settings: MonteCarloSettings
    sections: EnvironmentSections

    READS: ClassVar[tuple[str, ...]] = (MONTE_CARLO_SCHEMA,)  # the schemas from_json reads

    def to_json(self) -> dict:
        """audit.json's dictionary: plain JSON (hjbcheck.support.files.jsonable)."""
        d = self._json_fields()
        sections = d.pop("sections")
        return jsonable({**d, **sections})

    @classmethod
    def from_json(cls, d: dict, where: str = "") -> MonteCarloAudit:
        schema = d.get("schema") if isinstance(d, dict) else None
        if schema not in cls.READS:
            raise UserError(f"audit.json: schema {schema!r} is not one this hjbcheck reads "
                            f"({', '.join(cls.READS)})")
        return super().from_json({**d, "sections": d}, where)
