"""Studies: train and audit every (variant, seed) run of a study file and aggregate their audits
per variant (`hjbcheck study FILE --out DIR`, hjbcheck.commands.study).

A study file (TOML) names a task, a budget, seeds and variants:

    task = "oscillator"            # a name in hjbcheck.tasks.TASKS
    steps = 5000                   # environment steps per run (the laptop budget)
    paper_steps = 20000            # optional: the paper's budget (--budget paper)
    seeds = [111, 112, 113]
    config = "oscillator_vip.toml" # optional: a config file ([train] [algo] [task]) relative
                                   # to the study file, for the variants that name none
    set = { "train.n_envs" = 8 }   # optional: overrides for every variant
    [task_params]                  # optional: task constructor parameters for every variant
    rho = 0.95
    [audit]                        # optional: states, seed, dt_grid, slice_resolution,
    states = 512                   #   thresholds = { "gradient.rel_l2" = 0.05 }; for an
                                   #   environment task seed, mc_states, mc_dt
    [variants.vip]                 # the first variant is the baseline of the paired differences
    algo = "vip"
    [variants.relu]
    algo = "vip"
    set = { "algo.activation" = "relu" }
    [variants.paper]
    algo = "vip"
    preset = "paper"               # optional: a config preset (hjbcheck.training.config)
    config = "other.toml"          # optional: this variant's config file
    task_params = { dt_range = [0.05, 0.05] }   # optional: this variant's task parameters

A variant's settings are, each over the one before: its preset, its config file (else the
study's), the study's task_params and set, its own task_params and set.

Each run is its own directory DIR/runs/<variant>/seed-<seed>/ with run.pt (hjbcheck.training.loop) and
run-audit/ (the files of `hjbcheck audit`; for an environment task, which has no analytic
truth, its Monte-Carlo audit with --mc-states, --mc-dt and --seed from [audit], and beside it
policy-return.json, the policy's mean discounted return over the audit's states). The runs go
to an executor (hjbcheck.executors: local processes or Dask); each returns its metrics, and only
this process writes DIR/results.csv, results.json and results.md (after every finished run,
atomically).

Resuming: a run whose run file has every step, the study's settings and a readable audit.json
of the study's audit settings is not run again; a run file with fewer steps is resumed from its
last checkpoint (``hjbcheck train --resume``); a run file with other settings is an error of
that run. A second study into a DIR while one runs there refuses (the first holds DIR/.study.lock).
A failed run is recorded with its error (one line) and the others go on.

Reusing (``--reuse OTHER_DIR``): a run not yet started takes, instead of training, the finished
run of another study directory whose run file has exactly its settings (the same check as
resuming: algorithm, seed, task, train and algorithm config) and its steps, copied with its
audit when that audit is of this study's audit settings (else only audited here). Studies share
arms (our VIP, its ablation, the random-dt arm); the copy is the run that training would give,
since the same seed gives the same run on the same machine.

Interrupting: Ctrl-C (SIGINT, to the whole process group in a terminal), or SIGINT or SIGTERM to
the study process alone, stops the study: no run starts after it, the trainings in progress
finish their step, checkpoint it and end (on local workers; on Dask the runs in progress are
cut, see hjbcheck.executors), and the runs stopped part way are recorded as "interrupted" with the
steps their run file holds (a run not begun stays "pending"). The results files are written
once more, one line says what stopped and the command that resumes (the same command), and the
exit status is 130 (SIGINT) or 143 (SIGTERM). An interrupted run is no failure: the aggregate
leaves it out as it does a pending one, and running the study again resumes it from its
checkpoint, to the numbers of an uninterrupted study. A second signal stops the study at once
(the runs in progress keep their last checkpoint). A training that a signal to its worker alone
interrupts stops the study likewise.

Exit status: 0 when every run succeeded, 1 when some failed (the results are written either
way), 2 bad input (nothing run), 130 or 143 interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import re
import signal
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from analytic.problem import ProblemError
from hjbcheck.support import config as hconfig
from hjbcheck.support import files
from hjbcheck.support.config import first_difference
from hjbcheck.support.errors import UserError
from hjbcheck.support.locks import exclusive_lock
from hjbcheck.support.progress import duration
from hjbcheck.support.signals import SignalScope
from hjbcheck.training.config import SECTIONS, RunConfig, TrainConfig, preset_sections

__all__ = [
    "METRICS",
    "SCHEMA",
    "Job",
    "Study",
    "StudyInterrupted",
    "Variant",
    "aggregate",
    "execute",
    "expand",
    "job_state",
    "load_study",
    "read_metrics",
    "run_jobs",
    "run_study",
    "study_lock",
]

SCHEMA = "hjbcheck.study/1"
# Beside an environment task's Monte-Carlo audit.json: the policy's returns (mean over the
# audit's states; over EPISODES episodes of the task, the same for every run).
POLICY_RETURN = "policy-return.json"
POLICY_RETURN_SCHEMA = "hjbcheck.study.policy_return/1"
EPISODES = 100

# The headline metrics, in the order of the tables (read_metrics adds one return gap per dt of
# the audit's dt sweep after them): the analytic audit's, the Monte-Carlo audit's (environment
# tasks), the training's own. A run has None for those its kind of audit does not give.
METRICS = ("value_rel_l2", "gradient_rel_l2", "policy_rel_l2", "return_gap", "pass",
           "mc_value_rel_err", "mc_value_uncertainty", "fd_gradient_rel_err",
           "fd_gradient_uncertainty", "fd_gradient_cosine", "mc_return", "eval_return",
           "train_return", "train_time_s")
_LABELS = {"value_rel_l2": "V rel L2", "gradient_rel_l2": "grad V rel L2",
           "policy_rel_l2": "u rel L2", "return_gap": "return gap", "pass": "pass rate",
           "mc_value_rel_err": "V rel L2 (MC)", "mc_value_uncertainty": "± (MC)",
           "fd_gradient_rel_err": "grad V rel L2 (FD)", "fd_gradient_uncertainty": "± (FD)",
           "fd_gradient_cosine": "grad V cos (FD)", "mc_return": "return (MC)",
           "eval_return": "return (episodes)", "train_return": "train return",
           "train_time_s": "train s"}

_STUDY_KEYS = ("description", "task", "task_params", "steps", "paper_steps", "seeds", "config",
               "set", "audit", "variants")
_VARIANT_KEYS = ("algo", "preset", "config", "set", "task_params")
_AUDIT_KEYS = ("states", "seed", "dt_grid", "slice_resolution", "thresholds", "mc_states",
               "mc_dt", "episodes")
# The analytic audit's keys; an environment task's Monte-Carlo audit takes seed and mc_*.
_ANALYTIC_AUDIT_KEYS = ("states", "dt_grid", "slice_resolution", "thresholds")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
BUDGETS = ("laptop", "paper")
REUSED = "reused.json"  # beside a run file copied by --reuse: {"from": the source run file}


# --------------------------------------------------------------------------------------------
# The study file
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Variant:
    """One arm of a study: an algorithm and the settings that differ."""

    name: str
    algo: str
    preset: str | None = None
    config: Path | None = None
    sets: dict = field(default_factory=dict)
    """Dotted keys (``algo.activation``) -> TOML values."""
    task_params: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Study:
    """A parsed study file (see the module docstring)."""

    path: Path
    task: str
    steps: int
    seeds: tuple[int, ...]
    variants: dict[str, Variant]
    paper_steps: int | None = None
    task_params: dict = field(default_factory=dict)
    config: Path | None = None
    sets: dict = field(default_factory=dict)
    audit: dict = field(default_factory=dict)
    description: str = ""

    @property
    def name(self) -> str:
        return self.path.stem

    @property
    def baseline(self) -> str:
        """The variant the paired differences are taken against: the first one."""
        return next(iter(self.variants))


def _where(path: Path, key: str) -> str:
    return f"study file {path}: {key}"


def _positive_int(value, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise UserError(f"{what} must be a positive integer, got {value!r}")
    return value


def _flat_sets(value, what: str, prefix: str = "") -> dict:
    """``set`` as {dotted key: value}: quoted dotted keys ("algo.x" = 1) or nested tables."""
    if not isinstance(value, dict):
        raise UserError(f"{what} must be a table of \"section.key\" = value, got {value!r}")
    out = {}
    for k, v in value.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat_sets(v, what, f"{key}."))
        else:
            out[key] = v
    return out


def _table(value, what: str) -> dict:
    if not isinstance(value, dict):
        raise UserError(f"{what} must be a table, got {value!r}")
    return dict(value)


def _config_path(base: Path, value, what: str) -> Path:
    if not isinstance(value, str) or not value:
        raise UserError(f"{what} must be the path of a config file, got {value!r}")
    path = (base.parent / value) if not Path(value).is_absolute() else Path(value)
    if not path.is_file():
        raise UserError(f"{what} = {value!r}: no such config file ({path})")
    return path


def _check_keys(d: dict, allowed: Iterable[str], what: str) -> None:
    allowed = tuple(allowed)
    unknown = [k for k in d if k not in allowed]
    if unknown:
        raise UserError(f"{what}: unknown key {unknown[0]!r}; valid keys: {', '.join(allowed)}")


def _audit_settings(value, what: str) -> dict:
    from hjbcheck.audit.verdict import parse_thresholds

    d = _table(value, what)
    _check_keys(d, _AUDIT_KEYS, what)
    out: dict[str, Any] = {}
    if "states" in d:
        out["states"] = _positive_int(d["states"], f"{what}.states")
    if "seed" in d:
        if isinstance(d["seed"], bool) or not isinstance(d["seed"], int) or d["seed"] < 0:
            raise UserError(f"{what}.seed must be an integer >= 0, got {d['seed']!r}")
        out["seed"] = d["seed"]
    if "mc_states" in d:
        out["mc_states"] = _positive_int(d["mc_states"], f"{what}.mc_states")
    if "episodes" in d:
        out["episodes"] = _positive_int(d["episodes"], f"{what}.episodes")
    if "mc_dt" in d:
        dt = d["mc_dt"]
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not (
                math.isfinite(dt) and dt > 0):
            raise UserError(f"{what}.mc_dt must be a positive number, got {dt!r}")
        out["mc_dt"] = float(dt)
    if "dt_grid" in d:
        grid = d["dt_grid"]
        if not isinstance(grid, list) or not grid or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 for v in grid):
            raise UserError(f"{what}.dt_grid must be a list of positive numbers, got {grid!r}")
        out["dt_grid"] = [float(v) for v in grid]
    if "slice_resolution" in d:
        res = _positive_int(d["slice_resolution"], f"{what}.slice_resolution")
        if res < 2:
            raise UserError(f"{what}.slice_resolution must be >= 2, got {res}")
        out["slice_resolution"] = res
    if "thresholds" in d:
        t = _table(d["thresholds"], f"{what}.thresholds")
        out["thresholds"] = parse_thresholds([f"{k}={v}" for k, v in t.items()])
    return out


def load_study(path) -> Study:
    """Parse and check a study file; every mistake is a UserError naming the key."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = hconfig.tomllib.load(fh)
    except FileNotFoundError:
        raise UserError(f"study file {path} does not exist") from None
    except (hconfig.tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"study file {path} is not valid TOML: {exc}") from None
    except OSError as exc:
        raise UserError(f"cannot read study file {path}: {exc.strerror}") from None
    if set(data) and set(data) <= set(SECTIONS):
        raise UserError(f"{path} is a config file ([train] [algo] [task]), not a study file; "
                        "pass it to hjbcheck train --config, or name it in a study's config key")
    _check_keys(data, _STUDY_KEYS, f"study file {path}")
    for key in ("task", "steps", "seeds", "variants"):
        if key not in data:
            raise UserError(f"study file {path}: missing {key!r} (needs task, steps, seeds and "
                            "[variants.NAME] tables)")
    if not isinstance(data["task"], str):
        raise UserError(f"{_where(path, 'task')} must be a task name, got {data['task']!r}")
    steps = _positive_int(data["steps"], _where(path, "steps"))
    paper_steps = None
    if "paper_steps" in data:
        paper_steps = _positive_int(data["paper_steps"], _where(path, "paper_steps"))
    seeds = data["seeds"]
    if not isinstance(seeds, list) or not seeds or not all(
            isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise UserError(f"{_where(path, 'seeds')} must be a non-empty list of integers, "
                        f"got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise UserError(f"{_where(path, 'seeds')} lists a seed twice: {seeds}")
    variants_table = _table(data["variants"], _where(path, "variants"))
    if not variants_table:
        raise UserError(f"study file {path}: no variants; add [variants.NAME] tables")
    variants = {}
    for name, v in variants_table.items():
        what = _where(path, f"variants.{name}")
        if not _NAME.match(name):
            raise UserError(f"{what}: a variant name is a directory name (letters, digits, "
                            "'.', '_', '-')")
        v = _table(v, what)
        _check_keys(v, _VARIANT_KEYS, what)
        if not isinstance(v.get("algo"), str):
            raise UserError(f"{what}: needs algo = \"NAME\" (an algorithm name)")
        preset = v.get("preset")
        if preset is not None and not isinstance(preset, str):
            raise UserError(f"{what}.preset must be a preset name, got {preset!r}")
        variants[name] = Variant(
            name=name, algo=v["algo"], preset=preset,
            config=_config_path(path, v["config"], f"{what}.config") if "config" in v else None,
            sets=_flat_sets(v.get("set", {}), f"{what}.set"),
            task_params=_table(v.get("task_params", {}), f"{what}.task_params"))
    description = data.get("description", "")
    if not isinstance(description, str):
        raise UserError(f"{_where(path, 'description')} must be a string")
    return Study(
        path=path, task=data["task"], steps=steps, paper_steps=paper_steps, seeds=tuple(seeds),
        variants=variants, task_params=_table(data.get("task_params", {}),
                                              _where(path, "task_params")),
        config=_config_path(path, data["config"], _where(path, "config"))
        if "config" in data else None,
        sets=_flat_sets(data.get("set", {}), _where(path, "set")),
        audit=_audit_settings(data.get("audit", {}), _where(path, "audit")),
        description=description)


# --------------------------------------------------------------------------------------------
# Expansion into jobs
# --------------------------------------------------------------------------------------------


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
    analytic truth) the Monte-Carlo audit's, {"method": "monte_carlo", "states", "dt",
    "seed", "episodes"} with `hjbcheck audit`'s defaults (and EPISODES); a key of the other
    kind is a UserError."""
    from hjbcheck import tasks
    from hjbcheck.audit.core import DEFAULT_DT_GRID

    a = study.audit
    what = _where(study.path, "audit")
    if study.task in tasks.ENVIRONMENT_TASKS:
        given = [k for k in _ANALYTIC_AUDIT_KEYS if k in a]
        if given:
            raise UserError(f"{what}.{given[0]}: task {study.task!r} has no analytic ground "
                            "truth; its Monte-Carlo audit takes seed, mc_states, mc_dt and "
                            "episodes")
        defaults = _monte_carlo_args(["run.pt"])
        return {"method": "monte_carlo", "states": a.get("mc_states", defaults.mc_states),
                "dt": a.get("mc_dt", defaults.mc_dt), "seed": a.get("seed", defaults.seed),
                "episodes": a.get("episodes", EPISODES)}
    given = [k for k in ("mc_states", "mc_dt", "episodes") if k in a]
    if given:
        raise UserError(f"{what}.{given[0]}: the Monte-Carlo audit is for environment tasks "
                        f"({', '.join(tasks.ENVIRONMENT_TASKS)}); {study.task!r} gets the "
                        "analytic audit (states, seed, dt_grid, slice_resolution, thresholds)")
    return {"states": a.get("states", 512), "seed": a.get("seed", 0),
            "dt_grid": list(a.get("dt_grid", DEFAULT_DT_GRID)),
            "slice_resolution": a.get("slice_resolution", 31),
            "thresholds": dict(a.get("thresholds", {}))}


def parse_seeds(items: Iterable[str]) -> tuple[int, ...]:
    """``["111", "115-117"]`` -> (111, 115, 116, 117); UserError on anything else."""
    seeds: list[int] = []
    for item in items:
        m = re.fullmatch(r"\s*(-?\d+)\s*(?:-\s*(-?\d+)\s*)?", str(item))
        if not m:
            raise UserError(f"--seeds {item!r}: expected integers or ranges A-B (111-120)")
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if hi < lo:
            raise UserError(f"--seeds {item!r}: the range ends below its start")
        seeds.extend(range(lo, hi + 1))
    if not seeds:
        raise UserError("--seeds needs at least one seed")
    if len(set(seeds)) != len(seeds):
        raise UserError(f"--seeds lists a seed twice: {seeds}")
    return tuple(seeds)


def study_steps(study: Study, budget: str = "laptop", steps: int | None = None) -> int:
    """The environment steps per run: --steps, else the budget's (steps or paper_steps)."""
    if budget not in BUDGETS:
        raise UserError(f"unknown budget {budget!r}; use one of {', '.join(BUDGETS)}")
    if steps is not None:
        return _positive_int(steps, "--steps")
    if budget == "paper":
        if study.paper_steps is None:
            raise UserError(f"study file {study.path} has no paper_steps; add it or leave "
                            "--budget paper out")
        return study.paper_steps
    return study.steps


