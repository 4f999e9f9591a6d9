"""The algorithm registry: every name `--algo` accepts, with its class and its config.

Prose elsewhere points here rather than listing the names (a list goes stale).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

from hjbcheck.algorithms.baselines.ctmbrl import CTMBRL, CTMBRLConfig
from hjbcheck.algorithms.baselines.dpi import DPI, DPIConfig
from hjbcheck.algorithms.baselines.hjbppo import HJBPPO, HJBPPOConfig
from hjbcheck.algorithms.baselines.ipi import IPI, IPIConfig
from hjbcheck.algorithms.baselines.maddpg import MADDPG, MADDPGConfig
from hjbcheck.algorithms.baselines.torchrl_ddpg import (
    MATD3,
    MATD3Config,
    TorchRLMADDPG,
    TorchRLMADDPGConfig,
)
from hjbcheck.algorithms.baselines.torchrl_mappo import MAPPO, MAPPOConfig
from hjbcheck.algorithms.protocol import Algorithm
from hjbcheck.algorithms.vip import VIP, VIPConfig
from hjbcheck.support.config import from_dict
from hjbcheck.support.errors import UserError
from hjbcheck.tasks.protocol import Task

__all__ = ["ALGORITHMS", "AlgoSpec", "AlgorithmClass", "get_algorithm"]



class AlgorithmClass(Protocol):
    """How every algorithm is built: cls(task, config, seed=seed, device=device)."""

    def __call__(self, task: Task, config: Any, *, seed: int, device: Any) -> Algorithm: ...


@dataclass(frozen=True)
class AlgoSpec:
    """How to build one named algorithm.

    Parameters
    ----------
    name : str
        The registry name (``--algo``).
    algorithm : class
        The algorithm (hjbcheck.algorithms.protocol.Algorithm), built as
        ``algorithm(task, config, seed=seed, device=device)``.
    config : class
        Its config dataclass (the [algo] table).
    variant : str, optional
        The value of the config's `variant` field that this name stands for (VIP ablations).
    run_file_fallbacks : dict, optional
        [algo] values for keys that older run files lack: the behaviour they were trained
        with, not today's default.
    """

    name: str
    algorithm: AlgorithmClass
    config: type
    variant: str | None = None
    run_file_fallbacks: Mapping[str, Any] = field(default_factory=dict)

    def make_config(self, values: dict | None = None) -> Any:
        """The config from a (partial) [algo] dict, type-checked; the variant follows the name."""
        values = dict(values or {})
        if self.variant is not None:
            given = values.get("variant", self.variant)
            if given != self.variant:
                raise UserError(
                    f"algo.variant = {given!r} contradicts algorithm {self.name!r}; "
                    "choose the variant with --algo and leave algo.variant out"
                )
            values["variant"] = self.variant
        return from_dict(self.config, values, "algo")

    def build(self, task: Task, config, seed: int, device="cpu") -> Algorithm:
        return self.algorithm(task, config, seed=seed, device=device)


ALGORITHMS = {
    "vip": AlgoSpec("vip", VIP, VIPConfig, variant="vip",
                    run_file_fallbacks=VIPConfig.RUN_FILE_FALLBACKS),
    "vip-novgi": AlgoSpec("vip-novgi", VIP, VIPConfig, variant="vip-novgi",
                          run_file_fallbacks=VIPConfig.RUN_FILE_FALLBACKS),
    "maddpg": AlgoSpec("maddpg", MADDPG, MADDPGConfig),
    "dpi": AlgoSpec("dpi", DPI, DPIConfig),
    "ipi": AlgoSpec("ipi", IPI, IPIConfig),
    "hjbppo": AlgoSpec("hjbppo", HJBPPO, HJBPPOConfig),
    "ctmbrl": AlgoSpec("ctmbrl", CTMBRL, CTMBRLConfig),
    # torchrl is imported when one of these is built (the baselines extra; UserError without).
    "mappo": AlgoSpec("mappo", MAPPO, MAPPOConfig),
    "matd3": AlgoSpec("matd3", MATD3, MATD3Config),
    "maddpg-torchrl": AlgoSpec("maddpg-torchrl", TorchRLMADDPG, TorchRLMADDPGConfig),
}


def get_algorithm(name: str) -> AlgoSpec:
    if name not in ALGORITHMS:
        raise UserError(f"unknown algorithm {name!r}; known: {', '.join(ALGORITHMS)}")
    return ALGORITHMS[name]
