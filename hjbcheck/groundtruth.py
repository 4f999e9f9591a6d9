"""Ground truth per state, with its method and validity (`hjbcheck groundtruth TASK` writes it).

This module is the one place where ground truth is chosen and the one record it comes in: the
command, the audit (hjbcheck.audit.reference, hjbcheck.audit.trajectories) and
hjbcheck.testing all call `compute` (or `plan`, for the choice alone) and get a `GroundTruth`.

`compute(problem, X)` picks, state by state, the most exact method that applies (`plan`):

- "closed_form": the problem knows its value (it has `closed_form = True` and methods `value`,
  `grad`, `control`; see analytic.closed_form);
- "lqr": a linear-quadratic problem where the LQR law stays inside the input bounds along the
  whole optimal trajectory (analytic.lqr.bound_validity), or that has no bounds;
- "trajopt": everything else, by CasADi trajectory optimisation (analytic.trajopt; its options,
  `TRAJOPT_OPTIONS`, are checked by `check_options`).

Each state carries its method, whether its numbers are usable (`valid`) and a status in words.
Numbers that are not valid (an active input bound under method="lqr", a trajectory optimisation
that did not converge) are NaN, so that nothing downstream can use them by accident.

A user's problem needs no params(): `task_params` is then None, and `fingerprint` (the class
and the problem's f, r and their Jacobians on a fixed probe set) identifies it instead. Errors
raised by a user's dynamics or reward become one-line UserErrors (`check_problem`).

The command samples states from a task's initial distribution or its state box and writes the
ground truth atomically to an .npz file (arrays states, value, grad, control, method, valid,
status, and `info`, a JSON string with the task's params() and the settings).
"""

from __future__ import annotations

import hashlib
import inspect
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from analytic import lqr
from analytic.problem import LinearQuadraticProblem, Problem
from hjbcheck.support.errors import UserError
from hjbcheck.support.files import write_npz

__all__ = [
    "METHODS",
    "TRAJOPT_OPTIONS",
    "GroundTruth",
    "Plan",
    "check_options",
    "check_problem",
    "compute",
    "fingerprint",
    "from_solution",
    "load",
    "plan",
    "task_params",
]

METHODS = ("auto", "lqr", "trajopt", "closed_form")
TRAJOPT_CHUNK = 1024  # states per trajectory-optimisation call (memory bounded by a chunk)
SCHEMA = "hjbcheck.groundtruth/1"
_ARRAYS = ("states", "value", "grad", "control", "method", "valid", "status")

STATUS_LQR_VALID = "lqr: input bound inactive along the optimal trajectory"
STATUS_LQR_UNBOUNDED = "lqr: no input bounds"
STATUS_LQR_ACTIVE = "lqr: input bound active along the optimal trajectory"
STATUS_LQR_UNDETERMINED = (
    "lqr: not certified that the input bound stays inactive along the optimal trajectory"
)


