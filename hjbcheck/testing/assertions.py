"""The assertions of hjbcheck.testing: a critic's value, gradient, HJB residual and VGI fixed
point against ground truth, the VGI map's contraction, and a learned model's derivatives.

Each returns the number it measured and, on failure, raises AssertionError with that number,
the threshold and the worst state. Ground truth is resolved here (`_ground_truth`): a given
record, or hjbcheck.groundtruth.compute, refused with UserError where LQR does not hold.
"""

from __future__ import annotations

import numpy as np

from hjbcheck import groundtruth
from hjbcheck.audit.callables import BatchFunction
from hjbcheck.groundtruth import GroundTruth
from hjbcheck.support.errors import UserError
from hjbcheck.tasks import LinearQuadraticTask, Problem
from hjbcheck.testing.quantities import (
    _action_batch,
    _as_batch,
    _dt_batch,
    _one_step_jacobian,
    _true_vgi_target,
    contraction_modulus,
    critic_value_grad,
    hamiltonian_maximiser,
    hjb_residual,
)

# --------------------------------------------------------------------------------------------
# Ground truth
# --------------------------------------------------------------------------------------------


def _ground_truth(task: Problem, x: np.ndarray, ground_truth) -> GroundTruth:
    """Ground truth at x, as hjbcheck.groundtruth's record (its `valid` says where it holds).

    A given record or dict is used as it is; otherwise hjbcheck.groundtruth.compute decides,
    with method "lqr" for linear-quadratic tasks, where states whose optimal trajectory meets
    the input bound are refused (UserError) rather than sent to trajopt.
    """
    count = x.shape[0]
    if ground_truth is not None:
        value = np.asarray(_field(ground_truth, "value"), dtype=float).reshape(count)
        grad = np.asarray(_field(ground_truth, "grad"), dtype=float).reshape(x.shape)
        valid = _field(ground_truth, "valid", None)
        valid = np.ones(count, bool) if valid is None else np.asarray(valid, bool).reshape(count)
        control = _field(ground_truth, "control", None)
        control = (np.full((count, task.action_dim), np.nan) if control is None else
                   np.asarray(control, dtype=float).reshape(count, task.action_dim))
        method = np.broadcast_to(np.asarray(_field(ground_truth, "method", "given"), str), (count,))
        return GroundTruth(states=x, value=value, grad=grad, control=control,
                           method=np.array(method), valid=valid,
                           status=np.full(count, "given by the caller"))
    lq = isinstance(task, LinearQuadraticTask)
    gt = groundtruth.compute(task, x, method="lqr" if lq else "auto")
    if lq and not gt.valid.all():
        bad = np.flatnonzero(~gt.valid)
        raise UserError(
            f"LQR is not the ground truth at {bad.size} of {count} states: the input bound "
            f"u_max = {_fmt(task.u_max)} is active (or not excluded) along their optimal "
            f"trajectories (first: x = {_fmt(x[bad[0]])}, {gt.status[bad[0]]}); draw states "
            "where it is inactive or pass ground_truth=hjbcheck.groundtruth.compute(task, states)"
        )
    return gt


_MISSING = object()


def _field(record, name, default=_MISSING):
    """record[name] for mappings, record.name otherwise."""
    if isinstance(record, dict):
        value = record.get(name, default)
    else:
        value = getattr(record, name, default)
    if value is _MISSING:
        raise UserError(f"ground_truth has no {name!r}; pass hjbcheck.groundtruth.compute(task, states)")
    return value


def _method_name(method) -> str:
    """A method string, or the distinct per-state methods joined."""
    if isinstance(method, str):
        return method
    return "+".join(sorted({str(m) for m in np.ravel(method)}))


def _fmt(a) -> str:
    return np.array2string(np.asarray(a, dtype=float), precision=4, separator=", ")


# --------------------------------------------------------------------------------------------
# Assertions
# --------------------------------------------------------------------------------------------


def _relative_error(estimate, truth, rtol, atol, x, label, method, extra=""):
    """Relative L2 error of a batch; AssertionError naming the worst state when it is too large."""
    diff = estimate - truth
    per_state = np.sqrt(np.sum(diff.reshape(len(x), -1) ** 2, axis=1))
    err, scale = float(np.linalg.norm(diff)), float(np.linalg.norm(truth))
    rel = err / scale if scale > 0 else (0.0 if err == 0 else float("inf"))
    if not err <= rtol * scale + atol * np.sqrt(len(x)):
        k = int(np.argmax(per_state))
        raise AssertionError(
            f"{label} relative L2 error {rel:.4g} exceeds rtol {rtol:g} over {len(x)} states "
            f"(ground truth: {method}{extra}); worst state x = {_fmt(x[k])}: critic "
            f"{_fmt(estimate[k])}, truth {_fmt(truth[k])}, error {per_state[k]:.4g}"
        )
    return rel


