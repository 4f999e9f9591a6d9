"""The paper's quantities at a state batch, with the true model: V and grad V of a critic, the
Hamiltonian maximiser, the HJB residual, the VGI contraction modulus and the VGI target.

hjbcheck.testing's assertions compare these with their thresholds; the functions are public
for users who want the numbers themselves.
"""

from __future__ import annotations

import numpy as np
import torch

from hjbcheck.algorithms import vip
from hjbcheck.algorithms.networks import TrueModel
from hjbcheck.audit import contraction, residual_map
from hjbcheck.audit.callables import BatchFunction
from hjbcheck.support.errors import UserError
from hjbcheck.tasks import LinearQuadraticTask, Problem

# --------------------------------------------------------------------------------------------
# Critics: value and gradient of a torch module, a torch callable or a numpy callable
# --------------------------------------------------------------------------------------------


def _as_batch(x, task: Problem) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != task.state_dim or x.shape[0] < 1:
        raise UserError(
            f"states must be a non-empty batch of shape (M, {task.state_dim}), got shape {x.shape}"
        )
    return x


def critic_value_grad(critic, x, device="cpu") -> tuple[np.ndarray, np.ndarray]:
    """The critic's V (M,) and grad V (M, n) at a state batch x (M, n).

    Torch modules and callables that take tensors are differentiated by autograd (a module in
    its parameters' dtype and device, a callable in float64, else float32, on `device`); other
    callables get numpy arrays and central differences (hjbcheck.audit.callables).

    Parameters
    ----------
    critic : torch module or callable, (M, n) -> (M,) or (M, 1)
    x : array (M, n)
    device : str
        Where a parameter-free torch critic is evaluated.

    Returns
    -------
    (array (M,), array (M, n))
        V and grad V.
    """
    x = np.asarray(x, dtype=float)
    fn = BatchFunction(critic, "critic", (x[:1],), device)
    value, jac = fn.value_and_jacobian(x)
    if value.shape != (x.shape[0], 1):
        raise UserError(f"the critic must return shape ({x.shape[0]},) or ({x.shape[0]}, 1), "
                        f"got {value.shape[1]} outputs per state")
    return value[:, 0], jac[:, 0, :]


# --------------------------------------------------------------------------------------------
# The paper's quantities at a batch, with the true model
# --------------------------------------------------------------------------------------------


def hamiltonian_maximiser(task: Problem, grad: np.ndarray) -> np.ndarray:
    """argmax_u grad V'(Ax + Bu) - u'Ru = R^{-1} B' grad V / 2 (clipped to u_max): (M, m).

    The Hamiltonian is separable in u when R is diagonal, so clipping is then the exact
    maximiser over the input box; for a non-diagonal R with bounds it is not, and a policy must
    be given instead.

    Parameters
    ----------
    task : LinearQuadraticTask
        Other tasks are refused with UserError (pass a policy to `hjb_residual` instead).
    grad : array (M, n)
        The critic's grad V at the states.
    """
    if not isinstance(task, LinearQuadraticTask):
        raise UserError(
            f"the Hamiltonian maximiser is known in closed form only for linear-quadratic tasks; "
            f"pass policy= (or actions=) for task {task.name!r}"
        )
    R = task.R
    if task.u_max is not None and np.any(R != np.diag(np.diag(R))):
        raise UserError(
            "with input bounds and a non-diagonal R the Hamiltonian maximiser is a box QP, not a "
            "clipped gain; pass policy= (or actions=)"
        )
    u = 0.5 * np.linalg.solve(R, task.B.T @ np.asarray(grad, dtype=float).T).T
    return task.clip_action(u)


def _policy_actions(policy, x: np.ndarray, task: Problem, device) -> np.ndarray:
    """policy(x) as a clipped numpy batch (M, m), called on the inputs it accepts."""
    u = BatchFunction(policy, "policy", (x[:1],), device)(x)
    if u.shape != (x.shape[0], task.action_dim):
        raise UserError(f"the policy must return shape ({x.shape[0]}, {task.action_dim}), got {u.shape}")
    return task.clip_action(u)


def hjb_residual(critic, task: Problem, states, policy=None, device="cpu") -> np.ndarray:
    """R(x) = -rho V(x) + grad V(x)'f(x, u) + r(x, u) (paper eq. fh-hjb), per state: (M,).

    u = policy(x), clipped to the input box, or, for linear-quadratic tasks without a policy,
    the maximiser of the Hamiltonian under the critic's own gradient (then R = 0 is the HJB
    equation itself).

    Parameters
    ----------
    critic : torch module or callable, (M, n) -> (M,)
    task : Problem
    states : array (M, n)
    policy : callable, (M, n) -> (M, m), optional
        The actions in the residual; default, for linear-quadratic tasks, the Hamiltonian
        maximiser under the critic's gradient.
    device : str
        Where a parameter-free torch critic or policy is evaluated.
    """
    x = _as_batch(states, task)
    value, grad = critic_value_grad(critic, x, device)
    if policy is None:
        u = hamiltonian_maximiser(task, grad)
    else:
        u = _policy_actions(policy, x, task, device)
    return residual_map.hjb_residual(task.rho, value, grad, np.asarray(task.dynamics(x, u)),
                                     np.asarray(task.reward(x, u)))