@dataclass
class GroundTruth:
    """Ground truth at M states.

    Attributes
    ----------
    states : ndarray (M, n)
    value : ndarray (M,)
        V(x), NaN where not valid.
    grad : ndarray (M, n)
        grad V(x), NaN where not valid.
    control : ndarray (M, m)
        u*(x), NaN where not valid.
    method : ndarray (M,) str
        "lqr", "trajopt", "closed_form", or who gave the numbers ("given", "override").
    valid : ndarray (M,) bool
        The row may be used as ground truth.
    status : ndarray (M,) str
        Why (or why not), in words.
    info : dict
        JSON-able: schema, the task's params(), the requested method and the settings used.
    """

    states: np.ndarray
    value: np.ndarray
    grad: np.ndarray
    control: np.ndarray
    method: np.ndarray
    valid: np.ndarray
    status: np.ndarray
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.states.shape[0])

    def take(self, rows) -> GroundTruth:
        """The rows `rows` (indices, a boolean mask or a slice), with the same info."""
        return _record({k: getattr(self, k)[rows] for k in _ARRAYS}, self.info)

    def method_counts(self) -> dict:
        """{method: number of states}."""
        names, counts = np.unique(np.asarray(self.method, dtype=str), return_counts=True)
        return {str(k): int(c) for k, c in zip(names, counts)}

    def summary(self) -> dict:
        """Counts per method (all and valid) and the valid fraction."""
        names = sorted(set(self.method.tolist()))
        return {
            "n_states": len(self),
            "methods": {k: int(np.sum(self.method == k)) for k in names},
            "valid_by_method": {k: int(np.sum(self.valid & (self.method == k))) for k in names},
            "valid_fraction": float(np.mean(self.valid)) if len(self) else 0.0,
        }

    def arrays(self, prefix: str = "") -> dict:
        """The arrays under names `prefix.field` (or `field`), strings as fixed-width str."""
        dot = f"{prefix}." if prefix else ""
        out = {f"{dot}{k}": getattr(self, k) for k in _ARRAYS}
        out[f"{dot}method"] = np.asarray(self.method, dtype=str)
        out[f"{dot}status"] = np.asarray(self.status, dtype=str)
        return out

    @classmethod
    def from_arrays(cls, arrays, prefix: str = "", info: dict | None = None) -> GroundTruth:
        """The inverse of `arrays`."""
        dot = f"{prefix}." if prefix else ""
        return _record({k: arrays[f"{dot}{k}"] for k in _ARRAYS}, info or {})

    def to_npz(self, path) -> None:
        """Write the arrays and `info` (a JSON string) to an .npz file, atomically."""
        write_npz(path, **self.arrays(), info=np.array(json.dumps(self.info, allow_nan=False)))


def _record(arrays: dict, info: dict) -> GroundTruth:
    return GroundTruth(states=arrays["states"], value=arrays["value"], grad=arrays["grad"],
                       control=arrays["control"], method=arrays["method"],
                       valid=arrays["valid"], status=arrays["status"], info=dict(info))


