"""The networks of VIP (paper Table "network architectures") and the exact model of a task.

- `DynamicsModel`: the one-step map x' = F(x, u, dt) (paper eq. dyna), written as
  x' = x + dt h(x, u, dt) so that the rate (x' - x)/dt = h is the network's output itself;
- `RewardModel`: the reward rate r(x, u) (paper eq. reward);
- `ValueNetwork`: the critic V(x);
- `TrueModel`: the task's own dynamics and reward behind the same interface as the two learned
  models (`next_state`, `rate`, `reward`), for oracle runs and for tests;
- `mlp`, the fully connected network every method builds on, with `near_zero_output` (the
  actors' initialisation) and `soft_update` (the target networks').

All of them work on batches: x (M, n), u (M, m), dt (M,).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from analytic.problem import LinearQuadraticProblem, Problem

__all__ = [
    "ACTIVATIONS",
    "DynamicsModel",
    "RewardModel",
    "Standardiser",
    "TrueModel",
    "ValueNetwork",
    "mlp",
    "near_zero_output",
    "soft_update",
]

ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "silu": nn.SiLU}


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, activation: str = "relu",
        generator: torch.Generator | None = None, device=None) -> nn.Sequential:
    """A fully connected network in_dim -> hidden... -> out_dim with `activation` between layers.

    With a generator, every layer gets PyTorch's default Linear initialisation,
    U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases, drawn from that generator only
    (so that a seed fixes the weights without touching the global RNG).
    """
    if activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; choose one of {sorted(ACTIVATIONS)}")
    dims = [int(in_dim), *(int(h) for h in hidden), int(out_dim)]
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(dims)):
        if generator is None:
            layer = nn.Linear(a, b, device=device)
        else:
            layer = torch.nn.utils.skip_init(nn.Linear, a, b, device=device or "cpu")
            bound = 1.0 / math.sqrt(a)
            with torch.no_grad():
                layer.weight.uniform_(-bound, bound, generator=generator)
                layer.bias.uniform_(-bound, bound, generator=generator)
        layers.append(layer)
        if i < len(dims) - 2:
            layers.append(ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


def near_zero_output(net: nn.Module) -> None:
    """Scale the last layer's weights of an `mlp` by 0.01 and zero its bias: an actor's initial
    action is then near zero, so that early rollouts explore around the uncontrolled system
    instead of along a random constant force of a few u_max tenths."""
    last = net[-1] if isinstance(net, nn.Sequential) else None
    if not isinstance(last, nn.Linear):
        raise TypeError(f"near_zero_output needs an mlp ending in a Linear layer, got {net!r}")
    with torch.no_grad():
        last.weight.mul_(0.01)
        last.bias.zero_()


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- target + tau (source - target), parameter by parameter (the soft update of a
    target network, rate tau)."""
    for p, q in zip(source.parameters(), target.parameters()):
        q.lerp_(p, tau)


def robust_square(error: torch.Tensor, huber: float | None = None) -> torch.Tensor:
    """error^2 elementwise, or with `huber` = delta > 0 the Huber loss 2 huber_delta(error),
    equal to error^2 within |error| <= delta and growing as 2 delta |error| - delta^2 beyond.

    Why: a few transitions far from the rest (MPE's stiff contacts: rates 5-20 standard
    deviations out) dominate a squared loss, and the fit of everything else stays at its error
    floor; on mpe-spread the velocity rate's median error at contact-free states is 13% after
    10000 Adam steps with the square, 2.7% with delta 0.1 (docs/algorithms/vip.md).
    """
    if huber is None:
        return error ** 2
    return 2.0 * torch.nn.functional.huber_loss(error, torch.zeros_like(error), reduction="none",
                                                delta=float(huber))