def _compared(critic, task, states, ground_truth, device):
    x = _as_batch(states, task)
    truth = _ground_truth(task, x, ground_truth)
    valid, method = truth.valid, _method_name(truth.method)
    if not np.any(valid):
        raise UserError(f"no valid ground truth at any of the {len(x)} states ({method})")
    value, grad = critic_value_grad(critic, x[valid], device)
    extra = "" if np.all(valid) else f"; {int(np.sum(~valid))} states without valid truth left out"
    return x[valid], value, grad, truth.value[valid], truth.grad[valid], method, extra


def assert_gradient_close(critic, task: Problem, states, rtol: float = 0.05, ground_truth=None,
                          atol: float = 1e-8, device="cpu") -> float:
    """Assert ||grad V - grad V*|| <= rtol ||grad V*|| + atol sqrt(M) over the batch.

    Parameters
    ----------
    critic : torch module or callable, (M, n) -> (M,)
    task : Problem
    states : array (M, n)
    rtol : float
        Allowed relative L2 error (Frobenius norms over the batch).
    ground_truth : record or dict with value, grad (and optionally valid, method), optional
        Default: LQR for linear-quadratic tasks (refused with UserError where the input bound is
        active along an optimal trajectory), the closed form for closed-form tasks, else
        hjbcheck.groundtruth.compute(task, states) on its valid states.
    atol : float
        Absolute floor per state, for batches whose true gradient is ~0.
    device : str
        Where a parameter-free torch critic is evaluated.

    Returns
    -------
    float
        The relative L2 error measured.
    """
    x, _, grad, _, true_grad, method, extra = _compared(critic, task, states, ground_truth, device)
    return _relative_error(grad, true_grad, rtol, atol, x, "gradient", method, extra)


def assert_value_close(critic, task: Problem, states, rtol: float = 0.05, ground_truth=None,
                       atol: float = 1e-8, device="cpu") -> float:
    """Assert ||V - V*|| <= rtol ||V*|| + atol sqrt(M) over the batch.

    Parameters
    ----------
    critic : torch module or callable, (M, n) -> (M,)
    task : Problem
    states : array (M, n)
    rtol : float
        Allowed relative L2 error over the batch.
    ground_truth : record or dict with value, grad (and optionally valid, method), optional
        Default as in `assert_gradient_close`.
    atol : float
        Absolute floor per state, for batches whose true value is ~0.
    device : str
        Where a parameter-free torch critic is evaluated.

    Returns
    -------
    float
        The relative L2 error measured.
    """
    x, value, _, true_value, _, method, extra = _compared(critic, task, states, ground_truth, device)
    return _relative_error(value, true_value, rtol, atol, x, "value", method, extra)


def assert_hjb_residual_small(critic, task: Problem, states, policy=None, tol: float = 1e-3,
                              device="cpu") -> float:
    """Assert max |R(x)| <= tol for the HJB residual R of `hjb_residual` (true model).

    Parameters
    ----------
    critic : torch module or callable, (M, n) -> (M,)
    task : Problem
    states : array (M, n)
    policy : callable, (M, n) -> (M, m), optional
        The actions in the residual (clipped to u_max); default, for linear-quadratic tasks,
        the Hamiltonian maximiser under the critic's gradient.
    tol : float
        Allowed largest |R|, in reward units (the reward rate's scale sets it).
    device : str

    Returns
    -------
    float
        The largest |R| measured.
    """
    x = _as_batch(states, task)
    res = hjb_residual(critic, task, x, policy, device)
    worst = int(np.argmax(np.abs(res)))
    measured = float(np.abs(res[worst]))
    if not measured <= tol:
        source = "policy" if policy is not None else "Hamiltonian maximiser"
        raise AssertionError(
            f"HJB residual max |R| = {measured:.4g} exceeds tol {tol:g} over {len(x)} states "
            f"(mean |R| {np.mean(np.abs(res)):.4g}, u from the {source}); worst state "
            f"x = {_fmt(x[worst])}, R = {res[worst]:.4g}"
        )
    return measured


def assert_vgi_contraction(task: Problem, dt, states, actions=None, model=None,
                           device="cpu", one_step="exact") -> float:
    """Assert e^{-rho dt} ||dx'/dx||_2 < 1 at every state (see `contraction_modulus`).

    Parameters
    ----------
    task : Problem
    dt : float or array (M,)
    states : array (M, n)
    actions : array (M, m), optional
        The held actions; default u = 0.
    model : hjbcheck.algorithms.networks.DynamicsModel or callable, optional
        A learned one-step model (next_state(x, u, dt), or (x, u, dt) -> x'); default the
        task's true map.
    device : str
        Where the model's tensors go when the model has no parameters.
    one_step : {"exact", "euler"}
        The true one-step map, or its first-order (Euler) version I + dt f_x.

    Returns
    -------
    float
        The largest modulus measured.
    """
    x = _as_batch(states, task)
    modulus = contraction_modulus(task, dt, x, actions, model, device, one_step)
    worst = int(np.argmax(modulus))
    measured = float(modulus[worst])
    if not measured < 1.0:
        dts = _dt_batch(dt, len(x))
        which = "learned model" if model is not None else f"true model, {one_step} map"
        raise AssertionError(
            f"VGI map is not a contraction: e^(-rho dt) ||dx'/dx||_2 = {measured:.4g} >= 1 "
            f"({which}, rho = {task.rho:g}) over {len(x)} states; worst state x = {_fmt(x[worst])} "
            f"at dt = {dts[worst]:g}"
        )
    return measured