def load(path) -> GroundTruth:
    """Read a file written by `GroundTruth.to_npz` (UserError if it is not one)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in (*_ARRAYS, "info")}
    except (OSError, ValueError, KeyError) as exc:
        raise UserError(f"{path}: not a readable ground-truth file ({exc})") from None
    try:
        info = json.loads(str(arrays.pop("info")))
    except json.JSONDecodeError:
        raise UserError(f"{path}: its info entry is not JSON") from None
    if not isinstance(info, dict) or info.get("schema") != SCHEMA:
        raise UserError(f"{path}: not a ground-truth file of schema {SCHEMA}")
    return GroundTruth.from_arrays(arrays, info=info)


def from_solution(solution, X, method: str, status: str) -> GroundTruth:
    """A caller's solution as ground truth at X: value(X), grad(X), control(X), valid where
    all three are finite (a row with a NaN or inf is marked invalid, never compared with).

    `solution` is any object with those three methods (e.g. analytic.lqr.LQRSolution); UserError
    if one is missing or returns the wrong shape.
    """
    X = np.asarray(X, dtype=float)
    count = X.shape[0]
    numbers = []
    for attr, shape in (("value", (count,)), ("grad", X.shape), ("control", (count, -1))):
        fn = getattr(solution, attr, None)
        if not callable(fn):
            raise UserError(f"a ground-truth solution needs value(X), grad(X) and control(X) "
                            f"methods; {type(solution).__name__} has no {attr}()")
        try:
            numbers.append(np.asarray(fn(X), dtype=float).reshape(shape))
        except ValueError as exc:
            raise UserError(f"{type(solution).__name__}.{attr}(X) on {count} states: {exc}") from None
    value, grad, control = numbers
    valid = np.isfinite(value) & np.isfinite(grad).all(axis=1) & np.isfinite(control).all(axis=1)
    return GroundTruth(
        states=X, value=np.where(valid, value, np.nan),
        grad=np.where(valid[:, None], grad, np.nan),
        control=np.where(valid[:, None], control, np.nan),
        method=np.full(count, method), valid=valid,
        status=np.where(valid, status, f"{status}: not finite at this state"),
    )


# --------------------------------------------------------------------------------------------
# The problem: its parameters, its fingerprint, its definition checked
# --------------------------------------------------------------------------------------------


def task_params(problem: Problem) -> dict | None:
    """problem.params(), or None for a problem that defines none (a user's own)."""
    try:
        return problem.params()
    except NotImplementedError:
        return None


def _call(problem: Problem, what: str, fn, *args):
    """A user's definition called on a probe; any failure becomes one line."""
    try:
        return fn(*args)
    except Exception as exc:  # noqa: BLE001 - any failure of a user's definition is reported
        first = str(exc).splitlines()[0][:160] if str(exc) else ""
        raise UserError(
            f"{type(problem).__qualname__}: its {what} failed: {type(exc).__name__}: {first}"
        ) from None


def _probe(problem: Problem, count: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """A fixed, seeded probe set: states in the state box, actions within the bounds (or +-1)."""
    rng = np.random.default_rng(20260101)
    X = rng.uniform(problem.box_low, problem.box_high, size=(count, problem.state_dim))
    bound = np.ones(problem.action_dim) if problem.u_max is None else problem.u_max
    U = rng.uniform(-bound, bound, size=(count, problem.action_dim))
    return X, U


def check_problem(problem: Problem, casadi: bool = True) -> None:
    """Evaluate the problem's f and r on numpy (and CasADi) once; UserError naming what failed.

    Checks the shapes (f: (M, n), r: (M,)) and that both are finite on the probe states.
    """
    if not isinstance(problem, Problem):
        raise UserError(f"a task must be an analytic.problem.Problem, got {type(problem).__name__}")
    name = type(problem).__qualname__
    X, U = _probe(problem)
    f = np.asarray(_call(problem, "dynamics", problem.dynamics, X, U), dtype=float)
    r = np.asarray(_call(problem, "reward", problem.reward, X, U), dtype=float)
    if f.shape != X.shape:
        raise UserError(f"{name}: its dynamics return shape {f.shape} on a batch of "
                        f"{X.shape[0]} states; _dynamics must return (M, {problem.state_dim})")
    if r.shape != (X.shape[0],):
        raise UserError(f"{name}: its reward returns shape {r.shape} on a batch of "
                        f"{X.shape[0]} states; _reward must return (M,)")
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(r))):
        raise UserError(f"{name}: its dynamics or reward is not finite inside the state box")
    if casadi:
        _call(problem, "dynamics or reward on CasADi symbols (write them with the ops namespace "
                       "only)", lambda: problem.casadi_functions)


def _rounded(a) -> list:
    """Numbers to 10 significant digits (what the fingerprint hashes)."""
    return [float(f"{v:.10g}") for v in np.asarray(a, dtype=float).ravel()]


def fingerprint(problem: Problem) -> dict:
    """What identifies a problem, params() or not: its class, its settings, and a hash of f, r
    and their Jacobians on a fixed seeded probe set of (x, u), rounded to 10 digits.

    Two problems with the same params() but other dynamics or rewards get different
    fingerprints, so they never share a ground-truth cache entry.
    """
    check_problem(problem)
    X, U = _probe(problem)
    jac = _call(problem, "Jacobians (CasADi)", problem.jacobians, X, U)
    numbers = {
        "f": _rounded(problem.dynamics(X, U)),
        "r": _rounded(problem.reward(X, U)),
        **{k: _rounded(v) for k, v in sorted(jac.items())},
    }
    settings = {
        "state_dim": problem.state_dim,
        "action_dim": problem.action_dim,
        "rho": problem.rho,
        "u_max": None if problem.u_max is None else problem.u_max.tolist(),
        "agent_actions": [list(a) for a in problem.agent_actions],
        "box": [problem.box_low.tolist(), problem.box_high.tolist()],
        "initial": [problem.initial_low.tolist(), problem.initial_high.tolist()],
        "dt_range": list(problem.dt_range),
        "episode_steps": problem.episode_steps,
        "closed_form": _has_closed_form(problem),
    }
    text = json.dumps({"numbers": numbers, "settings": settings}, sort_keys=True)
    cls = type(problem)
    return {
        "class": f"{cls.__module__}.{cls.__qualname__}",
        "settings": settings,
        "definition_sha256": hashlib.sha256(text.encode("utf-8")).hexdigest(),
    }


