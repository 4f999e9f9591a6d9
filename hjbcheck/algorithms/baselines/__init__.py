"""Comparison methods; each implements the algorithm protocol (hjbcheck.algorithms.protocol.Algorithm).

- `MADDPG`: multi-agent DDPG trained at a fixed dt, the paper's discrete-time (DT-MARL) baseline.
- `DPI`, `IPI`: differential and integral policy iteration in continuous time (Lee & Sutton,
  2021), model-based and partially model-free; shared parts in `policy_iteration`.
- `HJBPPO`: a PINN (HJB-residual) critic with PPO-clip actors (Mukherjee & Liu, 2023).
- `CTMBRL`: continuous-time model-based actor-critic on a neural-ODE ensemble (Yildiz et al.,
  2021), with a deterministic ensemble in place of the Bayesian one.
"""

from hjbcheck.algorithms.baselines.ctmbrl import CTMBRL, CTMBRLConfig
from hjbcheck.algorithms.baselines.dpi import DPI, DPIConfig
from hjbcheck.algorithms.baselines.hjbppo import HJBPPO, HJBPPOConfig
from hjbcheck.algorithms.baselines.ipi import IPI, IPIConfig
from hjbcheck.algorithms.baselines.maddpg import MADDPG, MADDPGConfig

__all__ = ["CTMBRL", "DPI", "HJBPPO", "IPI", "MADDPG", "CTMBRLConfig", "DPIConfig",
           "HJBPPOConfig", "IPIConfig", "MADDPGConfig"]