def expand(study: Study, out, budget: str = "laptop", steps: int | None = None,
           seeds: Iterable[int] | None = None) -> list[Job]:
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
                audit_dir=str(default_out_dir(run_path)), audit=audit))
    return jobs


# --------------------------------------------------------------------------------------------
# One run
# --------------------------------------------------------------------------------------------


def read_metrics(audit: dict, curves: dict, policy_return: dict | None = None) -> dict:
    """The study's numbers of one run, from its audit.json dictionary and training curves.

    The only place that knows the audit's key paths. The analytic audit (schema
    hjbcheck.audit/1): value.rel_l2, gradient.rel_l2, policy.rel_l2, policy.return_gap,
    verdict.pass and dt_sweep's return gap per dt (as ``return_gap@dt=<dt>``, and beyond the
    LQR law's at that dt as ``excess_gap@dt=<dt>``). The Monte-Carlo
    audit of an environment task (`_monte_carlo_metrics`), with `policy_return` (the
    policy-return.json beside it) for mc_return and eval_return. From the curves: the training
    time (the last time_s) and train_return, the last logged mean discounted return of the
    training's own (exploring) episodes. A metric the run's kind of audit does not give, or a
    part it skipped, is None.
    """
    from hjbcheck.audit.environment import MONTE_CARLO_SCHEMA

    def get(section: str, key: str):
        value = audit.get(section, {}).get(key)
        return None if value is None else float(value)

    out: dict = dict.fromkeys(METRICS)
    returns = [float(v) for v in curves.get("return_discounted", []) if _finite(v)]
    out.update(train_return=returns[-1] if returns else None,
               train_time_s=float(curves["time_s"][-1]) if curves.get("time_s") else None)
    if audit.get("schema") == MONTE_CARLO_SCHEMA:
        out.update(_monte_carlo_metrics(audit))
        r = policy_return or {}
        for key, value in (("mc_return", r.get("mean")),
                           ("eval_return", r.get("episodes", {}).get("mean"))):
            out[key] = None if value is None else float(value)
        return out
    out.update(value_rel_l2=get("value", "rel_l2"), gradient_rel_l2=get("gradient", "rel_l2"),
               policy_rel_l2=get("policy", "rel_l2"), return_gap=get("policy", "return_gap"),
               **{"pass": float(bool(audit["verdict"]["pass"]))})
    sweep = audit.get("dt_sweep", {})
    if "skipped" not in sweep and "audited" in sweep.get("policies", {}):
        for dt, gap in zip(sweep["dt_grid"], sweep["policies"]["audited"]["return_gap"]):
            out[f"return_gap@dt={dt:g}"] = None if gap is None else float(gap)
        # Any policy held over dt falls short of V*; the optimal (LQR) law held the same way
        # is the reference that tells a method's own loss from the zero-order hold's.
        lqr = sweep.get("lqr_law") or {}
        for dt, gap, ref in zip(sweep["dt_grid"], sweep["policies"]["audited"]["return_gap"],
                                lqr.get("return_gap") or []):
            out[f"excess_gap@dt={dt:g}"] = (None if gap is None or ref is None
                                            else float(gap) - float(ref))
    return out


