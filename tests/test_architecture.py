"""The layering of docs/architecture.md: no import circles, navsim_adapter a leaf, logs below world.

The import graph is read from the source (``ast``), module-level imports only (the ones that run
when a module is imported; ``if TYPE_CHECKING:`` blocks never run and are left out).
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("bevad", "navsim_adapter", "recipes", "tensordict_specs")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imported_names(module: str, path: Path, body: list[ast.stmt], deep: bool):
    """Absolute names imported by ``body`` (top-level statements, or every statement if deep).

    ``from pkg import name`` gives ``pkg.name`` (a submodule, or resolved back to ``pkg``). The
    parent packages a submodule import loads are not counted as edges.
    """
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    nodes = [n for stmt in body for n in ast.walk(stmt)] if deep else list(body)
    for node in nodes:
        if not deep and isinstance(node, ast.If):
            if not _is_type_checking(node):
                yield from _imported_names(module, path, node.body + node.orelse, deep)
        elif not deep and isinstance(node, ast.Try):
            handlers = [s for h in node.handlers for s in h.body]
            yield from _imported_names(module, path, node.body + handlers + node.orelse, deep)
        elif isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[: len(parts) - node.level + 1]
                base = ".".join([*parts, *([node.module] if node.module else [])])
            yield from (f"{base}.{alias.name}" for alias in node.names)


def import_graph(deep: bool = False) -> dict[str, set[str]]:
    """Module -> the project modules it imports (module level, or anywhere if ``deep``)."""
    modules = _modules()
    graph = {}
    for module, path in modules.items():
        tree = ast.parse(path.read_text(), str(path))
        deps = set()
        for name in _imported_names(module, path, tree.body, deep):
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name and name != module:
                deps.add(name)
        graph[module] = deps
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        top = stack.pop()
                        on_stack.discard(top)
                        comp.append(top)
                        if top == node:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
            elif child not in index:
                index[child] = low[child] = len(index)
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(graph[child]))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])
    return out


def test_the_module_level_import_graph_has_no_cycle():
    assert _cycles(import_graph()) == []


def test_imports_inside_functions_close_no_cycle_either():
    assert _cycles(import_graph(deep=True)) == []


def test_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def _edges(graph, source: str, target: str) -> list[str]:
    def inside(module, prefix):
        return module == prefix or module.startswith(prefix + ".")

    return sorted(
        f"{m} -> {d}"
        for m, deps in graph.items()
        if inside(m, source)
        for d in deps
        if inside(d, target)
    )


def test_layers_point_one_way():
    # Every import counts here, those inside functions too: a lazy import is still a dependency.
    graph = import_graph(deep=True)
    # The logs own their record types and know nothing of the world.
    assert _edges(graph, "bevad.logs", "bevad.world") == []
    # The world uses only the logs' record types; collection (collect, testing) uses the logs.
    collection = ("bevad.world.collect", "bevad.world.testing")
    world_to_logs = [
        e
        for e in _edges(graph, "bevad.world", "bevad.logs")
        if not e.startswith(collection) and not e.endswith("-> bevad.logs.records")
    ]
    assert world_to_logs == []
    for higher in ("bevad.modules", "bevad.data", "bevad.policy", "bevad.train", "recipes"):
        assert _edges(graph, "bevad.world", higher) == []
        assert _edges(graph, "bevad.logs", higher) == []
    # navsim_adapter is a leaf: of bevad it uses only the frame maths and the Ray connection.
    allowed = {"bevad", "bevad.geometry", "bevad.ray_cluster"}
    reached = {e.split(" -> ")[1] for e in _edges(graph, "navsim_adapter", "bevad")}
    assert reached <= allowed, sorted(reached - allowed)
    assert _edges(graph, "navsim_adapter", "recipes") == []
    assert _edges(graph, "tensordict_specs", "recipes") == []


_FORBIDDEN = ("bevad.world", "bevad.modules", "bevad.logs", "bevad.suites", "recipes")

_LEAF_SCRIPT = """
import importlib, json, pkgutil, sys
import navsim_adapter
loaded = {}
def forbidden():
    return sorted(m for m in sys.modules if m.split(".")[0] == "recipes" or any(
        m == p or m.startswith(p + ".") for p in %r))
loaded["navsim_adapter"] = forbidden()
for info in pkgutil.walk_packages(navsim_adapter.__path__, "navsim_adapter."):
    importlib.import_module(info.name)
    loaded[info.name] = forbidden()
print(json.dumps(loaded))
"""


def test_navsim_adapter_imports_without_the_world_the_model_or_recipes():
    script = _LEAF_SCRIPT % (_FORBIDDEN,)
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300, check=True
    )
    loaded = json.loads(done.stdout.strip().splitlines()[-1])
    assert len(loaded) > 20  # every module was imported
    assert {module: mods for module, mods in loaded.items() if mods} == {}


def test_world_logs_reach_navsim_adapter_through_entry_points():
    from bevad.navsim_scenes import scenes_from_log
    from bevad.suites.worldtest import resolve_split
    from navsim_adapter.plugins import SCENE_READERS, SCENE_SPLITS, load_entry_points
    from navsim_adapter.scene_io import scene_reader

    assert load_entry_points(SCENE_READERS)["mcap"] is scenes_from_log
    assert load_entry_points(SCENE_SPLITS)["worldtest"] is resolve_split
    assert scene_reader(".mcap") is scenes_from_log
    from bevad.two_stage_scenes import groups_from_log
    from navsim_adapter.plugins import TWO_STAGE_READERS

    assert load_entry_points(TWO_STAGE_READERS)["mcap"] is groups_from_log