# --------------------------------------------------------------------------------------------
# Options of the trajectory optimisation
# --------------------------------------------------------------------------------------------


def _trajopt_defaults() -> dict:
    from analytic import trajopt

    params = inspect.signature(trajopt.solve).parameters
    return {k: p.default for k, p in params.items() if k not in ("problem", "X0", "processes")}


TRAJOPT_OPTIONS = tuple(sorted(_trajopt_defaults()))


def check_options(options: dict | None) -> dict:
    """Ground-truth (trajopt) options checked: known keys, values of the right kind.

    Keys are analytic.trajopt.solve's keyword options (TRAJOPT_OPTIONS: horizon, intervals,
    degree, tol, max_iter, terminal_share_max, max_horizon_factor, stretch, warm_start,
    terminal); UserError naming the key and the valid ones otherwise.
    """
    defaults = _trajopt_defaults()
    out: dict[str, Any] = {}
    for key, value in dict(options or {}).items():
        if key not in defaults:
            raise UserError(f"unknown ground-truth option {key!r}; valid: {', '.join(TRAJOPT_OPTIONS)}")
        kind = type(defaults[key])
        if key in ("horizon", "intervals") or kind in (int, float):
            integer = key in ("intervals", "degree", "max_iter")
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and bool(
                np.isfinite(value) and (value >= 0 if key == "stretch" else value > 0))
            if integer and ok and float(value) != int(value):
                ok = False
            if not ok:
                kind_text = "a positive integer" if integer else "a positive number"
                raise UserError(f"ground-truth option {key} must be {kind_text}, got {value!r}")
            out[key] = int(value) if integer else float(value)
        elif kind is bool:
            if not isinstance(value, bool):
                raise UserError(f"ground-truth option {key} must be true or false, got {value!r}")
            out[key] = value
        else:
            if not isinstance(value, str):
                raise UserError(f"ground-truth option {key} must be text, got {value!r}")
            out[key] = value
    return out


# --------------------------------------------------------------------------------------------
# The choice of method and the computation
# --------------------------------------------------------------------------------------------


def _has_closed_form(problem: Problem) -> bool:
    """The problem declares a closed form (Problem.closed_form) and provides its three parts."""
    return problem.closed_form is True and all(
        callable(getattr(problem, name, None)) for name in ("value", "grad", "control")
    )


@dataclass
class Plan:
    """Which method each state gets (`plan`), before any number is computed past LQR.

    Attributes
    ----------
    method : ndarray (M,) str
        "closed_form", "lqr" or "trajopt".
    lqr : LQRSolution or None
        The discounted LQR solution of a linear-quadratic problem.
    lqr_valid : ndarray (M,) bool
        LQR is the constrained optimum from the state (False where LQR was not considered).
    lqr_status : ndarray (M,) str
        Why (not), for the states where LQR was considered.
    info : dict
        The LQR figures (CARE residual, the bound check's method).
    """

    method: np.ndarray
    lqr: lqr.LQRSolution | None
    lqr_valid: np.ndarray
    lqr_status: np.ndarray
    info: dict


