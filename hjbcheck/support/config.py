"""Configs: dataclasses with a docstring under every field, read from and written to TOML.

A training config has three sections, each a TOML table:

    [train]   TrainConfig: rollouts, updates, logging and checkpoints (this module)
    [algo]    the algorithm's own dataclass (hjbcheck.algorithms.vip.VIPConfig, MADDPGConfig, ...)
    [task]    keyword parameters of the task constructor (hjbcheck.tasks.make)

and dotted overrides `section.field=value` (``algo.lambda_g=300``, ``train.n_envs=16``;
nested dataclasses go one level deeper, ``algo.defects.vgi_jacobian=rate``) whose values are TOML
values (``300``, ``1e-3``, ``true``, ``[0.01, 0.1]``, ``"tanh"`` or a bare word ``tanh``);
TOML has no null, so ``none`` (or ``null``) sets a field that may be None to None.
Every value is checked against the field's type; an unknown key or a value of the wrong type
raises UserError naming the valid keys.

A *preset* (`PRESETS`, ``hjbcheck train --preset paper``) is a named set of such values, applied
first, so that a config file and ``--set`` still override it.
"""

from __future__ import annotations

import dataclasses
import sys
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import tomli_w

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10: the same parser, as the package it came from
    import tomli as tomllib

from hjbcheck.support.errors import UserError

__all__ = [
    "PRESETS",
    "SECTIONS",
    "RunConfig",
    "TrainConfig",
    "apply_overrides",
    "check_moved_keys",
    "field_keys",
    "from_dict",
    "merge_sections",
    "parse_assignment",
    "parse_value",
    "preset_sections",
    "read_toml",
    "to_dict",
    "to_toml",
]

SECTIONS = ("train", "algo", "task")


@dataclass
class TrainConfig:
    """How `hjbcheck.training.loop.train` runs Algorithm 1 (paper appendix "Training Algorithm").

    One *environment step* advances all `n_envs` parallel episodes by one decision step and is
    followed by `updates_per_step` algorithm updates on minibatches from the replay buffer.
    """

    n_envs: int = 8
    """Parallel episodes per rollout (one batched simulator); each env step adds n_envs transitions."""

    updates_per_step: int = 1
    """Algorithm updates (model, critic and actor in one call) after every environment step."""

    log_every: int = 100
    """Environment steps per row of the training curves (run.csv and the run file)."""

    checkpoint_every: int = 1000
    """Environment steps between checkpoints into the run file (paper: model save interval 1000)."""

    probe_states: int = 256
    """States on exact optimal trajectories at which grad V is compared with LQR (LQ tasks only)."""

    integrator: Literal["auto", "exact", "rk4", "euler"] = "auto"
    """How the simulator steps the task over each decision interval (hjbcheck.tasks.Simulator):
    "exact", the closed-form step of a linear-quadratic task; "rk4", RK4 sub-steps; "euler",
    one explicit Euler step, x' = x + dt f and the step's reward r dt (the paper's
    continuous-time MPE); "auto", exact where the task is linear-quadratic, RK4 otherwise.
    The paper does not state the oscillator's integrator."""

    def __post_init__(self):
        for name in ("n_envs", "updates_per_step", "log_every", "checkpoint_every", "probe_states"):
            if getattr(self, name) < 1:
                raise UserError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        allowed = typing.get_args(typing.get_type_hints(TrainConfig)["integrator"])
        if self.integrator not in allowed:
            raise UserError(f"train.integrator must be one of {', '.join(allowed)}, "
                            f"got {self.integrator!r}")


@dataclass
class RunConfig:
    """The full config of a run: the [train] and [algo] sections (the task is stored whole)."""

    train: TrainConfig
    """Rollouts, updates, logging, checkpoints."""

    algo: Any
    """The algorithm's config dataclass (VIPConfig, MADDPGConfig)."""

    preset: str | None = None
    """The name of the preset the values started from (`PRESETS`), or None; a record only,
    the values themselves are in train and algo."""


