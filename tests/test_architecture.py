"""The import map of the three packages: layers import downward only, no module imports
itself back through others, and no private name crosses a module boundary.

Every import counts, also one inside a function: a deferred import is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("wildpose", "videodepth", "eval")

# Lowest first. A module belongs to the longest prefix listed; it may import its own layer
# and the ones below it.
LAYERS = [
    ["wildpose"],  # the package itself: __version__ only
    ["wildpose.errors"],
    ["wildpose.runtime"],
    ["wildpose.geometry"],
    ["wildpose.ba"],
    ["wildpose.contracts"],  # the frontend's contracts: import nothing of ours
    ["wildpose.io"],
    ["wildpose.synth", "wildpose.nets"],
    ["wildpose.frontend"],
    ["wildpose.tracker"],
    ["wildpose.train"],
    ["wildpose.pipeline"],
    ["wildpose.cli"],
    ["videodepth"],
    ["videodepth.cli"],
    ["videodepth.batch"],  # runs wp-pose / wp-depth per video: above both commands
    ["eval"],
    ["eval.cli"],
]


def _modules(root: Path) -> dict[str, tuple[Path, bool]]:
    mods = {}
    for pkg in PACKAGES:
        for p in (root / pkg).rglob("*.py"):
            parts = list(p.relative_to(root).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            mods[".".join(parts)] = (p, is_pkg)
    return mods


def import_map(root: Path = ROOT) -> tuple[dict[str, set[str]], list[tuple[str, str, str]]]:
    """Module -> modules of ours it imports, and (importer, module, name) of every private
    name imported from another module."""
    mods = _modules(root)
    edges: dict[str, set[str]] = {m: set() for m in mods}
    private = []
    for m, (path, is_pkg) in mods.items():
        here = m.split(".") if is_pkg else m.split(".")[:-1]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = here[: len(here) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if target.split(".")[0] not in PACKAGES:
                    continue
                for alias in node.names:
                    full = f"{target}.{alias.name}"
                    edges[m].add(full if full in mods else target)
                    if alias.name.startswith("_") and not alias.name.startswith("__"):
                        private.append((m, target, alias.name))
            elif isinstance(node, ast.Import):
                edges[m].update(a.name for a in node.names if a.name.split(".")[0] in PACKAGES)
    for m in edges:
        edges[m].discard(m)
    return edges, private


def layer_of(module: str) -> int:
    best, layer = -1, None
    for k, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, layer = len(p), k
    assert layer is not None, f"{module} is in no layer: add it to LAYERS"
    return layer


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected component of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in edges:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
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

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_every_module_has_a_layer():
    for m in _modules(ROOT):
        layer_of(m)


def test_imports_run_downward_only():
    edges, _ = import_map()
    upward = [f"{m} (layer {layer_of(m)}) imports {t} (layer {layer_of(t)})"
              for m, targets in sorted(edges.items()) for t in sorted(targets) if layer_of(t) > layer_of(m)]
    assert not upward, "\n".join(upward)


def test_no_import_circle():
    edges, _ = import_map()
    found = cycles(edges)
    assert not found, "\n".join(" <-> ".join(c) for c in found)


def test_no_private_name_crosses_modules():
    _, private = import_map()
    assert not private, "\n".join(f"{m} imports {name} from {t}" for m, t, name in private)


def test_contracts_import_nothing_of_ours():
    edges, _ = import_map()
    assert edges["wildpose.contracts"] == set()


def test_the_map_sees_a_circle_and_an_upward_import():
    """The checks can fail: a made-up map with a circle and an upward edge is caught."""
    made_up = {"wildpose.io.a": {"wildpose.tracker.b"}, "wildpose.tracker.b": {"wildpose.io.a"}}
    assert cycles(made_up) == [["wildpose.io.a", "wildpose.tracker.b"]]
    assert layer_of("wildpose.tracker.b") > layer_of("wildpose.io.a")


def test_lazy_package_names_are_not_shadowed_by_modules():
    """wildpose.synth exports its names on first use; a submodule of the same name, once
    imported, would replace the exported function with itself."""
    import importlib
    import pkgutil
    import types

    import wildpose.synth as synth

    for m in pkgutil.iter_modules(synth.__path__):
        importlib.import_module(f"wildpose.synth.{m.name}")
    for name in synth.__all__:
        assert not isinstance(getattr(synth, name), types.ModuleType), name
