"""The exploration schedule that every algorithm shares: the noise level at environment step k.

The level is a fraction of u_max (in action units for unbounded inputs), constant for the first
`exploration_steps` steps (paper: "the exploration schedule remains fixed" for 1000 steps), then
decaying exponentially with time constant `exploration_decay_steps` towards
`exploration_std_final`:

    std(k) = std_0                                                    k <  k_0
    std(k) = std_f + (std_0 - std_f) exp(-(k - k_0) / tau)            k >= k_0

Every algorithm's config holds the four settings as flat fields (the [algo] keys of TOML files and
run files) by inheriting `ExplorationConfig`, which also checks them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hjbcheck.support.errors import UserError

__all__ = ["ExplorationConfig", "exploration_std"]


@dataclass
class ExplorationConfig:
    """The schedule's settings, a mixin of every algorithm's config dataclass; a subclass
    that defines its own __post_init__ calls this one (super().__post_init__())."""

    exploration_steps: int = 1000
    """Environment steps during which the exploration noise stays at exploration_std (paper:
    1000); it decays afterwards (the schedule every algorithm shares,
    hjbcheck.algorithms.exploration)."""

    exploration_std: float = 0.3
    """Standard deviation of the exploration noise (of the Gaussian policies, for the methods
    that have them) during the first exploration_steps, as a fraction of u_max (in action
    units for unbounded inputs)."""

    exploration_std_final: float = 0.05
    """The level the standard deviation decays to, same units."""

    exploration_decay_steps: float = 2000.0
    """Time constant (environment steps) of the exponential decay after exploration_steps."""

    def __post_init__(self):
        # UserError (one line, naming the [algo] key) for settings outside the schedule's domain.
        if self.exploration_steps < 0:
            raise UserError(f"algo.exploration_steps must be >= 0, got {self.exploration_steps}")
        for name in ("exploration_std", "exploration_decay_steps"):
            if not getattr(self, name) > 0:
                raise UserError(f"algo.{name} must be > 0, got {getattr(self, name)}")
        if not self.exploration_std_final >= 0:
            raise UserError(f"algo.exploration_std_final must be >= 0, "
                            f"got {self.exploration_std_final}")


def exploration_std(config: ExplorationConfig, step: int) -> float:
    """The noise level at environment step `step` (fraction of u_max; see the module doc)."""
    if step < config.exploration_steps:
        return config.exploration_std
    decay = math.exp(-(step - config.exploration_steps) / config.exploration_decay_steps)
    return config.exploration_std_final + (config.exploration_std - config.exploration_std_final) * decay