# --------------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------------

# The paper's settings (paper/vip_paper.tex), for VIP and its ablation. Every departure of
# VIPConfig's defaults is set back, and every value the paper states is written out even where
# the default already has it. What the paper does not state keeps our default (DESIGN.md,
# "The paper's settings and ours", lists both).
_PAPER_VIP = {
    "train": {
        "checkpoint_every": 1000,       # Table hyperparams: model save interval 1000
    },
    "algo": {
        "loss_scale": "paper",          # eq. critic_loss: L_res + l_a L_anchor + l_g L_vgi
        "lambda_anchor": 1.0,           # Fig. revised_weights: "balanced weights" (no number)
        "lambda_g": 1.0,                # the same
        "residual_action": "data",      # eq. res at the rollout's (x_t, u_t), observed r
        "vgi_action": "data",           # eq. vgi_eq: u_t held, grad V at the observed x'
        "vgi_quadrature": "left",       # eq. vgi_eq: grad_x r dt
        "state_jitter": 0.0,            # Algorithm 1: the losses at the rollout's states
        "anchor_reward": "left",        # R_t = r(x_t, u_t) dt + e^{-rho dt} V(x') (Sec. 3.4.2)
        "activation": "tanh",           # appendix Hyper-parameters: tanh value network
        "critic_hidden": [128, 128],    # Table net_arch: FC(128) - FC(128) - FC(1)
        "model_hidden": [128, 128],     # Table net_arch: dynamics and reward FC(128) - FC(128)
        "model_activation": "relu",     # Table net_arch: dynamics and reward ReLU
        "actor_hidden": [128, 128, 64],  # Table net_arch: PolicyNet FC(128)-FC(128)-FC(64)
        "actor_activation": "relu",     # Table net_arch: PolicyNet ReLU
        "actor_baseline": "none",       # eq. agent_i_loss: -A(x, u) log pi_i(u_i | x)
        "advantage_normalisation": "none",  # the same
        "actor_delay_steps": 0,         # Algorithm 1: the actors update in every iteration
        "lr_critic": 1e-3,              # Table hyperparams: critic learning rate 0.001
        "lr_actor": 1e-4,               # Table hyperparams: actor learning rate 0.0001
        "lr_dynamics": 1e-3,            # Table hyperparams: dynamics model 0.001
        "lr_reward": 1e-3,              # Table hyperparams: reward model 0.001
        "lr_final_fraction": 1.0,       # Table hyperparams: constant rates (no schedule)
        "tau": 0.001,                   # Table hyperparams: soft update rate 0.001
        "replay_size": 10_000,          # Table hyperparams: replay buffer 10^4
        "exploration_steps": 1000,      # Table hyperparams / appendix: schedule fixed 1000 steps
    },
}

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"algorithms": ("vip", "vip-novgi"), "sections": _PAPER_VIP},
}
"""Named sets of config values: per name the algorithms it is for and its section dicts."""


def preset_sections(name: str, algo: str) -> dict:
    """The section dicts of preset `name` for algorithm `algo` (a copy), or UserError."""
    if name not in PRESETS:
        raise UserError(f"unknown preset {name!r}; known: {', '.join(sorted(PRESETS))}")
    preset = PRESETS[name]
    if algo not in preset["algorithms"]:
        raise UserError(f"preset {name!r} is for --algo {' or '.join(preset['algorithms'])}, "
                        f"not {algo!r}; leave --preset out")
    return {k: _deep_copy(v) for k, v in preset["sections"].items()}


def merge_sections(base: dict, over: dict) -> dict:
    """`over`'s values on top of `base`'s (nested tables merged key by key), as a new dict."""
    out = _deep_copy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_sections(out[k], v)
        else:
            out[k] = _deep_copy(v) if isinstance(v, dict) else v
    return out


