"""The replay buffer of `hjbcheck train`: the transitions Algorithm 1 collects, sampled for the
algorithm's updates (single transitions, or contiguous sequences of one copy's episode for a
method that fits its model to them) and saved whole in every checkpoint (a resume draws the same
minibatches)."""

from __future__ import annotations

import numpy as np
import torch

from hjbcheck.support.errors import UserError

__all__ = ["ReplayBuffer"]


class ReplayBuffer:
    """A ring buffer of transitions as torch tensors, sampled uniformly with its own generator.

    Keys: x (n), u (m), r (), R (), x_next (n), dt (), terminal () as 0.0 / 1.0, matching
    `algo.update`'s batch (hjbcheck.algorithms.protocol.BATCH_KEYS). Beside them, outside the
    batches, `episode_end` marks the transitions that ended their copy's episode (a terminal
    state or the time limit): no sequence runs past one (`sample_sequences`).

    Parameters
    ----------
    capacity : int
        The most transitions held; the oldest are overwritten first.
    state_dim : int
        n, the length of x and x_next.
    action_dim : int
        m, the length of the joint action u.
    seed : int
        Seeds the sampling generator.
    device : str or torch.device
        Where the tensors live.
    """

    def __init__(self, capacity: int, state_dim: int, action_dim: int, seed: int, device="cpu"):
        if capacity < 1:
            raise UserError(f"replay capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)
        self.device = torch.device(device)
        dtype = torch.get_default_dtype()
        shapes = {"x": (state_dim,), "u": (action_dim,), "r": (), "R": (), "x_next": (state_dim,),
                  "dt": (), "terminal": ()}
        self.data = {k: torch.zeros((self.capacity, *s), dtype=dtype, device=self.device)
                     for k, s in shapes.items()}
        self.episode_end = torch.zeros(self.capacity, dtype=torch.bool, device=self.device)
        self.pos = 0
        self.size = 0
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(int(seed))

    def __len__(self) -> int:
        return self.size

    def add(self, end=None, **batch) -> None:
        """Append a batch of transitions (arrays or tensors with a leading batch axis; without
        "terminal", none is terminal). `end`: where a transition ended its copy's episode (a
        terminal state or the time limit); without it, where it is terminal."""
        count = len(batch["x"])
        idx = (self.pos + torch.arange(count, device=self.device)) % self.capacity
        for k, store in self.data.items():
            value = batch[k] if k != "terminal" or k in batch else np.zeros(count)
            store[idx] = torch.as_tensor(np.asarray(value), dtype=store.dtype, device=self.device)
        ended = self.data["terminal"][idx] > 0 if end is None else \
            torch.as_tensor(np.asarray(end), device=self.device).bool()
        self.episode_end[idx] = ended
        self.pos = (self.pos + count) % self.capacity
        self.size = min(self.size + count, self.capacity)

    def drain(self) -> dict:
        """All stored transitions in the order they were added (a buffer filled from empty to
        at most its capacity), and empty the buffer: an on-policy algorithm's rollout."""
        batch = {k: v[: self.size].clone() for k, v in self.data.items()}
        self.pos = self.size = 0
        return batch

    def sample(self, count: int) -> dict:
        """`count` transitions drawn uniformly, with replacement."""
        idx = torch.randint(self.size, (count,), generator=self.generator, device=self.device)
        return {k: v[idx] for k, v in self.data.items()}

    def _chronological(self) -> torch.Tensor:
        """The slots of the stored transitions, oldest first."""
        ages = torch.arange(self.size, device=self.device)
        return ages if self.size < self.capacity else (self.pos + ages) % self.capacity

    def sequence_starts(self, length: int, stride: int) -> torch.Tensor:
        """The chronological positions j (0 the oldest stored transition) that start a sequence
        of `length` transitions of one copy's episode: j, j + stride, ..., j + (length - 1)
        stride are all stored and none of the first length - 1 ended its episode (the last one
        may). Consecutive transitions of a copy lie `stride` apart when every `add` appends
        `stride` rows, one per copy in a fixed order (the trainer: n_envs)."""
        span = (length - 1) * stride
        count = self.size - span
        if count <= 0:
            return torch.zeros(0, dtype=torch.long, device=self.device)
        ended = self.episode_end[self._chronological()]
        ok = torch.ones(count, dtype=torch.bool, device=self.device)
        for k in range(length - 1):
            ok &= ~ended[k * stride: k * stride + count]
        return torch.nonzero(ok).squeeze(1)

    def sample_sequences(self, count: int, length: int, stride: int) -> dict:
        """`count` sequences of `length` consecutive transitions of one copy's episode, drawn
        uniformly with replacement among those stored (`sequence_starts`): each key (count,
        length, ...), x[:, k + 1] = x_next[:, k]. UserError where none is stored yet."""
        starts = self.sequence_starts(length, stride)
        if len(starts) == 0:
            raise UserError(f"the replay buffer holds no sequence of {length} transitions yet")
        pick = starts[torch.randint(len(starts), (count,), generator=self.generator,
                                    device=self.device)]
        offsets = stride * torch.arange(length, device=self.device)
        idx = self._chronological()[pick[:, None] + offsets]
        return {k: v[idx] for k, v in self.data.items()}

    def state_dict(self) -> dict:
        """The stored transitions, the ring position and the generator's state (a checkpoint)."""
        return {"data": {k: v[: self.size].clone() for k, v in self.data.items()},
                "episode_end": self.episode_end[: self.size].clone(), "pos": self.pos, "size": self.size, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        """Restore what `state_dict` returned; UserError if it holds more than the capacity."""
        size = int(state["size"])
        if size > self.capacity:
            raise UserError(f"saved replay buffer holds {size} > capacity {self.capacity}")
        for k, v in self.data.items():
            if k == "terminal" and k not in state["data"]:  # run files before terminations
                v[:size] = 0.0
                continue
            v[:size] = state["data"][k].to(self.device)
        # Run files from before sequences: their episode ends are unknown, so every stored
        # transition counts as one and no sequence runs through them.
        saved_ends = state.get("episode_end")
        self.episode_end[:size] = True if saved_ends is None else saved_ends.to(self.device)
        self.pos, self.size = int(state["pos"]), size
        self.generator.set_state(state["generator"].cpu())
