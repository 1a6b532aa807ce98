"""The code's layout, read from its source (the AST): the packages follow the data flow.

- No import cycle between modules, nor between the engine's packages (``case`` → ``robot``
  → ``sim`` / ``clearance`` → ``search`` → ``outputs``; ``imaging`` reads into ``case``).
- The engine (``portopt_core``) never imports the app (``portopt_app``): ``portopt serve``
  finds the app through its entry point.
- No underscore name crosses a package: a name that starts with ``_`` is private to its
  package.

Imports inside ``if TYPE_CHECKING:`` are for the type checker only and are not counted.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
#: Source folder → the import name it installs as (pyproject.toml's package-dir).
PACKAGES = {"portopt_core": "portopt_core", "app": "portopt_app"}


def _modules() -> dict[str, tuple[Path, bool]]:
    """Every module of the two packages: import name → (file, is a package's __init__)."""
    out: dict[str, tuple[Path, bool]] = {}
    for folder, name in PACKAGES.items():
        for path in (ROOT / folder).rglob("*.py"):
            parts = [name, *path.relative_to(ROOT / folder).with_suffix("").parts]
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            out[".".join(parts)] = (path, is_pkg)
    return out


MODULES = _modules()


def _runtime_imports(tree: ast.AST):
    """The import nodes of a module, those under ``if TYPE_CHECKING:`` left out."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def _absolute(module: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".")
    if not is_pkg:
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _known(name: str) -> str | None:
    """The innermost module of ours that ``name`` is or lies in (None: not ours)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports() -> dict[str, set[tuple[str, str | None]]]:
    """module → {(imported module, imported name or None)}."""
    edges: dict[str, set[tuple[str, str | None]]] = defaultdict(set)
    for module, (path, is_pkg) in MODULES.items():
        for node in _runtime_imports(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    target = _known(alias.name)
                    if target:
                        edges[module].add((target, None))
                continue
            base = _absolute(module, is_pkg, node)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                if sub in MODULES:
                    edges[module].add((sub, None))
                elif (target := _known(base)) is not None:
                    edges[module].add((target, alias.name))
    return edges


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on: set[str] = set()
    stack: list[str] = []
    found: list[list[str]] = []
    counter = 0
    nodes = set(graph) | {w for ws in graph.values() for w in ws}
    for root in sorted(nodes):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.get(root, ()))))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    component = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        component.append(w)
                        if w == v:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
    return found


def _package(module: str) -> str:
    """The package a module belongs to: ``portopt_core.<first part>`` (a top-level module
    of the engine is its own), or ``portopt_app``."""
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "portopt_core" else parts[0]


EDGES = _imports()


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_module_imports_itself_back():
    graph = {m: {t for t, _ in ts if t != m} for m, ts in EDGES.items()}
    assert _cycles(graph) == []


def test_the_engines_packages_follow_the_data_flow():
    graph: dict[str, set[str]] = defaultdict(set)
    for m, ts in EDGES.items():
        for t, _ in ts:
            if _package(m) != _package(t):
                graph[_package(m)].add(_package(t))
    assert _cycles(graph) == []
    # The direction of the flow, spelled out.
    flow = ["case", "robot", "clearance", "sim", "search", "outputs"]
    for i, lower in enumerate(flow):
        for upper in flow[i + 1 :]:
            assert f"portopt_core.{upper}" not in graph[f"portopt_core.{lower}"], (lower, upper)


def test_the_engine_never_imports_the_app():
    offenders = sorted(
        (m, t)
        for m, ts in EDGES.items()
        if m.startswith("portopt_core")
        for t, _ in ts
        if t.startswith("portopt_app")
    )
    assert offenders == []
    # Nor by the repository folder's name.
    for module, (path, _) in MODULES.items():
        if module.startswith("portopt_core"):
            for node in _runtime_imports(ast.parse(path.read_text())):
                names = (
                    [a.name for a in node.names]
                    if isinstance(node, ast.Import)
                    else [node.module or ""]
                )
                assert not any(n == "app" or n.startswith("app.") for n in names), module


def test_no_underscore_name_crosses_a_package():
    crossing = sorted(
        f"{m} imports {t}.{name}"
        for m, ts in EDGES.items()
        for t, name in ts
        if name is not None
        and name.startswith("_")
        and not name.startswith("__")
        and _package(m) != _package(t)
    )
    assert crossing == []