def _monte_carlo_metrics(audit: dict) -> dict:
    """A Monte-Carlo audit.json's numbers (schema hjbcheck.audit.monte_carlo/1): value.rel_l2
    and .uncertainty, gradient.all.rel_l2, .uncertainty and .cosine_mean. Only these keys are
    read, so sections the audit adds do not matter; one it lacks gives None."""

    def get(*path: str):
        node: Any = audit
        for key in path:
            node = node.get(key) if isinstance(node, dict) else None
        return None if node is None else float(node)

    return {"mc_value_rel_err": get("value", "rel_l2"),
            "mc_value_uncertainty": get("value", "uncertainty"),
            "fd_gradient_rel_err": get("gradient", "all", "rel_l2"),
            "fd_gradient_uncertainty": get("gradient", "all", "uncertainty"),
            "fd_gradient_cosine": get("gradient", "all", "cosine_mean")}


def _run_file_mismatch(job: Job, data: dict) -> str | None:
    """What in a run file differs from the job's settings (None when it is this job's run)."""
    if data["algo"] != job.algo:
        return f"algo ({data['algo']!r} in the run file, {job.algo!r} in the study)"
    if data["seed"] != job.seed:
        return f"seed ({data['seed']} in the run file, {job.seed} in the study)"
    return first_difference(job.task_params, data["task"], "task.", "in the study") or \
        first_difference({"train": job.train, "algo": job.algo_config},
                         {k: data["config"].get(k, {}) for k in ("train", "algo")}, "",
                         "in the study")


