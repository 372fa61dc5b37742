"""Layering: no import cycle between the project's own modules (firmware_py, hal, sim_bus, tools).

The graph is read from the source with ``ast``, not from ``sys.modules``: every ``import x.y`` and
``from .z import w`` at any nesting level counts, inside functions and ``if`` blocks too (a
function-local import hides a cycle from the interpreter, not from the layering). Relative imports
are resolved against the importing module's package; ``from pkg import name`` is an edge to
``pkg.name`` when that is a module, else to ``pkg``. A package's ``__init__`` is a module of its
own: importing ``pkg.sub`` is an edge to ``pkg.sub`` only, so an ``__init__`` that re-exports its
submodules is fine as long as none of them imports the package back.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("firmware_py", "hal", "sim_bus", "tools")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    """module name -> file, for every .py file of the project's packages."""
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            out[module_name(f)] = f
    return out


def _known(name: str, modules) -> str | None:
    """``name`` if it is a project module, else its longest prefix that is one (None: not ours)."""
    parts = name.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in modules:
            return cand
        parts.pop()
    return None


def imports_in(source: str, module: str, is_package: bool, modules) -> list[tuple[str, int]]:
    """(imported project module, line) for every import statement of ``source``, at any depth."""
    package = module if is_package else module.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for a in node.names:
                target = _known(a.name, modules)
                if target:
                    out.append((target, node.lineno))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".") if package else []
                up = node.level - 1
                if up > len(base):
                    continue  # beyond the top-level package: not a project module
                base = base[: len(base) - up]
                base_name = ".".join(base + ([node.module] if node.module else []))
            else:
                base_name = node.module or ""
            for a in node.names:
                sub = f"{base_name}.{a.name}" if base_name else a.name
                target = sub if sub in modules else _known(base_name, modules)
                if target:
                    out.append((target, node.lineno))
    return out


def import_graph() -> tuple[dict[str, set], dict[tuple[str, str], str]]:
    """(module -> the project modules it imports, (a, b) -> "file:line" of the first such import)."""
    modules = project_modules()
    graph: dict[str, set] = {m: set() for m in modules}
    where: dict[tuple[str, str], str] = {}
    for m, f in modules.items():
        for target, line in imports_in(f.read_text(), m, f.name == "__init__.py", modules):
            graph[m].add(target)
            where.setdefault((m, target), f"{f.relative_to(ROOT)}:{line}")
    return graph, where


def strongly_connected(graph: dict[str, set]) -> list[list[str]]:
    """Tarjan's strongly connected components (iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set = set()
    stack: list = []
    comps = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    comps.append(sorted(comp))
    return comps


def a_cycle(graph: dict[str, set], comp: list[str]) -> list[str]:
    """One cycle through the component's first module: [m, ..., m] (shortest, by BFS)."""
    start = comp[0]
    inside = set(comp)
    prev: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & inside):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(prev[path[-1]])
                    return [start, *reversed(path[:-1]), start] if v != start else [start, start]
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    return comp


def test_the_parser_sees_function_local_and_relative_imports():
    modules = {"pkg", "pkg.a", "pkg.b", "pkg.sub", "pkg.sub.b", "pkg.sub.c"}
    src = (
        "import pkg.a\n"
        "from . import b\n"
        "def f():\n"
        "    from .b import name\n"
        "    if True:\n"
        "        from ..a import other\n"
        "from pkg.sub import c, not_a_module\n"
        "import os\n"
    )
    got = sorted(imports_in(src, "pkg.sub.c", False, modules), key=lambda e: (e[1], e[0]))
    assert got == [("pkg.a", 1), ("pkg.sub.b", 2), ("pkg.sub.b", 4), ("pkg.a", 6), ("pkg.sub", 7), ("pkg.sub.c", 7)]
    assert sorted(imports_in("from . import b\nfrom .sub import c\n", "pkg", True, modules)) == [
        ("pkg.b", 1),
        ("pkg.sub.c", 2),
    ]


def test_the_graph_covers_the_project():
    graph, _ = import_graph()
    assert {"tools.cli", "sim_bus.plant", "firmware_py.loop", "hal.bus"} <= set(graph)
    assert "sim_bus.kernel" in graph["sim_bus.plant"]  # `from . import kernel`


def test_no_import_cycles():
    graph, where = import_graph()
    problems = []
    for comp in strongly_connected(graph):
        if len(comp) > 1 or comp[0] in graph[comp[0]]:
            cyc = a_cycle(graph, comp)
            edges = ", ".join(f"{a} -> {b} ({where[(a, b)]})" for a, b in zip(cyc, cyc[1:]))
            problems.append(f"import cycle {' -> '.join(cyc)} (component: {', '.join(comp)}): {edges}")
    assert not problems, "\n".join(problems)
