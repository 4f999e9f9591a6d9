"""Comparison methods with the VIP interface (act, update, value, value_grad, policy, state_dict).

- `MADDPG`: multi-agent DDPG trained at a fixed dt, the paper's discrete-time (DT-MARL) baseline.
"""

from hjbcheck.baselines.maddpg import MADDPG, MADDPGConfig

__all__ = ["MADDPG", "MADDPGConfig"]
