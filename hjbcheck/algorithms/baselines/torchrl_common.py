"""What the torchrl baselines (MAPPO, MATD3, a library MADDPG) share.

torchrl computes their losses, value estimators and target updates; hjbcheck's trainer steps
the environment. torchrl is an optional extra (``pip install 'hjbcheck[baselines]'``) that
takes seconds to import, so it is imported only when one of these algorithms is built:
`library` turns its absence into one line for the user.

Conventions of the three methods:

- The library sees actions normalised by u_max, a = u / u_max in [-1, 1] (u itself for an
  unbounded task): torchrl's bounds, TD3's target smoothing noise and PPO's std are then
  fractions of u_max, as hjbcheck's shared exploration schedule is.
- `DecentralisedActors` is the joint policy made of one actor per agent, each on its own
  observation (the whole state or the task's local observation), never dt; `CentralCritic` is
  a network on the global state (and the joint action, for Q).
- A replay batch becomes a torchrl transition: reward R (the discounted reward integral over
  the fixed step), ("next", "terminated") from the batch's "terminal" flag where the trainer
  gives one (zeros otherwise: hjbcheck's episodes end at a time limit).
- Every random draw of an update (TD3's target noise, minibatch order) comes from the
  algorithm's own generator, saved in its state: the global RNG is left untouched, and a
  loaded state updates exactly as the saved one would.
"""

from __future__ import annotations

import contextlib
import types
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import torch
from torch import nn

from hjbcheck.algorithms.networks import mlp
from hjbcheck.algorithms.protocol import TERMINAL_KEY
from hjbcheck.support.errors import UserError
from hjbcheck.tasks.protocol import Task

__all__ = ["CentralCritic", "DecentralisedActors", "check_fixed_dt", "library", "private_rng",
           "transitions"]


def library(name: str) -> types.SimpleNamespace:
    """The torchrl and tensordict names the baselines use; UserError (one line) without them."""
    try:
        from tensordict import TensorDict
        from tensordict.nn import TensorDictModule
        from torchrl.modules import ProbabilisticActor, ValueOperator
        from torchrl.objectives import ClipPPOLoss, DDPGLoss, SoftUpdate, TD3Loss, ValueEstimators
        from torchrl.objectives.value import GAE
    except ImportError as exc:
        raise UserError(f"algorithm {name!r} needs torchrl ({exc}): "
                        "pip install 'hjbcheck[baselines]'") from None
    return types.SimpleNamespace(
        TensorDict=TensorDict, TensorDictModule=TensorDictModule,
        ProbabilisticActor=ProbabilisticActor, ValueOperator=ValueOperator,
        ClipPPOLoss=ClipPPOLoss, DDPGLoss=DDPGLoss, TD3Loss=TD3Loss, SoftUpdate=SoftUpdate,
        ValueEstimators=ValueEstimators, GAE=GAE)


class DecentralisedActors(nn.Module):
    """The joint deterministic policy a(x) (M, m), normalised by u_max, from one actor per
    agent on its own observation: agent i's block of a is tanh(pi_i(x[:, obs_i])) (pi_i(...)
    for an unbounded task), in the positions of task.agent_actions."""

    def __init__(self, task: Task, observations: Sequence[Sequence[int]],
                 hidden: Sequence[int], activation: str, generator: torch.Generator, device):
        super().__init__()
        self.bounded = task.u_max is not None
        self.actors = nn.ModuleList(
            mlp(len(o), hidden, len(a), activation, generator, device)
            for o, a in zip(observations, task.agent_actions))
        self.observations = [list(o) for o in observations]
        order = [j for a in task.agent_actions for j in a]
        self.joint: torch.Tensor  # concatenated agent blocks -> joint order
        self.register_buffer("joint", torch.argsort(torch.tensor(order, device=device)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        parts = [actor(x[..., o]) for actor, o in zip(self.actors, self.observations)]
        a = torch.cat(parts, dim=-1)[..., self.joint]
        return torch.tanh(a) if self.bounded else a


class CentralCritic(nn.Module):
    """A network on the global state, and on the joint (normalised) action where one is given:
    Q(x, a) or V(x), (M, 1) as torchrl's value keys hold them."""

    def __init__(self, in_dim: int, hidden: Sequence[int], activation: str,
                 generator: torch.Generator, device):
        super().__init__()
        self.net = mlp(in_dim, hidden, 1, activation, generator, device)

    def forward(self, x: torch.Tensor, a: torch.Tensor | None = None) -> torch.Tensor:
        return self.net(x if a is None else torch.cat([x, a], dim=-1))


def check_fixed_dt(name: str, dt: torch.Tensor, train_dt: float, terminal=None) -> None:
    """ValueError unless every transition of the batch is at the fixed training dt; a terminal
    transition ends at its exit time, earlier (it is not bootstrapped, so its dt is unused)."""
    off = torch.abs(dt - train_dt) > 1e-5 * train_dt
    if terminal is not None:
        off &= torch.as_tensor(terminal, device=dt.device) < 0.5
    if torch.any(off):
        raise ValueError(f"{name} trains at the fixed dt {train_dt}; the batch holds dt in "
                         f"[{float(dt[off].min()):.4g}, {float(dt[off].max()):.4g}]")


def transitions(lib, batch: Mapping[str, Any], scale: torch.Tensor, device) -> Any:
    """A replay batch as a torchrl TensorDict of transitions (batch size M): observation,
    action (normalised), and under "next" the observation, the reward R (M, 1) and the
    terminated/done flags (M, 1) from the batch's "terminal" (zeros where it has none)."""
    dtype = torch.get_default_dtype()
    x, u, R, x_next = (torch.as_tensor(batch[k], dtype=dtype, device=device)
                       for k in ("x", "u", "R", "x_next"))
    terminal = batch.get(TERMINAL_KEY)
    ended = (torch.zeros(len(x), dtype=torch.bool, device=device) if terminal is None
             else torch.as_tensor(terminal, device=device) > 0.5)
    return lib.TensorDict({
        "observation": x, "action": u / scale,
        "next": {"observation": x_next, "reward": R[:, None], "terminated": ended[:, None],
                 "done": ended[:, None].clone()},
    }, batch_size=[len(x)], device=device)


@contextlib.contextmanager
def private_rng(generator: torch.Generator) -> Iterator[None]:
    """Run the block on torch's global RNG seeded from `generator` (one draw), then restore the
    global RNG: library code that draws from the global RNG draws from the algorithm's stream."""
    seed = int(torch.randint(2**62, (1,), generator=generator, device=generator.device))
    cuda = [generator.device] if generator.device.type == "cuda" else []
    with torch.random.fork_rng(devices=cuda):
        torch.manual_seed(seed)
        yield
