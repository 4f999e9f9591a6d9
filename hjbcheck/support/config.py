"""Configs as dataclasses with a docstring under every field, read from and written to TOML.

A config file is a set of TOML tables, one per section; each section is built into its
dataclass by `from_dict`, which checks every key and value against the field's type (an
unknown key or a value of the wrong type raises UserError naming the valid keys). Dotted
overrides ``section.field=value`` (``algo.lambda_g=300``; nested dataclasses go one level
deeper, ``algo.defects.vgi_jacobian=rate``) take TOML values (``300``, ``1e-3``, ``true``,
``[0.01, 0.1]``, ``"tanh"`` or a bare word ``tanh``); TOML has no null, so ``none`` (or
``null``) sets a field that may be None to None. A key that moved (the dataclass's MOVED_KEYS)
is read at its new place in a stored config and refused, naming the new key, in a new one.

Nothing here knows which sections a run has: hjbcheck.training.config does.
"""

from __future__ import annotations

import dataclasses
import sys
import types
import typing
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Literal

import tomli_w

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10: the same parser, as the package it came from
    import tomli as tomllib

from hjbcheck.support.errors import UserError

__all__ = [
    "apply_overrides",
    "check_moved_keys",
    "field_keys",
    "first_difference",
    "from_dict",
    "merge_sections",
    "parse_assignment",
    "parse_device",
    "parse_value",
    "read_toml",
    "to_dict",
    "to_toml",
]


# --------------------------------------------------------------------------------------------
# dataclass <-> dict
# --------------------------------------------------------------------------------------------


def to_dict(config) -> dict:
    """A config dataclass (`config`) as plain python (tuples become lists), ready for TOML or a
    run file."""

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
    """All settable dotted keys of a config dataclass (nested dataclasses expanded).

    Parameters
    ----------
    cls : type
        The config dataclass.
    prefix : str
        Put before every key (``"algo."``).
    """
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
    """UserError naming the new key if `values` uses a key that moved (cls.MOVED_KEYS).

    Parameters
    ----------
    cls : type
        The config dataclass.
    values : dict
        A section's values as given now (a config file or overrides, not a stored config).
    section : str
        The section's name in the message.
    """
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

    Missing keys keep their defaults. A key that moved (cls.MOVED_KEYS) is read at its new place
    (run files written before the move).

    Parameters
    ----------
    cls : type
        The config dataclass.
    values : dict
        The section's values; a nested dataclass field takes a table or the dataclass itself.
    section : str
        The TOML table's name in error messages.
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
    """`text` as a TOML value (``300``, ``1e-3``, ``true``, ``[1, 2]``, ``"s"``); a bare word
    is a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_assignment(text: str) -> tuple[str, Any]:
    """`text` ``"algo.lambda_g=300"`` -> ``("algo.lambda_g", 300)``; UserError without a key
    or a value."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key or not value.strip():
        raise UserError(f"expected key=value, got {text!r}")
    return key, parse_value(value.strip())


def apply_overrides(sections: dict, assignments: Iterable[str],
                    allowed: Sequence[str]) -> dict:
    """Merge ``section.key[.sub]=value`` assignments into a dict of section dicts (a new one).

    Values are type-checked later, by `from_dict`, against the section's dataclass.

    Parameters
    ----------
    sections : dict
        Section dicts, left unchanged; a section it lacks starts empty.
    assignments : iterable of str
        ``section.key=value`` texts, applied in order.
    allowed : sequence of str
        The section names; the result has exactly these.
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


def merge_sections(base: dict, over: dict) -> dict:
    """`over`'s values on top of `base`'s (nested tables merged key by key), as a new dict.

    Parameters
    ----------
    base : dict
        Section dicts (or any nested dict of tables), left unchanged.
    over : dict
        The values that win, left unchanged.
    """
    out = _deep_copy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_sections(out[k], v)
        else:
            out[k] = _deep_copy(v) if isinstance(v, dict) else v
    return out


def _deep_copy(d):
    return {k: _deep_copy(v) if isinstance(v, dict) else v for k, v in d.items()}


def read_toml(path, sections: Sequence[str]) -> dict:
    """The sections of a config file; an unknown section or a malformed file is a UserError.

    Parameters
    ----------
    path : str or Path
        The TOML file.
    sections : sequence of str
        The tables it may hold.
    """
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
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise UserError(
            f"config file {path}: unknown section or key {unknown[0]!r}; "
            f"use the tables {', '.join(f'[{s}]' for s in sections)}"
        )
    for name, value in data.items():
        if not isinstance(value, dict):
            raise UserError(f"config file {path}: {name} must be a table [{name}]")
    return data


def to_toml(sections: dict) -> str:
    """TOML text of `sections` (dataclasses or plain dicts); None values are left out.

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
    """The torch device `name` of a `--device` option, or a UserError saying what to use
    instead."""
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
    in the run file, 0.002 now)"); None where they are equal.

    Parameters
    ----------
    now : dict or value
        The value compared with the run file's.
    had : dict or value
        The run file's.
    prefix : str
        Put before every key (``"task."``).
    where : str
        Where `now` comes from, in the text.
    """
    if isinstance(now, dict) and isinstance(had, dict):
        for k in list(now) + [k for k in had if k not in now]:
            d = first_difference(now.get(k), had.get(k), f"{prefix}{k}.", where)
            if d:
                return d
        return None
    return None if now == had else f"{prefix[:-1]} ({had!r} in the run file, {now!r} {where})"
