"""The house's import rules, read from the source (every import, at module level or inside a function): no package
imports upward (pipeline -> storage -> model -> flows -> actloc, docs/architecture.md), no two modules import each other
round a circle, and no module imports another one's private name."""

from __future__ import annotations

import ast
from pathlib import Path

from .conftest import ROOT

LAYERS = ("pipeline", "storage", "model", "flows", "actloc")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in LAYERS:
        for f in (ROOT / pkg).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> list[tuple[str, str | None]]:
    """(module imported, name taken from it or None) for every import in the file, resolved to our modules."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(a.name, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
                base = ".".join(pkg[: len(pkg) - node.level + 1] + ([base] if base else []))
            found += [(f"{base}.{a.name}", None) if f"{base}.{a.name}" in modules else (base, a.name) for a in node.names]
    resolved = []
    for mod, what in found:
        while mod and mod not in modules:
            mod = mod.rpartition(".")[0]
        if mod and mod != name:
            resolved.append((mod, what))
    return resolved


def _graph() -> tuple[dict[str, set[str]], list[str]]:
    modules = _modules()
    graph, private = {m: set() for m in modules}, []
    for m, f in modules.items():
        for mod, what in _imports(m, f, modules):
            graph[m].add(mod)
            if what and what.startswith("_") and not what.startswith("__"):
                private.append(f"{m} imports {mod}.{what}")
    return graph, private


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_no_module_imports_round_a_circle_or_another_ones_private_name():
    graph, private = _graph()
    assert len(graph) > 80 and graph["model.evaluate"] >= {"model.methods", "model.fitted"}  # it reads the real tree
    assert _circles(graph) == [] and private == []


def test_the_circle_finder_finds_a_circle_and_no_other():
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _circles({"a": {"b"}, "b": set()}) == []


def test_no_package_imports_a_package_above_it():
    graph, _ = _graph()
    rank = {p: k for k, p in enumerate(LAYERS)}
    upward = [f"{m} -> {t}" for m, ts in graph.items() for t in ts if rank[t.split(".")[0]] > rank[m.split(".")[0]]]
    assert upward == []