class Standardiser(nn.Module):
    """z = (v - mean) / std per feature, with mean and std buffers set once from data by `fit`.

    Until `fit` is called it is the identity. A feature that is constant in the data (std 0, e.g.
    dt when training at a fixed step) keeps std 1, so it is only shifted.
    """

    mean: torch.Tensor
    std: torch.Tensor
    fitted: torch.Tensor

    def __init__(self, dim: int, device=None):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim, device=device))
        self.register_buffer("std", torch.ones(dim, device=device))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool, device=device))

    @torch.no_grad()
    def fit(self, data: torch.Tensor) -> None:
        mean = data.mean(dim=0)
        std = data.std(dim=0, unbiased=False) if data.shape[0] > 1 else torch.zeros_like(mean)
        scale = torch.clamp(mean.abs(), min=1.0)
        self.mean.copy_(mean)
        self.std.copy_(torch.where(std > 1e-6 * scale, std, torch.ones_like(std)))
        self.fitted.fill_(True)

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        return (v - self.mean) / self.std

    def inverse(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.std + self.mean


class DynamicsModel(nn.Module):
    """The learned one-step map x' = x + dt h(x, u, dt) (paper eq. dyna).

    The paper fits a network to x' directly and recovers the rate by the finite difference
    (F(x, u) - x)/dt. That difference divides the network's error by dt: an error of 1e-3 in x'
    is an error of 0.1 in the rate at dt = 0.01, and the HJB residual and the advantage need the
    rate. Here the network outputs the rate h itself (standardised), the one-step map is
    x + dt h, and the rate carries the network's error undivided. h depends on dt because the
    mean rate over a zero-order-hold step is f(x, u) + dt/2 (df/dx) f + O(dt^2), not f.

    Parameters
    ----------
    state_dim, action_dim : int
    hidden : sequence of int
        Hidden layer widths (paper: 128, 128).
    activation : "relu", "tanh" or "silu"
        (paper: ReLU).
    generator : torch.Generator, optional
        Source of the initial weights.
    device : torch.device or str, optional
    """

    def __init__(self, state_dim: int, action_dim: int, hidden: Sequence[int] = (128, 128),
                 activation: str = "relu", generator: torch.Generator | None = None, device=None):
        super().__init__()
        self.state_dim, self.action_dim = int(state_dim), int(action_dim)
        self.net = mlp(state_dim + action_dim + 1, hidden, state_dim, activation, generator, device)
        self.input_norm = Standardiser(state_dim + action_dim + 1, device)
        self.rate_norm = Standardiser(state_dim, device)

    @property
    def fitted(self) -> bool:
        """Whether the normalisation has been set from data."""
        return bool(self.input_norm.fitted)

    def fit_normalisation(self, x, u, dt, x_next) -> None:
        """Set the input and rate standardisation from transitions (x, u, dt) -> x_next."""
        self.input_norm.fit(torch.cat([x, u, dt[:, None]], dim=1))
        self.rate_norm.fit((x_next - x) / dt[:, None])

    def rate(self, x, u, dt) -> torch.Tensor:
        """The model's mean rate over a step of length dt, (x' - x)/dt = h(x, u, dt): (M, n).

        As dt -> 0 it tends to the instantaneous rate f(x, u), so VIP evaluates it at dt = 0
        where it needs f (the HJB residual and the advantage). At the step's own dt it carries
        the O(dt) term: on oscillator data (dt in [0.01, 0.1], 4000 Adam steps) h(x, u, 0) was
        within 1.2% of f, h(x, u, dt) within 3.4%.
        """
        z = self.input_norm(torch.cat([x, u, dt[:, None]], dim=1))
        return self.rate_norm.inverse(self.net(z))

    def next_state(self, x, u, dt) -> torch.Tensor:
        """x' = x + dt h(x, u, dt): (M, n)."""
        return x + dt[:, None] * self.rate(x, u, dt)

    def loss(self, x, u, dt, x_next, huber: float | None = None) -> torch.Tensor:
        """Paper eq. dyna, ||F(x, u, dt) - x'||^2, per state coordinate divided by (dt std_rate)^2;
        with `huber` = delta, the Huber loss of each standardised coordinate's error instead
        (quadratic within delta standard deviations, linear beyond, scaled to agree with the
        square for small errors: `robust_square`).

        With F = x + dt h this is the squared error of the standardised rate, ||(h - (x'-x)/dt)
        / std_rate||^2: every dt counts alike, where eq. dyna as written weights a sample by
        dt^2 and leaves the rate at small dt, the one the residual needs, nearly free. The
        target (x' - x)/dt is exact here (the simulator is deterministic); the paper's caution
        about it concerns a network that outputs x', whose own error the difference amplifies.
        """
        target = self.rate_norm((x_next - x) / dt[:, None])
        pred = self.net(self.input_norm(torch.cat([x, u, dt[:, None]], dim=1)))
        return robust_square(pred - target, huber).sum(dim=1).mean()


class RewardModel(nn.Module):
    """The learned reward rate r(x, u) (paper eq. reward): (M, n), (M, m) -> (M,).

    Parameters are those of `DynamicsModel`.
    """

    def __init__(self, state_dim: int, action_dim: int, hidden: Sequence[int] = (128, 128),
                 activation: str = "relu", generator: torch.Generator | None = None, device=None):
        super().__init__()
        self.state_dim, self.action_dim = int(state_dim), int(action_dim)
        self.net = mlp(state_dim + action_dim, hidden, 1, activation, generator, device)
        self.input_norm = Standardiser(state_dim + action_dim, device)
        self.reward_norm = Standardiser(1, device)

    @property
    def fitted(self) -> bool:
        return bool(self.input_norm.fitted)

    def fit_normalisation(self, x, u, r) -> None:
        """Set the input and output standardisation from samples r = r(x, u)."""
        self.input_norm.fit(torch.cat([x, u], dim=1))
        self.reward_norm.fit(r[:, None])

    def reward(self, x, u) -> torch.Tensor:
        z = self.input_norm(torch.cat([x, u], dim=1))
        return self.reward_norm.inverse(self.net(z))[:, 0]

    def loss(self, x, u, r, huber: float | None = None) -> torch.Tensor:
        """Paper eq. reward, ||r_phi(x, u) - r||^2, on the standardised reward (`huber`: as
        `DynamicsModel.loss`)."""
        pred = self.net(self.input_norm(torch.cat([x, u], dim=1)))[:, 0]
        return robust_square(pred - self.reward_norm(r[:, None])[:, 0], huber).mean()


class ValueNetwork(nn.Module):
    """The critic V(x): (M, n) -> (M,) (paper: FC 128 - FC 128 - FC 1, tanh or ReLU).

    Tanh (the paper's choice) keeps grad V smooth; with ReLU grad V is piecewise constant and
    the residual's derivative with respect to the weights sees no curvature.
    """

    def __init__(self, state_dim: int, hidden: Sequence[int] = (128, 128),
                 activation: str = "tanh", generator: torch.Generator | None = None, device=None):
        super().__init__()
        self.state_dim = int(state_dim)
        self.net = mlp(state_dim, hidden, 1, activation, generator, device)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)[:, 0]

    def value_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """V(x) (M,) and grad V(x) (M, n) by the chain rule written out: the forward pass keeps
        each hidden layer's activation derivative s_k, and grad V = W_1' (s_1 * W_2' (s_2 * ...
        w_L)), row by row. Ordinary differentiable ops: without a graph they cost no autograd
        pass at all, and a loss on grad V trains through a first-order graph (instead of the
        backward of autograd's backward; hjbcheck.algorithms.hjb.value_and_grad uses this).
        """
        layers = list(self.net)
        linears = [layer for layer in layers if isinstance(layer, nn.Linear)]
        slopes = []
        h = x
        for layer in layers[:-1]:
            h = layer(h)
            if isinstance(layer, nn.Tanh):
                slopes.append(1.0 - h * h)
            elif isinstance(layer, nn.ReLU):
                slopes.append((h > 0).to(h.dtype))
            elif not isinstance(layer, nn.Linear):
                raise TypeError(f"value_and_grad has no derivative for {layer!r}")
        V = linears[-1](h)[:, 0]
        grad = linears[-1].weight[0].expand(h.shape)
        for layer, slope in zip(reversed(linears[:-1]), reversed(slopes)):
            grad = (grad * slope) @ layer.weight
        return V, grad


