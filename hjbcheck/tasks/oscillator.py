"""The paper's coupled spring-damper oscillator (appendix "Coupled Oscillator"), as a chain.

Agent i owns mass i with state (x_i, v_i) and force u_i:

    x_i' = v_i,    v_i' = -k x_i - b v_i + u_i,        |u_i| <= u_max,

and all agents share the reward

    r = -scale * ( sum_i x_i^2 + lambda_c sum_{i ~ i+1} (x_i - x_{i+1})^2 + beta sum_i u_i^2 ).

With two agents this is exactly the paper's task (k=1, b=0.5, lambda_c=2, beta=0.01, u_max=10,
scale 1/10, 50 steps, positions starting uniform in [0.9, 1.1], velocities at 0). The chain
generalises the coupling to neighbours i, i+1. The state layout is (x1, v1, x2, v2, ...).
"""

from __future__ import annotations

import numpy as np

from analytic.problem import LinearQuadraticProblem, ProblemError


class Oscillator(LinearQuadraticProblem):
    """A chain of N >= 2 coupled oscillators; a linear-quadratic problem with bounded inputs."""

    def __init__(
        self,
        n_agents: int = 2,
        k: float = 1.0,
        b: float = 0.5,
        lambda_c: float = 2.0,
        beta: float = 0.01,
        u_max: float | None = 10.0,
        reward_scale: float = 0.1,
        rho: float = 0.95,
        dt_range=(0.01, 0.1),
        episode_steps: int = 50,
        initial_position=(0.9, 1.1),
        box=(-1.0, 1.0),
    ):
        n_agents = int(n_agents)
        if n_agents < 2:
            raise ProblemError(f"the oscillator chain needs n_agents >= 2, got {n_agents}")
        if beta <= 0 or reward_scale <= 0:
            raise ProblemError("beta and reward_scale must be positive")
        self.k, self.b, self.lambda_c, self.beta = float(k), float(b), float(lambda_c), float(beta)
        self.reward_scale = float(reward_scale)
        self.initial_position = tuple(float(p) for p in initial_position)
        self.box = tuple(float(p) for p in box)
        n = 2 * n_agents
        A = np.zeros((n, n))
        B = np.zeros((n, n_agents))
        for i in range(n_agents):
            A[2 * i, 2 * i + 1] = 1.0
            A[2 * i + 1, 2 * i] = -self.k
            A[2 * i + 1, 2 * i + 1] = -self.b
            B[2 * i + 1, i] = 1.0
        # Position weights: each x_i^2 plus lambda_c (x_i - x_{i+1})^2 for each neighbour pair.
        Qx = np.eye(n_agents)
        for i in range(n_agents - 1):
            d = np.zeros(n_agents)
            d[i], d[i + 1] = 1.0, -1.0
            Qx += self.lambda_c * np.outer(d, d)
        Q = np.zeros((n, n))
        Q[0::2, 0::2] = Qx
        Q *= self.reward_scale
        R = self.reward_scale * self.beta * np.eye(n_agents)
        initial_low = np.zeros(n)
        initial_high = np.zeros(n)
        initial_low[0::2], initial_high[0::2] = self.initial_position
        super().__init__(
            A, B, Q, R, rho=rho, u_max=u_max, name="oscillator",
            initial_low=initial_low, initial_high=initial_high,
            box_low=self.box[0], box_high=self.box[1],
            dt_range=dt_range, episode_steps=episode_steps,
        )

    @property
    def position_dims(self) -> tuple[int, ...]:
        """The state coordinates of the agents' positions x_i (the paper's d1-d2 frame)."""
        return tuple(range(0, self.state_dim, 2))

    @property
    def local_observations(self) -> tuple[tuple[int, ...], ...]:
        """Per agent, the state coordinates it observes locally: (x_j, v_j) of j = i-1, i, i+1."""
        last = self.n_agents - 1
        return tuple(
            tuple(k for j in range(max(i - 1, 0), min(i + 1, last) + 1) for k in (2 * j, 2 * j + 1))
            for i in range(self.n_agents)
        )

    def params(self) -> dict:
        return {
            "kind": "oscillator",
            "n_agents": self.n_agents,
            "k": self.k,
            "b": self.b,
            "lambda_c": self.lambda_c,
            "beta": self.beta,
            "u_max": None if self.u_max is None else float(self.u_max[0]),
            "reward_scale": self.reward_scale,
            "rho": self.rho,
            "dt_range": list(self.dt_range),
            "episode_steps": self.episode_steps,
            "initial_position": list(self.initial_position),
            "box": list(self.box),
        }
