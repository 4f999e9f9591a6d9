"""Typed JSON records: dataclasses written to JSON field by field and read back by their types.

The engine under audit.json. A `Record` is a dataclass whose `to_json()` writes its fields in
order (nested records, dicts and lists of them too) and whose `from_json()` reads a dict back
through the fields' annotations (records, dicts, lists, tuples, unions with None and Skipped,
floats from JSON integers). Keys a reader does not know are ignored, so a file written by a
later version with more keys still reads; a required field that is missing is a UserError.

- `Skipped(reason)`: a part that was not measured, {"skipped": reason} in JSON.
- `OPTIONAL` (field metadata): a field left out of the JSON while it holds its default, so
  that files written before it existed read back to themselves.
- `json_key(name)`: a field written under another key (a Python keyword: "pass", "return").
- `Sampled`: the fields saying how a number was made (over which states, how many, seed,
  method), written after the numbers.
- `PerDistribution`: one metrics record per state distribution and the primary one, whose
  metrics are also written at the section's top level.
- `Document`: a record that is a whole file, with a `schema` key checked on reading, and
  `Document.read(path)`.

The analytic audit's sections are in hjbcheck.audit.sections.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from hjbcheck.support.errors import UserError

if TYPE_CHECKING:  # typing.Self from Python 3.11 on
    from typing_extensions import Self

__all__ = ["OPTIONAL", "Document", "PerDistribution", "Record", "Sampled", "Skipped", "json_key"]


@dataclass(frozen=True)
class Skipped:
    """A part of the audit that was not measured, and why."""

    reason: str

    def to_json(self) -> dict:
        return {"skipped": self.reason}


# Metadata of a field that a run may lack: absent from the JSON while it holds its default.
OPTIONAL = {"optional": True}


def json_key(name: str, **kwargs) -> Any:
    """A field written under another JSON key (a Python keyword such as "pass" or "return")."""
    return field(metadata={"key": name}, **kwargs)


def _json(value):
    if isinstance(value, (Record, Skipped)):
        return value.to_json()
    if isinstance(value, dict):
        return {str(k): _json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json(v) for v in value]
    return value


def _from(tp, value, where: str):
    """A JSON value as the annotated type tp (records, dicts, lists, unions, scalars)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        if isinstance(value, dict) and "skipped" in value and Skipped in args:
            return Skipped(str(value["skipped"]))
        rest = [a for a in args if a not in (type(None), Skipped)]
        return _from(rest[0], value, where) if len(rest) == 1 else value
    if origin is dict:
        _, item = typing.get_args(tp)
        if not isinstance(value, dict):
            raise UserError(f"audit.json: {where} should be a mapping")
        return {k: _from(item, v, f"{where}.{k}") for k, v in value.items()}
    if origin in (list, tuple):
        item = typing.get_args(tp)[0]
        if not isinstance(value, list):
            raise UserError(f"audit.json: {where} should be a list")
        out = [_from(item, v, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if isinstance(tp, type) and issubclass(tp, Record):
        if not isinstance(value, dict):
            raise UserError(f"audit.json: {where} should be a mapping")
        return tp.from_json(value, where)
    if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        try:
            return float(value)
        except OverflowError:  # a JSON integer beyond any float
            raise UserError(f"audit.json: {where} is out of range ({str(value)[:20]}...)") \
                from None
    return value


class Record:
    """A dataclass written to JSON field by field (nested records too) and read back alike."""

    def _json_fields(self) -> dict:
        out = {}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if f.metadata.get("optional") and value == f.default:
                continue
            out[f.metadata.get("key", f.name)] = _json(value)
        return out

    def to_json(self) -> dict:
        """The section as audit.json writes it (plain dicts, lists, numbers, strings)."""
        return self._json_fields()

    @classmethod
    def from_json(cls, d: dict, where: str = ""):
        """The section read from its audit.json dict (keys it does not know are ignored)."""
        hints = typing.get_type_hints(cls)
        kwargs = {}
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            name = f.metadata.get("key", f.name)
            if name in d:
                kwargs[f.name] = _from(hints[f.name], d[name], f"{where}.{name}".lstrip("."))
            elif (f.default is dataclasses.MISSING
                  and f.default_factory is dataclasses.MISSING):
                raise UserError(f"audit.json: {where or 'the file'} has no {name!r}")
        return cls(**kwargs)


@dataclass(kw_only=True)
class Sampled(Record):
    """How a number was made: over which states, how many, with which seed and method."""

    distribution: str
    count: int
    seed: int
    method: Any  # a description, or {ground-truth method: valid states measured}
    # the distribution's states left out for invalid ground truth (absent from files before it)
    excluded: int | None = field(default=None, metadata=OPTIONAL)

    @staticmethod
    def how(distribution: str, count, seed, method) -> dict:
        """The fields of a Sampled record (count and seed as ints), for a subclass's keywords."""
        return {"distribution": distribution, "count": int(count), "seed": int(seed),
                "method": method}

    def to_json(self) -> dict:
        # the measured numbers first, how they were made after them
        d = self._json_fields()
        how = {k: d.pop(k) for k in ("distribution", "count", "seed", "method", "excluded")
               if k in d}
        return {**d, **how}


class PerDistribution(Record):
    """A section with one metrics record per state distribution and a primary distribution."""

    by_distribution: dict
    primary: str

    @property
    def primary_metrics(self) -> Any:
        """The metrics of the primary distribution (what the checks read)."""
        return self.by_distribution[self.primary]

    def to_json(self) -> dict:
        d = self._json_fields()
        return {**d, **self.primary_metrics.to_json()}


class Document(Record):
    """A record that is a whole JSON file: its `schema` field names the layout, and reading
    accepts only the schemas in READS."""

    READS: ClassVar[tuple[str, ...]] = ()  # the schemas from_json reads

    @classmethod
    def from_json(cls, d: dict, where: str = ""):
        schema = d.get("schema") if isinstance(d, dict) else None
        if schema not in cls.READS:
            raise UserError(f"audit.json: schema {schema!r} is not one this hjbcheck reads "
                            f"({', '.join(cls.READS)})")
        return super().from_json(d, where)

    @classmethod
    def read(cls, path) -> Self:
        """The file at `path` as this document; UserError (one line) when it is not one."""
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise UserError(f"{path}: not a readable audit.json ({exc})") from None
        if not isinstance(d, dict):
            raise UserError(f"{path}: not an audit.json (no mapping at the top)")
        try:
            return cls.from_json(d)
        except UserError as exc:
            raise UserError(f"{path}: {exc}") from None
