"""The import graph of the packages keeps one direction (README, *Architecture*).

The graph is read with :mod:`ast` from the package files (nothing is imported): every
``import`` and ``from ... import`` of a first-party module, at module level and inside
functions alike. Importing ``a.b.c`` also runs ``a`` and ``a.b`` (their ``__init__``), so an
edge to a module is an edge to its packages too, except the importer's own packages (those
already run).

The layers, lowest first::

    dfsm_core                      numerics: no web, database or queue
    service.store                  persistence: models, sessions, repository, artifacts, settings
    service.orchestration          study and model work: claim, advance, persist, enqueue
    service (API, CLI) | workers   the HTTP API and CLI | the task adapters (Celery, in-process)

A layer imports only the layers below it. ``service`` and ``workers`` never import each
other, except in the composition roots (:data:`ROOTS`), which wire a dispatcher of
``workers`` into the API or the CLI.
"""
from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("dfsm_core", "service", "workers")

#: The only modules of ``service`` that may import ``workers``: they pick and build the
#: dispatcher (Celery or the in-process executor) and hand it to the layers below.
ROOTS = {"service.wiring", "service.app", "service.cli_admin"}

#: Function-local first-party imports are allowed only where they break no cycle (the test
#: below checks it). They exist to keep ``dfsm``'s numerical commands and ``--help`` quick:
#: the CLI imports a subcommand's numerics (NumPy, SciPy, Numba JIT) when that command runs.
#: Heavy optional third-party libraries (torch, matplotlib) are imported lazily too; those are
#: not first-party and not checked here.


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in (REPO / pkg).rglob("*.py"):
            out[_module_name(p)] = p
    return out


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES.get(name, Path()).name == "__init__.py"


def _targets(importer: str, node: ast.AST) -> list[str]:
    """First-party modules one import statement runs (the named module, or the submodule a
    ``from`` names), without the implied parent packages."""
    found = []
    if isinstance(node, ast.Import):
        for alias in node.names:
            if alias.name.split(".")[0] in PACKAGES:
                found.append(alias.name)
    elif isinstance(node, ast.ImportFrom):
        if node.level:
            base = importer.split(".")
            if not _is_package(importer):
                base = base[:-1]
            base = base[:len(base) - (node.level - 1)]
            mod = ".".join(base + ([node.module] if node.module else []))
        else:
            mod = node.module or ""
        if mod.split(".")[0] not in PACKAGES:
            return []
        found.append(mod)
        for alias in node.names:
            if f"{mod}.{alias.name}" in MODULES:
                found.append(f"{mod}.{alias.name}")
    return [t for t in found if t in MODULES]


def _with_parents(importer: str, target: str) -> list[str]:
    """``target`` and the packages above it that importing it runs (not the importer's own)."""
    own = set()
    parts = importer.split(".")
    for i in range(1, len(parts) + 1):
        own.add(".".join(parts[:i]))
    out = [target]
    tparts = target.split(".")
    for i in range(1, len(tparts)):
        parent = ".".join(tparts[:i])
        if parent not in own and parent in MODULES:
            out.append(parent)
    return [t for t in out if t != importer]


def _graph():
    """(module-level edges, function-level edges): ``{importer: {target: line}}``."""
    top: dict[str, dict[str, int]] = defaultdict(dict)
    local: dict[str, dict[str, int]] = defaultdict(dict)
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        in_function = set()
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                for sub in ast.walk(node):
                    if isinstance(sub, (ast.Import, ast.ImportFrom)):
                        in_function.add(id(sub))
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            edges = local if id(node) in in_function else top
            for target in _targets(name, node):
                for t in _with_parents(name, target):
                    edges[name].setdefault(t, node.lineno)
    return top, local


TOP, LOCAL = _graph()


def _all_edges() -> dict[str, set[str]]:
    out: dict[str, set[str]] = defaultdict(set)
    for edges in (TOP, LOCAL):
        for u, vs in edges.items():
            out[u].update(vs)
    return out


