"""No import cycle among the modules of ``fedskill/``, ``privacy/`` and ``audit/``.

The graph has one node per module (a package is its ``__init__.py``) and an edge from a
module to every module of the tree it imports, wherever the import statement is: at the top,
or inside a function or method, where it runs later but still ties the two modules together
(a lazy import is how a cycle is hidden, not removed). Relative imports are resolved, and
``from pkg import name`` is an edge to ``pkg.name`` where that is a submodule, else to
``pkg``. An edge goes to the module named only, not to its parent packages, which any
import of a submodule runs first: a package importing its own submodules is no cycle.

Imports under ``if TYPE_CHECKING:`` count too: a cycle that only type hints close is still
two modules that cannot be read, or moved, one without the other. A module importing itself
is no cycle.

A cycle is a strongly connected component of two or more modules (Tarjan's algorithm). A
second test counts each subpackage (``fedskill.explain``, ``privacy.dp``, ...) as one unit,
which finds a cycle between a module and a subpackage that is none between modules.
"""

from __future__ import annotations

import ast
from collections.abc import Callable, Container, Iterable, Iterator, Sequence
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fedskill", "privacy", "audit")

Graph = dict[str, dict[str, list[int]]]  # module -> {imported module: [line of each import]}


def tree_modules(root: Path, packages: Sequence[str]) -> dict[str, Path]:
    """Every module of the packages under ``root``, by dotted name."""
    modules = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def _import_nodes(nodes: Iterable[ast.AST]) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement in or under ``nodes``."""
    for node in nodes:
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        else:
            yield from _import_nodes(ast.iter_child_nodes(node))


def _absolute(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    """The absolute name of the module a ``from ... import`` statement in ``module`` names."""
    if not node.level:
        return node.module or ""
    package = module.split(".") if is_package else module.split(".")[:-1]
    anchor = package[: len(package) - (node.level - 1)]
    return ".".join([*anchor, *([node.module] if node.module else [])])


def _targets(node: ast.Import | ast.ImportFrom, module: str, is_package: bool, modules: Container[str]) -> set[str]:
    """The modules of the tree an import statement in ``module`` imports."""
    if isinstance(node, ast.Import):  # import a.b.c: the module a.b.c (or its longest known prefix)
        return {_known_prefix(alias.name, modules) for alias in node.names} - {""}
    base = _absolute(node, module, is_package)
    # from pkg import name: the submodule pkg.name, or else pkg, which defines name.
    targets = {f"{base}.{alias.name}" if f"{base}.{alias.name}" in modules else base for alias in node.names}
    return {target for target in targets if target in modules}


def _known_prefix(name: str, modules: Container[str]) -> str:
    """The longest prefix of ``name`` that is a module of the tree ('' if none)."""
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        if (prefix := ".".join(parts[:end])) in modules:
            return prefix
    return ""


def import_graph(root: Path, packages: Sequence[str]) -> Graph:
    """The imports between the packages' modules (module docstring)."""
    modules = tree_modules(root, packages)
    graph: Graph = {name: {} for name in modules}
    for name, path in modules.items():
        for node in _import_nodes([ast.parse(path.read_text(), filename=str(path))]):
            for target in _targets(node, name, path.name == "__init__.py", modules) - {name}:
                graph[name].setdefault(target, []).append(node.lineno)
    return graph


def strongly_connected(graph: Graph) -> list[list[str]]:
    """Tarjan's algorithm: the components of two or more nodes, each sorted, in order."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in graph[node]:
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(components)


def module(name: str) -> str:
    """Each module is a node of its own."""
    return name


def unit(name: str) -> str:
    """Each subpackage of a top-level package is one node (``fedskill.explain`` for every module
    of ``fedskill/explain/``); the top-level packages' own modules stay nodes of their own."""
    return ".".join(name.split(".")[:2])


def grouped(graph: Graph, group: Callable[[str], str]) -> Graph:
    """The graph between the groups of modules; the imports inside a group are left out."""
    groups: Graph = {}
    for name, targets in graph.items():
        imports = groups.setdefault(group(name), {})
        for target, at in targets.items():
            if group(target) != group(name):
                imports.setdefault(group(target), []).extend(at)
    return groups


def import_cycles(root: Path, packages: Sequence[str], group: Callable[[str], str] = module) -> list[list[str]]:
    """The import cycles among the packages' modules (or units: ``group=unit``), each a sorted
    list of the modules (or units) in it."""
    return strongly_connected(grouped(import_graph(root, packages), group))


