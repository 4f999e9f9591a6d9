"""Task parameters on the command line, checked against the task's constructor before it runs.

`hjbcheck train` and `hjbcheck groundtruth` both take ``--task-set KEY=VALUE`` (repeatable) and
``--set task.KEY=VALUE``; values are TOML values (``0.5``, ``3``, ``[0.01, 0.1]``,
``[[0, 1], [-1, 0]]``, ``true``, a bare word is a string, ``none`` is None). Before a task is
built, every key is checked against the parameters its constructor accepts, and a value against
the kind of the parameter's default, so that a mistake is one line naming the parameter.
"""

from __future__ import annotations

import functools
import inspect
from typing import Any

from analytic.problem import ProblemError
from hjbcheck import tasks
from hjbcheck.support.config import parse_assignment
from hjbcheck.support.errors import UserError

__all__ = ["make_task", "parameters", "parse"]

# tasks.TASKS maps linear_quadratic to a keyword wrapper of this class.
_CLASSES = {"linear_quadratic": tasks.LinearQuadraticTask}

_MATRIX_HINT = ("matrices are TOML arrays of rows, e.g. --task-set 'A=[[0, 1], [-1, 0]]' "
                "--task-set 'B=[[0], [1]]' --task-set 'Q=[[1, 0], [0, 1]]' --task-set 'R=[[1]]'")


def parse(items, option: str = "--task-set") -> dict:
    """{key: value} of KEY=VALUE items (TOML values); a key given twice is an error."""
    params: dict = {}
    for item in items:
        try:
            key, value = parse_assignment(item)
        except UserError:
            raise UserError(f"{option} {item!r}: expected KEY=VALUE with KEY a parameter "
                            "name") from None
        if not key.isidentifier():
            raise UserError(f"{option} {item!r}: expected KEY=VALUE with KEY a parameter name")
        if key in params:
            raise UserError(f"{option} {key} is given twice")
        params[key] = value
    return params


def parameters(name: str) -> dict[str, inspect.Parameter]:
    """The keyword parameters the task `name` accepts, in constructor order.

    A constructor that passes ``**settings`` on to its base class accepts the base's parameters
    that have a default (those without one, such as the dimensions, it fills in itself).
    """
    if name not in tasks.TASKS:
        raise UserError(f"unknown task {name!r}; known tasks: {', '.join(sorted(tasks.TASKS))}")
    found: dict[str, inspect.Parameter] = {}
    base = False
    constructor: Any = _CLASSES[name] if name in _CLASSES else tasks.TASKS[name]
    bound = 0  # leading positional parameters a functools.partial fills (a MaMuJoCo robot's kind)
    if isinstance(constructor, functools.partial):
        constructor, bound = constructor.func, len(constructor.args)
    for cls in inspect.getmro(constructor):
        if "__init__" not in vars(cls) or cls is object:
            continue
        params = list(inspect.signature(vars(cls)["__init__"]).parameters.values())[1 + bound:]
        bound = 0
        for p in params:
            named = p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
            if named and p.name not in found and not (base and p.default is p.empty):
                found[p.name] = p
        base = True
        if not any(p.kind is p.VAR_KEYWORD for p in params):
            break
    return found


def _is_number(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _check_value(task: str, p: inspect.Parameter, value):
    """The value, with ``none`` read as None where the parameter may be None."""
    optional = p.default is None or "None" in str(p.annotation)
    if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
        if optional:
            return None
        raise UserError(f"task {task!r}: {p.name} cannot be none")
    default = p.default
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise UserError(f"task {task!r}: {p.name} must be true or false, got {value!r}")
    elif isinstance(default, int):
        if not (_is_number(value) and float(value).is_integer()):
            raise UserError(f"task {task!r}: {p.name} must be an integer, got {value!r}")
    elif isinstance(default, float):
        if not _is_number(value):
            raise UserError(f"task {task!r}: {p.name} must be a number, got {value!r}")
    elif isinstance(default, tuple) and all(_is_number(d) for d in default) and not (
            isinstance(value, list) and len(value) == len(default)
            and all(_is_number(v) for v in value)):
            example = ", ".join(f"{d:g}" for d in default)
            raise UserError(f"task {task!r}: {p.name} must be a list of {len(default)} numbers "
                            f"such as [{example}], got {value!r}")
    return value


def make_task(name: str, params: dict) -> tasks.Task:
    """The task `name` built with `params`, each checked first; UserError with the reason."""
    accepted = parameters(name)
    unknown = [k for k in params if k not in accepted]
    if unknown:
        raise UserError(f"bad parameters for task {name!r}: unknown parameter {unknown[0]!r}; "
                        f"valid: {', '.join(accepted)}")
    missing = [k for k, p in accepted.items() if p.default is p.empty and k not in params]
    if missing:
        hint = f"; {_MATRIX_HINT}" if name == "linear_quadratic" else ""
        raise UserError(f"task {name!r} needs the parameters {', '.join(missing)} "
                        f"(--task-set KEY=VALUE or a [task] table in --config){hint}")
    checked = {k: _check_value(name, accepted[k], v) for k, v in params.items()}
    try:
        return tasks.make(name, **checked)
    except ProblemError as exc:
        raise UserError(f"task {name!r}: {exc}") from None
    except (TypeError, ValueError) as exc:
        raise UserError(f"bad parameters for task {name!r}: {exc}") from None
