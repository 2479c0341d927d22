"""No import cycle in the package (issue 10, item 2).

The graph is read from the source with ``ast``: every ``import`` and ``from ... import`` of a
``dmpc`` module, at module level or inside a function (a function-level import only hides a cycle
until that function runs), except those under ``if TYPE_CHECKING:``. The packages and their source
folders are those pyproject.toml installs (``dmpc.agents`` is the top-level ``agents/`` folder, ...).
Then every module is imported in a fresh interpreter in a few orders, so a cycle that the graph
would miss (an import built at run time) still fails at import.
"""

from __future__ import annotations

import ast
import importlib.util
import random
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = "dmpc"


def package_folders() -> dict[str, Path]:
    """Each package pyproject.toml installs -> the folder its modules are read from (the installed one)."""
    packages = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    folders = {}
    for package in packages:
        spec = importlib.util.find_spec(package)
        assert spec is not None and spec.submodule_search_locations, f"{package} is not importable"
        folders[package] = Path(list(spec.submodule_search_locations)[0])
    return folders


def project_modules() -> dict[str, Path]:
    """Every module of the project (``__main__`` modules left out: importing one runs it) -> its file."""
    modules = {}
    for package, folder in package_folders().items():
        for path in sorted(folder.glob("*.py")):
            if path.stem == "__main__":
                continue
            modules[package if path.stem == "__init__" else f"{package}.{path.stem}"] = path
    return modules


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST):
    """Import nodes anywhere in ``tree`` except in the body of ``if TYPE_CHECKING:``."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def imported_modules(module: str, path: Path, known: set[str]) -> dict[str, int]:
    """The project modules ``module`` imports -> the line of the (first) import."""
    package = module if path.stem == "__init__" else module.rpartition(".")[0]
    found: dict[str, int] = {}

    def add(target: str, line: int) -> None:
        while target and target not in known:  # ``import dmpc.x.y.name``: the longest module prefix
            target = target.rpartition(".")[0]
        if target and target != module:
            found.setdefault(target, line)

    for node in _imports(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == PROJECT:
                    add(alias.name, node.lineno)
            continue
        if node.level:
            base = package.split(".")
            base = base[: len(base) - (node.level - 1)]
            source = ".".join(base + ([node.module] if node.module else []))
        else:
            source = node.module or ""
        if source.split(".")[0] != PROJECT:
            continue
        for alias in node.names:
            if f"{source}.{alias.name}" in known:  # ``from .records import check``: the submodule
                add(f"{source}.{alias.name}", node.lineno)
            else:
                add(source, node.lineno)
    return found


def import_graph() -> dict[str, dict[str, int]]:
    modules = project_modules()
    known = set(modules)
    return {module: imported_modules(module, path, known) for module, path in modules.items()}


def find_cycle(graph: dict[str, dict[str, int]]) -> list[str] | None:
    """One cycle of ``graph`` as [a, b, ..., a], or None."""
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for target in sorted(graph.get(node, {})):
            if state.get(target) == 1:
                return path[path.index(target) :] + [target]
            if target not in state and (cycle := visit(target)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def describe(cycle: list[str], graph: dict[str, dict[str, int]], modules: dict[str, Path]) -> str:
    return "\n".join(
        f"  {a} -> {b}  ({modules[a].relative_to(ROOT) if modules[a].is_relative_to(ROOT) else modules[a]}:{graph[a][b]})" for a, b in zip(cycle, cycle[1:])
    )


def test_the_graph_sees_the_project_modules():
    graph = import_graph()
    assert {
        "dmpc.cli",
        "dmpc.model.physics",
        "dmpc.agents.ocp",
        "dmpc.plant.process",
        "dmpc.coordinator.process",
        "dmpc.records.reconstruct",
        "dmpc.output.rundir",
        "dmpc.messages.keys",
    } <= set(graph)
    assert "dmpc.model.physics" in graph["dmpc.agents.ocp"] and "dmpc.model.physics" in graph["dmpc.plant.simulator"]
    assert "dmpc.coordinator.resume" in graph["dmpc.coordinator.process"], "function-level imports are edges too"


def test_find_cycle_reports_a_cycle():
    assert find_cycle({"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}, "d": {}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b": 1}, "b": {}, "c": {"b": 1}}) is None


def test_no_import_cycle():
    graph = import_graph()
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle (module-level and function-level imports):\n" + describe(cycle, graph, project_modules())


@pytest.mark.parametrize("order", ["alphabetical", "reversed", "shuffled"])
def test_every_module_imports_in_a_fresh_interpreter(order):
    modules = sorted(project_modules())
    if order == "reversed":
        modules.reverse()
    elif order == "shuffled":
        random.Random(10).shuffle(modules)
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}:\n"
        "    try:\n"
        "        importlib.import_module(name)\n"
        "    except Exception as error:\n"
        "        sys.exit(f'{name}: {type(error).__name__}: {error}')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT.parent)
    assert done.returncode == 0, done.stderr[-3000:] or done.stdout[-3000:]


def reachable(graph: dict[str, dict[str, int]], start: str) -> set[str]:
    """Every module ``start`` imports, directly or through others."""
    seen, stack = set(), [start]
    while stack:
        for target in graph.get(stack.pop(), {}):
            if target not in seen:
                seen.add(target)
                stack.append(target)
    return seen


def test_reachable_follows_imports_through_modules():
    assert reachable({"a": {"b": 1}, "b": {"c": 1}, "c": {}, "d": {"a": 1}}, "a") == {"b", "c"}


def test_the_records_read_forecasts_without_the_zone_process():
    graph = import_graph()
    for module in ("dmpc.records.resolve", "dmpc.records.reconstruct", "dmpc.records.check"):
        assert "dmpc.agents.process" not in reachable(graph, module), f"{module} imports the zone process (and so zenoh)"


def test_the_in_process_closed_loop_imports_no_zenoh():
    modules = ["dmpc.coordinator.closed_loop", "dmpc.coordinator.loop", "dmpc.agents.forecast", "dmpc.output.timeseries"]
    code = f"import importlib, sys\nfor name in {modules!r}:\n    importlib.import_module(name)\nprint('zenoh' in sys.modules)\n"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT.parent)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip() == "False", "the in-process run, the forecast window and the timeseries rows need no bus"
