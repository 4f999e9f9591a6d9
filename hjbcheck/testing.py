"""Hypothesis strategies and assertions for users' own property tests of HJB critics.

Example (a user's test file)::

    from hypothesis import given, strategies as st
    from hjbcheck.testing import oscillator_chains, states, assert_gradient_close

    @given(task=oscillator_chains(), data=st.data())
    def test_my_critic(task, data):
        assert_gradient_close(my_critic(task), task, data.draw(states(task, "initial")), rtol=0.05)

A critic is a torch module or callable on state batches (M, n) -> (M,) or (M, 1), differentiated
by autograd, or a numpy callable, differentiated by central differences. Every assertion
returns the number it measured and, on failure, raises AssertionError with that number, the
threshold and the worst state. Ground truth (LQR, a closed form, or hjbcheck.groundtruth) is
refused with a UserError where it does not hold, never used. Learned models get
`assert_model_derivatives_close` (dx'/dx and grad_x r, what the VGI target is built from).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg
import torch
from hypothesis import assume
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from analytic import lqr
from hjbcheck import groundtruth
from hjbcheck.algorithms import vip
from hjbcheck.algorithms.networks import TrueModel
from hjbcheck.audit import contraction, residual_map
from hjbcheck.audit.callables import BatchFunction
from hjbcheck.groundtruth import GroundTruth
from hjbcheck.support.errors import UserError
from hjbcheck.tasks import LinearQuadraticTask, Oscillator, Problem, make

__all__ = [
    "actions",
    "assert_gradient_close",
    "assert_hjb_residual_small",
    "assert_model_derivatives_close",
    "assert_value_close",
    "assert_vgi_contraction",
    "assert_vgi_fixed_point",
    "contraction_modulus",
    "critic_value_grad",
    "dt_values",
    "hamiltonian_maximiser",
    "hjb_residual",
    "lq_problems",
    "oscillator_chains",
    "states",
]

# --------------------------------------------------------------------------------------------
# Strategies
# --------------------------------------------------------------------------------------------

# A drawn LQ problem must have its CARE solved to this relative residual by scipy; problems
# whose Riccati equation is that badly conditioned are not the ones users mean to test.
_CARE_RTOL = 1e-10
# PBH margin: sigma_min [A_s - lambda I, B] above this for every eigenvalue with Re >= -margin.
_PBH_MARGIN = 1e-2
# Discount rates are drawn around the paper's rho = 0.95 (its oscillator), +-0.5.
PAPER_RHO = 0.95
_DEFAULT_RHO = st.floats(PAPER_RHO - 0.5, PAPER_RHO + 0.5)
# States closer to the origin than this (relative to the box's size) are never drawn: the
# value and its gradient vanish there, and a relative error is undefined.
_ORIGIN_MARGIN = 1e-6


def _as_strategy(value):
    return value if isinstance(value, st.SearchStrategy) else st.just(value)


def _stabilisable(A: np.ndarray, B: np.ndarray, margin: float = _PBH_MARGIN) -> bool:
    """PBH test with a margin: every mode that is not clearly stable is clearly controllable."""
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        if lam.real >= -margin:
            pencil = np.hstack([A - lam * np.eye(n), B])
            if np.linalg.svd(pencil, compute_uv=False)[-1] < margin:
                return False
    return True


def _care_well_posed(A_s, B, Q, R) -> bool:
    """scipy solves the shifted CARE to _CARE_RTOL relative residual, with P symmetric PD."""
    try:
        with np.errstate(invalid="ignore"):  # scipy's balancing warns on extreme draws
            P = scipy.linalg.solve_continuous_are(A_s, B, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        return False
    if not np.all(np.isfinite(P)):
        return False
    res = A_s.T @ P + P @ A_s - P @ B @ np.linalg.solve(R, B.T @ P) + Q
    scale = np.linalg.norm(Q) + 2 * np.linalg.norm(A_s) * np.linalg.norm(P) + np.linalg.norm(P) ** 2
    return bool(
        np.linalg.norm(res) <= _CARE_RTOL * scale
        and np.min(np.linalg.eigvalsh(0.5 * (P + P.T))) > 0
    )


def _spd(draw, k: int, low: float) -> np.ndarray:
    """A symmetric matrix L L' + low I with L entries in [-1, 1]: eigenvalues in [low, k + low]."""
    L = np.array(draw(st.lists(st.floats(-1, 1), min_size=k * k, max_size=k * k))).reshape(k, k)
    return L @ L.T + low * np.eye(k)


