"""The public API's docstrings document every parameter and point at the registry, not a list.

In the style of python-control's docstring test: every public function of the modules in
PUBLIC_API (and every public class's constructor and methods) names each of its parameters
(from inspect.signature; self, *args and **kwargs excepted) in the numpydoc "Parameters" section
of its docstring, on a line `name : type` or `name1, name2 : type`. A class's constructor may
be documented in the class's Parameters or Attributes section (dataclass records list their
fields as attributes) or in __init__'s own docstring. The docstrings of those modules and
objects do not list algorithm names either (a list of three or more goes stale as algorithms
are added): the prose points at hjbcheck.algorithms.registry.ALGORITHMS.
"""

from __future__ import annotations

import importlib
import inspect
import re

import pytest

# The modules under test, one constant each so that a module that moves is one edit here (the
# Monte-Carlo audit is moving to hjbcheck.audit.environment.monte_carlo).
TESTING = "hjbcheck.testing"
TRAIN_LOOP = "hjbcheck.training.loop"
RUN_FILE = "hjbcheck.training.runfile"
MONTE_CARLO = "hjbcheck.audit.environment.monte_carlo"

# (module, names): the public API under test; names None means the module's __all__.
PUBLIC_API: tuple[tuple[str, tuple[str, ...] | None], ...] = (
    ("hjbcheck", ("audit_critic",)),
    (TESTING, None),
    (TRAIN_LOOP, ("train",)),
    (RUN_FILE, ("load_run", "read_run_file", "save_run")),
    (MONTE_CARLO, None),
)

# Where the algorithm names come from (the dict's keys).
REGISTRY = ("hjbcheck.algorithms.registry", "ALGORITHMS")

# A docstring may name this many registry names (VIP and a baseline it is compared with, say);
# three or more is a list of them.
MAX_REGISTRY_NAMES = 2



# -- reading docstrings ------------------------------------------------------------------------

_SECTION_RULE = re.compile(r"^-{3,}\s*$")
# A parameter line at the section's own indentation: `x`, `x : type`, `x, y : type`, `**kwargs`.
_PARAMETER_LINE = re.compile(r"^(\*{0,2}\w+(?:\s*,\s*\*{0,2}\w+)*)\s*(?::.*)?$")


def documented_parameters(doc: str | None, sections=("Parameters", "Other Parameters")) -> set[str]:
    """The names on parameter lines of the docstring's numpydoc sections of those titles."""
    lines = inspect.cleandoc(doc or "").splitlines()
    names: set[str] = set()
    inside = False
    for k, line in enumerate(lines):
        if k + 1 < len(lines) and _SECTION_RULE.match(lines[k + 1]) and line.strip():
            inside = line.strip() in sections
            continue
        if not inside or _SECTION_RULE.match(line) or not line or line[0].isspace():
            continue
        match = _PARAMETER_LINE.match(line)
        if match:
            names.update(name.strip().lstrip("*") for name in match.group(1).split(","))
    return names


def checked_parameters(function) -> list[str]:
    """The signature's parameters a docstring must name: not self/cls, *args or **kwargs."""
    try:
        signature = inspect.signature(function)
    except (TypeError, ValueError):  # builtins without a signature
        return []
    return [
        p.name for p in signature.parameters.values()
        if p.name not in ("self", "cls")
        and p.kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    ]


def registry_names_in(doc: str | None, names) -> list[str]:
    """Registry names the prose uses as words (not inside a dotted path, a file name or a longer
    name: "vip" in hjbcheck.algorithms.vip or in vip-novgi is not "vip"), case-insensitively."""
    found = []
    for name in sorted(names):
        word = re.compile(r"(?<![\w./-])" + re.escape(name) + r"(?![\w/-]|\.\w)", re.IGNORECASE)
        if word.search(doc or ""):
            found.append(name)
    return found


# -- the public API ----------------------------------------------------------------------------


def public_names(module_name: str, names) -> list[tuple[str, object]]:
    module = importlib.import_module(module_name)
    if names is None:
        names = module.__all__
    return [(f"{module_name}.{name}", getattr(module, name)) for name in names]