def plan(problem: Problem, X, method: str = "auto") -> Plan:
    """The method per state (see the module docstring); UserError for a method that cannot apply.

    "lqr" keeps every state on LQR (its validity in `lqr_valid`); "auto" sends the states where
    the LQR law would leave the input bounds to trajopt.
    """
    X = np.asarray(X, dtype=float)
    count = X.shape[0]
    if method not in METHODS:
        raise UserError(f"unknown ground-truth method {method!r}; choose one of {', '.join(METHODS)}")
    is_lq = isinstance(problem, LinearQuadraticProblem)
    if method == "lqr" and not is_lq:
        raise UserError(
            f"method 'lqr' needs a linear-quadratic problem; {problem.name!r} is not "
            "(use auto or trajopt)"
        )
    if method == "closed_form" and not _has_closed_form(problem):
        raise UserError(f"{problem.name!r} has no closed-form value (use auto or trajopt)")
    chosen = np.full(count, "trajopt", dtype=object)
    lqr_valid = np.zeros(count, dtype=bool)
    lqr_status = np.full(count, "", dtype=object)
    info: dict = {}
    sol = None
    if method == "closed_form" or (method == "auto" and _has_closed_form(problem)):
        chosen[:] = "closed_form"
    elif is_lq and method in ("auto", "lqr"):
        assert isinstance(problem, LinearQuadraticProblem)
        sol = lqr.solve_problem(problem)
        info["lqr"] = {"care_residual": sol.care_residual}
        if problem.u_max is None:
            lqr_valid[:] = True
            lqr_status[:] = STATUS_LQR_UNBOUNDED
        else:
            check = lqr.bound_validity(sol, X, problem.u_max)
            info["lqr"]["bound_check"] = check.method
            lqr_valid = np.asarray(check.valid, dtype=bool)
            lqr_status = np.where(
                lqr_valid, STATUS_LQR_VALID,
                np.where(check.undetermined, STATUS_LQR_UNDETERMINED, STATUS_LQR_ACTIVE),
            ).astype(object)
        chosen[lqr_valid if method == "auto" else slice(None)] = "lqr"
    return Plan(method=chosen.astype(str), lqr=sol, lqr_valid=lqr_valid,
                lqr_status=lqr_status.astype(str), info=info)


class _Rows:
    """The output arrays, filled method by method."""

    def __init__(self, count, n, m):
        self.value = np.full(count, np.nan)
        self.grad = np.full((count, n), np.nan)
        self.control = np.full((count, m), np.nan)
        self.method = np.full(count, "", dtype=object)
        self.valid = np.zeros(count, dtype=bool)
        self.status = np.full(count, "", dtype=object)

    def put(self, rows, method, valid, status, value=None, grad=None, control=None):
        """Fill `rows`; the numbers only where valid."""
        rows = np.asarray(rows, dtype=int)
        valid = np.broadcast_to(np.asarray(valid, dtype=bool), rows.shape)
        self.method[rows] = method
        self.valid[rows] = valid
        self.status[rows] = status
        if value is not None:
            ok = rows[valid]
            self.value[ok] = np.asarray(value)[valid]
            self.grad[ok] = np.asarray(grad)[valid]
            self.control[ok] = np.asarray(control)[valid]


def _closed_form(problem, X, rows: _Rows, where):
    if where.size == 0:
        return
    Xw = X[where]
    value = np.asarray(problem.value(Xw), dtype=float).reshape(len(Xw))
    grad = np.asarray(problem.grad(Xw), dtype=float).reshape(Xw.shape)
    control = np.asarray(problem.control(Xw), dtype=float).reshape(len(Xw), problem.action_dim)
    finite = np.isfinite(value) & np.all(np.isfinite(grad), 1) & np.all(np.isfinite(control), 1)
    status = np.where(finite, "closed_form", "closed_form: not finite at this state")
    rows.put(where, "closed_form", finite, status, value, grad, control)


def _lqr(X, rows: _Rows, where, p: Plan):
    if where.size == 0 or p.lqr is None:
        return
    Xw = X[where]
    rows.put(where, "lqr", p.lqr_valid[where], p.lqr_status[where], p.lqr.value(Xw),
             p.lqr.grad(Xw), p.lqr.control(Xw))


