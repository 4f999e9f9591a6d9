"""The comparison methods; each implements the algorithm protocol
(hjbcheck.algorithms.protocol.Algorithm) and is registered by name in
hjbcheck.algorithms.registry.ALGORITHMS, where the list of them lives.

Each module's docstring says what it implements, from which paper, and links its page under
docs/algorithms/. What several share: `policy_iteration` (DPI and IPI), `rollouts` (the time
structure of an on-policy rollout), `torchrl_common` (the methods on torchrl's losses).
"""

from hjbcheck.algorithms.baselines.ctmbrl import CTMBRL, CTMBRLConfig
from hjbcheck.algorithms.baselines.dpi import DPI, DPIConfig
from hjbcheck.algorithms.baselines.hjbppo import HJBPPO, HJBPPOConfig
from hjbcheck.algorithms.baselines.ipi import IPI, IPIConfig
from hjbcheck.algorithms.baselines.maddpg import MADDPG, MADDPGConfig

__all__ = ["CTMBRL", "DPI", "HJBPPO", "IPI", "MADDPG", "CTMBRLConfig", "DPIConfig",
           "HJBPPOConfig", "IPIConfig", "MADDPGConfig"]
