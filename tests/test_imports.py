"""No import cycles among spikeloop's own modules.

The graph is built from the source (ast), not by importing: module A -> B when
A imports B, at module level or inside a function (a lazy import closes a cycle
just as well, only later).  Imports under ``if TYPE_CHECKING:`` do not run and
do not count.  The modules are those of the installed package, found from what is installed
rather than from a list: the files of ``spikeloop``, the modules its entry
points (the ``spikeloop`` command) name, and every package of ours any of
them imports, with all of that package's files (``nodes``, ``messages``,
``benchmarks``: folders installed as subpackages, wherever they live).
"""

from __future__ import annotations

import ast
import importlib.metadata
import importlib.util
import pkgutil
from pathlib import Path

import pytest

ROOT = "spikeloop"


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.AST, lazy: bool):
    """Import nodes that run: the module's own statements, and with `lazy` those in functions too."""
    stack = list(ast.iter_child_nodes(tree))
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)) and not lazy:
            continue
        else:
            stack.extend(ast.iter_child_nodes(node))


class Package:
    """Modules of the installed spikeloop: name -> (source path, is a package)."""

    def __init__(self) -> None:
        self.modules: dict[str, tuple[Path, bool]] = {}
        self._add_package(ROOT)
        for ep in importlib.metadata.distribution(ROOT).entry_points:
            self.resolve(ep.value.partition(":")[0].strip())
        # every package of ours that some module imports, until nothing new turns up
        done: set[str] = set()
        while todo := [m for m in self.modules if m not in done]:
            for m in todo:
                done.add(m)
                for node in _imports(self.tree(m), lazy=True):
                    self.targets(m, node)

    def tree(self, module: str) -> ast.Module:
        path = self.modules[module][0]
        return ast.parse(path.read_text(), filename=str(path))

    def _add_package(self, name: str) -> None:
        spec = importlib.util.find_spec(name)
        assert spec is not None and spec.origin, name
        self.modules[name] = (Path(spec.origin), True)
        for info in pkgutil.iter_modules(spec.submodule_search_locations):
            sub = f"{name}.{info.name}"
            if info.ispkg:
                self._add_package(sub)
            else:
                s = importlib.util.find_spec(sub)
                if s is not None and s.origin and s.origin.endswith(".py"):
                    self.modules[sub] = (Path(s.origin), False)

    def resolve(self, name: str) -> str | None:
        """`name` if it is one of ours, its package's modules added when first seen; else None."""
        if name != ROOT and not name.startswith(ROOT + "."):
            return None
        if name not in self.modules:
            try:
                spec = importlib.util.find_spec(name)
            except (ImportError, ValueError):
                return None
            if spec is None:
                return None
            if spec.submodule_search_locations is not None:
                self._add_package(name)
            elif spec.origin and spec.origin.endswith(".py"):
                self.modules[name] = (Path(spec.origin), False)
                self.resolve(name.rpartition(".")[0])  # and the rest of its package
            else:
                return None
        return name

    def targets(self, module: str, node: ast.Import | ast.ImportFrom) -> set[str]:
        if isinstance(node, ast.Import):
            return {t for a in node.names if (t := self.resolve(a.name))}
        if node.level:
            pkg = module if self.modules[module][1] else module.rpartition(".")[0]
            for _ in range(node.level - 1):
                pkg = pkg.rpartition(".")[0]
            base = f"{pkg}.{node.module}" if node.module else pkg
        else:
            base = node.module
        out = set()
        for a in node.names:  # `from pkg import mod` imports the module pkg.mod
            sub = self.resolve(f"{base}.{a.name}") if a.name != "*" else None
            if sub:
                out.add(sub)
            elif (t := self.resolve(base)) is not None:
                out.add(t)
        return out

    def graph(self, lazy: bool) -> dict[str, set[str]]:
        g: dict[str, set[str]] = {m: set() for m in self.modules}
        for m in list(g):
            for node in _imports(self.tree(m), lazy):
                g[m] |= self.targets(m, node) - {m}
        return g


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(g.get(v, ())):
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

    for v in sorted(g):
        if v not in index:
            visit(v)
    return sorted(out)


@pytest.fixture(scope="module")
def package() -> Package:
    return Package()


def test_the_graph_sees_the_package(package):
    g = package.graph(lazy=True)
    # the core and the folders installed as subpackages are all found
    assert {"spikeloop.izhikevich", "spikeloop.mpc", "spikeloop.controllers", "spikeloop.anytime"} <= set(g)
    assert any(m.startswith("spikeloop.nodes.") for m in g) and any(m.startswith("spikeloop.messages") for m in g)
    assert "spikeloop.config" in g["spikeloop.mpc"] and "spikeloop.izhikevich" in g["spikeloop.plant"]
    assert "spikeloop.mpc" in g["spikeloop.anytime"]  # a lazy import is an edge


def test_cycles_are_found():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
    tree = ast.parse("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import x\ndef f():\n    import y\n")
    def name(n):
        return n.module if isinstance(n, ast.ImportFrom) else n.names[0].name

    assert [name(n) for n in _imports(tree, lazy=False)] == ["typing"]
    assert sorted(name(n) for n in _imports(tree, lazy=True)) == ["typing", "y"]


@pytest.mark.parametrize("lazy", [False, True], ids=["module-level", "with-lazy-imports"])
def test_no_import_cycle(package, lazy):
    found = cycles(package.graph(lazy))
    assert not found, "import cycles: " + "; ".join(" <-> ".join(c) for c in found)


@pytest.mark.parametrize("module", ["spikeloop.nodes.plant", "spikeloop.nodes.recorder", "spikeloop.nodes.replay"])
def test_nodes_that_do_not_plan_start_without_torch(module):
    # torch's import is a second or more of CPU per process on these machines;
    # the plant steps its map on numpy alone and must not pay for it.
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", f"import sys, {module}; print('torch' in sys.modules)"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "False"
