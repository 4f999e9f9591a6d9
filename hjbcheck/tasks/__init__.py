"""Continuous-time tasks: problem definitions (analytic.problem) and a batched simulator.

`make(name, **params)` builds a task by name; `from_params(task.params())` rebuilds one from the
JSON-able definition stored in run files and ground-truth caches.
"""

from __future__ import annotations

from analytic.closed_form import CoupledDuffing
from analytic.problem import LinearQuadraticProblem, Problem, ProblemError
from hjbcheck.tasks.oscillator import Oscillator
from hjbcheck.tasks.simulator import Simulator, Step

# Any user linear-quadratic problem is a task as it stands; the name says so at call sites.
LinearQuadraticTask = LinearQuadraticProblem


def _linear_quadratic(**params):
    return LinearQuadraticProblem(**params)


# kind -> constructor taking the keyword parameters that the task's params() writes.
TASKS = {
    "oscillator": Oscillator,
    "linear_quadratic": _linear_quadratic,
    "coupled_duffing": CoupledDuffing,
}


def make(name: str, /, **params) -> Problem:
    """Build a task by name with parameter overrides."""
    # `name` is positional-only: a task's own parameters may include "name" (linear_quadratic).
    if name not in TASKS:
        raise ProblemError(f"unknown task {name!r}; known tasks: {', '.join(sorted(TASKS))}")
    try:
        return TASKS[name](**params)
    except TypeError as exc:
        raise ProblemError(f"bad parameters for task {name!r}: {exc}") from None


def from_params(params: dict) -> Problem:
    """Rebuild a task from its params() dictionary."""
    if not isinstance(params, dict) or "kind" not in params:
        raise ProblemError("task definition must be a dict with a 'kind' entry")
    rest = {k: v for k, v in params.items() if k != "kind"}
    return make(params["kind"], **rest)


__all__ = [
    "TASKS",
    "LinearQuadraticTask",
    "Oscillator",
    "Problem",
    "ProblemError",
    "Simulator",
    "Step",
    "from_params",
    "make",
]
