"""The package's shape: no import cycle in sacclf_core or app, and the layers import downwards only.

The graph is read from the source with :mod:`ast`: an edge a -> b for every ``import b`` or
``from b import ...`` in module a at import time (module level, including ``if`` and ``try``
blocks, but not inside functions and not under ``if TYPE_CHECKING``); the deferred graph adds
the imports inside functions, and the full graph those under ``if TYPE_CHECKING`` too, so that
not even an import for type hints closes a cycle or points up a layer. ``from pkg import x`` is
an edge to the submodule ``pkg.x`` when that is a module and to ``pkg`` (its ``__init__``)
otherwise; the parent packages Python imports first are not edges.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("sacclf_core", "app")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _import_time_nodes(body: list[ast.stmt]):
    for node in body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, ast.If):
            if not _is_type_checking(node.test):
                yield from _import_time_nodes(node.body)
            yield from _import_time_nodes(node.orelse)
        elif isinstance(node, ast.Try):
            for block in (node.body, node.orelse, node.finalbody, *[h.body for h in node.handlers]):
                yield from _import_time_nodes(block)
        elif isinstance(node, ast.With):
            yield from _import_time_nodes(node.body)


def _every_import(node: ast.AST, *, type_hints: bool = False):
    """Every import that can run, in functions too (those under ``if TYPE_CHECKING`` only with
    ``type_hints``)."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, (ast.Import, ast.ImportFrom)):
            yield child
        elif isinstance(child, ast.If) and _is_type_checking(child.test) and not type_hints:
            for other in child.orelse:
                yield from _every_import(other) if not isinstance(other, (ast.Import, ast.ImportFrom)) else [other]
        else:
            yield from _every_import(child, type_hints=type_hints)


def import_graph(*, deferred: bool = False, type_hints: bool = False) -> dict[str, set[str]]:
    """module -> the modules of sacclf_core and app it imports when it is imported (``deferred``:
    or at any time, counting the imports inside functions too; ``type_hints``: and those only a
    type checker runs, under ``if TYPE_CHECKING``)."""
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        is_pkg = path.name == "__init__.py"
        tree = ast.parse(path.read_text())
        every = deferred or type_hints
        for node in _every_import(tree, type_hints=type_hints) if every else _import_time_nodes(tree.body):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                if node.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[: len(base) - node.level + 1]
                    src = ".".join(base + ([node.module] if node.module else []))
                else:
                    src = node.module or ""
                # ``from pkg import submodule`` needs the submodule; any other name, the module ``src``
                targets = [f"{src}.{a.name}" if f"{src}.{a.name}" in mods else src for a in node.names]
            for t in targets:
                while t and t not in mods:  # a name inside a module: the module
                    t = t.rpartition(".")[0]
                if t and t != mod:
                    graph[mod].add(t)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a list of modules (first = last), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                return [*stack[stack.index(m):], m]
            if m not in state and (c := visit(m)) is not None:
                return c
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (c := visit(n)) is not None:
            return c
    return None


def test_the_import_graph_is_read() -> None:
    g = import_graph()
    assert "sacclf_core.safety.filter" in g["sacclf_core.safety.wrapper"]
    assert "sacclf_core.studies.tasks" in g["sacclf_core.studies.local_pool"]


def test_no_import_cycle_in_sacclf_core_or_app() -> None:
    """A package importing its own submodules (``__init__`` re-exports) is a parent edge, not a
    cycle, unless a submodule imports the package back at import time."""
    assert find_cycle(import_graph()) is None, find_cycle(import_graph())


def test_no_cycle_even_through_deferred_imports() -> None:
    """Imports inside functions (kept there to defer torch, gymnasium or Ray) do not close a cycle
    either: no module reaches back to one that needs it."""
    assert find_cycle(import_graph(deferred=True)) is None, find_cycle(import_graph(deferred=True))


def test_no_cycle_even_through_imports_for_type_hints_only() -> None:
    """An import under ``if TYPE_CHECKING`` is an edge too: a module that names another's type for
    a hint does so through a protocol of its own layer (``training/run_state.py``,
    ``projection.KeptProjections``), not by importing the module that imports it."""
    full = import_graph(deferred=True, type_hints=True)
    assert find_cycle(full) is None, find_cycle(full)


def test_type_checking_imports_are_read() -> None:
    """The full graph sees an import that only a type checker runs, which the others leave out."""
    tree = ast.parse("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import sacclf_core.clf\n")
    assert [n.names[0].name for n in _every_import(tree, type_hints=True) if isinstance(n, ast.Import)] == [
        "sacclf_core.clf"]
    assert not [n for n in _every_import(tree) if isinstance(n, ast.Import)]
    assert not [n for n in _import_time_nodes(tree.body) if isinstance(n, ast.Import)]


def test_find_cycle_finds_one() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


LAYERS = ["systems", "envs", "clf", "safety", "training", "studies"]


def test_layers_import_downwards() -> None:
    """safety does not import training or studies; training does not import studies; nothing in
    sacclf_core imports app (docs/ARCHITECTURE.md, data flow): not at import time, not inside a
    function, not for type hints."""
    g = import_graph(deferred=True, type_hints=True)
    for mod, deps in g.items():
        if not mod.startswith("sacclf_core."):
            continue
        assert not any(d == "app" or d.startswith("app.") for d in deps), (mod, deps)
        layer = mod.split(".")[1]
        if layer not in LAYERS:
            continue
        above = LAYERS[LAYERS.index(layer) + 1:]
        bad = [d for d in deps if d.split(".")[1:2] and d.split(".")[1] in above]
        assert not bad, (mod, bad)


#: what docs/ARCHITECTURE.md ("Why some files are long") lists as longer than the limits, and why
LONG_MODULES = {"sacclf_core/config.py", "sacclf_core/safety/kernel.py"}
LONG_FUNCTIONS = {"sacclf_core/training/projection.py::_solve_rows_py"}


def test_functions_and_modules_are_short_or_listed_in_the_architecture_doc() -> None:
    """No function in sacclf_core over 80 lines, no module over 500, unless docs/ARCHITECTURE.md
    says why (and this test lists it)."""
    doc = (ROOT / "docs" / "ARCHITECTURE.md").read_text()
    too_long = []
    for path in sorted((ROOT / "sacclf_core").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        src = path.read_text()
        if src.count("\n") > 500 and rel not in LONG_MODULES:
            too_long.append(f"{rel}: {src.count(chr(10))} lines")
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > 80 and f"{rel}::{node.name}" not in LONG_FUNCTIONS:
                    too_long.append(f"{rel}::{node.name}: {n} lines")
    assert not too_long, too_long
    for name in (*LONG_MODULES, *LONG_FUNCTIONS):
        assert name.removeprefix("sacclf_core/").split("::")[0] in doc, name