def _trajopt(problem, X, rows: _Rows, where, options, processes, info: dict):
    from analytic import trajopt  # CasADi is loaded only when a state needs it

    if where.size == 0:
        return
    check_problem(problem, casadi=True)
    # TRAJOPT_CHUNK states per solve: trajopt.solve holds every state's optimal trajectory and
    # multipliers until it returns, of which only V, grad V and u* at x0 are kept here. Each
    # chunk starts its own warm-start chain, so the numbers agree to IPOPT's tolerance.
    factors, iterations = [], 0
    for lo in range(0, where.size, TRAJOPT_CHUNK):
        part = where[lo:lo + TRAJOPT_CHUNK]
        res = trajopt.solve(problem, X[part], processes=processes, **options)
        status = np.array([f"trajopt: {s}" for s in res.status], dtype=object)
        rows.put(part, "trajopt", res.ok, status, res.value, res.grad, res.control)
        factors.append(np.round(res.horizons / res.horizon).astype(int))
        iterations = max(iterations, int(np.max(res.iterations)))
    names, counts = np.unique(np.concatenate(factors), return_counts=True)
    info["trajopt"] = {"horizon": res.horizon, "intervals": res.intervals, "degree": res.degree,
                       "iterations_max": iterations,
                       "horizon_factors": {str(f): int(c) for f, c in zip(names, counts)}}


def compute(
    problem: Problem,
    X,
    method: str = "auto",
    trajopt_options: dict | None = None,
    processes: int = 1,
) -> GroundTruth:
    """Ground truth V, grad V, u* at the states X, each with its method and validity.

    Parameters
    ----------
    problem : Problem
    X : array (M, n)
    method : {"auto", "lqr", "trajopt", "closed_form"}
        "auto": the closed form if the problem has one; for a linear-quadratic problem, LQR
        where the input bound stays inactive along the optimal trajectory and trajopt for the
        rest; trajopt otherwise. An explicit "lqr" marks the states where the bound is active
        invalid (status "lqr: input bound active along the optimal trajectory") instead of
        returning the unconstrained LQR numbers there.
    trajopt_options : dict, optional
        Keyword options of analytic.trajopt.solve (`check_options`: horizon, intervals, tol,
        terminal_share_max, max_horizon_factor, ...).
    processes : int
        Worker processes of the trajectory optimisation.

    Returns
    -------
    GroundTruth
    """
    # The matrices are small (n + m up to a few dozen): BLAS threads only add synchronisation,
    # which on a loaded machine made bound_validity for 1000 states of the 16-agent chain take
    # 25 s instead of 1.5 s.
    with threadpool_limits(limits=1, user_api="blas"):
        return _compute(problem, X, method, trajopt_options, processes)


def _compute(problem, X, method, trajopt_options, processes) -> GroundTruth:
    if method not in METHODS:
        raise UserError(f"unknown ground-truth method {method!r}; choose one of {', '.join(METHODS)}")
    if int(processes) < 1:
        raise UserError(f"processes must be >= 1, got {processes}")
    options = check_options(trajopt_options)
    check_problem(problem, casadi=False)
    X = np.asarray(X, dtype=float)
    n, m = problem.state_dim, problem.action_dim
    if X.ndim != 2 or X.shape[1] != n:
        raise UserError(f"states must be a batch of shape (M, {n}), got shape {X.shape}")
    if not np.all(np.isfinite(X)):
        raise UserError("states must be finite")
    p = plan(problem, X, method)
    info = {
        "schema": SCHEMA,
        "task": task_params(problem),
        "method": method,
        "trajopt_options": options,
        "processes": int(processes),
        **p.info,
    }
    rows = _Rows(X.shape[0], n, m)
    _closed_form(problem, X, rows, np.flatnonzero(p.method == "closed_form"))
    _lqr(X, rows, np.flatnonzero(p.method == "lqr"), p)
    _trajopt(problem, X, rows, np.flatnonzero(p.method == "trajopt"), options, processes, info)
    return GroundTruth(
        states=X.copy(),
        value=rows.value,
        grad=rows.grad,
        control=rows.control,
        method=rows.method.astype(str),
        valid=rows.valid,
        status=rows.status.astype(str),
        info=info,
    )
