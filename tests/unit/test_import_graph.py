"""The layering rules, checked on the source: the module import graph (imports inside
functions and under ``TYPE_CHECKING`` included) has no circle, ``app/`` never imports
``worker/``, ``models/`` imports nothing above it, and routes never import each other."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("app", "worker", "models", "bench")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {
        _module_name(p): p
        for pkg in PACKAGES
        for p in (ROOT / pkg).rglob("*.py")
        if "migrations" not in p.parts
    }


def _resolve(name: str, known: dict[str, Path]) -> str | None:
    """The most specific project module ``name`` refers to (``None``: not ours)."""
    while name:
        if name in known:
            return name
        name = name.rpartition(".")[0]
    return None


def import_graph() -> dict[str, set[str]]:
    """Module -> project modules it imports anywhere in its body."""
    known = _modules()
    graph: dict[str, set[str]] = {}
    for mod, path in known.items():
        edges: set[str] = set()
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text("utf-8"))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*up, base] if base else up)
                # ``from pkg import sub`` imports the submodule; ``from mod import name`` mod
                targets = [
                    f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names
                ]
            for t in targets:
                hit = _resolve(t, known)
                if hit is not None and hit != mod:
                    edges.add(hit)
        graph[mod] = edges
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, it = work[-1]
            nxt = next(it, None)
            if nxt is not None:
                if nxt not in index:
                    index[nxt] = low[nxt] = counter
                    counter += 1
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(graph.get(nxt, ())))))
                elif nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == node:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def _edges(graph: dict[str, set[str]], src: str, dst: str) -> list[str]:
    return sorted(
        f"{a} -> {b}"
        for a, bs in graph.items()
        for b in bs
        if (a == src or a.startswith(src + ".")) and (b == dst or b.startswith(dst + "."))
    )


def test_the_finder_sees_function_level_imports() -> None:
    """The checker itself: a circle hidden inside functions is a circle."""
    graph = {"a": {"b"}, "b": {"a"}, "c": {"a"}}
    assert cycles(graph) == [["a", "b"]]
    assert "app.loop.retrain" in import_graph()["app.routes.review"]  # an import in a body


def test_no_import_circle() -> None:
    assert cycles(import_graph()) == []


def test_app_never_imports_worker() -> None:
    assert _edges(import_graph(), "app", "worker") == []


def test_models_imports_nothing_above_it() -> None:
    graph = import_graph()
    assert [*_edges(graph, "models", "app"), *_edges(graph, "models", "worker")] == []
    assert _edges(graph, "models", "bench") == []


def test_routes_do_not_import_routes() -> None:
    graph = import_graph()
    bad = [e for e in _edges(graph, "app.routes", "app.routes") if not e.endswith("app.routes")]
    assert bad == []


def test_worker_is_thin() -> None:
    """worker/ holds the Celery app, task registrations, beat's ticks, the reconciler and
    the clean-up of killed workers' temp folders."""
    mods = {m for m in import_graph() if m.startswith("worker.")}
    assert mods == {
        "worker.base",
        "worker.celery_app",
        "worker.control_app",
        "worker.reconciler",
        "worker.schedule",
        "worker.tasks",
        "worker.tempdirs",
    }
