"""The layout the README promises, checked on the source: imports run one way
(``omniunet_bench`` -> ``omniunet_export`` -> ``omniunet_edge``), no module imports itself
back through any chain, and no module is long without saying why.

The imports are read from the syntax trees of every ``.py`` file of the three packages,
imports inside functions included (the lazy ones a process only runs on one path), so a
lazy import cannot slip past. ``from pkg import name`` counts as an import of ``pkg.name``
where that is a module, else of ``pkg``; the implicit import of a parent package's
``__init__`` is not counted (every submodule has it).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: Package -> its source folder, from the top layer down: a package may import only the
#: ones after it.
LAYERS = {
    "omniunet_bench": ROOT / "benchmarks" / "omniunet_bench",
    "omniunet_export": ROOT / "export" / "omniunet_export",
    "omniunet_edge": ROOT / "omniunet_edge",
}

#: Third-party packages the runtime never imports (it runs on the rover: numpy, OpenCV,
#: ONNX Runtime; the ONNX metadata is read without onnx).
RUNTIME_NEVER = ("torch", "onnx", "onnxscript", "matplotlib")

#: A module over this many lines needs a line of its docstring starting with
#: :data:`LONG_MARKER` that says why it reads best whole.
LONG_LINES = 400
LONG_MARKER = "Long because"

#: Long modules whose split is another issue's work: (path from the root, owner issue).
#: Emptied as those land.
LONG_PENDING = {
}


def modules(layers: dict[str, Path] = LAYERS) -> dict[str, tuple[Path, bool]]:
    """Dotted module name -> (file, whether it is a package's ``__init__``)."""
    found = {}
    for package, folder in layers.items():
        for path in sorted(folder.rglob("*.py")):
            parts = [package, *path.relative_to(folder).with_suffix("").parts]
            init = parts[-1] == "__init__"
            found[".".join(parts[:-1] if init else parts)] = (path, init)
    return found


def imports(layers: dict[str, Path] = LAYERS) -> dict[str, dict[str, set[str]]]:
    """Module -> {"internal": modules of the packages it imports, "external": top-level
    names of the other packages it imports}; every import statement, at any depth."""
    known = modules(layers)

    def owner(name: str) -> str | None:
        while name and name not in known:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for name, (path, init) in known.items():
        here = name.split(".") if init else name.split(".")[:-1]
        internal, external = set(), set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = ".".join(here[: len(here) - node.level + 1] + [node.module or ""]).strip(".") if node.level \
                    else node.module
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
            else:
                continue
            for target in targets:
                hit = owner(target)
                if hit is None:
                    external.add(target.split(".")[0])
                elif hit != name:
                    internal.add(hit)
        graph[name] = {"internal": internal, "external": external}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (as a path a -> ... -> a) per strongly connected group of ``graph``."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[set[str]] = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, edges = work[-1]
            step = next(edges, None)
            if step is not None:
                if step not in index:
                    index[step] = low[step] = len(index)
                    stack.append(step)
                    on_stack.add(step)
                    work.append((step, iter(sorted(graph.get(step, ())))))
                elif step in on_stack:
                    low[node] = min(low[node], index[step])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                group = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    group.add(member)
                    if member == node:
                        break
                if len(group) > 1:
                    groups.append(group)
    return [_path_through(group, graph) for group in groups]


def _path_through(group: set[str], graph: dict[str, set[str]]) -> list[str]:
    """A shortest cycle inside ``group`` from its first member (breadth first)."""
    start = min(group)
    parent: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for node in frontier:
            for step in sorted(graph[node] & group):
                if step == start:
                    path = [node]
                    while path[-1] != start:
                        path.append(parent[path[-1]])
                    return [start, *reversed(path[:-1]), start] if node != start else [start, start]
                if step not in parent:
                    parent[step] = node
                    nxt.append(step)
        frontier = nxt
    raise AssertionError(f"no cycle through {sorted(group)}")  # a strongly connected group has one


def layer_breaches(graph: dict[str, dict[str, set[str]]], order: tuple[str, ...]) -> list[str]:
    """``a -> b`` for every import of a package above ``a``'s own in ``order``."""
    rank = {p: k for k, p in enumerate(order)}
    return sorted(f"{a} -> {b}" for a, deps in graph.items() for b in deps["internal"]
                  if rank[b.split(".")[0]] < rank[a.split(".")[0]])


@pytest.fixture(scope="module")
def graph():
    return imports()


def test_the_walk_sees_every_module_and_lazy_imports(graph):
    """The graph holds all three packages, and an import inside a function counts."""
    assert {m.split(".")[0] for m in graph} == set(LAYERS)
    assert len(graph) == sum(1 for folder in LAYERS.values() for _ in folder.rglob("*.py"))
    # omniunet_bench.workers imports the exporter only inside its torch worker.
    assert "omniunet_export.exporter" in graph["omniunet_bench.workers"]["internal"]


def test_no_import_cycle(graph):
    found = cycles({m: deps["internal"] for m, deps in graph.items()})
    assert not found, "import cycles: " + "; ".join(" -> ".join(c) for c in found)


def test_imports_run_one_way(graph):
    """omniunet_bench -> omniunet_export -> omniunet_edge, never back."""
    breaches = layer_breaches(graph, tuple(LAYERS))
    assert not breaches, "imports against the layers: " + ", ".join(breaches)


def test_the_runtime_imports_no_torch_onnx_or_plotting(graph):
    bad = sorted(f"{m} -> {e}" for m, deps in graph.items() if m.startswith("omniunet_edge")
                 for e in deps["external"] & set(RUNTIME_NEVER))
    assert not bad, ", ".join(bad)


def test_the_checker_fails_on_a_lazy_cycle_and_an_upward_import(tmp_path):
    """A cycle closed only by an import inside a function, and a low layer importing a high
    one lazily, are both caught."""
    low, high = tmp_path / "low", tmp_path / "high"
    for folder in (low, high):
        folder.mkdir()
        (folder / "__init__.py").write_text("")
    (low / "a.py").write_text("from . import b\n")
    (low / "b.py").write_text("def f():\n    from .a import g\n    import high.c\n")
    (high / "c.py").write_text("from low.a import x\n")
    fake = imports({"high": high, "low": low})
    assert fake["low.b"]["internal"] == {"low.a", "high.c"}
    assert cycles({m: d["internal"] for m, d in fake.items()}) == [["high.c", "low.a", "low.b", "high.c"]]
    assert layer_breaches(fake, ("high", "low")) == ["low.b -> high.c"]


def test_no_long_module_without_its_reason():
    """A module over LONG_LINES lines says in its docstring why it reads best whole."""
    unexplained = []
    for package, folder in LAYERS.items():
        for path in sorted(folder.rglob("*.py")):
            text = path.read_text()
            rel = path.relative_to(ROOT).as_posix()
            if len(text.splitlines()) <= LONG_LINES or rel in LONG_PENDING:
                continue
            doc = ast.get_docstring(ast.parse(text)) or ""
            if not any(line.strip().startswith(LONG_MARKER) for line in doc.splitlines()):
                unexplained.append(f"{rel} ({len(text.splitlines())} lines)")
    assert not unexplained, f"over {LONG_LINES} lines without a '{LONG_MARKER}' docstring line: " + ", ".join(unexplained)


def test_the_pending_long_modules_are_still_long():
    """An entry of LONG_PENDING goes once its module is short (or says why it is long)."""
    done = []
    for rel, issue in LONG_PENDING.items():
        text = (ROOT / rel).read_text()
        doc = ast.get_docstring(ast.parse(text)) or ""
        if len(text.splitlines()) <= LONG_LINES or any(line.strip().startswith(LONG_MARKER) for line in doc.splitlines()):
            done.append(f"{rel} ({issue})")
    assert not done, "take these out of LONG_PENDING: " + ", ".join(done)


#: The optional fleet wing (Ray): only these import Ray, or the wing.
FLEET_WING = ("omniunet_edge.fleet", "omniunet_edge.cli.fleet")


def _in_fleet_wing(module: str) -> bool:
    return any(module == m or module.startswith(m + ".") for m in FLEET_WING)


def test_only_the_fleet_wing_imports_ray_or_the_wing(graph):
    """The runtime core never imports Ray or omniunet_edge.fleet: only the wing and its CLI do."""
    bad = sorted(f"{m} -> {d}" for m, deps in graph.items() if not _in_fleet_wing(m)
                 for d in ({"ray"} & deps["external"]) | {d for d in deps["internal"] if _in_fleet_wing(d)})
    assert not bad, ", ".join(bad)


def _import_time_imports(tree: ast.AST) -> set[str]:
    """Top-level names imported when a module is imported: every import outside a function."""
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                continue
            if isinstance(child, ast.Import):
                found.update(a.name.split(".")[0] for a in child.names)
            elif isinstance(child, ast.ImportFrom) and not child.level and child.module:
                found.add(child.module.split(".")[0])
            visit(child)

    visit(tree)
    return found


def test_the_fleet_wing_imports_ray_only_inside_functions():
    """Importing the wing starts nothing and, without Ray, fails in one line (its __init__)."""
    paths = sorted((ROOT / "omniunet_edge" / "fleet").rglob("*.py")) + [ROOT / "omniunet_edge" / "cli" / "fleet.py"]
    bad = [p.relative_to(ROOT).as_posix() for p in paths if "ray" in _import_time_imports(ast.parse(p.read_text()))]
    assert len(paths) > 2 and not bad, "imports ray at import time: " + ", ".join(bad)
