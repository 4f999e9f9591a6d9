"""The layout's one rule, checked on the source: imports run one way, down the layers of
docs/architecture.md ("Layout"), and no modules import each other in a loop.

Every import counts, the lazy ones inside functions too (they load the module all the same,
only later). The imports are read from the source with ast, nothing is imported.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Layer of each top-level unit of the source (hjbcheck's subpackages and modules, analytic); a
# unit may import only units of a lower layer. Units on one layer (audit and training; study,
# executors and testing) do not import each other.
LAYERS = {
    "analytic": 0,
    "support": 1,
    "tasks": 2,
    "groundtruth": 3,
    "algorithms": 4,
    "audit": 5, "training": 5,
    "study": 6, "executors": 6, "testing": 6,
    "figures": 7,
    "commands": 8,
    "cli": 9, "hjbcheck": 9,  # hjbcheck: the package's own __init__ (audit_critic)
}


def _module_name(path: Path) -> str:
    name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
    return name.removesuffix(".__init__")


def _imported(tree: ast.AST) -> list[tuple[str, ...]]:
    """What a module's imports of hjbcheck and analytic name: ("M",) for `import M`, ("P", "N")
    for `from P import N` (N a submodule of P, or a name defined in P)."""
    found: list[tuple[str, ...]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name,) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found += [(node.module, a.name) for a in node.names]
    return [f for f in found if f[0].split(".")[0] in ("hjbcheck", "analytic")]


def _resolve(name: tuple[str, ...], modules) -> str:
    """The module an import loads for what it uses: P.N where that is a module, else P (for
    `import P.Q.f`-like names, the nearest enclosing module)."""
    full = ".".join(name)
    if full in modules:
        return full
    module = name[0]
    while module not in modules and "." in module:
        module = module.rsplit(".", 1)[0]
    return module


def _modules() -> dict[str, set[str]]:
    sources = sorted((ROOT / "hjbcheck").rglob("*.py")) + sorted((ROOT / "analytic").rglob("*.py"))
    imports = {_module_name(p): _imported(ast.parse(p.read_text(encoding="utf-8")))
               for p in sources}
    return {m: {_resolve(n, imports) for n in names} - {m} for m, names in imports.items()}


def _unit(module: str) -> str:
    parts = module.split(".")
    return parts[0] if parts[0] == "analytic" or len(parts) == 1 else parts[1]


GRAPH = _modules()


def test_every_unit_has_a_layer():
    assert {_unit(m) for m in GRAPH} <= set(LAYERS), {_unit(m) for m in GRAPH} - set(LAYERS)


@pytest.mark.parametrize("module", sorted(GRAPH))
def test_imports_run_down_the_layers(module):
    here = _unit(module)
    upward = sorted(n for n in GRAPH[module]
                    if _unit(n) != here and LAYERS[_unit(n)] >= LAYERS[here])
    assert not upward, (f"{module} (layer {here}) imports {', '.join(upward)}: a layer at or "
                        "above its own (docs/architecture.md, 'Layout')")


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One loop of imports in `graph` (its modules in order, the first again at the end), or
    None."""
    state: dict[str, int] = {}  # 1 on the path being walked, 2 done
    path: list[str] = []

    def walk(m: str) -> list[str] | None:
        state[m] = 1
        path.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                return path[path.index(n):] + [n]
            if n in graph and not state.get(n):
                found = walk(n)
                if found:
                    return found
        path.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if not state.get(m):
            found = walk(m)
            if found:
                return found
    return None


def test_no_import_cycle():
    cycle = _cycle(GRAPH)
    assert cycle is None, " -> ".join(cycle or [])


def test_the_checks_see_an_upward_import_and_a_cycle():
    """The reader on code written here: a lazy upward import and a two-module loop."""
    tree = ast.parse("def f():\n    from hjbcheck.commands import audit\n")
    assert _imported(tree) == [("hjbcheck.commands", "audit")]
    assert _resolve(("hjbcheck.commands", "audit"), GRAPH) == "hjbcheck.commands.audit"
    assert _resolve(("hjbcheck.support.files", "write_json"), GRAPH) == "hjbcheck.support.files"
    assert LAYERS[_unit("hjbcheck.commands.audit")] > LAYERS[_unit("hjbcheck.study.execute")]
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None
