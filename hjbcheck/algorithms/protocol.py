"""The algorithm protocol: what the trainer, the run file, the audit and studies ask of a method.

VIP, its ablation vip-novgi, the discrete-time baselines (trained at a fixed dt with the
per-step discount e^{-rho dt}) and the continuous-time baselines all implement `Algorithm`;
hjbcheck.algorithms.registry.ALGORITHMS registers them by name. Every method is built as
`cls(task, config, seed=seed, device=device)` from a config dataclass that has at least
`batch_size` and `replay_size` (read by the trainer).

Conventions shared by all:

- x is the full task state (M, n), batch first; each agent's actor sees only its own
  observation of it (the whole state, or the task's local observation) and, for
  continuous-time methods, dt. Actions are joint actions (M, m), agent blocks in the positions
  of `task.agent_actions`, inside the input bounds.
- `act(x, dt, step, explore)` draws the exploring action at environment step `step` from the
  shared schedule (hjbcheck.algorithms.exploration); explore=False gives the deterministic policy. Acting
  changes no training state except the exploration noise's generator.
- `update(batch, step)` makes one update at environment step `step`: every schedule of the
  method (learning rates, delays) reads this step, never a step remembered from acting.
- `value`/`value_grad` are the critic's V(x) (M,) and grad V(x) (M, n) on the scale of the
  value itself, so that every method's critic is audited against V* alike.
- `state_dict()` holds tensors and plain python only (run files load with weights_only) and
  everything an exact resume needs; `load_state_dict` restores it.
- `requirements` says what the method needs from a task; `check_requirements` turns a
  mismatch into one line for the user.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from hjbcheck.support.errors import UserError
from hjbcheck.tasks.protocol import Task
from hjbcheck.tasks.rollout import Policy

__all__ = [
    "BATCH_KEYS",
    "SEQUENCE_KEY",
    "TERMINAL_KEY",
    "Algorithm",
    "AlgorithmConfig",
    "Requirements",
    "check_requirements",
    "complete_batch",
    "observation_indices",
    "policy_of",
]

# The replay batch every update receives: tensors with a leading batch axis M.
#   x (M, n), u (M, m), r (M,) the reward rate at the step start, R (M,) the discounted reward
#   integral over the step, x_next (M, n), dt (M,) the interval run.
BATCH_KEYS = ("x", "u", "r", "R", "x_next", "dt")
# And, in the trainer's batches: terminal (M,) 1.0 where the transition ended in a terminal
# state (the value after it is 0), else 0.0 (a time limit too). Updates read it through
# complete_batch, so that a batch without it (a task without terminations, built by hand) works.
TERMINAL_KEY = "terminal"
# And, for a method whose requirements ask for sequences (Requirements.sequence_length L):
# sequence, a dict of the replay's keys shaped (S, L, ...), S = Requirements.sequence_batch,
# each row L consecutive transitions of one copy's episode (x[:, k + 1] = x_next[:, k]; none
# but the last ends the episode), drawn beside the transitions, not instead of them.
SEQUENCE_KEY = "sequence"


def complete_batch(batch: Mapping[str, Any]) -> dict[str, Any]:
    """The entries BATCH_KEYS and TERMINAL_KEY of `batch`; without "terminal" none is
    terminal (zeros like its "R")."""
    out = {k: batch[k] for k in BATCH_KEYS}
    if TERMINAL_KEY in batch:
        out[TERMINAL_KEY] = batch[TERMINAL_KEY]
    else:
        R = batch["R"]
        out[TERMINAL_KEY] = torch.zeros_like(R) if isinstance(R, torch.Tensor) else \
            torch.zeros(len(R))
    return out


@dataclass(frozen=True)
class Requirements:
    """What an algorithm (with its config) needs from a task.

    Attributes
    ----------
    analytic_dynamics : bool
        Uses the task's exact model (e.g. VIP's oracle mode): needs an analytic task.
    local_observations : bool
        Its actors see the task's local observations: the task must define them.
    training_dt : float or None
        Trains at this fixed decision interval (discrete-time methods); None: at the task's
        random dt, one per step from task.dt_range.
    on_policy : bool
        Learns from its own latest rollout: the trainer hands one update all the transitions
        collected since the previous update, in collection order (n_envs rows per step), each
        time they fill its buffer (replay_size, a multiple of n_envs), then empties it;
        False: a replay sample of batch_size every step.
    terminations : bool
        Handles terminal transitions (the batch's "terminal"): every bootstrap term is masked
        by 1 - terminal. Tasks with capabilities.terminations need it.
    sequence_length : int or None
        Fits to contiguous stretches of this many transitions of one copy's episode: each
        replay batch also holds SEQUENCE_KEY, `sequence_batch` of them, and updates start once
        the buffer holds one (off-policy methods only). None: transitions only.
    sequence_batch : int
        Sequences per batch (with sequence_length).
    """

    analytic_dynamics: bool = False
    local_observations: bool = False
    training_dt: float | None = None
    on_policy: bool = False
    terminations: bool = False
    sequence_length: int | None = None
    sequence_batch: int = 0


def check_requirements(name: str, requirements: Requirements, task: Task) -> None:
    """UserError with one line when `task` lacks what algorithm `name` needs."""
    caps = task.capabilities
    if requirements.analytic_dynamics and not caps.analytic_dynamics:
        raise UserError(f"{name} with these settings needs the task's exact model, and task "
                        f"{task.name!r} has no analytic dynamics (e.g. algo.oracle = false)")
    if requirements.local_observations and not caps.local_observations:
        raise UserError(f"task {task.name!r} defines no local observations; "
                        "use algo.observation = full")
    if caps.terminations and not requirements.terminations:
        raise UserError(f"task {task.name!r} has terminal states and {name} does not handle "
                        "terminal transitions; choose an algorithm that does")


def observation_indices(task: Task, observation: str) -> tuple[tuple[int, ...], ...]:
    """Per agent, the state coordinates its actor sees: "full", all of them; "local", the
    task's local observation (checked by `check_requirements` first)."""
    if observation == "full":
        return tuple(tuple(range(task.state_dim)) for _ in range(task.n_agents))
    local = task.local_observations
    if local is None:
        raise UserError(f"task {task.name!r} defines no local observations; "
                        "use algo.observation = full")
    return tuple(tuple(int(i) for i in idx) for idx in local)


class AlgorithmConfig(Protocol):
    """What the trainer reads of every algorithm's config dataclass."""

    @property
    def batch_size(self) -> int:
        """Transitions per update, drawn from the replay buffer."""
        ...

    @property
    def replay_size(self) -> int:
        """Replay buffer capacity in transitions."""
        ...


@runtime_checkable
class Algorithm(Protocol):
    """A trainable multi-agent method with a critic (see the module docstring).

    Attributes
    ----------
    name : str
        Its registry name (hjbcheck.algorithms.registry.ALGORITHMS).
    device : torch.device
    requirements : Requirements
    models : (dynamics, reward) or None
        The learned models, objects with next_state(x, u, dt), rate(x, u, dt) and reward(x, u)
        (the audit checks them); None for a model-free method.
    """

    @property
    def name(self) -> str: ...

    @property
    def device(self) -> torch.device: ...

    @property
    def requirements(self) -> Requirements: ...

    @property
    def models(self) -> tuple[Any, Any] | None: ...

    def act(self, x: Any, dt: Any, step: int, explore: bool) -> torch.Tensor:
        """The joint action (M, m) at environment step `step`, inside the input bounds:
        exploring (the shared schedule at `step`) or deterministic (explore False)."""
        ...

    def update(self, batch: Mapping[str, Any], step: int) -> dict[str, float]:
        """One update on a replay batch (BATCH_KEYS, and TERMINAL_KEY: see complete_batch) at
        environment step `step`; the losses and diagnostics as floats."""
        ...

    def value(self, x: Any) -> torch.Tensor:
        """V(x): (M,), differentiable with respect to a tensor x that requires grad."""
        ...

    def value_grad(self, x: Any) -> torch.Tensor:
        """grad V(x): (M, n), detached."""
        ...

    def policy(self, x: Any, dt: Any) -> torch.Tensor:
        """The deterministic joint action (M, m); dt is ignored by discrete-time methods."""
        ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


def policy_of(algo: Algorithm) -> Policy:
    """The deterministic policy of a trained algorithm as a numpy function, the rollout
    engine's (hjbcheck.tasks.rollout): what the audit, the training's evaluation and the
    studies roll out.

    Parameters
    ----------
    algo : Algorithm
        A trained algorithm (``run.algo``): its ``policy(x, dt)`` on torch tensors, on
        ``algo.device``. Calling it draws from no random generator.

    Returns
    -------
    callable
        (x (M, n), dt (M,)) -> u (M, m), float64 numpy arrays, without gradients.
    """
    dtype = torch.get_default_dtype()

    def policy(x: np.ndarray, dt: np.ndarray) -> np.ndarray:
        xt = torch.as_tensor(x, dtype=dtype, device=algo.device)
        dtt = torch.as_tensor(dt, dtype=dtype, device=algo.device)
        with torch.no_grad():
            return algo.policy(xt, dtt).detach().cpu().double().numpy()

    return policy
