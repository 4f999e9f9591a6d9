"""The exploration schedule that every algorithm shares: the noise level at environment step k.

The level is a fraction of u_max (in action units for unbounded inputs), constant for the first
`exploration_steps` steps (paper: "the exploration schedule remains fixed" for 1000 steps), then
decaying exponentially with time constant `exploration_decay_steps` towards
`exploration_std_final`:

    std(k) = std_0                                                    k <  k_0
    std(k) = std_f + (std_0 - std_f) exp(-(k - k_0) / tau)            k >= k_0

An algorithm's config holds the four settings as flat fields (the [algo] keys of TOML files and
run files); any object with them is an `ExplorationSettings`.
"""

from __future__ import annotations

import math
from typing import Protocol

from hjbcheck.support.errors import UserError

__all__ = ["ExplorationSettings", "check_exploration", "exploration_std"]


class ExplorationSettings(Protocol):
    """The schedule's settings, as fields of an algorithm's config."""

    @property
    def exploration_steps(self) -> int:
        """Environment steps during which the noise stays at exploration_std."""
        ...

    @property
    def exploration_std(self) -> float:
        """The level during the first exploration_steps (fraction of u_max)."""
        ...

    @property
    def exploration_std_final(self) -> float:
        """The level the decay tends to, same units."""
        ...

    @property
    def exploration_decay_steps(self) -> float:
        """Time constant (environment steps) of the decay after exploration_steps."""
        ...


def exploration_std(config: ExplorationSettings, step: int) -> float:
    """The noise level at environment step `step` (fraction of u_max; see the module doc)."""
    if step < config.exploration_steps:
        return config.exploration_std
    decay = math.exp(-(step - config.exploration_steps) / config.exploration_decay_steps)
    return config.exploration_std_final + (config.exploration_std - config.exploration_std_final) * decay


def check_exploration(config: ExplorationSettings) -> None:
    """UserError (one line, naming the [algo] key) for settings outside the schedule's domain."""
    if config.exploration_steps < 0:
        raise UserError(f"algo.exploration_steps must be >= 0, got {config.exploration_steps}")
    for name in ("exploration_std", "exploration_decay_steps"):
        if not getattr(config, name) > 0:
            raise UserError(f"algo.{name} must be > 0, got {getattr(config, name)}")
    if not config.exploration_std_final >= 0:
        raise UserError(f"algo.exploration_std_final must be >= 0, "
                        f"got {config.exploration_std_final}")