def _audit_current(job: Job) -> bool:
    """audit.json is there, readable, and of the job's audit settings (for the Monte-Carlo
    audit, its policy-return.json too)."""
    from hjbcheck.audit.environment import MONTE_CARLO_SCHEMA

    try:
        with open(Path(job.audit_dir) / "audit.json", encoding="utf-8") as fh:
            d = json.load(fh)
        s = d["settings"]
        if job.audit.get("method") == "monte_carlo":
            with open(Path(job.audit_dir) / POLICY_RETURN, encoding="utf-8") as fh:
                r = json.load(fh)
            mine = {k: job.audit[k] for k in ("states", "dt", "seed")}
            return (d["schema"] == MONTE_CARLO_SCHEMA and r["schema"] == POLICY_RETURN_SCHEMA
                    and {k: s[k] for k in mine} == mine
                    and r["settings"] == {**mine, "episodes": job.audit["episodes"]})
        return (str(d["schema"]).startswith("hjbcheck.audit/")
                and s["states"] == job.audit["states"] and s["seed"] == job.audit["seed"]
                and list(s["dt_grid"]) == job.audit["dt_grid"]
                and s["slice_resolution"] == job.audit["slice_resolution"]
                and all(d["verdict"]["thresholds"].get(k) == v
                        for k, v in job.audit["thresholds"].items()))
    except (OSError, ValueError, KeyError, TypeError):
        return False


def job_state(job: Job) -> str:
    """"new" (no run file), "resume" (fewer steps than the job's), "audit" (trained, no
    current audit) or "done". UserError when the run file is another run's."""
    from hjbcheck.training.runfile import read_run_file

    path = Path(job.run)
    if not path.exists():
        return "new"
    data = read_run_file(path)
    mismatch = _run_file_mismatch(job, data)
    if mismatch:
        raise UserError(f"{path} was trained with other settings: {mismatch}; delete it or "
                        "use another --out")
    if data["steps"] > job.steps:
        raise UserError(f"{path} has {data['steps']} steps, more than the {job.steps} asked "
                        "for; use another --out for another budget")
    if data["steps"] < job.steps:
        return "resume"
    return "done" if _audit_current(job) else "audit"


def _copy_file(src: Path, dst: Path) -> None:
    files.write_bytes(dst, src.read_bytes())


