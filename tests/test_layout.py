"""Imports run one way: ``nativemem_rl`` -> ``nativemem_rl.collectors`` -> ``nativemem_rl.envs``, with no cycle.

Every import of every module under ``nativemem_rl/``, ``collectors/`` and ``envs/`` is read with ``ast``
(function-level ones too, since they run as well, only later) and mapped to the project module it names.
A back edge (``collectors`` or ``envs`` importing ``nativemem_rl`` proper, ``envs`` importing
``collectors``) or a cycle between modules fails, naming the edge and the file and line it comes from.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# folder -> the package it is installed as (pyproject's package-dir)
PACKAGES = {"nativemem_rl": "nativemem_rl", "collectors": "nativemem_rl.collectors", "envs": "nativemem_rl.envs"}
LAYERS = {"nativemem_rl.envs": 0, "nativemem_rl.collectors": 1, "nativemem_rl": 2}  # may import lower only


def project_modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the three folders."""
    modules = {}
    for folder, package in PACKAGES.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join([package, *parts])] = path
    return modules


def layer(module: str) -> int:
    """The rank of the most specific package holding ``module``."""
    prefix = max((p for p in LAYERS if module == p or module.startswith(p + ".")), key=len)
    return LAYERS[prefix]


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> list[tuple[str, int]]:
    """(imported project module, line) of every import statement in ``path``, at any depth."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            # ``from pkg import sub`` imports the submodule pkg.sub; ``from mod import name`` the module
            names = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in modules:  # a name inside a module -> that module
                name = name.rpartition(".")[0]
            if name and name != module:
                found.append((name, node.lineno))
    return found


def import_graph() -> tuple[dict[str, set[str]], dict[tuple[str, str], str]]:
    """module -> the project modules it imports; (importer, imported) -> 'file:line' of the first import."""
    modules = project_modules()
    graph, where = {m: set() for m in modules}, {}
    for module, path in modules.items():
        for target, line in imports_of(module, path, modules):
            graph[module].add(target)
            where.setdefault((module, target), f"{path.relative_to(ROOT)}:{line}")
    return graph, where


def back_edges(graph, where) -> list[str]:
    return [f"{a} -> {b} ({where[a, b]})" for a in sorted(graph) for b in sorted(graph[a]) if layer(b) > layer(a)]


def cycles(graph) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, found, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def describe(component, graph, where) -> str:
    edges = [f"{a} -> {b} ({where[a, b]})" for a in component for b in sorted(graph[a]) if b in component]
    return "cycle between " + ", ".join(component) + ": " + "; ".join(edges)


def test_the_graph_sees_the_known_edges():
    """The walk finds imports at every depth and through relative and package-dir names."""
    graph, _ = import_graph()
    assert "nativemem_rl.collectors.dataset" in graph["nativemem_rl.train.token_cache"]  # function-level, relative
    assert "nativemem_rl.envs.factory" in graph["nativemem_rl.collectors.collect"]  # absolute, package-dir name
    assert "nativemem_rl.envs.tasks.common" in graph["nativemem_rl.envs.experts.base"]  # two levels up


def test_imports_run_one_way():
    graph, where = import_graph()
    assert not back_edges(graph, where), "imports against nativemem_rl -> collectors -> envs:\n" + "\n".join(
        back_edges(graph, where))


def test_no_import_cycles():
    graph, where = import_graph()
    found = cycles(graph)
    assert not found, "\n".join(describe(c, graph, where) for c in found)


def test_a_back_edge_or_a_cycle_is_caught():
    """The checks themselves: an envs module importing a collector, and two modules importing each other."""
    graph, where = import_graph()
    graph["nativemem_rl.envs.rendering"].add("nativemem_rl.collectors.collect")
    where["nativemem_rl.envs.rendering", "nativemem_rl.collectors.collect"] = "envs/rendering.py:1"
    assert back_edges(graph, where) == ["nativemem_rl.envs.rendering -> nativemem_rl.collectors.collect "
                                        "(envs/rendering.py:1)"]
    graph, where = import_graph()
    graph["nativemem_rl.envs.rendering"].add("nativemem_rl.envs.lite_meshes")  # the cycle that was there
    where["nativemem_rl.envs.rendering", "nativemem_rl.envs.lite_meshes"] = "envs/rendering.py:9"
    assert cycles(graph) == [["nativemem_rl.envs.lite_meshes", "nativemem_rl.envs.rendering"]]
    assert "nativemem_rl.envs.rendering -> nativemem_rl.envs.lite_meshes (envs/rendering.py:9)" in describe(
        cycles(graph)[0], graph, where)