@st.composite
def lq_problems(
    draw,
    max_state_dim: int = 4,
    max_action_dim: int = 3,
    rho=_DEFAULT_RHO,
    bounded: bool = False,
) -> LinearQuadraticTask:
    """Linear-quadratic tasks with a well-posed discounted CARE.

    Draws n in [1, max_state_dim], m in [1, max_action_dim], A and B with entries in [-2, 2],
    Q and R symmetric positive definite (eigenvalues in [0.1, k + 0.1]) and rho, keeping only
    problems whose shifted pair (A - rho/2 I, B) passes the PBH stabilisability test with a
    margin and whose CARE scipy solves to a relative residual of 1e-10.

    Parameters
    ----------
    max_state_dim, max_action_dim : int
    rho : float or hypothesis strategy of floats
        The discount rate (a strategy is drawn from); default uniform in [0.45, 1.45], around
        the paper's 0.95.
    bounded : bool
        If True, the task has input bounds u_max drawn per input from [0.5, 10].

    Returns
    -------
    hypothesis strategy of hjbcheck.tasks.LinearQuadraticTask
    """
    n = draw(st.integers(1, max_state_dim))
    m = draw(st.integers(1, max_action_dim))
    entries = st.floats(-2, 2, allow_nan=False, allow_infinity=False)
    A = np.array(draw(st.lists(entries, min_size=n * n, max_size=n * n))).reshape(n, n)
    B = np.array(draw(st.lists(entries, min_size=n * m, max_size=n * m))).reshape(n, m)
    Q = _spd(draw, n, 0.1)
    R = _spd(draw, m, 0.1)
    rho_value = float(draw(_as_strategy(rho)))
    A_s = A - 0.5 * rho_value * np.eye(n)
    assume(_stabilisable(A_s, B) and _care_well_posed(A_s, B, Q, R))
    u_max = None
    if bounded:
        u_max = draw(st.lists(st.floats(0.5, 10), min_size=m, max_size=m))
    return LinearQuadraticTask(A, B, Q, R, rho=rho_value, u_max=u_max)


@st.composite
def oscillator_chains(
    draw, min_agents: int = 2, max_agents: int = 6, rho=_DEFAULT_RHO
) -> Oscillator:
    """The paper's coupled oscillator as chains of N agents, N in [min_agents, max_agents].

    Parameters
    ----------
    min_agents, max_agents : int
        Range of the number of agents (each owns one mass and one force), >= 2.
    rho : float or hypothesis strategy of floats
        The discount rate; default uniform in [0.45, 1.45], around the paper's 0.95. Below
        rho ~ 1 the input bound u_max = 10 becomes active along the optimal trajectories from
        some initial states of the longer chains: `states` leaves those out (LQR is not the
        ground truth there).

    Returns
    -------
    hypothesis strategy of hjbcheck.tasks.Oscillator (made by hjbcheck.tasks.make); a failing
    example prints it with its parameters, Oscillator(n_agents=..., rho=..., ...).
    """
    n_agents = draw(st.integers(min_agents, max_agents))
    task = make("oscillator", n_agents=n_agents, rho=float(draw(_as_strategy(rho))))
    assert isinstance(task, Oscillator)
    return task


