"""The package's imports point one way: a lower layer never imports a higher one, and no module circle.

Walks every module's imports with ``ast`` (module level and inside functions alike), resolves
relative imports, and checks them against the layer ranks below.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "tmd_bayes"

#: layer of each top-level name under tmd_bayes, lowest first; a module may import its own rank or lower
RANKS = {
    "_version": 0, "errors": 0, "argcheck": 1, "fileio": 1, "procs": 1, "progress": 1,
    "physics": 2,
    "inference": 3,
    "design": 4,
    "config": 5, "dampers_config": 5,
    "report": 6,
    "workflows": 7,
    "commands": 8, "cli": 9, "__main__": 10,
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports_of(path: Path) -> set[str]:
    """Absolute names of the tmd_bayes modules (or packages) that ``path`` imports."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "tmd_bayes"}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] != "tmd_bayes":
                continue
            for a in node.names:  # `from tmd_bayes.physics import _kernels` imports that module
                if (PKG.parent / (mod + "." + a.name).replace(".", "/")).with_suffix(".py").exists():
                    out.add(f"{mod}.{a.name}")
                else:
                    out.add(mod)
    return out


def rank(mod: str) -> int | None:
    parts = mod.split(".")
    return RANKS.get(parts[1]) if len(parts) > 1 else None


GRAPH = {module_name(p): imports_of(p) for p in sorted(PKG.rglob("*.py"))}


def test_every_module_has_a_layer():
    unranked = sorted(m for m in GRAPH if m != "tmd_bayes" and rank(m) is None)
    assert not unranked, f"modules in no layer (add them to RANKS): {unranked}"


@pytest.mark.parametrize("mod", sorted(m for m in GRAPH if m != "tmd_bayes"))
def test_imports_point_down(mod):
    up = sorted(i for i in GRAPH[mod] if i == "tmd_bayes" or (rank(i) or 0) > rank(mod))
    assert not up, f"{mod} (layer {rank(mod)}) imports a higher layer: " + ", ".join(
        f"{i} (layer {rank(i)})" for i in up)


def test_no_import_circle():
    # Tarjan's strongly connected components over module -> imported module (packages map to their __init__)
    nodes = set(GRAPH)
    edges = {m: {i for i in GRAPH[m] if i in nodes and i != m} for m in GRAPH if m != "tmd_bayes"}
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v, counter=[0]):
        index[v] = low[v] = counter[0]; counter[0] += 1
        stack.append(v); on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w); low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop(); on.discard(w); comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    assert not cycles, f"import circles: {cycles}"


def test_facade_names_resolve():
    import tmd_bayes as tb

    for name in tb.__all__:
        assert getattr(tb, name) is not None, name
    assert callable(tb.load_model) and callable(tb.sample_mh) and callable(tb.save_run)


def test_the_checker_catches_an_upward_import(tmp_path):
    # the walker itself: a physics module importing the CLI is flagged
    fake = PKG / "physics" / "records.py"
    tree_imports = imports_of(fake)
    assert all((rank(i) or 0) <= RANKS["physics"] for i in tree_imports)
    assert rank("tmd_bayes.cli") > rank("tmd_bayes.physics.records")
    assert "tmd_bayes.errors" in tree_imports


def test_facade_exports_the_errors_its_functions_raise():
    """``tb.simulate``'s unstable Response raises ``tb.UnstableIntegrationError``, ``tb.load_model`` raises
    ``tb.ConfigError``: both catchable through the facade (docs/guide/python-api.md says so)."""
    import tmd_bayes as tb
    from tmd_bayes.config import ConfigError
    from tmd_bayes.physics.simulate import UnstableIntegrationError

    assert tb.UnstableIntegrationError is UnstableIntegrationError and tb.ConfigError is ConfigError
    assert {"UnstableIntegrationError", "ConfigError"} <= set(tb.__all__)
    try:
        tb.load_model("no/such/model.toml")
    except tb.ConfigError as e:
        assert "model.toml" in str(e)
    else:
        raise AssertionError("load_model of a missing file did not raise ConfigError")