def describe(root: Path, packages: Sequence[str], group: Callable[[str], str] = module) -> str:
    """Each cycle and the imports that make it, with the line of each."""
    graph = import_graph(root, packages)
    lines = []
    for cycle in strongly_connected(grouped(graph, group)):
        lines.append("cycle: " + ", ".join(cycle))
        for name, targets in sorted(graph.items()):
            for target, at in sorted(targets.items()):
                if group(name) != group(target) and group(name) in cycle and group(target) in cycle:
                    lines.append(f"    {name} (line {', '.join(map(str, at))}) imports {target}")
    return "\n".join(lines)


def test_the_tree_has_no_import_cycle():
    assert len(tree_modules(ROOT, PACKAGES)) > 50, "the scan found almost no modules: it would be vacuous"
    assert import_cycles(ROOT, PACKAGES) == [], describe(ROOT, PACKAGES)


@pytest.mark.xfail(
    strict=True,
    reason="the round core (fedskill.rounds) draws a site's projection with fedskill.explain.prototypes, and "
    "fedskill.explain reads the core's checkpoints: one known cycle between the two subpackages",
)
def test_no_subpackage_is_in_an_import_cycle():
    """A cycle through a subpackage need not be one between modules: ``fedskill.train``
    imports ``fedskill.explain`` (its ``__init__``), and ``fedskill.explain.site`` imports
    ``fedskill.train``. Counting each subpackage as one unit finds it."""
    assert import_cycles(ROOT, PACKAGES, group=unit) == [], describe(ROOT, PACKAGES, group=unit)


def _write(root: Path, files: dict[str, str]) -> None:
    for relative, text in files.items():
        path = root / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_a_planted_cycle_through_a_function_level_import_is_found(tmp_path):
    _write(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/a.py": "from pkg.b import helper\n",
            "pkg/b.py": "def helper():\n    from pkg import a  # lazy: still a cycle\n    return a\n",
            "pkg/fine.py": "import pkg.a\n",
        },
    )
    assert import_cycles(tmp_path, ["pkg"]) == [["pkg.a", "pkg.b"]]
    assert "pkg.b (line 2) imports pkg.a" in describe(tmp_path, ["pkg"])


def test_relative_imports_and_imports_across_packages_are_resolved(tmp_path):
    _write(
        tmp_path,
        {
            "one/__init__.py": "from .sub import thing\n",  # a package importing its submodule: no cycle
            "one/sub/__init__.py": "",
            "one/sub/thing.py": "from .. import helpers\nimport two.mod\n",
            "one/helpers.py": "",
            "two/__init__.py": "",
            "two/mod.py": "def f():\n    from one.sub import thing as _\n",
        },
    )
    assert import_cycles(tmp_path, ["one", "two"]) == [["one.sub.thing", "two.mod"]]
    _write(tmp_path, {"two/mod.py": "def f():\n    from .other import y\n", "two/other.py": "from . import mod\n"})
    assert import_cycles(tmp_path, ["one", "two"]) == [["two.mod", "two.other"]]


def test_type_checking_imports_count_and_self_imports_are_no_cycle(tmp_path):
    _write(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/a.py": "import pkg.a\n",
            "pkg/b.py": "import typing\nimport pkg.b\nif typing.TYPE_CHECKING:\n    pass\nelse:\n    import pkg.c\n",
            "pkg/c.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg import d\n",
            "pkg/d.py": "",
        },
    )
    assert import_cycles(tmp_path, ["pkg"]) == []
    (tmp_path / "pkg/d.py").write_text("from pkg import b\n")  # c's hint-only import closes b -> c -> d -> b
    assert import_cycles(tmp_path, ["pkg"]) == [["pkg.b", "pkg.c", "pkg.d"]]


def test_a_planted_cycle_through_a_subpackage_is_found_between_units_only(tmp_path):
    _write(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/train.py": "from pkg.explain import draw\n",  # the package's __init__ defines draw
            "pkg/explain/__init__.py": "from pkg.explain.plot import draw\n",
            "pkg/explain/plot.py": "def draw():\n    pass\n",
            "pkg/explain/site.py": "from pkg.train import train\n",
        },
    )
    assert import_cycles(tmp_path, ["pkg"]) == []
    assert import_cycles(tmp_path, ["pkg"], group=unit) == [["pkg.explain", "pkg.train"]]
    assert describe(tmp_path, ["pkg"], group=unit).splitlines() == [
        "cycle: pkg.explain, pkg.train",
        "    pkg.explain.site (line 1) imports pkg.train",
        "    pkg.train (line 1) imports pkg.explain",
    ]