def assert_model_derivatives_close(task: Problem, states, dt, dynamics=None, reward=None,
                                   actions=None, rtol: float = 0.1, device="cpu") -> dict:
    """Assert a learned model's derivatives, the ones the VGI target is built from, are right.

    ||J_model - J|| <= rtol ||J - I|| (J = dx'/dx of the one-step map under the held action,
    against the true map's; the identity part is exact in any x' = x + dt h model) and
    ||grad_x r_model - grad_x r|| <= rtol ||grad_x r||, relative L2 over the batch. A model's
    values can fit while its derivatives do not: on the oscillator a ReLU model with a 0.8%
    rate error had its Jacobian 20% and grad_x r 19% off (hjbcheck/algorithms/vip/).

    Parameters
    ----------
    task : Problem
    states : array (M, n)
    dt : float or array (M,)
    dynamics : object with next_state(x, u, dt), or a callable (x, u, dt) -> x', optional
    reward : object with reward(x, u), or a callable (x, u) -> r, optional
        At least one of the two. Torch models are differentiated by autograd, other callables
        by central differences.
    actions : array (M, m), optional
        The held actions; default u = 0.
    rtol : float
        Allowed relative L2 error of each derivative.
    device : str
        Where the tensors of parameter-free torch models go.

    Returns
    -------
    dict
        The relative errors measured: "jacobian" and/or "reward_grad".
    """
    if dynamics is None and reward is None:
        raise UserError("give dynamics=, reward= or both")
    x = _as_batch(states, task)
    dt = _dt_batch(dt, len(x))
    u = np.zeros((len(x), task.action_dim)) if actions is None else _action_batch(
        actions, task, len(x))
    measured = {}
    if dynamics is not None:
        J = _one_step_jacobian(task, x, u, dt, dynamics, device)
        J_true = _one_step_jacobian(task, x, u, dt, None, device)
        eye = np.eye(x.shape[1])[None]
        measured["jacobian"] = _relative_error(J - eye, J_true - eye, rtol, 0.0, x,
                                               "model Jacobian dx'/dx - I", "the true one-step map")
    if reward is not None:
        fn = BatchFunction(getattr(reward, "reward", reward), "reward model", (x[:1], u[:1]),
                           device)
        r_x = fn.value_and_jacobian(x, u)[1].reshape(x.shape)
        r_x_true = np.asarray(task.jacobians(x, u)["r_x"], dtype=float).reshape(x.shape)
        measured["reward_grad"] = _relative_error(r_x, r_x_true, rtol, 0.0, x,
                                                  "model reward gradient grad_x r",
                                                  "the task's reward")
    return measured


def assert_vgi_fixed_point(task: Problem, critic, states, dt, actions=None, rtol: float = 1e-3,
                           device="cpu") -> float:
    """Assert the critic's gradient is a fixed point of VGI with the true one-step map.

    The VGI target g = grad_x r(x, u) dt + e^{-rho dt} J' grad V(x') (paper eq. vgi_eq, J the
    true dx'/dx, x' the true next state) must match grad V(x): ||g - grad V|| <= rtol ||grad V||.
    For the exact value the mismatch is O(dt^2) (the action is held over dt while the optimal
    one varies): on the paper's oscillator 2.8e-4 at dt = 0.01 and 2.6e-2 at dt = 0.1, against
    2.3e-3 and 4.1e-2 for a critic with a 5% error. Set rtol for the dt you test at.

    The target is hjbcheck.algorithms.vip.vgi_target with the task's exact model, so the critic
    must be a torch function (a numpy critic is refused with UserError).

    Parameters
    ----------
    task : Problem
    critic : torch module or callable, (M, n) -> (M,)
    states : array (M, n)
    dt : float or array (M,)
    actions : array (M, m), optional
        The held actions; default, for linear-quadratic tasks, the Hamiltonian maximiser under
        the critic's gradient (u* = -Kx for the exact value).
    rtol : float
        Allowed relative L2 mismatch.
    device : str
        Where a parameter-free torch critic is evaluated.

    Returns
    -------
    float
        The relative L2 mismatch measured.
    """
    x = _as_batch(states, task)
    dt = _dt_batch(dt, len(x))
    _, grad = critic_value_grad(critic, x, device)
    u = hamiltonian_maximiser(task, grad) if actions is None else _action_batch(actions, task, len(x))
    target = _true_vgi_target(critic, task, x, u, dt, device)
    return _relative_error(grad, target, rtol, 0.0, x, "VGI fixed point: grad V vs its target",
                           "VGI target, true model")
