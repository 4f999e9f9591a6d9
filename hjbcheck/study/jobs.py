"""A study's expansion into jobs: one `Job` per (variant, seed), each variant's settings merged
(preset, config file, the study's and the variant's task_params and set) and checked, and the
audit settings every job gets."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from analytic.problem import ProblemError
from hjbcheck.study.environment import monte_carlo_settings
from hjbcheck.study.spec import ANALYTIC_AUDIT_KEYS, Study, Variant, study_steps, where
from hjbcheck.support import config as hconfig
from hjbcheck.support.errors import UserError
from hjbcheck.training.config import SECTIONS, TrainConfig, preset_sections

__all__ = ["Job", "expand", "variant_sections"]


@dataclass(frozen=True)
class Job:
    """One (variant, seed) run: everything a worker needs, as plain picklable data."""

    variant: str
    seed: int
    algo: str
    task: str
    task_params: dict
    train: dict
    """The [train] section (a TrainConfig as a dict)."""
    algo_config: dict
    """The [algo] section (the algorithm's config as a dict)."""
    steps: int
    run: str
    """The run file, DIR/runs/<variant>/seed-<seed>/run.pt."""
    audit_dir: str
    audit: dict
    """audit_critic's settings: states, seed, dt_grid, slice_resolution, thresholds."""
    device: str = "cpu"
    """The torch device of the training and of the audit's networks (`hjbcheck study
    --device`); not a setting of the run (a run resumes on any device)."""


def _assign(sections: dict, key: str, value, what: str) -> None:
    parts = key.split(".")
    if len(parts) < 2 or parts[0] not in SECTIONS or not all(parts):
        raise UserError(f"{what}: override {key!r} must be section.key with section one of "
                        f"{', '.join(SECTIONS)} (e.g. \"algo.lambda_g\" = 300)")
    node = sections.setdefault(parts[0], {})
    for p in parts[1:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise UserError(f"{what}: override {key!r}: {p} is not a table")
    node[parts[-1]] = value


def _merge(base: dict, over: dict) -> dict:
    out = {k: _merge(v, {}) if isinstance(v, dict) else v for k, v in base.items()}
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) \
            else (_merge(v, {}) if isinstance(v, dict) else v)
    return out


def variant_sections(study: Study, variant: Variant) -> dict:
    """The variant's [train], [algo] and [task] dicts (not yet type-checked)."""
    sections: dict = {name: {} for name in SECTIONS}
    if variant.preset is not None:
        sections = _merge(sections, preset_sections(variant.preset, variant.algo))
    config = variant.config or study.config
    if config is not None:
        sections = _merge(sections, hconfig.read_toml(config, SECTIONS))
    sections = _merge(sections, {"task": study.task_params})
    for k, v in study.sets.items():
        _assign(sections, k, v, "set")
    sections = _merge(sections, {"task": variant.task_params})
    for k, v in variant.sets.items():
        _assign(sections, k, v, f"variants.{variant.name}.set")
    return sections


def _resolved_audit(study: Study) -> dict:
    """The jobs' audit settings: the analytic audit's, or for an environment task (no
    analytic truth) the Monte-Carlo audit's (hjbcheck.study.environment.monte_carlo_settings);
    a key of the other kind is a UserError."""
    from hjbcheck import tasks
    from hjbcheck.audit.core import DEFAULT_DT_GRID

    a = study.audit
    what = where(study.path, "audit")
    if study.task in tasks.ENVIRONMENT_TASKS:
        given = [k for k in ANALYTIC_AUDIT_KEYS if k in a]
        if given:
            raise UserError(f"{what}.{given[0]}: task {study.task!r} has no analytic ground "
                            "truth; its Monte-Carlo audit takes seed, mc_states, mc_dt, mc_repeats, "
                            "gradient_repeats and episodes")
        return monte_carlo_settings(a)
    given = [k for k in ("mc_states", "mc_dt", "mc_repeats", "gradient_repeats", "episodes")
             if k in a]
    if given:
        raise UserError(f"{what}.{given[0]}: the Monte-Carlo audit is for environment tasks "
                        f"({', '.join(tasks.ENVIRONMENT_TASKS)}); {study.task!r} gets the "
                        "analytic audit (states, seed, dt_grid, slice_resolution, thresholds)")
    return {"states": a.get("states", 512), "seed": a.get("seed", 0),
            "dt_grid": list(a.get("dt_grid", DEFAULT_DT_GRID)),
            "slice_resolution": a.get("slice_resolution", 31),
            "thresholds": dict(a.get("thresholds", {}))}




def expand(study: Study, out, budget: str = "laptop", steps: int | None = None,
           seeds: Iterable[int] | None = None, device: str = "cpu") -> list[Job]:
    """The study's (variant, seed) runs in file order, each variant's settings checked.

    Parameters
    ----------
    study : Study
    out : path
        The study directory; run files go under out/runs/.
    budget : {"laptop", "paper"}
        steps or paper_steps of the study file.
    steps : int, optional
        Replaces the budget.
    seeds : iterable of int, optional
        Replaces the study's seeds.
    device : str
        The torch device every job trains and audits on.
    """
    from hjbcheck import tasks
    from hjbcheck.algorithms.registry import get_algorithm
    from hjbcheck.audit.result import default_out_dir

    n_steps = study_steps(study, budget, steps)
    seed_list = tuple(seeds) if seeds is not None else study.seeds
    audit = _resolved_audit(study)
    jobs = []
    for variant in study.variants.values():
        try:
            spec = get_algorithm(variant.algo)
            sections = variant_sections(study, variant)
            train_config = hconfig.from_dict(TrainConfig, sections["train"], "train")
            algo_config = spec.make_config(sections["algo"])
            task = tasks.make(study.task, **sections["task"])
        except (ProblemError, TypeError) as exc:
            raise UserError(f"study {study.path}, variant {variant.name}: {exc}") from None
        for seed in seed_list:
            run_path = Path(out) / "runs" / variant.name / f"seed-{seed}" / "run.pt"
            jobs.append(Job(
                variant=variant.name, seed=int(seed), algo=variant.algo, task=study.task,
                task_params=task.params(), train=hconfig.to_dict(train_config),
                algo_config=hconfig.to_dict(algo_config), steps=n_steps, run=str(run_path),
                audit_dir=str(default_out_dir(run_path)), audit=audit, device=str(device)))
    return jobs