# --------------------------------------------------------------------------------------------
# dataclass <-> dict
# --------------------------------------------------------------------------------------------


def to_dict(config) -> dict:
    """A config dataclass as plain python (tuples become lists), ready for TOML or a run file."""

    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (tuple, list)):
            return [plain(e) for e in v]
        if isinstance(v, dict):
            return {k: plain(e) for k, e in v.items()}
        return v

    return plain(config)


def field_keys(cls, prefix: str = "") -> list[str]:
    """All settable dotted keys of a config dataclass (nested dataclasses expanded)."""
    keys = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        if dataclasses.is_dataclass(t):
            keys += field_keys(t, f"{prefix}{f.name}.")
        else:
            keys.append(f"{prefix}{f.name}")
    return keys


def check_moved_keys(cls, values: dict, section: str) -> None:
    """UserError naming the new key if `values` uses a key that moved (cls.MOVED_KEYS)."""
    for old, new in getattr(cls, "MOVED_KEYS", {}).items():
        if old in values:
            raise UserError(f"{section}.{old} is now {section}.{new}; set that instead")


def _move_keys(cls, values: dict) -> dict:
    """`values` with the keys that moved (cls.MOVED_KEYS: old -> new dotted key) at their new
    place, so that a run file written before the move reads as it was trained."""
    moved = getattr(cls, "MOVED_KEYS", {})
    if not any(old in values for old in moved):
        return values
    values = _deep_copy(values)
    for old, new in moved.items():
        if old in values:
            value = values.pop(old)
            *tables, last = new.split(".")
            node = values
            for t in tables:
                node = node.setdefault(t, {})
            if isinstance(node, dict):  # anything else: from_dict reports the bad table
                node.setdefault(last, value)
    return values


def from_dict(cls, values: dict, section: str):
    """Build `cls` from a (possibly partial) dict, checking every key and value type.

    Missing keys keep their defaults. `section` names the TOML table in error messages. A key
    that moved (cls.MOVED_KEYS) is read at its new place (run files written before the move).
    """
    if not isinstance(values, dict):
        raise UserError(f"[{section}] must be a table of key = value, got {type(values).__name__}")
    values = _move_keys(cls, values)
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise UserError(
            f"unknown key {section}.{unknown[0]}; valid keys: "
            + ", ".join(f"{section}.{k}" for k in field_keys(cls))
        )
    kwargs = {}
    for name, value in values.items():
        t = hints[name]
        key = f"{section}.{name}"
        if dataclasses.is_dataclass(t):  # a table, or the nested config itself
            kwargs[name] = value if type(value) is t else from_dict(t, value, key)
        else:
            kwargs[name] = _coerce(value, t, key)
    try:
        return cls(**kwargs)
    except UserError:
        raise
    except (TypeError, ValueError) as exc:
        raise UserError(f"bad [{section}] settings: {exc}") from None


def _type_name(t) -> str:
    if typing.get_origin(t) is Literal:
        return " | ".join(repr(a) for a in typing.get_args(t))
    return getattr(t, "__name__", None) or str(t).replace("typing.", "")


