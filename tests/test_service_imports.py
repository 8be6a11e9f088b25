"""The import graph: no service imports another (what two services share lives in common/), the library imports
no service and no tool, and no module imports itself back through others."""

from __future__ import annotations

import ast
from pathlib import Path

from common.keys import Service
from tests.support import REPO

PACKAGES = ("common", "services", "tools")
# Services share code only through common/. The virtual pilot is a rig that plays the operator with the services'
# own models (the gesture shapes, the arbiter's mapping), so it may import them; the benches and the end-to-end
# rig that drive several services live in tools/, which may import anything.
CHECKED = frozenset(s.value for s in Service if s is not Service.PILOT)
KNOWN: set[tuple[str, str]] = set()  # (importer's service, imported service) still to move down into common/


def _module_of(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_of(p): p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py")}


def _imported(tree: ast.AST, modules: dict[str, Path]) -> set[str]:
    """The project's modules this module imports, at its top or inside a function alike."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            # `from pkg import mod` imports the module pkg.mod; `from mod import name` imports mod
            names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                     for a in node.names]
        else:
            continue
        out |= {n for n in names if n.split(".")[0] in PACKAGES and n in modules}
    return out


def import_graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imported(ast.parse(path.read_text()), modules) for name, path in modules.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (or a module importing itself), by Tarjan."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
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
            if len(component) > 1 or v in graph.get(v, ()):
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_service_imports_another():
    crossing = set()
    for importer, imported in import_graph().items():
        parts = importer.split(".")
        if parts[0] != "services" or len(parts) < 2 or parts[1] not in CHECKED:
            continue
        for name in imported:
            target = name.split(".")
            if target[0] == "services" and len(target) > 1 and target[1] != parts[1] \
                    and (parts[1], target[1]) not in KNOWN:
                crossing.add((importer, name))
    assert not crossing, f"services importing other services: {sorted(crossing)}"


def test_no_service_imports_a_tool():
    wrong = {(a, b) for a, imported in import_graph().items() if a.startswith("services.")
             for b in imported if b.split(".")[0] == "tools"}
    assert not wrong, f"services importing the command-line tools: {sorted(wrong)}"


def test_the_library_imports_no_service_and_no_tool():
    wrong = {(a, b) for a, imported in import_graph().items() if a.split(".")[0] == "common"
             for b in imported if b.split(".")[0] in ("services", "tools")}
    assert not wrong, f"common/ importing services or tools: {sorted(wrong)}"


def test_no_import_cycles():
    cycles = _cycles(import_graph())
    assert not cycles, f"modules that import each other: {cycles}"


def test_the_graph_sees_the_imports_it_checks():
    # the checks above pass on an empty graph too: make sure it holds the edges they look for
    graph = import_graph()
    assert "common.bus" in graph["services.arbiter.main"]
    assert "tools.status" in graph["tools.bench.flightlink"]
    assert {"services.capture.core"} <= graph["tools.bench.handpose"]
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]
