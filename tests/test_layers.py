"""Layers run one way: the import graph of `iblf_jax` has no circle and no upward arrow.

Every module of the package is parsed with `ast` (nothing is imported); an arrow is any
`import iblf_jax...` or `from iblf_jax... import ...`, at module level or inside a function.
The layers are the ones docs/design.md ("Layers") and docs/api/index.md describe, lowest first;
a module may import from its own layer or a lower one, never from a higher one.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "iblf_jax"

# Lowest first. A name is a module or a package (then every module below it).
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("base", ("iblf_jax", "errors", "status", "bounds", "process", "references", "files",
              "intervals", "signals", "adaptation", "barrier", "rbf_grid", "rbf", "plants",
              "controllers", "columns", "params", "closed_loop", "rk4", "rk4_factored",
              "carry", "integrate", "segments", "lane_pool", "batching", "metrics",
              "model_checks", "cache", "executables")),
    ("box and schema", ("designs", "schema")),
    ("config", ("config",)),
    ("figures of a run", ("report", "drawer")),
    ("sweep", ("sweep", "estimate")),
    ("failure event", ("failure",)),
    ("studies", ("search", "sensitivity", "probability", "gate")),
    ("commands", ("run", "reproduce")),
    ("cli", ("cli",)),
)  # fmt: skip


def module_name(path: Path, package: Path) -> str:
    """`iblf_jax/sweep/store.py` -> `iblf_jax.sweep.store`; a package's `__init__` is its name."""
    parts = path.relative_to(package.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules(package: Path) -> dict[str, Path]:
    return {module_name(p, package): p for p in sorted(package.rglob("*.py"))}


def _absolute(node: ast.ImportFrom, name: str, is_package: bool) -> str:
    """The module an `ImportFrom` names, relative imports resolved against `name`."""
    if not node.level:
        return node.module or ""
    base = name.split(".")
    base = base[: len(base) - node.level + (1 if is_package else 0)]
    return ".".join([*base, *([node.module] if node.module else [])])


def imports(package: Path) -> dict[str, set[str]]:
    """Module -> the package's modules it imports (module level and inside functions)."""
    mods = modules(package)
    root = package.name
    graph: dict[str, set[str]] = {}
    for name, path in mods.items():
        out: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                out |= {a.name for a in node.names if a.name.split(".")[0] == root}
            elif isinstance(node, ast.ImportFrom):
                src = _absolute(node, name, path.name == "__init__.py")
                if src.split(".")[0] != root:
                    continue
                for a in node.names:  # `from pkg import module` imports the module
                    out.add(f"{src}.{a.name}" if f"{src}.{a.name}" in mods else src)
        graph[name] = out - {name}
    return graph


def layer_of(name: str) -> int:
    """The index in LAYERS of the longest name that is `name` or a package above it."""
    best, depth = None, -1
    for i, (_, names) in enumerate(LAYERS):
        for n in names:
            full = n if n == "iblf_jax" else f"iblf_jax.{n}"
            if (name == full or name.startswith(full + ".")) and full.count(".") > depth:
                best, depth = i, full.count(".")
    if best is None:
        raise KeyError(name)
    return best


def upward_arrows(graph: dict[str, set[str]]) -> list[str]:
    return sorted(
        f"{a} ({LAYERS[layer_of(a)][0]}) -> {b} ({LAYERS[layer_of(b)][0]})"
        for a, targets in graph.items()
        for b in targets
        if layer_of(b) > layer_of(a)
    )


def circle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle as a list of modules (first == last), or None."""
    state: dict[str, int] = {}  # 1: on the path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start)):
            return found
    return None


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return imports(PACKAGE)


def test_every_module_has_a_layer(graph):
    missing = [name for name in graph if not _has_layer(name)]
    assert not missing, f"modules in no layer of tests/test_layers.py: {missing}"


def _has_layer(name: str) -> bool:
    try:
        layer_of(name)
    except KeyError:
        return False
    return True


def test_every_import_names_a_module_of_the_package(graph):
    known = set(graph)
    unknown = sorted(f"{a} -> {b}" for a, bs in graph.items() for b in bs if b not in known)
    assert not unknown, unknown


def test_no_arrow_runs_up_a_layer(graph):
    assert upward_arrows(graph) == []


def test_no_import_circle(graph):
    assert circle(graph) is None


def test_the_checks_see_what_they_are_for():
    # The checks themselves, on a graph with an upward arrow and a circle in it.
    graph = {
        "iblf_jax.config": {"iblf_jax.sweep.runner"},
        "iblf_jax.sweep.runner": {"iblf_jax.sweep.store"},
        "iblf_jax.sweep.store": {"iblf_jax.sweep.runner"},
    }
    assert upward_arrows(graph) == ["iblf_jax.config (config) -> iblf_jax.sweep.runner (sweep)"]
    assert circle(graph) == ["iblf_jax.sweep.runner", "iblf_jax.sweep.store",
                             "iblf_jax.sweep.runner"]  # fmt: skip
    assert layer_of("iblf_jax.sweep") == layer_of("iblf_jax.sweep.store") == 4
    assert layer_of("iblf_jax.rk4_factored") == layer_of("iblf_jax") == 0