def _coerce(value, t, key: str):
    """`value` as type `t`, or UserError. Ints are accepted for floats; lists for tuples."""
    origin = typing.get_origin(t)
    args = typing.get_args(t)
    bad = UserError(f"{key} must be {_type_name(t)}, got {value!r}")
    if t is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
            raise bad
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except UserError:
                pass
        raise bad
    if origin is Literal:
        if value in args and not isinstance(value, bool):
            return value
        raise bad
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise bad
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise UserError(f"{key} needs {len(args)} entries, got {len(value)}: {value!r}")
            items = [_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        else:
            item_t = args[0] if args else Any
            items = [_coerce(v, item_t, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict or t is dict:
        if not isinstance(value, dict):
            raise bad
        return dict(value)
    if t is bool:
        if isinstance(value, bool):
            return value
        raise bad
    if t is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise bad
    if t is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise bad
    if t is str:
        if isinstance(value, str):
            return value
        raise bad
    raise UserError(f"{key} has a type ({_type_name(t)}) that cannot be set from a config")


# --------------------------------------------------------------------------------------------
# TOML and dotted overrides
# --------------------------------------------------------------------------------------------


def parse_value(text: str):
    """A TOML value (``300``, ``1e-3``, ``true``, ``[1, 2]``, ``"s"``); a bare word is a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_assignment(text: str) -> tuple[str, Any]:
    """``"algo.lambda_g=300"`` -> ``("algo.lambda_g", 300)``."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key or not value.strip():
        raise UserError(f"expected key=value, got {text!r}")
    return key, parse_value(value.strip())


def apply_overrides(sections: dict, assignments, allowed=SECTIONS) -> dict:
    """Merge ``section.key[.sub]=value`` assignments into a dict of section dicts (a new one).

    Values are type-checked later, by `from_dict`, against the section's dataclass.
    """
    out = {name: _deep_copy(sections.get(name, {})) for name in allowed}
    for text in assignments:
        key, value = parse_assignment(text)
        parts = key.split(".")
        if len(parts) < 2 or parts[0] not in allowed or not all(parts):
            raise UserError(
                f"override {key!r} must be section.key with section one of {', '.join(allowed)} "
                "(e.g. algo.lambda_g=300)"
            )
        node = out[parts[0]]
        for p in parts[1:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise UserError(f"override {key!r}: {p} is not a table")
        node[parts[-1]] = value
    return out


def _deep_copy(d):
    return {k: _deep_copy(v) if isinstance(v, dict) else v for k, v in d.items()}


def read_toml(path) -> dict:
    """The sections of a config file; an unknown section or a malformed file is a UserError."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise UserError(f"config file {path} does not exist") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"config file {path} is not valid TOML: {exc}") from None
    except OSError as exc:
        raise UserError(f"cannot read config file {path}: {exc.strerror}") from None
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise UserError(
            f"config file {path}: unknown section or key {unknown[0]!r}; "
            f"use the tables {', '.join(f'[{s}]' for s in SECTIONS)}"
        )
    for name, value in data.items():
        if not isinstance(value, dict):
            raise UserError(f"config file {path}: {name} must be a table [{name}]")
    return data


def to_toml(sections: dict) -> str:
    """TOML text of section dicts (dataclasses or plain dicts); None values are left out.

    A None field is written by leaving it out, so it must be that field's default to round-trip.
    """

    def drop_none(d):
        return {k: drop_none(v) if isinstance(v, dict) else v for k, v in d.items() if v is not None}

    plain = {}
    for name, section in sections.items():
        d = to_dict(section) if dataclasses.is_dataclass(section) else to_dict(dict(section))
        plain[name] = drop_none(d)
    return tomli_w.dumps(plain)


def parse_device(name: str):
    """The torch device of a `--device` option, or a UserError saying what to use instead."""
    import torch  # only commands that run networks need it

    try:
        device = torch.device(name)
    except (RuntimeError, TypeError, ValueError):
        raise UserError(f"unknown device {name!r}; use cpu, cuda or cuda:N") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"device {name!r} requested but CUDA is not available; use --device cpu")
    return device


def first_difference(now, had, prefix: str = "", where: str = "now") -> str | None:
    """The first dotted key at which two nested dicts differ, with both values ("algo.lr (0.001
    in the run file, 0.002 now)"); None where they are equal. `had` is the run file's, `now`
    the value it is compared with, described by `where`."""
    if isinstance(now, dict) and isinstance(had, dict):
        for k in list(now) + [k for k in had if k not in now]:
            d = first_difference(now.get(k), had.get(k), f"{prefix}{k}.", where)
            if d:
                return d
        return None
    return None if now == had else f"{prefix[:-1]} ({had!r} in the run file, {now!r} {where})"