class TrueModel:
    """A task's exact model behind the learned models' interface (oracle mode, tests, audits).

    - `next_state(x, u, dt)`: the zero-order-hold step, exact for linear-quadratic problems
      (x' = [I 0] exp([[A, B], [0, 0]] dt) (x, u), by torch.linalg.matrix_exp, so that autograd
      gives the one-step Jacobian exp(A dt)), RK4 with `substeps` sub-steps otherwise;
    - `rate(x, u, dt)`: the instantaneous rate f(x, u) itself, for every dt (the exact model
      needs no finite difference; the ZOH mean rate (x' - x)/dt is not f);
    - `reward(x, u)`: r(x, u).

    All three are differentiable torch functions on the dtype and device of x.
    """

    def __init__(self, problem: Problem, substeps: int = 8):
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.problem = problem
        self.substeps = int(substeps)
        # Linear-quadratic: z' = F z for z = (x, u), F = [[A, B], [0, 0]]; None otherwise.
        self._F: np.ndarray | None = None
        if isinstance(problem, LinearQuadraticProblem):
            n, m = problem.state_dim, problem.action_dim
            F = np.zeros((n + m, n + m))
            F[:n, :n], F[:n, n:] = problem.A, problem.B
            self._F = F

    def rate(self, x, u, dt=None) -> torch.Tensor:
        """f(x, u): (M, n). `dt` is accepted for the learned models' signature; f needs none."""
        return self.problem.dynamics(x, u)

    def reward(self, x, u) -> torch.Tensor:
        return self.problem.reward(x, u)

    def next_state(self, x, u, dt) -> torch.Tensor:
        if self._F is not None:
            n = self.problem.state_dim
            F = torch.as_tensor(self._F, dtype=x.dtype, device=x.device)
            Phi = torch.linalg.matrix_exp(dt[:, None, None] * F)  # (M, n+m, n+m)
            z = torch.cat([x, u], dim=1)
            return torch.einsum("mij,mj->mi", Phi[:, :n, :], z)
        h = (dt / self.substeps)[:, None]
        f = self.problem.dynamics
        for _ in range(self.substeps):
            k1 = f(x, u)
            k2 = f(x + 0.5 * h * k1, u)
            k3 = f(x + 0.5 * h * k2, u)
            k4 = f(x + h * k3, u)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x
