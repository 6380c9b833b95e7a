"""The package's layering: no import cycle between modules of ``torchphong``.

The imports are read from the source with :mod:`ast`, without importing anything. Module-level imports count:
those at the top level, in module-level ``if``/``try``/``with`` blocks and in class bodies, and those under
``if TYPE_CHECKING:`` too (they do not run, but the module depends on what they name all the same, so a cycle
through them is a layering cycle). Imports inside functions are ignored: they run only when called. Importing
``a.b.c`` runs the packages ``a.b`` and ``a`` as well, so it counts as importing them too (except a package the
importing module sits in, which is already running).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent / "torchphong"

def module_files(root: Path = ROOT) -> dict[str, Path]:
    """Module name -> source file, for every module and package of the package at ``root``."""
    modules = {}
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path
    return modules


def module_level_imports(tree: ast.Module) -> list[ast.Import | ast.ImportFrom]:
    """The import statements outside functions (see the module's docstring)."""
    found: list[ast.Import | ast.ImportFrom] = []

    def visit(body: list[ast.stmt]) -> None:
        for node in body:
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                found.append(node)
            elif isinstance(node, ast.If):
                visit(node.body)
                visit(node.orelse)
            elif isinstance(node, ast.Try) or type(node).__name__ == "TryStar":
                visit(node.body)
                for handler in node.handlers:
                    visit(handler.body)
                visit(node.orelse)
                visit(node.finalbody)
            elif isinstance(node, (ast.With, ast.ClassDef)):
                visit(node.body)

    visit(tree.body)
    return found


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """Module -> the modules of the package at ``root`` that its module-level imports run."""
    modules = module_files(root)
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        package = name if is_package else name.rpartition(".")[0]
        targets: set[str] = set()
        for node in module_level_imports(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets.update(alias.name for alias in node.names)
                continue
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            targets.add(source)
            # ``from package import submodule`` runs the submodule too.
            targets.update(f"{source}.{alias.name}" for alias in node.names if f"{source}.{alias.name}" in modules)
        edges = set()
        for target in targets:
            parts = target.split(".")
            for i in range(1, len(parts) + 1):
                ran = ".".join(parts[:i])
                # The packages the importing module sits in are already running: importing them is no edge.
                if ran in modules and ran != name and not name.startswith(ran + "."):
                    edges.add(ran)
        graph[name] = edges
    return graph


def cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components of ``graph`` with more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[frozenset[str]] = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(frozenset(component))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return found


def test_the_graph_sees_the_package():
    graph = import_graph()
    # A few edges any layout has: the package imports its modules, modules import the checks.
    assert "torchphong.shading" in graph["torchphong"]
    assert "torchphong._checks" in graph["torchphong.shading"]
    assert "torchphong.gbuffer.buffer" in graph["torchphong.gbuffer"]


def test_imports_inside_functions_do_not_count():
    tree = ast.parse("from .a import x\nif TYPE_CHECKING:\n    import b\nelse:\n    import c\n"
                     "try:\n    import d\nexcept ImportError:\n    d = None\n"
                     "class K:\n    import e\ndef f():\n    from . import g\n")
    assert [ast.unparse(n) for n in module_level_imports(tree)] == [
        "from .a import x", "import b", "import c", "import d", "import e"]


def test_importing_a_submodule_runs_its_package(tmp_path):
    # low imports high.spec, and high/__init__ imports low: a cycle through the package high, though no
    # module imports low's importer directly.
    pkg = tmp_path / "pkg"
    (pkg / "high").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from . import low\n")
    (pkg / "low.py").write_text("from .high.spec import NAMES\n")
    (pkg / "high" / "__init__.py").write_text("from ..low import helper\nfrom . import spec\n")
    (pkg / "high" / "spec.py").write_text("import os\n")
    graph = import_graph(pkg)
    assert graph["pkg.low"] == {"pkg.high", "pkg.high.spec"}
    assert graph["pkg.high"] == {"pkg.low", "pkg.high.spec"}  # not pkg itself: it is already running
    assert cycles(graph) == [frozenset({"pkg.low", "pkg.high"})]


def test_cycles_are_found():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [frozenset("abc")]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle():
    found = [sorted(c) for c in cycles(import_graph())]
    assert not found, f"import cycles between modules of torchphong: {found}"
