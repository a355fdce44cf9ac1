"""The import contract, read from the source (every `import` statement, function-level ones
included, found by walking each module's AST; nothing is imported to check it):

- `render` imports nothing of `tracker`;
- `tracker.fap` imports nothing of `tracker.tracking`;
- no cycles among the library's modules (`tracker.cli`, the command-line front end, may import
  anything and is left out of the cycle search: nothing of the library imports it);
- every package has an `__all__`, and the names it lists exist.
"""
from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("render", "tracker")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules() -> dict[str, Path]:
    """Every module of the project's packages: dotted name → file."""
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            out[_module_name(f)] = f
    return out


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """The project modules `name` imports (absolute and relative; `from a import b` counts as a
    import of a.b when a.b is a module, else of a)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    is_pkg = path.name == "__init__.py"
    out = set()

    def add(mod: str):
        while mod and mod not in known:           # a name inside a module: the module
            mod = mod.rpartition(".")[0]
        if mod and mod != name:
            out.add(mod)

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                add(a.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name if is_pkg else name.rpartition(".")[0]
                for _ in range(node.level - 1):
                    base = base.rpartition(".")[0]
                mod = f"{base}.{node.module}" if node.module else base
            else:
                mod = node.module or ""
            for a in node.names:
                full = f"{mod}.{a.name}"
                add(full if full in known else mod)
    return out


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {m: imports_of(m, p, known) for m, p in mods.items()}


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(g.get(v, ())):
            if w not in g:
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

    import sys
    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10000))
    try:
        for v in sorted(g):
            if v not in index:
                visit(v)
    finally:
        sys.setrecursionlimit(limit)
    return out


def _in(mod: str, pkg: str) -> bool:
    return mod == pkg or mod.startswith(pkg + ".")


def test_the_graph_is_read():
    """The walker sees the imports it should (a check that the contract checks can fail)."""
    g = graph()
    assert "tracker.tracking.track" in g and "render.clone" in g
    assert "tracker.tracking.fit" in g["tracker.tracking.track"]
    assert "tracker.tracking.status" in g["tracker.tracking.real"]
    assert "render.files" in g["render.clone"]                    # a relative import
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_render_imports_nothing_of_tracker():
    bad = {m: sorted(d for d in deps if _in(d, "tracker")) for m, deps in graph().items() if _in(m, "render")}
    assert not {m: d for m, d in bad.items() if d}, bad


def test_fap_imports_nothing_of_tracking():
    bad = {m: sorted(d for d in deps if _in(d, "tracker.tracking"))
           for m, deps in graph().items() if _in(m, "tracker.fap")}
    assert not {m: d for m, d in bad.items() if d}, bad


def test_no_import_cycles():
    g = {m: {d for d in deps if not _in(d, "tracker.cli")} for m, deps in graph().items()
         if not _in(m, "tracker.cli")}
    found = cycles(g)
    assert not found, found


def test_nothing_of_the_library_imports_the_cli():
    bad = {m: sorted(d for d in deps if _in(d, "tracker.cli"))
           for m, deps in graph().items() if not _in(m, "tracker.cli") and m not in ("tracker.__main__",)}
    assert not {m: d for m, d in bad.items() if d}, bad


PACKAGES_WITH_ALL = sorted(m for m, p in modules().items() if p.name == "__init__.py")


@pytest.mark.parametrize("package", PACKAGES_WITH_ALL)
def test_every_package_has_all(package):
    mod = importlib.import_module(package)
    names = getattr(mod, "__all__", None)
    assert isinstance(names, list) and names, f"{package} has no __all__"
    for n in names:
        assert hasattr(mod, n) or importlib.util.find_spec(f"{package}.{n}") is not None, (package, n)
