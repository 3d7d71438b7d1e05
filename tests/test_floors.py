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


def _started_modules(node: ast.AST) -> list[str]:
    """The modules a command line in ``node`` starts with ``-m`` (``[sys.executable, "-m",
    "workers.actor", ...]``): a subprocess entry point depends on that module as an
    import does."""
    if not isinstance(node, (ast.List, ast.Tuple)):
        return []
    items = [e.value if isinstance(e, ast.Constant) else None for e in node.elts]
    return [str(b) for a, b in zip(items, items[1:], strict=False) if a == "-m" and b]


def _imports() -> dict[str, set[str]]:
    """Module -> project modules it imports (``from a.b import c`` counts as a.b and a.b.c),
    or starts as a subprocess (``-m``)."""
    modules = {_module_of(p): p for pkg in FLOOR for p in (ROOT / pkg).rglob("*.py")}
    graph: dict[str, set[str]] = defaultdict(set)
    for mod, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            started = _started_modules(node)
            if started:
                graph[mod].update(m for m in started if m in modules)
                continue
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


def test_the_floor_checks_see_subprocess_entry_points() -> None:
    """A command line that starts a project module with ``-m`` counts as an import: the
    embedded launcher starts its workers through the workers' own entry point."""
    graph = _imports()
    assert "workers.actor" in graph["workers.launch"]
    tree = ast.parse('cmd = [sys.executable, "-m", "cli.main", "worker"]')
    assert [m for n in ast.walk(tree) for m in _started_modules(n)] == ["cli.main"]


PLOTTING = ("matplotlib", "tensorboard", "torch.utils.tensorboard", "PIL")
"""Libraries a worker process has no use for (and pays start-up time and memory for)."""


def test_a_worker_process_imports_no_plotting_library() -> None:
    """A fresh interpreter that imports the worker's entry point and acts as a worker does
    (a simulated task, its oracle, a Q-policy episode, a message encoded) loads none."""
    import subprocess
    import sys

    script = """
import sys
import workers.actor
from shared.abstraction import HistoryTracker
from shared.episode import StepRecorder, run_episode
from shared.learning.action_selection import OraclePolicy
from shared.learning.replay import Transitions
from shared.tasks import make_task
task = make_task("block-align", stage=2)
rec = StepRecorder()
run_episode(task, OraclePolicy(task), HistoryTracker(1, task.crop_size), (rec,), seed=0)
Transitions.of_steps(rec.steps)
print(",".join(sorted(m for m in sys.modules if m.split(".")[0] in TOPS)))
""".replace("TOPS", repr(tuple(p.split(".")[0] for p in PLOTTING)))
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert out.returncode == 0, out.stderr[-2000:]
    loaded = [m for m in out.stdout.strip().split(",") if m]
    assert not [m for m in loaded if m.startswith(PLOTTING)], loaded


def test_the_command_line_parser_imports_neither_torch_nor_zenoh() -> None:
    """Every ``deictic`` command builds its whole parser, flags derived from the configs:
    the configs are torch- and Zenoh-free, so ``deictic robot`` and ``--help`` start fast."""
    import subprocess
    import sys

    script = (
        "import sys, cli.main; cli.main.build_parser(); "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'zenoh', 'pybullet'}))"
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"
