"""The architecture rules of docs/architecture.md, checked on the source tree.

* no import cycle among the modules of guidance/, adapters/, sitl/;
* nothing in guidance/, adapters/, sitl/ or bench/ imports ``tests``;
* no module-level ``def main(`` in the shipped packages but guidance/app/cli.py.

Every import statement counts, also one inside a function, and so does
``importlib.import_module("literal")``: lazy imports are how cycles hide. An edge goes
to the module named: ``from a.b import c`` goes to ``a.b.c`` if that is a module, else
to ``a.b``. A file that calls ``import_module`` on a variable (a lazy registry, as in
guidance/app/cli.py) also gets an edge to every string constant in it that names a module.
(grimp follows neither kind of ``import_module``, hence this short graph.)
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ("guidance", "adapters", "sitl")
THE_MAIN = "guidance.app.cli"


def module_files(root: Path, packages: tuple[str, ...]) -> dict[str, Path]:
    """Dotted module name -> file, for every .py file of the packages under ``root``."""
    found = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def imports(module: str, path: Path) -> Iterator[tuple[str, list[str]]]:
    """(module named, names imported from it) for every import in the file, at any depth.

    ``import a.b`` and ``importlib.import_module("a.b")`` give ("a.b", []); ``from .b import
    c, d`` in package ``a`` gives ("a.b", ["c", "d"]).
    """
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, []
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            yield ".".join([*base, *([node.module] if node.module else [])]), [a.name for a in node.names]
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and "import_module" in (getattr(node.func, "attr", None), getattr(node.func, "id", None))):
            yield node.args[0].value, []


def registry_names(path: Path) -> set[str]:
    """Every string constant of a file that calls ``import_module`` on something other than a literal."""
    tree = ast.parse(path.read_text(), str(path))
    dynamic = any(isinstance(node, ast.Call) and node.args and not isinstance(node.args[0], ast.Constant)
                  and "import_module" in (getattr(node.func, "attr", None), getattr(node.func, "id", None))
                  for node in ast.walk(tree))
    if not dynamic:
        return set()
    return {node.value for node in ast.walk(tree) if isinstance(node, ast.Constant) and isinstance(node.value, str)}


def import_graph(root: Path, packages: tuple[str, ...]) -> dict[str, set[str]]:
    """Module -> the modules of ``packages`` it imports (the edge rule is in the module docstring)."""
    files = module_files(root, packages)
    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        edges = graph.setdefault(module, set())
        edges.update(name for name in registry_names(path) if name in files and name != module)
        for named, names in imports(module, path):
            for target in [f"{named}.{n}" if f"{named}.{n}" in files else named for n in names] or [named]:
                while target and target not in files:  # ``import a.b.c`` of an outside or missing name
                    target = target.rpartition(".")[0]
                if target and target != module:
                    edges.add(target)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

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
    return sorted(found)


# ----------------------------------------------------------------------------- the rules
def test_no_import_cycle_in_the_shipped_packages() -> None:
    graph = import_graph(ROOT, SHIPPED)
    assert len(graph) > 30 and {"sitl.cli", "adapters.cli", "guidance.app.up"} <= graph[THE_MAIN]  # its registry
    assert cycles(graph) == []


def test_nothing_shipped_and_no_benchmark_imports_tests() -> None:
    offenders = sorted(f"{module} imports {named}"
                       for module, path in module_files(ROOT, (*SHIPPED, "bench")).items()
                       for named, _ in imports(module, path) if named == "tests" or named.startswith("tests."))
    assert offenders == []


def test_one_main_in_the_shipped_packages() -> None:
    mains = sorted(module for module, path in module_files(ROOT, SHIPPED).items()
                   if any(isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name == "main"
                          for node in ast.parse(path.read_text()).body))
    assert mains == [THE_MAIN]


# ----------------------------------------------------------------------------- the checker can fail
def _package(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_cycle_finder_sees_a_cycle_hidden_in_lazy_imports(tmp_path: Path) -> None:
    _package(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a.py": "def f():\n    from pkg import b\n    return b\n",  # a function-level import
        "pkg/b.py": "import importlib\n\ndef g():\n    return importlib.import_module('pkg.c')\n",
        "pkg/c.py": "from .a import f\n",  # relative, naming a function: the edge goes to pkg.a
        "pkg/d.py": "import pkg.c\n",  # into the cycle, not part of it
        # a lazy registry whose command module imports the registry back
        "pkg/cli.py": "import importlib\nREG = {'go': 'pkg.go'}\n\ndef main(c):\n    importlib.import_module(REG[c])\n",
        "pkg/go.py": "def run():\n    from pkg.cli import main\n",
    })
    graph = import_graph(tmp_path, ("pkg",))
    assert graph["pkg.a"] == {"pkg.b"} and graph["pkg.b"] == {"pkg.c"} and graph["pkg.c"] == {"pkg.a"}
    assert graph["pkg.cli"] == {"pkg.go"} and graph["pkg.go"] == {"pkg.cli"}
    assert cycles(graph) == [["pkg.a", "pkg.b", "pkg.c"], ["pkg.cli", "pkg.go"]]


def test_the_cycle_finder_passes_a_tree_without_one(tmp_path: Path) -> None:
    _package(tmp_path, {
        "pkg/__init__.py": "from pkg.sub import x\n",
        "pkg/sub/__init__.py": "",
        "pkg/sub/x.py": "import os\nfrom pkg.sub import y\n",
        "pkg/sub/y.py": "from .. import z\n",
        "pkg/z.py": "import numpy\n",
    })
    graph = import_graph(tmp_path, ("pkg",))
    assert graph["pkg"] == {"pkg.sub.x"} and graph["pkg.sub.x"] == {"pkg.sub.y"} and graph["pkg.sub.y"] == {"pkg.z"}
    assert cycles(graph) == []