def _reaches(edges: dict[str, dict[str, int]] | dict[str, set[str]], start: str, goal: str) -> list[str] | None:
    """A path start -> ... -> goal in ``edges``, or None."""
    prev = {start: None}
    todo = [start]
    while todo:
        u = todo.pop()
        for v in edges.get(u, ()):
            if v in prev:
                continue
            prev[v] = u
            if v == goal:
                path = [v]
                while prev[path[-1]] is not None:
                    path.append(prev[path[-1]])
                return path[::-1]
            todo.append(v)
    return None


def _layer(mod: str) -> str:
    if mod == "service":  # the package itself: its version, nothing imported (test below)
        return "core"
    if mod.startswith("dfsm_core"):
        return "core"
    if mod == "service.store" or mod.startswith("service.store."):
        return "store"
    if mod == "service.orchestration" or mod.startswith("service.orchestration."):
        return "orchestration"
    if mod.startswith("workers"):
        return "workers"
    return "api"


#: What each layer may import (besides itself).
ALLOWED = {
    "core": {"core"},
    "store": {"core", "store"},
    "orchestration": {"core", "store", "orchestration"},
    "api": {"core", "store", "orchestration", "api"},
    "workers": {"core", "store", "orchestration", "workers"},
}


def test_the_graph_is_read():
    # the reader finds the edges it must (a broken reader would pass every rule below)
    assert "service.store.repository" in MODULES
    assert "service.store.models" in TOP["service.store.repository"] or any(
        t.startswith("service.store.") for t in TOP["service.store.repository"])
    assert "service.orchestration" in TOP["workers.tasks"] or any(
        t.startswith("service.orchestration") for t in TOP["workers.tasks"])
    assert any(t.startswith("dfsm_core") for t in LOCAL["service.cli"])


def test_layers_import_only_downwards():
    bad = []
    for edges, where in ((TOP, "module level"), (LOCAL, "in a function")):
        for u, vs in edges.items():
            lu = _layer(u)
            for v, line in vs.items():
                lv = _layer(v)
                if lv in ALLOWED[lu] or u in ROOTS and lv == "workers":
                    continue
                bad.append(f"{MODULES[u].relative_to(REPO)}:{line}: {u} ({lu}) imports {v} ({lv}) {where}")
    assert not bad, "imports against the layering:\n" + "\n".join(sorted(bad))


def test_no_service_workers_cycle():
    edges = _all_edges()
    bad = []
    for u, vs in edges.items():
        if not u.startswith("workers"):
            continue
        for v in vs:
            if v.startswith("service"):
                back = _reaches(edges, v, u)
                if back:
                    bad.append(f"{u} -> " + " -> ".join(back))
    assert not bad, "service <-> workers import cycles:\n" + "\n".join(sorted(bad))


def test_no_import_cycles_at_module_level():
    bad = []
    for u, vs in TOP.items():
        for v in vs:
            back = _reaches(TOP, v, u)
            if back:
                bad.append(f"{u} -> " + " -> ".join(back))
    assert not bad, "module-level import cycles:\n" + "\n".join(sorted(bad))


def test_no_function_local_import_dodges_a_cycle():
    """A function-local first-party import that would be a cycle were it (and every other
    import) at module level: the imported module, or a package above it, imports the importer
    back, directly or through others, at module level or in a function."""
    edges = _all_edges()
    bad = []
    for u, vs in LOCAL.items():
        for v, line in vs.items():
            back = _reaches(edges, v, u)
            if back:
                bad.append(f"{MODULES[u].relative_to(REPO)}:{line}: {u} imports {v} in a function; "
                           f"at module level it would close {' -> '.join([u] + back)}")
    assert not bad, "function-local imports that dodge a cycle:\n" + "\n".join(sorted(bad))


def test_the_service_package_itself_imports_nothing():
    # every layer runs service/__init__.py; it must not pull a layer in
    assert not TOP.get("service") and not LOCAL.get("service")


@pytest.mark.parametrize("mod", ["dfsm_core"])
def test_core_knows_nothing_of_the_service(mod):
    edges = _all_edges()
    bad = [f"{u} -> {v}" for u, vs in edges.items() if u.startswith(mod) for v in vs if not v.startswith(mod)]
    assert not bad, bad
