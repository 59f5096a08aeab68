"""The import graph of our packages: no cycles, and the layering of docs/contracts.md ("Imports").

Every import statement counts, also those inside functions: a lazy import hides a cycle from the
interpreter, not from the reader. `from P import name` depends on P (and on P.name when that is a
module), also when P is the module's own package (`from . import x` reads the package).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("firmware_proto", "hil_sim", "runtime", "trainer", "tools")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            out[_module_name(path)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """Every module name (ours or not) that `name` imports anywhere in its file."""
    is_pkg = path.name == "__init__.py"
    here = name.split(".") if is_pkg else name.split(".")[:-1]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[:len(here) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.add(target)
            out.update(f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in MODULES)
    return {m for m in out if m and m != name}


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _ours(mods: set[str]) -> set[str]:
    return {m for m in mods if m in MODULES}


# C901: Tarjan's strongly-connected-components algorithm in its textbook shape; each branch is one of its steps
def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:  # noqa: C901
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle() -> None:
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles_among_our_modules() -> None:
    cycles = find_cycles({m: _ours(deps) for m, deps in GRAPH.items()})
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def _top(mod: str) -> str:
    return mod.split(".")[0]


# (package, what it must never import, why); docs/contracts.md "Imports" says the same in words
LAYERS = [
    ("firmware_proto", {"hil_sim", "runtime", "trainer", "tools"}, "the wire imports nothing of ours"),
    ("hil_sim", {"runtime", "trainer", "tools"}, "the device knows only the wire"),
    ("runtime", {"trainer", "hil_sim", "tools", "torch"}, "the runtime is torch-free and knows no trainer"),
]


@pytest.mark.parametrize(("package", "banned", "why"), LAYERS, ids=[row[0] for row in LAYERS])
def test_layering(package: str, banned: set[str], why: str) -> None:
    bad = sorted(f"{m} imports {d}" for m, deps in GRAPH.items() if _top(m) == package
                 for d in deps if _top(d) in banned)
    assert not bad, f"{why}: " + "; ".join(bad)


def test_the_graph_sees_relative_lazy_and_package_imports() -> None:
    # these edges exist today; if the parser stopped seeing them the tests above would pass vacuously
    assert "firmware_proto.packet" in GRAPH["firmware_proto.stream"]
    assert "firmware_proto.control_table" in GRAPH["firmware_proto.device"]
    assert any(_top(d) == "firmware_proto" for d in GRAPH["tools.cal_proto.decode"])
    assert len(MODULES) > 60


def test_every_import_of_our_packages_names_a_module_that_exists() -> None:
    # a lazy import of a deleted module only fails when its function runs; catch it here
    missing = sorted(f"{m} imports {d}" for m, deps in GRAPH.items() for d in deps
                     if _top(d) in PACKAGES and d not in MODULES)
    assert not missing, "; ".join(missing)