def reuse_finished(job: Job, sources: Iterable[Path], seen: dict | None = None) -> Path | None:
    """Copy into the job's place a finished run of another study directory with the job's
    settings and steps (`_run_file_mismatch`), with its audit when that is current for the job;
    the source run file, or None when no directory has one.

    `seen` caches the read run files' headers between calls. The audit (audit.json last) and
    run.csv are copied before run.pt, so a copy killed half way leaves a "new" job.
    """
    from hjbcheck.training.runfile import read_run_file

    seen = {} if seen is None else seen
    for source in sources:
        for path in sorted(Path(source).glob(f"runs/*/seed-{job.seed}/run.pt")):
            if path.resolve() == Path(job.run).resolve():
                continue
            if path not in seen:
                try:
                    data = read_run_file(path)
                    seen[path] = {k: data[k] for k in ("algo", "seed", "task", "config", "steps")}
                except UserError:
                    seen[path] = None
            data = seen[path]
            if data is None or data["steps"] != job.steps or _run_file_mismatch(job, data):
                continue
            dst = Path(job.run)
            audit_src = path.parent / Path(job.audit_dir).name
            if _audit_current(replace(job, audit_dir=str(audit_src))):
                audit_dir = Path(job.audit_dir)
                lock = audit_dir.with_name(f".{audit_dir.name}.lock")
                with exclusive_lock(lock, f"another process is writing the audit "
                                              f"{audit_dir} (it holds {lock})",
                                        guards=[audit_dir]):
                    audit_files = sorted(f for f in audit_src.iterdir() if f.is_file())
                    for f in sorted(audit_files, key=lambda f: f.name == "audit.json"):
                        _copy_file(f, audit_dir / f.name)
            if (path.parent / "run.csv").is_file():
                _copy_file(path.parent / "run.csv", dst.parent / "run.csv")
            files.write_json(dst.parent / REUSED, {"from": str(path)})
            _copy_file(path, dst)
            return path
    return None


def finished_metrics(job: Job) -> dict:
    """The metrics of a finished run, from its run file's curves and its audit.json."""
    from hjbcheck.training.runfile import read_run_file

    with open(Path(job.audit_dir) / "audit.json", encoding="utf-8") as fh:
        audit = json.load(fh)
    policy_return = None
    if job.audit.get("method") == "monte_carlo":
        with open(Path(job.audit_dir) / POLICY_RETURN, encoding="utf-8") as fh:
            policy_return = json.load(fh)
    return read_metrics(audit, read_run_file(job.run)["curves"], policy_return)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if isinstance(exc, UserError):
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _reused_from(job: Job) -> str | None:
    """The run file this job's run was copied from (study --reuse), or None."""
    try:
        with open(Path(job.run).parent / REUSED, encoding="utf-8") as fh:
            source = json.load(fh)["from"]
        return source if isinstance(source, str) and Path(job.run).exists() else None
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _record(job: Job, status: str, state: str = "", metrics: dict | None = None,
            error: str | None = None, seconds: float | None = None, step: int | None = None,
            signame: str | None = None) -> dict:
    return {"variant": job.variant, "seed": job.seed, "status": status, "state": state,
            "error": error, "metrics": metrics or {}, "run": job.run, "audit": job.audit_dir,
            "seconds": seconds, "reused_from": _reused_from(job), "step": step,
            "signal": signame}


def _train_and_audit(job: Job, state: str) -> None:
    from hjbcheck import tasks
    from hjbcheck.algorithms.registry import get_algorithm
    from hjbcheck.audit.core import audit_critic
    from hjbcheck.audit.sections import RunSource
    from hjbcheck.training.loop import train
    from hjbcheck.training.runfile import load_run

    if state == "new":  # a run trained here, not the copy a marker left behind may name
        (Path(job.run).parent / REUSED).unlink(missing_ok=True)
    if state in ("new", "resume"):
        spec = get_algorithm(job.algo)
        config = RunConfig(
            train=hconfig.from_dict(TrainConfig, job.train, "train"),
            algo=spec.make_config(job.algo_config))
        task = tasks.from_params(job.task_params)
        train(task, job.algo, config, seed=job.seed, steps=job.steps, out=job.run,
              resume=state == "resume", progress=False)
    if job.audit.get("method") == "monte_carlo":
        _monte_carlo_audit(job)
        return
    run = load_run(job.run)
    result = audit_critic(
        run.critic, run.task, run.algo.policy, run.algo.models,
        states=job.audit["states"], seed=job.audit["seed"], thresholds=job.audit["thresholds"],
        dt_grid=job.audit["dt_grid"], slice_resolution=job.audit["slice_resolution"],
        source=RunSource.of(job.run, run))
    # Under a lock on the audit directory, whose next holder removes what a killed write left.
    audit_dir = Path(job.audit_dir)
    lock = audit_dir.with_name(f".{audit_dir.name}.lock")
    with exclusive_lock(lock, f"another process is writing the audit {audit_dir} (it holds "
                                  f"{lock})", guards=[audit_dir]):
        result.write(audit_dir)


def _monte_carlo_args(argv: list[str]) -> argparse.Namespace:
    """`hjbcheck audit`'s options parsed from `argv` (its own parser: its defaults and checks)."""
    from hjbcheck.commands import audit as command

    parser = argparse.ArgumentParser(prog="hjbcheck audit")
    command.add_arguments(parser)
    return parser.parse_args(argv)


def _episode_returns(env, policy, count: int, seed: int):
    """Discounted returns (count,) of `policy` over `count` episodes of the task from its
    initial states at its own dt law, discounted from each episode's start as the trainer's
    returns are; seeded, so every run meets the same episodes (and dt draws)."""
    import numpy as np

    env.seed(int(seed))
    x = env.reset(count)
    t, total = np.zeros(count), np.zeros(count)
    for _ in range(env.episode_steps):
        dt = env.draw_dt(count)
        s = env.step(env.clip_action(np.asarray(policy(x, dt), dtype=float)), dt)
        total += np.exp(-env.rho * t) * s.discounted_reward
        t, x = t + dt, s.x_next
    return total


