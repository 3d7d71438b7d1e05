"""The import structure: floors that import only downwards, and no import loop.

Floors, top to bottom: ``cli`` (the command line), then the services
(``server``, ``workers``, ``robot_client``), then ``shared``. A package may
import its own floor's modules and anything below; ``shared`` imports no
service and not the CLI; the services import neither each other nor the CLI.
Every import counts, lazy ones inside functions included.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FLOOR = {"cli": 2, "server": 1, "workers": 1, "robot_client": 1, "shared": 0}
"""Packages of the project and their floor."""


def _module_of(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports() -> dict[str, set[str]]:
    """Module -> project modules it imports (``from a.b import c`` counts as a.b and a.b.c)."""
    modules = {_module_of(p): p for pkg in FLOOR for p in (ROOT / pkg).rglob("*.py")}
    graph: dict[str, set[str]] = defaultdict(set)
    for mod, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            graph[mod].update(n for n in names if n in modules)
    return graph


def test_no_import_runs_up_a_floor_or_across_services() -> None:
    bad = []
    for mod, targets in _imports().items():
        top = mod.split(".")[0]
        for t in targets:
            other = t.split(".")[0]
            if other == top:
                continue
            if FLOOR[other] >= FLOOR[top]:
                bad.append(f"{mod} -> {t}")
    assert not bad, "imports that run up a floor or across services:\n" + "\n".join(sorted(bad))


def test_shared_imports_no_service_and_not_the_cli() -> None:
    up = {
        f"{m} -> {t}"
        for m, ts in _imports().items()
        if m.split(".")[0] == "shared"
        for t in ts
        if t.split(".")[0] != "shared"
    }
    assert not up, sorted(up)


def _cycles(edges: dict[str, set[str]]) -> list[str]:
    """Every back edge of a depth-first walk, as the loop it closes."""
    state: dict[str, int] = {}
    loops: list[str] = []

    def visit(n: str, path: list[str]) -> None:
        state[n] = 1
        for t in sorted(edges.get(n, ())):
            if state.get(t) == 1:
                loops.append(" -> ".join(path[path.index(t) :] + [t]))
            elif t not in state:
                visit(t, path + [t])
        state[n] = 2

    for n in sorted(edges):
        if n not in state:
            visit(n, [n])
    return loops


def test_no_import_loop_between_modules_or_packages() -> None:
    graph = _imports()
    # A package's __init__ re-exporting its modules is not a loop of the design.
    modules = {m: {t for t in ts if not m.startswith(t + ".")} for m, ts in graph.items()}
    assert not _cycles(modules), _cycles(modules)
    packages: dict[str, set[str]] = defaultdict(set)
    for m, ts in graph.items():
        packages[m.split(".")[0]].update(
            t.split(".")[0] for t in ts if t.split(".")[0] != m.split(".")[0]
        )
    assert not _cycles(packages), _cycles(packages)


def test_the_loop_check_finds_a_loop() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a -> b -> c -> a"]


def test_the_floor_checks_see_lazy_imports() -> None:
    """The graph is read from every import statement, not only the module-level ones."""
    graph = _imports()
    assert "workers.train" in graph["cli.learning"]  # imported inside a handler
