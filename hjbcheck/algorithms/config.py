"""What the algorithms' config dataclasses share: the checks of their [algo] values and the
fixed-step mixin of the discrete-time methods.

Every check raises UserError with one line that names the [algo] key, as
hjbcheck.support.config reports a value of the wrong type. The exploration schedule's fields
and checks are `hjbcheck.algorithms.exploration.ExplorationConfig`, which every config inherits.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from hjbcheck.algorithms.exploration import ExplorationConfig
from hjbcheck.support.errors import UserError

__all__ = ["FixedStepConfig", "as_widths", "check_at_least_one", "check_choices",
           "check_positive", "check_widths"]


def check_choices(config, choices: Mapping[str, Iterable[str]], section: str = "algo") -> None:
    """Each field named in `choices` holds one of its allowed values."""
    for name, allowed in choices.items():
        if getattr(config, name) not in allowed:
            raise UserError(f"{section}.{name} must be one of {', '.join(allowed)}, "
                            f"got {getattr(config, name)!r}")


def check_positive(config, names: Iterable[str]) -> None:
    """Each named field is > 0 (NaN is not)."""
    for name in names:
        if not getattr(config, name) > 0:
            raise UserError(f"algo.{name} must be > 0, got {getattr(config, name)}")


def check_at_least_one(config, names: Iterable[str]) -> None:
    """Each named field (a count) is >= 1."""
    for name in names:
        if getattr(config, name) < 1:
            raise UserError(f"algo.{name} must be >= 1, got {getattr(config, name)}")


def as_widths(config, names: Iterable[str]) -> None:
    """The named hidden-width fields as tuples of int (a TOML list or a tuple given in code)."""
    for name in names:
        setattr(config, name, tuple(int(h) for h in getattr(config, name)))


def check_widths(config, names: Iterable[str]) -> None:
    """Each named hidden-width field has at least one layer, every width >= 1."""
    for name in names:
        if not getattr(config, name) or min(getattr(config, name)) < 1:
            raise UserError(f"algo.{name} needs at least one positive width")


@dataclass
class FixedStepConfig(ExplorationConfig):
    """The decision interval of a discrete-time method (MADDPG, MATD3, MAPPO), and the
    exploration schedule."""

    train_dt: float = 0.05
    """The fixed decision interval it is trained at (the DT-MARL comparison's dt_fixed)."""

    def __post_init__(self):
        if not (math.isfinite(self.train_dt) and self.train_dt > 0):
            raise UserError(f"algo.train_dt must be positive, got {self.train_dt}")
        super().__post_init__()
