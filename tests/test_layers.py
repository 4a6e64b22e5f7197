"""The package's imports run one way: each layer imports only its own and lower layers, no cycles.

The layers, lowest first (README, Layout). Every import counts: at module level, inside
functions and under ``TYPE_CHECKING``. Modules of one layer may import each other; the module
graph as a whole has no cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = "metadreamer_rl"
SOURCE = Path(__file__).resolve().parents[1] / "src" / PACKAGE
LAYERS = (
    ("keys", "config", "registry", "checkpoint"),
    ("tasks",),
    ("families",),
    ("",),  # the package's own __init__: re-exports of the core
    ("data", "modules", "plotting"),
    ("objectives", "imagination"),
    ("collectors",),
    ("evaluation",),
    ("algorithms",),
    ("experiments",),
    ("reports", "demo"),
)
RANK = {part: rank for rank, parts in enumerate(LAYERS) for part in parts}


def module_sources(root: Path = SOURCE) -> dict[str, tuple[str, bool]]:
    """Module name -> (its source, whether it is a package's ``__init__``)."""
    modules = {}
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root.parent).with_suffix("").parts
        is_package = parts[-1] == "__init__"
        name = ".".join(parts[:-1] if is_package else parts)
        modules[name] = (path.read_text(), is_package)
    return modules


def import_graph(modules: dict[str, tuple[str, bool]]) -> dict[str, set[str]]:
    """Module -> the package's modules it imports (``from pkg import name`` is ``pkg.name``
    where that is a module, else ``pkg``)."""

    def known(name: str) -> str:
        while name not in modules and "." in name:
            name = name.rsplit(".", 1)[0]
        return name

    graph: dict[str, set[str]] = {}
    for module, (source, is_package) in modules.items():
        package = module if is_package else module.rsplit(".", 1)[0]
        targets = set()
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*anchor, base] if base else anchor)
                for alias in node.names:
                    candidate = f"{base}.{alias.name}"
                    targets.add(candidate if candidate in modules else base)
        graph[module] = {
            known(t) for t in targets if t.split(".")[0] == PACKAGE and known(t) != module
        }
    return graph


def layer_of(module: str) -> str:
    """The top-level part of the package a module belongs to ("" for the package itself).

    A family's ``analysis`` module (`MetaEnv.analysis`: its own figures) lives in its folder
    but belongs to the experiments, which alone import it.
    """
    parts = module.split(".")
    if len(parts) == 4 and parts[1] == "families" and parts[3] == "analysis":
        return "experiments"
    return parts[1] if len(parts) > 1 else ""


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """Every import of a higher layer, or of a part no layer names, as ``a -> b`` lines."""
    problems = []
    for module, targets in sorted(graph.items()):
        for target in sorted(targets):
            here, there = layer_of(module), layer_of(target)
            if here not in RANK or there not in RANK:
                problems.append(f"{module} -> {target} (not in LAYERS)")
            elif RANK[there] > RANK[here]:
                problems.append(f"{module} -> {target}")
    return problems


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def test_every_part_of_the_package_has_a_layer():
    parts = {layer_of(module) for module in module_sources()}
    assert parts <= set(RANK), f"add {sorted(parts - set(RANK))} to LAYERS (and the README)"


def test_no_import_runs_upward():
    assert upward_imports(import_graph(module_sources())) == []


def test_no_import_cycle():
    assert cycles(import_graph(module_sources())) == []


def _fake(**sources: str) -> dict[str, tuple[str, bool]]:
    return {name.replace("__", "."): (source, False) for name, source in sources.items()}


@pytest.mark.parametrize(
    "import_line",
    [
        "from metadreamer_rl.algorithms.pearl import PEARLTrainer",
        "import metadreamer_rl.algorithms.pearl",
        "from metadreamer_rl.algorithms import pearl",
        "from ..algorithms.pearl import PEARLTrainer",
        "def f():\n    from metadreamer_rl.algorithms.pearl import PEARLTrainer",
        "if TYPE_CHECKING:\n    from metadreamer_rl.algorithms.pearl import PEARLTrainer",
    ],
)
def test_an_upward_import_is_caught_however_it_is_written(import_line):
    modules = _fake(
        metadreamer_rl__evaluation__metrics=import_line,
        metadreamer_rl__algorithms__pearl="x = 1",
    )
    modules["metadreamer_rl.algorithms"] = ("", True)
    modules["metadreamer_rl.evaluation"] = ("", True)
    graph = import_graph(modules)
    assert graph["metadreamer_rl.evaluation.metrics"] & {
        "metadreamer_rl.algorithms.pearl",
        "metadreamer_rl.algorithms",
    }
    assert upward_imports(graph)


def test_a_family_analysis_module_sits_in_the_experiments_layer():
    modules = _fake(
        metadreamer_rl__families__walker2d__analysis="from metadreamer_rl.algorithms import x",
        metadreamer_rl__families__walker2d__env="import metadreamer_rl.families.walker2d.analysis",
        metadreamer_rl__algorithms="x = 1",
    )
    modules["metadreamer_rl.families.walker2d"] = ("", True)
    graph = import_graph(modules)
    assert upward_imports(graph) == [
        "metadreamer_rl.families.walker2d.env -> metadreamer_rl.families.walker2d.analysis"
    ]


def test_a_cycle_within_a_layer_is_caught():
    modules = _fake(
        metadreamer_rl__tasks="from metadreamer_rl.families import get_family",
        metadreamer_rl__families="from metadreamer_rl.tasks import TaskSet",
    )
    graph = import_graph(modules)
    assert upward_imports(graph) == ["metadreamer_rl.tasks -> metadreamer_rl.families"]
    assert cycles(graph) == [["metadreamer_rl.families", "metadreamer_rl.tasks"]]
    same_layer = _fake(
        metadreamer_rl__data__a="from metadreamer_rl.modules.b import x",
        metadreamer_rl__modules__b="from metadreamer_rl.data.a import y",
    )
    graph = import_graph(same_layer)
    assert upward_imports(graph) == []
    assert cycles(graph) == [["metadreamer_rl.data.a", "metadreamer_rl.modules.b"]]