def _dt_batch(dt, count: int) -> np.ndarray:
    dt = np.broadcast_to(np.asarray(dt, dtype=float), (count,)).copy()
    if not np.all(np.isfinite(dt) & (dt > 0)):
        raise UserError(f"dt must be positive and finite, got {dt.min():g}..{dt.max():g}")
    return dt


def _action_batch(actions, task: Problem, count: int) -> np.ndarray:
    u = np.asarray(actions, dtype=float)
    if u.shape != (count, task.action_dim):
        raise UserError(f"actions must have shape ({count}, {task.action_dim}), got {u.shape}")
    return u


_ONE_STEP_MAPS = ("exact", "euler")


def _one_step_jacobian(task: Problem, x, u, dt, model=None, device="cpu", one_step="exact"):
    """J = dx'/dx under the action u held over dt: (M, n, n).

    one_step "exact": the task's true zero-order-hold map (hjbcheck.algorithms.networks.TrueModel: exp(A dt)
    for linear-quadratic tasks, RK4 otherwise) or a learned one-step model, by autograd;
    "euler": I + dt f_x(x, u), the first-order map of the paper's contraction proof.
    """
    if one_step not in _ONE_STEP_MAPS:
        raise UserError(f"one_step must be one of {', '.join(_ONE_STEP_MAPS)}, got {one_step!r}")
    if one_step == "euler":
        if model is not None:
            raise UserError("a learned model is its own one-step map; leave one_step='exact' with model=")
        return np.eye(x.shape[1])[None] + dt[:, None, None] * task.jacobians(x, u)["f_x"]
    step = getattr(model, "next_state", model) if model is not None else TrueModel(task).next_state
    fn = BatchFunction(step, "one-step model", (x[:1], u[:1], dt[:1]), device)
    x_next, J = fn.value_and_jacobian(x, u, dt)
    if x_next.shape != x.shape:
        raise UserError(f"the model must return next states of shape {x.shape}, got {x_next.shape}")
    return J


def contraction_modulus(task: Problem, dt, states, actions=None, model=None, device="cpu",
                        one_step="exact"):
    """e^{-rho dt} ||dx'/dx||_2 per state (appendix "Proof of Theorem convergence of VGI"): (M,).

    The VGI map zeta -> r_x dt + e^{-rho dt} J' zeta is a contraction where this is below 1.
    The exact map of a dissipative system contracts at every dt (the paper's oscillator:
    ||exp(A dt)||_2 <= 1); the first-order map I + dt f_x of the paper's proof does not
    (oscillator, rho = 0.05: modulus above 1 from dt ~ 0.1).

    Parameters
    ----------
    task : Problem
    dt : float or array (M,)
    states : array (M, n)
    actions : array (M, m), optional
        The held actions; default u = 0 (the Jacobian of a linear task does not depend on u).
    model : hjbcheck.algorithms.networks.DynamicsModel or callable, optional
        A learned one-step model: an object with next_state(x, u, dt), or a function
        (x, u, dt) -> x' on tensors; default the task's true map.
    device : str
        Where the model's tensors go when the model has no parameters.
    one_step : {"exact", "euler"}
        The true one-step map, or its first-order (Euler) version I + dt f_x.
    """
    x = _as_batch(states, task)
    dt = _dt_batch(dt, x.shape[0])
    u = np.zeros((x.shape[0], task.action_dim)) if actions is None else _action_batch(
        actions, task, x.shape[0]
    )
    J = _one_step_jacobian(task, x, u, dt, model, device, one_step)
    return contraction.contraction_modulus(J, task.rho, dt)


def _true_vgi_target(critic, task: Problem, x, u, dt, device) -> np.ndarray:
    """g = grad_x r(x, u) dt + e^{-rho dt} J' grad V(x') (paper eq. vgi_eq), true model: (M, n).

    hjbcheck.algorithms.vip.vgi_target with the task's exact one-step map and reward (TrueModel); the
    critic must be a torch function, since VIP differentiates V(x') by autograd.
    """
    fn = BatchFunction(critic, "critic", (x[:1],), device)
    if fn.differentiation != "autograd":
        raise UserError(
            "the VGI fixed point needs a torch critic (VIP's vgi_target differentiates V(x') by "
            "autograd); wrap a numpy critic in torch, or check it with assert_gradient_close"
        )

    def tensor(a):
        return torch.as_tensor(np.asarray(a, dtype=float), dtype=fn.dtype, device=fn.device)

    true = TrueModel(task)
    u = task.clip_action(u)  # the simulator holds the clipped action
    g = vip.vgi_target(lambda z: critic(z).reshape(z.shape[0]), true.next_state, true.reward,
                       tensor(x), tensor(u), tensor(dt), task.rho)
    return g.cpu().double().numpy()