def _monte_carlo_audit(job: Job) -> None:
    """An environment task's audit: `hjbcheck audit RUN.pt` itself (the Monte-Carlo audit.json
    and report.md), then policy-return.json with the run's deterministic policy's returns: the
    mean over the audit's states of the Monte-Carlo value the audit compares V with (audit.json
    keeps only the comparison), and the mean over the task's episodes (`_episode_returns`),
    the one return every run of a study is measured on alike."""
    import numpy as np

    from hjbcheck import tasks
    from hjbcheck.audit.environment import monte_carlo
    from hjbcheck.commands import audit as command
    from hjbcheck.training.runfile import load_run

    a = job.audit
    args = _monte_carlo_args([job.run, "--out", job.audit_dir, "--mc-states", str(a["states"]),
                              "--mc-dt", repr(a["dt"]), "--seed", str(a["seed"])])
    with contextlib.redirect_stdout(io.StringIO()):  # its summary; the study has results.md
        command.run(args)
    run = load_run(job.run)
    # The audit's states and rollouts (monte_carlo.audit_run): the same seed and dt.
    env = tasks.environment(run.task, a["seed"])
    policy = monte_carlo.policy_of(run.algo)
    states = monte_carlo.sample_states(env, policy, a["states"], a["seed"])
    value = monte_carlo.monte_carlo_value(env, policy, states, dt=a["dt"], seed=a["seed"])
    episodes = _episode_returns(env, policy, a["episodes"], a["seed"])
    files.write_json(Path(job.audit_dir) / POLICY_RETURN, {
        "schema": POLICY_RETURN_SCHEMA, "method": "monte_carlo",
        "source": f"{job.run} ({run.algo_name}, seed {run.seed}, {run.steps} steps)",
        "settings": {k: a[k] for k in ("states", "dt", "seed", "episodes")},
        "mean": float(np.mean(value.value)),
        "std": float(np.std(value.value, ddof=1)) if len(value.value) > 1 else None,
        "uncertainty_mean": float(np.mean(value.uncertainty)),
        "episodes": {"count": len(episodes), "steps": run.task.episode_steps,
                     "mean": float(np.mean(episodes)),
                     "standard_error": float(np.std(episodes, ddof=1) / math.sqrt(len(episodes)))
                     if len(episodes) > 1 else None}})


def execute(job: Job) -> dict:
    """Train (or resume) and audit one run, in one torch and BLAS thread; its record.

    The record: variant, seed, status ("ok", "failed" or "interrupted"), state (what was done:
    "new", "resume", "audit", "done"), error (one line, or None), metrics (read_metrics), run,
    audit, seconds, reused_from (the run file --reuse copied, or None), and for an interrupted
    training the step saved and the signal's name (step, signal; else None). Any error of the run is caught and recorded: the study goes on.
    """
    import torch
    from threadpoolctl import threadpool_limits

    from hjbcheck.training.loop import TrainingInterrupted

    t0 = time.perf_counter()
    threads = torch.get_num_threads()
    state = ""
    try:
        torch.set_num_threads(1)
        with threadpool_limits(limits=1):
            state = job_state(job)
            if state != "done":
                _train_and_audit(job, state)
            metrics = finished_metrics(job)
        return _record(job, "ok", state, metrics, seconds=time.perf_counter() - t0)
    except TrainingInterrupted as stop:  # checkpointed: a rerun resumes it
        return _record(job, "interrupted", state, seconds=time.perf_counter() - t0,
                       step=stop.step, signame=signal.Signals(stop.signum).name)
    except Exception as exc:  # noqa: BLE001  a failed run is recorded; the others go on
        return _record(job, "failed", state, error=_one_line(exc),
                       seconds=time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)


# --------------------------------------------------------------------------------------------
# Aggregation and the results files
# --------------------------------------------------------------------------------------------


def _stats(values: list[float]) -> dict:
    n = len(values)
    if n == 0:
        return {"n": 0, "mean": None, "std": None, "min": None, "max": None}
    mean = math.fsum(values) / n
    std = math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else None
    return {"n": n, "mean": mean, "std": std, "min": min(values), "max": max(values)}


def _finite(value) -> bool:
    return value is not None and math.isfinite(value)


def aggregate(records: list[dict], variants: list[str]) -> dict:
    """Per variant and metric: n, mean, std (sample, n - 1), min, max over the successful
    runs; and the paired differences (variant - baseline, the first variant) over the seeds
    where both succeeded with a finite value.

    Returns {"metrics": [...], "per_variant": {v: {m: stats}}, "paired": {v: {m: stats}}}.
    """
    ok = [r for r in records if r["status"] == "ok"]
    metrics = list(METRICS)
    for r in ok:
        metrics += [k for k in r["metrics"] if k not in metrics]
    by = {(r["variant"], r["seed"]): r["metrics"] for r in ok}
    per_variant: dict[str, dict] = {}
    paired: dict[str, dict] = {}
    base = variants[0]
    for v in variants:
        runs = [r["metrics"] for r in ok if r["variant"] == v]
        per_variant[v] = {m: _stats([x[m] for x in runs if _finite(x.get(m))]) for m in metrics}
        if v == base:
            continue
        paired[v] = {}
        for m in metrics:
            diffs = []
            for (variant, seed), values in by.items():
                b = by.get((base, seed), {}).get(m)
                if variant == v and _finite(values.get(m)) and _finite(b):
                    diffs.append(values[m] - b)
            paired[v][m] = _stats(diffs)
    return {"metrics": metrics, "per_variant": per_variant, "paired": paired}


def _g(value) -> str:
    return "" if value is None else f"{value:.4g}"


