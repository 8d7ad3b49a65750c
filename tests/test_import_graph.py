"""The package's import graph has no cycle: every module's AST is read (imports inside
functions and methods included) and each intra-package import becomes an edge. A cycle means
some import order leaves a module half-initialised, and a late import inside a function only
hides that until the function runs. Also: no module imports a private (`_name`) from another."""

from __future__ import annotations

import ast
from pathlib import Path

import order_jax

ROOT = Path(order_jax.__file__).parent
PKG = "order_jax"


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _absolute(mod: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    """The absolute module an ImportFrom names (relative imports resolved against `mod`)."""
    if not node.level:
        return node.module or ""
    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(mod: str, path: Path, known: set[str]) -> list[tuple[str, str, int]]:
    """(imported module, imported name or '', line) for every order_jax import in the file."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == PKG:
                    out.append((a.name, "", node.lineno))
        elif isinstance(node, ast.ImportFrom):
            src = _absolute(mod, is_pkg, node)
            if src.split(".")[0] != PKG:
                continue
            for a in node.names:
                sub = f"{src}.{a.name}"
                # `from pkg import submodule` depends on the submodule; `from pkg import name`
                # on pkg's __init__.
                out.append((sub, "", node.lineno) if sub in known else (src, a.name, node.lineno))
    return out


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    edges: dict[str, set[str]] = {m: set() for m in mods}
    for m, p in mods.items():
        for target, _, _ in imports_of(m, p, known):
            # `import order_jax.a.b` binds through the packages above it, but Python initialises
            # those before the module itself, so only the named module is an edge.
            if target in known and target != m:
                edges[m].add(target)
    return edges


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    """One cycle as [a, b, ..., a], or None (iterative depth-first search, three colours)."""
    colour = {m: 0 for m in edges}
    for root in sorted(edges):
        if colour[root]:
            continue
        stack, path = [(root, iter(sorted(edges[root])))], [root]
        colour[root] = 1
        while stack:
            node, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                colour[node] = 2
                stack.pop()
                path.pop()
            elif colour[nxt] == 1:
                return path[path.index(nxt):] + [nxt]
            elif colour[nxt] == 0:
                colour[nxt] = 1
                stack.append((nxt, iter(sorted(edges[nxt]))))
                path.append(nxt)
    return None


def test_find_cycle_finds_a_hand_made_cycle():
    # The checker itself: a 3-cycle hidden behind an acyclic branch, and a DAG with a diamond.
    assert find_cycle({"a": {"b"}, "b": {"c", "d"}, "c": set(), "d": {"e"}, "e": {"b"}}) == ["b", "d", "e", "b"]
    assert find_cycle({"a": {"b", "c"}, "b": {"d"}, "c": {"d"}, "d": set()}) is None
    assert find_cycle({"a": {"a"}}) == ["a", "a"]


def test_graph_reads_imports_inside_functions(tmp_path):
    src = "def f():\n    from order_jax import pipeline\n    import order_jax.vq\n"
    (tmp_path / "m.py").write_text(src)
    found = imports_of("order_jax.m", tmp_path / "m.py", {"order_jax.pipeline", "order_jax.vq"})
    assert [(t, n) for t, n, _ in found] == [("order_jax.pipeline", ""), ("order_jax.vq", "")]


def test_the_graph_covers_the_package():
    edges = graph()
    assert "order_jax.pipeline" in edges and "order_jax.data.collect" in edges
    # pipeline reads vq at module level: an edge the walk must see.
    assert "order_jax.vq" in edges["order_jax.pipeline"]


def test_no_import_cycle():
    cycle = find_cycle(graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_no_private_name_imported_across_modules():
    mods = modules()
    known = set(mods)
    bad = [f"{p.relative_to(ROOT.parent)}:{line}: from {t} import {n}"
           for m, p in mods.items() for t, n, line in imports_of(m, p, known)
           if n.startswith("_") and t != m]
    assert not bad, "\n".join(bad)


def test_no_private_attribute_of_another_module():
    # `alias._name` where alias is bound by importing an order_jax module (`from order_jax
    # import proxy`, `import order_jax.pipeline as P`, `from order_jax.baselines import continuous as C`).
    mods = modules()
    known = set(mods)
    hits = []
    for m, p in mods.items():
        tree = ast.parse(p.read_text())
        aliases = set()
        for n in ast.walk(tree):
            if isinstance(n, ast.ImportFrom):
                src = _absolute(m, p.name == "__init__.py", n)
                aliases |= {a.asname or a.name for a in n.names if f"{src}.{a.name}" in known}
            elif isinstance(n, ast.Import):
                aliases |= {a.asname for a in n.names if a.asname and a.name in known}
        for n in ast.walk(tree):
            if (isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id in aliases
                    and n.attr.startswith("_") and not n.attr.startswith("__")):
                hits.append(f"{p.relative_to(ROOT.parent)}:{n.lineno}: {n.value.id}.{n.attr}")
    assert not hits, "\n".join(hits)


def test_policy_io_reaches_no_baseline_module():
    # policy_io knows kinds only from the registry: nothing it imports, directly or not, is a
    # baseline (the baselines register themselves when the entry points import them).
    edges, seen, todo = graph(), set(), ["order_jax.policy_io"]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo += sorted(edges[m])
    assert not [m for m in seen if m.startswith("order_jax.baselines")], sorted(seen)


def test_a_broken_baseline_module_fails_the_import_that_registers_it(monkeypatch):
    import importlib
    import sys

    for name in [n for n in sys.modules if n.startswith("order_jax.baselines")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "order_jax.baselines.continuous", None)   # import -> ImportError
    try:
        importlib.import_module("order_jax.baselines")
    except ImportError as e:
        assert "order_jax.baselines.continuous" in str(e)
    else:
        raise AssertionError("importing order_jax.baselines with a broken submodule did not fail")
