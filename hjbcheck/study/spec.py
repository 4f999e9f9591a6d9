"""The study file: its format, its checks, the seeds and the budget.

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
                                   #   environment task seed, mc_states, mc_dt,
                                   #   mc_repeats and gradient_repeats ("auto" or a count)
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
study's), the study's task_params and set, its own task_params and set
(hjbcheck.study.jobs.variant_sections). Every mistake is a UserError that names the key.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hjbcheck.support import config as hconfig
from hjbcheck.support.errors import UserError
from hjbcheck.training.config import SECTIONS

__all__ = ["BUDGETS", "Study", "Variant", "load_study", "parse_seeds", "study_steps"]

_STUDY_KEYS = ("description", "task", "task_params", "steps", "paper_steps", "seeds", "config",
               "set", "audit", "variants")
_VARIANT_KEYS = ("algo", "preset", "config", "set", "task_params")
_AUDIT_KEYS = ("states", "seed", "dt_grid", "slice_resolution", "thresholds", "mc_states",
               "mc_dt", "mc_repeats", "gradient_repeats", "episodes")
# The analytic audit's keys; an environment task's Monte-Carlo audit takes seed and mc_*.
ANALYTIC_AUDIT_KEYS = ("states", "dt_grid", "slice_resolution", "thresholds")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
BUDGETS = ("laptop", "paper")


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


def where(path: Path, key: str) -> str:
    """A key of the study file at `path`, as the messages name it."""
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
    if "mc_repeats" in d:
        from hjbcheck.audit.environment.writer import parse_repeats

        out["mc_repeats"] = parse_repeats(d["mc_repeats"], f"{what}.mc_repeats")
    if "gradient_repeats" in d:
        from hjbcheck.audit.environment.writer import parse_repeats

        out["gradient_repeats"] = parse_repeats(d["gradient_repeats"],
                                                f"{what}.gradient_repeats")
        if out["gradient_repeats"] == 1:
            raise UserError(f"{what}.gradient_repeats must be 'auto' or an integer >= 2 (a "
                            "standard error needs two rollouts), got 1")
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
        raise UserError(f"{where(path, 'task')} must be a task name, got {data['task']!r}")
    steps = _positive_int(data["steps"], where(path, "steps"))
    paper_steps = None
    if "paper_steps" in data:
        paper_steps = _positive_int(data["paper_steps"], where(path, "paper_steps"))
    seeds = data["seeds"]
    if not isinstance(seeds, list) or not seeds or not all(
            isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise UserError(f"{where(path, 'seeds')} must be a non-empty list of integers, "
                        f"got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise UserError(f"{where(path, 'seeds')} lists a seed twice: {seeds}")
    variants_table = _table(data["variants"], where(path, "variants"))
    if not variants_table:
        raise UserError(f"study file {path}: no variants; add [variants.NAME] tables")
    variants = {}
    for name, v in variants_table.items():
        what = where(path, f"variants.{name}")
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
        raise UserError(f"{where(path, 'description')} must be a string")
    return Study(
        path=path, task=data["task"], steps=steps, paper_steps=paper_steps, seeds=tuple(seeds),
        variants=variants, task_params=_table(data.get("task_params", {}),
                                              where(path, "task_params")),
        config=_config_path(path, data["config"], where(path, "config"))
        if "config" in data else None,
        sets=_flat_sets(data.get("set", {}), where(path, "set")),
        audit=_audit_settings(data.get("audit", {}), where(path, "audit")),
        description=description)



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