@st.composite
def states(draw, task: Problem, distribution: str = "box", min_size: int = 1, max_size: int = 64,
           lqr_valid: bool | None = None):
    """State batches (M, n) inside the task's state box or initial box.

    Two kinds of state are never drawn (so hypothesis never shrinks to one): states within
    1e-6 (relative to the box's size) of the origin, where V* and grad V* vanish and a relative
    error is undefined; and, with `lqr_valid`, states from which the input bound becomes active
    along the optimal trajectory (analytic.lqr.bound_validity), where LQR, the assertions'
    default ground truth for linear-quadratic tasks, does not hold.

    Parameters
    ----------
    task : Problem
    distribution : {"box", "initial"}
        "box": task.box_low..box_high (audit states); "initial": task.initial_low..initial_high
        (where episodes start; coordinates whose interval is a point, such as the oscillator's
        initial velocities, are that point).
    min_size, max_size : int
        Range of the batch size M (after leaving states out).
    lqr_valid : bool, optional
        Keep only states where LQR is the constrained optimum. Default: True for a
        linear-quadratic task with input bounds, else False. Pass False to draw saturated
        states too, and give the assertions ground_truth=hjbcheck.groundtruth.compute(task, x)
        (trajopt where the bound is active).

    Returns
    -------
    hypothesis strategy of float arrays (M, task.state_dim)
    """
    if distribution == "box":
        low, high = task.box_low, task.box_high
    elif distribution == "initial":
        low, high = task.initial_low, task.initial_high
    else:
        raise UserError(f"distribution must be 'box' or 'initial', got {distribution!r}")
    if lqr_valid is None:
        lqr_valid = isinstance(task, LinearQuadraticTask) and task.u_max is not None
    count = draw(st.integers(min_size, max_size))
    unit = draw(hnp.arrays(np.float64, (count, task.state_dim), elements=st.floats(0, 1)))
    # An affine map of [0, 1] keeps every draw inside the box, corners included.
    x = np.clip(low + (high - low) * unit, low, high)
    scale = float(np.max(np.abs(np.concatenate([low, high]))))
    if scale == 0:
        raise UserError(f"the task's {distribution} box is the origin alone; there is nothing to draw")
    keep = np.linalg.norm(x, axis=1) > _ORIGIN_MARGIN * scale
    if lqr_valid and np.any(keep):
        if not isinstance(task, LinearQuadraticTask):
            raise UserError(f"lqr_valid=True needs a linear-quadratic task; {task.name!r} is not")
        if task.u_max is not None:
            keep[keep] = lqr.bound_validity(lqr.solve_problem(task), x[keep], task.u_max).valid
    assume(int(np.sum(keep)) >= min_size)
    return x[keep]


def dt_values(task: Problem) -> st.SearchStrategy:
    """Decision intervals dt, floats in task.dt_range (both ends included)."""
    low, high = task.dt_range
    return st.floats(low, high)


@st.composite
def actions(draw, task: Problem, count: int = 1, bound=None):
    """Joint action batches (count, m) with |u_j| <= bound_j.

    Parameters
    ----------
    task : Problem
    count : int
        Batch size (pass len(states) to pair actions with a state batch).
    bound : float or array (m,), optional
        The box to draw from; default task.u_max. Tasks without input bounds need one.

    Returns
    -------
    hypothesis strategy of float arrays (count, task.action_dim)
    """
    if bound is None:
        if task.u_max is None:
            raise UserError(f"task {task.name!r} has no input bound u_max; pass actions(..., bound=...)")
        bound = task.u_max
    bound = np.broadcast_to(np.asarray(bound, dtype=float), (task.action_dim,))
    unit = draw(hnp.arrays(np.float64, (count, task.action_dim), elements=st.floats(-1, 1)))
    return unit * bound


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
    """
    x = np.asarray(x, dtype=float)
    fn = BatchFunction(critic, "critic", (x[:1],), device)
    value, jac = fn.value_and_jacobian(x)
    if value.shape != (x.shape[0], 1):
        raise UserError(f"the critic must return shape ({x.shape[0]},) or ({x.shape[0]}, 1), "
                        f"got {value.shape[1]} outputs per state")
    return value[:, 0], jac[:, 0, :]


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
# The paper's quantities at a batch, with the true model
# --------------------------------------------------------------------------------------------


def hamiltonian_maximiser(task: Problem, grad: np.ndarray) -> np.ndarray:
    """argmax_u grad V'(Ax + Bu) - u'Ru = R^{-1} B' grad V / 2 (clipped to u_max): (M, m).

    The Hamiltonian is separable in u when R is diagonal, so clipping is then the exact
    maximiser over the input box; for a non-diagonal R with bounds it is not, and a policy must
    be given instead.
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
    """Assert ||V - V*|| <= rtol ||V*|| + atol sqrt(M) over the batch (see assert_gradient_close).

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
    """Assert e^{-rho dt} ||dx'/dx||_2 < 1 at every state (arguments of `contraction_modulus`).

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
    rate error had its Jacobian 20% and grad_x r 19% off (hjbcheck/algorithms/vip.py).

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
    device : str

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

    Parameters
    ----------
    task : Problem
    critic : torch module or callable, (M, n) -> (M,)
    states : array (M, n)
    dt : float or array (M,)
    actions : array (M, m), optional
        The held actions; default, for linear-quadratic tasks, the Hamiltonian maximiser under
        the critic's gradient (u* = -Kx for the exact value).

    The target is hjbcheck.algorithms.vip.vgi_target with the task's exact model, so the critic must be a
    torch function (a numpy critic is refused with UserError).
    rtol : float
    device : str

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
