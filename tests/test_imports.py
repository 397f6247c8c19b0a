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
    assert len(graph) > 80 and graph["model.evaluation.evaluate"] >= {"model.methods.methods", "model.methods.fitted"}  # it reads the real tree
    assert _circles(graph) == [] and private == []


def test_the_circle_finder_finds_a_circle_and_no_other():
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _circles({"a": {"b"}, "b": set()}) == []


def test_no_package_imports_a_package_above_it():
    graph, _ = _graph()
    rank = {p: k for k, p in enumerate(LAYERS)}
    upward = [f"{m} -> {t}" for m, ts in graph.items() for t in ts if rank[t.split(".")[0]] > rank[m.split(".")[0]]]
    assert upward == []


# Each package's rooms in the order they may import one another: a room imports its package's core (the modules at
# its top) and the rooms before it, never one after it (docs/architecture.md)
ROOMS = {
    "pipeline": ("", "scenes", "rendering", "maps", "labelling"),
    "model": ("", "methods", "planning", "evaluation", "reports", "protocol"),
}
# What storage may read of the pipeline beyond its core: the map and label folders the shard writer packs, and the tracks
STORAGE_READS = {"pipeline.maps.capture", "pipeline.maps.map_files", "pipeline.maps.observations"}


def _room(module: str) -> tuple[str, int] | None:
    pkg, _, rest = module.partition(".")
    if pkg not in ROOMS:
        return None
    head = rest.split(".")[0] if "." in rest else ""
    return pkg, ROOMS[pkg].index(head) if head in ROOMS[pkg] else 0


def test_each_room_imports_only_its_packages_core_and_the_rooms_before_it():
    graph, _ = _graph()
    rooms = {m for m in graph if m.count(".") == 1 and m.split(".")[1] in ROOMS.get(m.split(".")[0], ())}
    assert rooms == {f"{p}.{r}" for p, rs in ROOMS.items() for r in rs if r}  # every room exists as a package
    later = []
    for m, ts in graph.items():
        if (here := _room(m)) is None:
            continue
        later += [f"{m} -> {t}" for t in ts if (there := _room(t)) and there[0] == here[0] and there[1] > here[1]]
    assert later == []


def test_storage_reads_the_pipeline_core_and_the_map_and_label_files_only():
    graph, _ = _graph()
    rooms = {t for ts in graph.values() for t in ts if t.startswith("pipeline.") and t.count(".") > 1}  # a room's module
    stages = sorted(f"{m} -> {t}" for m, ts in graph.items() if m.startswith("storage") for t in ts & rooms if t not in STORAGE_READS)
    assert stages == []