def _results_csv(agg: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    keys = ("n", "mean", "std", "min", "max")
    w.writerow(["variant", "metric", *keys, *(f"diff_{k}" for k in keys)])
    for v, stats in agg["per_variant"].items():
        for m in agg["metrics"]:
            s, d = stats[m], agg["paired"].get(v, {}).get(m)
            w.writerow([v, m, *(_g(s[k]) if k != "n" else s[k] for k in keys),
                        *((_g(d[k]) if k != "n" else d[k]) if d else "" for k in keys)])
    return buf.getvalue()


def _cell(s: dict) -> str:
    if s["n"] == 0:
        return "-"
    spread = f" ± {s['std']:.3g}" if s["std"] is not None else ""
    return f"{s['mean']:.3g}{spread} [{s['min']:.3g}, {s['max']:.3g}] ({s['n']})"


def _results_md(header: dict, records: list[dict], agg: dict) -> str:
    variants = list(agg["per_variant"])
    # The columns some run has (an environment task's study has no analytic metrics).
    head = [m for m in METRICS if any(s[m]["n"] for s in agg["per_variant"].values())] \
        or list(METRICS)
    counts = {s: sum(r["status"] == s for r in records)
              for s in ("ok", "failed", "interrupted", "pending")}
    lines = [f"# Study {header['name']}", ""]
    if header["description"]:
        lines += [header["description"], ""]
    lines += [
        (f"Study file `{header['file']}`: task {header['task']}, {header['steps']} steps per "
         f"run ({header['budget']} budget), seeds {', '.join(map(str, header['seeds']))}. "
         f"{len(records)} runs: {counts['ok']} ok, {counts['failed']} failed, "
         + (f"{counts['interrupted']} interrupted (a rerun resumes them), "
            if counts["interrupted"] else "")
         + f"{counts['pending']} not run yet."), "",
        "## Per variant", "",
        ("mean ± std [min, max] (n) over the seeds' successful runs; the audit's relative L2 "
         "errors and return gap (lower is better), the share of runs whose audit passed, the "
         "last logged return of the training's exploring episodes, and the training time."
         if (header["audit"] or {}).get("method") != "monte_carlo" else
         "mean ± std [min, max] (n) over the seeds' successful runs; the Monte-Carlo audit's "
         "relative L2 errors of V and grad V (lower is better) with their stated "
         "uncertainty (±) and the mean cosine of grad V, the deterministic policy's "
         "discounted return from the audit's states (return (MC), each run's own states) and "
         "over the task's episodes (return (episodes), the same episodes for every run), the "
         "last logged return of the training's exploring episodes (at the training's dt: a "
         "fixed-dt method's is not comparable), and the training time."), "",
        "| variant | algo | " + " | ".join(_LABELS[m] for m in head) + " |",
        "|---|---|" + "---|" * len(head)]
    algos = header["algos"]
    for v in variants:
        lines.append(f"| {v} | {algos[v]} | "
                     + " | ".join(_cell(agg["per_variant"][v][m]) for m in head) + " |")
    if agg["paired"]:
        lines += ["", f"## Paired differences against {variants[0]}", "",
                  f"variant - {variants[0]} on the same seed: mean ± std [min, max] (n seeds).",
                  "", "| variant | " + " | ".join(_LABELS[m] for m in head) + " |",
                  "|---|" + "---|" * len(head)]
        for v, stats in agg["paired"].items():
            lines.append(f"| {v} | " + " | ".join(_cell(stats[m]) for m in head) + " |")
    for prefix, title, text in (
            ("return_gap@dt=", "Return gap by decision interval",
             ("The audit's dt sweep: relative shortfall of the policy's mean return at a fixed "
              "dt from the optimum, mean ± std over seeds.")),
            ("excess_gap@dt=", "Return gap beyond the optimal law's, by decision interval",
             ("The same gap minus that of the optimal (LQR) law held over the same dt (the "
              "zero-order hold's own loss), mean ± std over seeds: what the method loses."))):
        by_dt = [m for m in agg["metrics"] if m.startswith(prefix)]
        if not by_dt:
            continue
        lines += ["", f"## {title}", "", text, "",
                  "| variant | " + " | ".join(m.split("=", 1)[1] for m in by_dt) + " |",
                  "|---|" + "---|" * len(by_dt)]
        for v in variants:
            cells = []
            for m in by_dt:
                s = agg["per_variant"][v][m]
                cells.append("-" if s["n"] == 0 else f"{s['mean']:.3g}"
                             + (f" ± {s['std']:.2g}" if s["std"] is not None else ""))
            lines.append(f"| {v} | " + " | ".join(cells) + " |")
    lines += ["", "## Runs", "",
              "| variant | seed | status | " + " | ".join(_LABELS[m] for m in head)
              + " | error or note |", "|---|---|---|" + "---|" * (len(head) + 1)]
    for r in records:
        cells = [_g(r["metrics"].get(m)) for m in head]
        note = f"copied from {r['reused_from']} (--reuse)" if r.get("reused_from") else ""
        if r["status"] == "interrupted":
            note = f"{r['signal']} at step {r['step']} of {header['steps']}; a rerun resumes it"
        error = (r["error"] or note).replace("|", "\\|")
        lines.append(f"| {r['variant']} | {r['seed']} | {r['status']} | " + " | ".join(cells)
                     + f" | {error} |")
    return "\n".join(lines) + "\n"


def write_results(out, header: dict, records: list[dict]) -> dict:
    """results.csv, results.json and results.md in `out`, each atomically; their paths."""
    out = Path(out)
    agg = aggregate(records, list(header["algos"]))
    paths = {"csv": out / "results.csv", "json": out / "results.json", "md": out / "results.md"}
    files.write_text(paths["csv"], _results_csv(agg))
    files.write_json(paths["json"], {"schema": SCHEMA, "study": header, "runs": records,
                                   "metrics": agg["metrics"], "per_variant": agg["per_variant"],
                                   "paired": agg["paired"]})
    files.write_text(paths["md"], _results_md(header, records, agg))
    return paths


# --------------------------------------------------------------------------------------------
# The runner
# --------------------------------------------------------------------------------------------


class RunProgress:
    """One line on stderr per finished run: runs done of all, skipped, failed, elapsed, ETA;
    and one per interrupted run (not counted as done)."""

    def __init__(self, total: int, skipped: int, enabled: bool):
        self.total, self.done, self.skipped, self.failed = total, skipped, skipped, 0
        self.enabled = enabled
        self.t0 = time.monotonic()
        self.ran = 0

    def update(self, record: dict) -> None:
        if record["status"] == "interrupted":
            if self.enabled:
                sys.stderr.write(f"study: {record['variant']} seed {record['seed']} "
                                 f"interrupted ({record['signal']}) at step {record['step']}\n")
                sys.stderr.flush()
            return
        self.done += 1
        self.ran += 1
        self.failed += record["status"] == "failed"
        if not self.enabled:
            return
        elapsed = time.monotonic() - self.t0
        left = self.total - self.done
        eta = duration(elapsed / self.ran * left) if left else "0m00s"
        what = "ok" if record["status"] == "ok" else f"FAILED: {record['error']}"
        sys.stderr.write(f"study: {self.done}/{self.total} runs ({self.skipped} skipped, "
                         f"{self.failed} failed), {duration(elapsed)} elapsed, ETA {eta}  "
                         f"[{record['variant']} seed {record['seed']}: {what}]\n")
        sys.stderr.flush()


def _header(study: Study, jobs: list[Job], budget: str) -> dict:
    return {"name": study.name, "file": str(study.path), "description": study.description,
            "task": study.task, "budget": budget, "steps": jobs[0].steps if jobs else None,
            "seeds": sorted({j.seed for j in jobs}),
            "algos": {v.name: v.algo for v in study.variants.values()},
            "variants": {v.name: {"algo": v.algo, "preset": v.preset,
                                  "config": str(v.config or study.config or "") or None,
                                  "set": {**study.sets, **v.sets},
                                  "task_params": {**study.task_params, **v.task_params}}
                         for v in study.variants.values()},
            "audit": jobs[0].audit if jobs else None}


def run_study(study: Study, out, executor, jobs: list[Job], budget: str = "laptop",
              progress: bool = True) -> list[dict]:
    """Run the jobs that are not finished on `executor` and write the results after each.

    Returns the records in job order. Raises StudyInterrupted (its records written) when SIGINT
    or SIGTERM stopped the study, or stopped a training on its worker (the module docstring).
    """
    out = Path(out)
    with study_lock(out):
        return run_jobs(study, out, executor, jobs, budget, progress)


def study_lock(out: Path):
    """An advisory lock on the study directory (DIR/.study.lock) while running, so that a second
    study into it refuses instead of training the same runs and overwriting the results files
    with its own view of them."""
    lock = out / ".study.lock"
    return exclusive_lock(lock, f"another hjbcheck study is running in {out} (it holds "
                                    f"{lock}); wait for it to end or choose another --out",
                              guards=[out])  # the results files, which only it writes


def run_jobs(study: Study, out: Path, executor, jobs: list[Job], budget: str,
               progress: bool, reuse: Iterable[Path] = ()) -> list[dict]:
    header = _header(study, jobs, budget)
    records: dict[int, dict] = {}
    todo = []
    seen: dict = {}
    reused = 0
    for i, job in enumerate(jobs):
        try:
            state = job_state(job)
            copied = state == "new" and reuse and reuse_finished(job, reuse, seen) is not None
            if copied:
                reused += 1
                state = job_state(job)
            if state == "done":
                records[i] = _record(job, "ok", "reused" if copied else "done",
                                     finished_metrics(job))
                continue
        except UserError as exc:
            records[i] = _record(job, "failed", error=str(exc))
            continue
        except (OSError, ValueError, KeyError) as exc:
            records[i] = _record(job, "failed", error=_one_line(exc))
            continue
        todo.append(i)

    def ordered() -> list[dict]:
        return [records.get(i) or _record(job, "pending") for i, job in enumerate(jobs)]

    write_results(out, header, ordered())
    if progress and reused:
        sys.stderr.write(f"study: {reused} runs copied from --reuse directories (the same "
                         "settings, seed and steps)\n")
    bar = RunProgress(len(jobs), len(jobs) - len(todo), progress)
    if progress and len(todo) < len(jobs):
        sys.stderr.write(f"study: {len(jobs) - len(todo)} of {len(jobs)} runs finished or "
                         "refused before this start; running the other "
                         f"{len(todo)} on {min(executor.workers, len(todo))} workers\n")
    index = {id(jobs[i]): i for i in todo}
    with _StopStudy(executor) as stop:
        for job, outcome in executor.map_unordered(execute, [jobs[i] for i in todo]):
            i = index[id(job)]
            if isinstance(outcome, BaseException):  # the engine lost the job (a dead worker)
                outcome = (_stopped_record(job, stop.name) if stop.signum is not None
                           else _record(job, "failed", error=_one_line(outcome)))
            if outcome["status"] == "interrupted":
                if stop.signum is None:  # a signal to its worker alone
                    stop.stop(signal.Signals[outcome["signal"]])
                else:  # the study's (its worker may have had the forwarded SIGINT last)
                    outcome = {**outcome, "signal": stop.name}
            records[i] = outcome
            bar.update(outcome)
            write_results(out, header, ordered())
            if stop.signum is not None and not stop.interrupts:
                break  # an executor that runs the jobs here: the job in progress has ended
        if stop.signum is None:
            return ordered()
        for i in todo:
            if i not in records:  # not begun, or cut (Dask)
                records[i] = _stopped_record(jobs[i], stop.name)
        write_results(out, header, ordered())
    raise StudyInterrupted(stop.signum, ordered())


class StudyInterrupted(Exception):
    """SIGINT or SIGTERM stopped the study (the module docstring); the results are written.

    Attributes
    ----------
    signum : int
    records : list of dict
        Every run's record, in job order.
    """

    def __init__(self, signum: int, records: list[dict]):
        self.signum, self.records = signum, records
        super().__init__(f"{signal.Signals(signum).name}: study stopped")


class _StopStudy(SignalScope):
    """Within the block (in the main thread), the first SIGINT or SIGTERM stops the study: it
    sets `signum` and interrupts the executor (which starts no more jobs and asks the running
    ones to stop), and the loop records what ends. A second one ends the process at once."""

    def __init__(self, executor) -> None:
        super().__init__()
        # An executor without interrupt() runs the jobs in this process (tests): the loop ends
        # after the job in progress, which a training's own handler stops.
        self._interrupt = getattr(executor, "interrupt", None)

    @property
    def interrupts(self) -> bool:
        return self._interrupt is not None

    def stop(self, signum: int) -> None:
        self.signum = signum
        if self._interrupt is not None:
            self._interrupt()

    def _handle(self, signum: int, frame) -> None:
        if self.signum is None:
            self.stop(signum)
            return
        sys.stderr.write(f"hjbcheck study: {signal.Signals(signum).name} again: stopped at "
                         "once; the runs in progress resume from their last checkpoint when "
                         "the same command is run again\n")
        sys.stderr.flush()
        signal.signal(signum, signal.SIG_DFL)
        signal.raise_signal(signum)


def _stopped_record(job: Job, signame: str | None) -> dict:
    """The record of a job that a stop left unfinished, from its files: ok when it finished
    after all, interrupted (the steps of its run file) when it began, else pending."""
    from hjbcheck.training.runfile import read_run_file

    try:
        state = job_state(job)
        if state == "done":
            return _record(job, "ok", "done", finished_metrics(job))
        if state == "new":
            return _record(job, "pending")
        return _record(job, "interrupted", state, step=int(read_run_file(job.run)["steps"]),
                       signame=signame)
    except UserError as exc:
        return _record(job, "failed", error=str(exc))
    except (OSError, ValueError, KeyError) as exc:
        return _record(job, "failed", error=_one_line(exc))
