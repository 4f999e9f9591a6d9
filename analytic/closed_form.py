"""Nonlinear problems whose value function is known in closed form (converse HJB construction).

For control-affine dynamics x' = F(x) + G(x) u and a reward r(x, u) = -q(x) - u'Ru with R > 0,
the Hamiltonian  grad V'(F + G u) + r  is strictly concave in u and its maximiser is

    u*(x) = (1/2) R^{-1} G(x)' grad V(x).

Substituting u* into the HJB equation  -rho V + max_u [grad V' f + r] = 0  leaves

    q(x) = -rho V + grad V' F + (1/4) grad V' G R^{-1} G' grad V.

The converse method picks V and F first and *defines* q by this identity; the work is to choose
them so that q >= 0 (the reward is a genuine penalty) and V is the value function, not merely a
solution of the HJB equation. `CoupledDuffing` does both by an energy construction, argued in
its docstring.
"""

from __future__ import annotations

import numpy as np

from analytic.problem import Ops, Problem, ProblemError, ops_for

__all__ = ["CoupledDuffing"]


class CoupledDuffing(Problem):
    r"""A chain of N >= 2 Duffing oscillators with nonlinear coupling, value -c * (energy).

    Agent i owns (p_i, v_i) (state layout (p1, v1, p2, v2, ...)) and the force u_i:

        p_i' = v_i,
        v_i' = -dU/dp_i - b v_i + g(p_i) u_i,          g(p) = 1 / (1 + gamma p^2),

    with the potential (Duffing springs plus pseudo-Huber coupling springs, d_i = p_i - p_{i+1})

        U(p) = sum_i [k p_i^2 / 2 + kappa p_i^4 / 4] + lambda_c sum_{i<N} [sqrt(1 + d_i^2) - 1],

    the energy H(x) = U(p) + |v|^2 / 2 and the shared reward

        r(x, u) = -q(x) - beta |u|^2,
        q(x)    = rho c H(x) + c b |v|^2 + (c^2 / (4 beta)) sum_i g(p_i)^2 v_i^2.

    Closed form (c = value_scale):

        V(x)      = -c H(x),
        grad V(x) = -c (dU/dp_1, v_1, dU/dp_2, v_2, ...),
        u*_i(x)   = -(c / (2 beta)) g(p_i) v_i.

    Why this is the value function:

    1. **HJB.** With F the drift, G = diag(g(p_i)) on the velocity rows and R = beta I, the
       conservative part of F does no work on H: grad H' F = -b |v|^2. The converse identity
       of the module docstring then gives exactly the q above, so -rho V + grad V' f(x, u*) +
       r(x, u*) = 0, and u* is the unique maximiser of the (strictly concave in u) Hamiltonian.
    2. **q >= 0 and r <= 0, by construction.** U is a sum of nonnegative terms (k > 0,
       kappa >= 0, lambda_c >= 0, sqrt(1 + d^2) >= 1), so H >= k|p|^2/2 + |v|^2/2 >= 0 and q is a
       sum of nonnegative terms; r(0, 0) = 0 and f(0, 0) = 0.
    3. **Verification (V is the maximum).** For any admissible control, d/dt[e^{-rho t} V(x)] =
       e^{-rho t}(-rho V + grad V' f) <= -e^{-rho t} r, since the bracket in the HJB equation is
       at most 0 for every u. Integrating over [0, T]:
       J_T(u) <= V(x0) + e^{-rho T} c H(x(T)). If J(u) > -inf then, because q >= rho c H,
       integral e^{-rho t} c H(x(t)) dt <= -J(u) / rho < inf, so e^{-rho T} c H(x(T)) -> 0 along a
       sequence T_k -> inf, and J(u) = lim J_{T_k}(u) <= V(x0) (J_T decreases to J as r <= 0).
       Under u* the inequality is an equality, and H(x(T)) <= H(x0) (item 4), so with rho > 0
       the tail vanishes and J(u*) = V(x0).
    4. **The optimal closed loop is globally asymptotically stable.** Along it
       dH/dt = -sum_i (b + c g(p_i)^2 / (2 beta)) v_i^2 <= 0, with equality only where v = 0;
       on that set v' = -grad U(p) vanishes only at p = 0 (U is strictly convex with its minimum
       at 0), and H is radially unbounded, so LaSalle's principle gives x(t) -> 0 from every x0.

    The nonlinearity sits in the drift (cubic springs, coupling forces d / sqrt(1 + d^2)) and in
    the input gain g, so the policy u* is nonlinear in the state and grad V couples the agents.
    Inputs are unbounded (u_max = None): the closed form is the optimum only without bounds.

    Parameters
    ----------
    n_agents : int
        Number of masses, N >= 2; agent i owns input i.
    k, kappa : float
        Linear (k > 0) and cubic (kappa >= 0) spring coefficients.
    b : float
        Linear damping per unit time, b >= 0.
    lambda_c : float
        Coupling spring strength, lambda_c >= 0.
    gamma : float
        Actuator weakening, gamma >= 0: the force of agent i is scaled by 1 / (1 + gamma p_i^2).
    beta : float
        Control penalty, R = beta I, beta > 0.
    value_scale : float
        c > 0 in V = -c H; it sets the scale of the reward.
    rho : float
        Discount rate, rho > 0 (the verification argument needs it).
    dt_range : (float, float)
    episode_steps : int
    initial_position, initial_velocity : (float, float)
        Initial positions and velocities are drawn uniformly from these intervals.
    box : (float, float)
        The state box for audits, the same interval in every coordinate.
    """

    closed_form = True

    def __init__(
        self,
        n_agents: int = 2,
        k: float = 1.0,
        kappa: float = 1.0,
        b: float = 0.5,
        lambda_c: float = 2.0,
        gamma: float = 0.5,
        beta: float = 0.05,
        value_scale: float = 0.2,
        rho: float = 0.95,
        dt_range=(0.01, 0.1),
        episode_steps: int = 50,
        initial_position=(-1.0, 1.0),
        initial_velocity=(-0.5, 0.5),
        box=(-1.0, 1.0),
    ):
        n_agents = int(n_agents)
        if n_agents < 2:
            raise ProblemError(f"the coupled Duffing chain needs n_agents >= 2, got {n_agents}")
        self.k, self.kappa, self.b = float(k), float(kappa), float(b)
        self.lambda_c, self.gamma, self.beta = float(lambda_c), float(gamma), float(beta)
        self.value_scale = float(value_scale)
        values = (self.k, self.kappa, self.b, self.lambda_c, self.gamma, self.beta, self.value_scale)
        if not all(np.isfinite(values)):
            raise ProblemError("coupled Duffing coefficients must be finite")
        if self.k <= 0 or self.beta <= 0 or self.value_scale <= 0:
            raise ProblemError(
                f"k, beta and value_scale must be positive, got {self.k}, {self.beta}, {self.value_scale}"
            )
        if min(self.kappa, self.b, self.lambda_c, self.gamma) < 0:
            raise ProblemError("kappa, b, lambda_c and gamma must be >= 0 (q >= 0 relies on it)")
        if not float(rho) > 0:
            raise ProblemError(f"the closed form needs a discount rate rho > 0, got {rho}")
        self.initial_position = tuple(float(p) for p in initial_position)
        self.initial_velocity = tuple(float(p) for p in initial_velocity)
        self.box = tuple(float(p) for p in box)
        n = 2 * n_agents
        initial_low, initial_high = np.zeros(n), np.zeros(n)
        initial_low[0::2], initial_high[0::2] = self.initial_position
        initial_low[1::2], initial_high[1::2] = self.initial_velocity
        super().__init__(
            n, n_agents, rho, u_max=None, name="coupled_duffing",
            initial_low=initial_low, initial_high=initial_high,
            box_low=self.box[0], box_high=self.box[1],
            dt_range=dt_range, episode_steps=episode_steps,
        )

    # -- pieces of the definition, on any namespace ------------------------------------------
    def _positions_velocities(self, x, ops: Ops):
        n_agents = self.action_dim
        p = [ops.col(x, 2 * i) for i in range(n_agents)]
        v = [ops.col(x, 2 * i + 1) for i in range(n_agents)]
        return p, v

    def _gain(self, p_i):
        return 1.0 / (1.0 + self.gamma * p_i**2)

    def _potential(self, p, ops: Ops):
        u = sum(0.5 * self.k * pi**2 + 0.25 * self.kappa * pi**4 for pi in p)
        for i in range(len(p) - 1):
            u = u + self.lambda_c * (ops.sqrt(1.0 + (p[i] - p[i + 1]) ** 2) - 1.0)
        return u

    def _potential_grad(self, p, ops: Ops):
        grad = [self.k * pi + self.kappa * pi**3 for pi in p]
        for i in range(len(p) - 1):
            d = p[i] - p[i + 1]
            force = self.lambda_c * d / ops.sqrt(1.0 + d**2)
            grad[i] = grad[i] + force
            grad[i + 1] = grad[i + 1] - force
        return grad

    def _dynamics(self, x, u, ops):
        p, v = self._positions_velocities(x, ops)
        grad_u = self._potential_grad(p, ops)
        cols = []
        for i in range(self.action_dim):
            cols.append(v[i])
            cols.append(-grad_u[i] - self.b * v[i] + self._gain(p[i]) * ops.col(u, i))
        return ops.stack(cols)

    def _reward(self, x, u, ops):
        return -self._state_penalty(x, ops) - self.beta * ops.sum(u * u)

    def _energy(self, x, ops):
        p, v = self._positions_velocities(x, ops)
        return self._potential(p, ops) + 0.5 * sum(vi**2 for vi in v)

    def _state_penalty(self, x, ops):
        p, v = self._positions_velocities(x, ops)
        c = self.value_scale
        injection = sum(self._gain(pi) ** 2 * vi**2 for pi, vi in zip(p, v))
        return (
            self.rho * c * self._energy(x, ops)
            + c * self.b * sum(vi**2 for vi in v)
            + c**2 / (4.0 * self.beta) * injection
        )

    # -- the closed form, batched (numpy, torch or CasADi rows) --------------------------------
    def energy(self, x):
        """H(x) = U(p) + |v|^2 / 2: (M, n) -> (M,)."""
        return self._energy(x, ops_for(x))

    def state_penalty(self, x):
        """q(x) >= 0, the state part of the reward r = -q(x) - beta |u|^2: (M, n) -> (M,)."""
        return self._state_penalty(x, ops_for(x))

    def value(self, x):
        """V(x) = -c H(x): (M, n) -> (M,)."""
        return -self.value_scale * self.energy(x)

    def grad(self, x):
        """grad V(x) = -c (dU/dp_1, v_1, dU/dp_2, v_2, ...): (M, n) -> (M, n)."""
        ops = ops_for(x)
        p, v = self._positions_velocities(x, ops)
        grad_u = self._potential_grad(p, ops)
        c = self.value_scale
        cols = []
        for i in range(self.action_dim):
            cols.append(-c * grad_u[i])
            cols.append(-c * v[i])
        return ops.stack(cols)

    def control(self, x):
        """u*(x) = (1/2) R^{-1} G(x)' grad V(x), u*_i = -(c / (2 beta)) g(p_i) v_i: (M, n) -> (M, m)."""
        ops = ops_for(x)
        p, v = self._positions_velocities(x, ops)
        gain = -self.value_scale / (2.0 * self.beta)
        return ops.stack([gain * self._gain(pi) * vi for pi, vi in zip(p, v)])

    def params(self) -> dict:
        return {
            "kind": "coupled_duffing",
            "n_agents": self.n_agents,
            "k": self.k,
            "kappa": self.kappa,
            "b": self.b,
            "lambda_c": self.lambda_c,
            "gamma": self.gamma,
            "beta": self.beta,
            "value_scale": self.value_scale,
            "rho": self.rho,
            "dt_range": list(self.dt_range),
            "episode_steps": self.episode_steps,
            "initial_position": list(self.initial_position),
            "initial_velocity": list(self.initial_velocity),
            "box": list(self.box),
        }