def public_methods(cls) -> list[tuple[str, object]]:
    """The class's own public methods (static and class methods too; not inherited ones)."""
    members = [(name, getattr(cls, name)) for name in vars(cls) if not name.startswith("_")]
    return [(name, m) for name, m in members if inspect.isfunction(m) or inspect.ismethod(m)]


def parameter_cases():
    """(qualified name, parameter, the names its docstrings document) for every checked one."""
    cases = []
    for module_name, names in PUBLIC_API:
        for qualname, obj in public_names(module_name, names):
            if inspect.isclass(obj):
                own_init = obj.__dict__.get("__init__")
                documented = (documented_parameters(obj.__doc__, ("Parameters", "Attributes",
                                                                  "Other Parameters"))
                              | documented_parameters(getattr(own_init, "__doc__", None)))
                cases += [(qualname, p, documented) for p in checked_parameters(obj)]
                for method_name, method in public_methods(obj):
                    documented = documented_parameters(method.__doc__)
                    cases += [(f"{qualname}.{method_name}", p, documented)
                              for p in checked_parameters(method)]
            elif callable(obj):
                documented = documented_parameters(obj.__doc__)
                cases += [(qualname, p, documented) for p in checked_parameters(obj)]
    return cases


def docstring_cases():
    """(qualified name, docstring) for the modules and every public object and method."""
    cases = []
    for module_name, names in PUBLIC_API:
        module = importlib.import_module(module_name)
        cases.append((module_name, module.__doc__))
        for qualname, obj in public_names(module_name, names):
            cases.append((qualname, obj.__doc__))
            if inspect.isclass(obj):
                cases += [(f"{qualname}.{name}", method.__doc__)
                          for name, method in public_methods(obj)]
    return cases


def _undocumented(qualname, parameter, documented=None):
    return f"{qualname}: parameter {parameter!r} not documented"


def _listing(qualname, doc=None):
    return f"{qualname}: docstring lists registry names"


def _params(cases, case_id):
    """pytest params, one per case, named by `case_id`."""
    return [pytest.param(*case, id=case_id(*case)) for case in cases]


def _registry_names():
    module_name, attribute = REGISTRY
    return tuple(getattr(importlib.import_module(module_name), attribute))


# -- the tests ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("qualname", "parameter", "documented"),
    _params(parameter_cases(), lambda name, parameter, _: f"{name}:{parameter}"),
)
def test_parameter_is_documented(qualname, parameter, documented):
    assert parameter in documented, _undocumented(qualname, parameter)


@pytest.mark.parametrize(
    ("qualname", "doc"), _params(docstring_cases(), lambda name, _: name)
)
def test_docstring_does_not_list_registry_names(qualname, doc):
    found = registry_names_in(doc, _registry_names())
    assert len(found) <= MAX_REGISTRY_NAMES, (
        f"{_listing(qualname)} {', '.join(map(repr, found))}; point at "
        f"{'.'.join(REGISTRY)} instead (a list goes stale)"
    )


# -- the checks themselves, on docstrings written here --------------------------------------------


def _documented_example(alpha, beta, gamma=1, *args, delta=None, **kwargs):
    """An example.

    Parameters
    ----------
    alpha, beta : float
        Two at once.
    A sentence at the section's own indentation is prose, not a parameter.
    gamma : int, optional
    **kwargs
        Passed on.

    Returns
    -------
    delta : float
        A return value of the same shape as a parameter line, in another section.
    """


def test_reader_finds_parameter_lines_in_the_parameters_section_only():
    documented = documented_parameters(_documented_example.__doc__)
    assert documented == {"alpha", "beta", "gamma", "kwargs"}
    assert checked_parameters(_documented_example) == ["alpha", "beta", "gamma", "delta"]
    # delta is in Returns, not Parameters: the check reports it.
    assert [p for p in checked_parameters(_documented_example) if p not in documented] == ["delta"]


def test_reader_sees_registry_lists_and_not_paths():
    listing = 'A name in the registry: "vip", "vip-novgi", "maddpg".'
    assert registry_names_in(listing, _registry_names()) == ["maddpg", "vip", "vip-novgi"]
    paths = "hjbcheck.algorithms.vip.vgi_target, hjbcheck/algorithms/vip.py, VIP's actors"
    assert registry_names_in(paths, _registry_names()) == ["vip"]
