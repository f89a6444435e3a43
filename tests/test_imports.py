"""The package's imports flow one way (STYLE: the data flows one way): no circles, and no
module imports a layer above its own (:data:`LAYERS`), counting the imports inside functions too.

Read with ``ast``, not by importing. A ``TYPE_CHECKING`` block never counts (it is for the type
checker only). An import inside a function runs only when called: it is fine for a lazy load
(pybullet, Storm, matplotlib), but it must not dodge a circle or reach up a layer, so the layer
and whole-graph checks count it; the module-level check is the stricter one Python itself needs.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "amarl_sim"


def module_names(package: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` file under ``package``."""
    names = {}
    for path in sorted(package.rglob("*.py")):
        parts = list(path.relative_to(package.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        names[".".join(parts)] = path
    return names


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def import_time_imports(
    tree: ast.Module, inside_functions: bool = False
) -> list[ast.Import | ast.ImportFrom]:
    """The import statements a module runs when it is imported (and, with
    ``inside_functions``, those its functions run when called)."""
    found: list[ast.Import | ast.ImportFrom] = []

    def walk(body: list[ast.stmt]) -> None:
        for node in body:
            if isinstance(node, ast.Import | ast.ImportFrom):
                found.append(node)
            elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                if inside_functions:
                    walk(node.body)
            elif isinstance(node, ast.If) and _is_type_checking(node.test):
                walk(node.orelse)
            else:
                for name in ("body", "orelse", "finalbody", "handlers", "cases"):
                    for child in getattr(node, name, None) or []:
                        walk(getattr(child, "body", None) if name in ("handlers", "cases")
                             else [child])

    walk(tree.body)
    return found


def import_graph(package: Path, inside_functions: bool = False) -> dict[str, set[str]]:
    """Module -> the package's modules it imports on import (``from a import b`` counts as
    ``a.b`` where that is a module, else as ``a``); with ``inside_functions``, also those its
    functions import."""
    modules = module_names(package)
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        here = name if is_package else name.rpartition(".")[0]
        edges: set[str] = set()
        tree = ast.parse(path.read_text(), str(path))
        for node in import_time_imports(tree, inside_functions):
            if isinstance(node, ast.Import):
                edges |= {a.name for a in node.names if a.name in modules}
                continue
            base = node.module or ""
            if node.level:  # relative: up from this module's package
                up = here.split(".")[: len(here.split(".")) - (node.level - 1)]
                base = ".".join(up + ([node.module] if node.module else []))
            for alias in node.names:
                target = f"{base}.{alias.name}"
                if target in modules:
                    edges.add(target)
                elif base in modules:
                    edges.add(base)
        edges.discard(name)
        graph[name] = edges
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each a circle."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycle_in_the_package():
    graph = import_graph(PACKAGE)
    assert len(graph) > 50, "the walk found too few modules"  # it read the real package
    assert "amarl_sim.synthesis.prism.common" in graph["amarl_sim.synthesis.prism"]
    found = cycles(graph)
    assert not found, "module-level import circles: " + "; ".join(" <-> ".join(c) for c in found)


def test_the_check_finds_a_circle(tmp_path):
    # A package whose two modules import each other at module level, and one that imports
    # back only inside a function and under TYPE_CHECKING (no circle).
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.sub import b\n")
    (pkg / "sub" / "b.py").write_text(
        "try:\n    from .. import a\nexcept ImportError:\n    a = None\n"
    )
    (pkg / "c.py").write_text("from pkg import d\n")
    (pkg / "d.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg import c\n"
        "def f():\n    from pkg import c\n    return c\n"
    )
    assert cycles(import_graph(pkg)) == [["pkg.a", "pkg.sub.b"]]


#: The package's layers, lowest first: a module may import its own layer and those below it,
#: never one above (the longest matching prefix names a module's layer). The line of the data:
#: world file -> world model -> option paths -> physics -> abstraction -> Storm -> allocation ->
#: env and learners -> runs and reports -> command line.
LAYERS: list[tuple[str, ...]] = [
    ("amarl_sim.util", "amarl_sim.assets"),  # errors, files, YAML, output folders, interrupts
    ("amarl_sim.models", "amarl_sim.geometry"),  # pure models: battery, dose, noise; shapes
    ("amarl_sim.world", "amarl_sim.fleet"),  # the plant files and robot types
    ("amarl_sim.planning", "amarl_sim.plant"),  # option paths (OMPL); world + fleet + paths
    ("amarl_sim.sim", "amarl_sim.render"),  # the physics (PyBullet) and its pictures
    ("amarl_sim.abstraction",),  # the measured table Storm verifies
    ("amarl_sim.synthesis",),  # PRISM, Storm, the allocation and its shield
    ("amarl_sim.env", "amarl_sim.runtime", "amarl_sim.learners"),  # learning and monitoring
    ("amarl_sim.experiments", "amarl_sim.api"),  # runs, grids, reports, the Python API
    ("amarl_sim.cli", "amarl_sim"),  # the command line and the package's lazy public names
]


def layer_of(module: str) -> int:
    best, rank = "", -1
    for i, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > len(best):
                best, rank = prefix, i
    return rank


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """``importer -> imported`` for each import of a layer above the importer's."""
    return [f"{a} -> {b}" for a in sorted(graph) for b in sorted(graph[a])
            if layer_of(b) > layer_of(a)]


def test_every_module_has_a_layer():
    graph = import_graph(PACKAGE)
    assert [m for m in graph if layer_of(m) < 0] == []


def test_imports_flow_one_way():
    found = upward_imports(import_graph(PACKAGE, inside_functions=True))
    assert not found, "imports up the layers (tests/test_imports.py LAYERS): " + "; ".join(found)


def test_no_circle_even_through_functions():
    found = cycles(import_graph(PACKAGE, inside_functions=True))
    assert not found, "import circles through functions: " + "; ".join(" <-> ".join(c) for c in found)


def test_the_layer_check_finds_an_import_up(tmp_path):
    # An import inside a function still counts for the layers.
    graph = {"amarl_sim.models.x": {"amarl_sim.world"}, "amarl_sim.world": {"amarl_sim.models.x"},
             "amarl_sim.cli": {"amarl_sim.util.errors"}}
    assert upward_imports(graph) == ["amarl_sim.models.x -> amarl_sim.world"]
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "low.py").write_text("def f():\n    from pkg import high\n    return high\n")
    (pkg / "high.py").write_text("from pkg import low\n")
    assert cycles(import_graph(pkg)) == []
    assert cycles(import_graph(pkg, inside_functions=True)) == [["pkg.high", "pkg.low"]]


def test_the_readme_layout_names_every_module_folder():
    readme = (PACKAGE.parent / "README.md").read_text()
    layout = readme[readme.index("## Layout"):]
    layout = layout[: layout.index("\n## ", 1)]
    folders = sorted(p.parent.name for p in PACKAGE.glob("*/__init__.py"))
    assert len(folders) >= 10
    assert [f for f in folders if f"  {f}/" not in layout] == []
    # ... and the layers of LAYERS are the ones docs/layout.md describes.
    doc = (PACKAGE.parent / "docs" / "layout.md").read_text()
    named = {p.removeprefix("amarl_sim.") for layer in LAYERS for p in layer} - {"amarl_sim"}
    missing = [n for n in sorted(named) if f"`{n}/`" not in doc and f"`{n}.py`" not in doc]
    assert missing == []
