"""No import cycle among the project's modules (issue 52).

The graph is read from the source with `ast`, importing nothing. An edge is every import a module
writes, at the top or inside a function (a lazy import is still a dependency, only a later one);
those under `if TYPE_CHECKING:` are left out, as they never run. `from package import name` is an
edge to the submodule `package.name` where one exists, else to the package. Importing `a.b.c` runs
`a/__init__` and `a/b/__init__` first, so such an import is also an edge to each of those packages,
but not to the importing module's own packages: Python has started them before the module itself.
A package `__init__` that imports nothing therefore closes no cycle.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
# pyproject.toml's packages (client/ builds service.client from these same files, and holds none).
PACKAGES = ("service", "model_export", "vitapes_bundle", "bench")
GENERATED = ("_pb2.py", "_pb2_grpc.py")  # grpcio-tools' output imports only protobuf

Graph = dict[str, dict[str, list[str]]]  # module -> imported module -> ["file:line (how)", ...]


def modules(root: Path, packages: tuple[str, ...]) -> dict[str, Path]:
    """Every module of the packages by its dotted name; a package is named by its __init__.py."""
    found = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            if path.name.endswith(GENERATED):
                continue
            parts = path.relative_to(root).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def run_time_imports(tree: ast.AST) -> Iterator[ast.Import | ast.ImportFrom]:
    """Every import statement that can run, at any depth; an `if TYPE_CHECKING:` body is skipped,
    its `else:` kept."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        elif isinstance(node, ast.If) and _is_type_checking(node.test):
            stack.extend(node.orelse)
        else:
            stack.extend(ast.iter_child_nodes(node))


class _Resolver:
    """Turns the names an import writes into the project's modules it runs."""

    def __init__(self, known: dict[str, Path]) -> None:
        self.known = known

    def module(self, dotted: str) -> str | None:
        """The longest prefix of `dotted` that is a project module (`import a.b.c` of a.b.c's attribute
        cannot happen, but `from a.b import c` of a function c can), or None outside the project."""
        parts = dotted.split(".")
        for end in range(len(parts), 0, -1):
            if ".".join(parts[:end]) in self.known:
                return ".".join(parts[:end])
        return None

    def base(self, source: str, node: ast.ImportFrom) -> str:
        """The absolute module name of `from X import ...`, relative ones resolved against `source`."""
        if node.level == 0:
            return node.module or ""
        package = source if self.known[source].name == "__init__.py" else source.rpartition(".")[0]
        for _ in range(node.level - 1):
            package = package.rpartition(".")[0]
        return f"{package}.{node.module}" if node.module else package

    def targets(self, source: str, node: ast.Import | ast.ImportFrom) -> Iterator[str]:
        """The modules an import statement names (before their packages are added)."""
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        else:
            base = self.base(source, node)
            names = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in self.known else base for alias in node.names]
        for name in names:
            found = self.module(name)
            if found is not None:
                yield found


def _packages_run(source: str, target: str, known: dict[str, Path]) -> Iterator[str]:
    """The packages that importing `target` from `source` runs first: its ancestors with an __init__.py
    (a namespace package runs nothing), less the source's own (already started, or the source itself)."""
    own = source.split(".")
    parts = target.split(".")
    for end in range(1, len(parts)):
        if parts[:end] != own[:end] and ".".join(parts[:end]) in known:
            yield ".".join(parts[:end])


def import_graph(root: Path, packages: tuple[str, ...]) -> Graph:
    """The edges between the project's modules, each with where it is written."""
    known = modules(root, packages)
    resolver = _Resolver(known)
    graph: Graph = {name: {} for name in known}
    for source, path in known.items():
        where = path.relative_to(root).as_posix()
        for node in run_time_imports(ast.parse(path.read_text(), str(path))):
            for target in sorted(set(resolver.targets(source, node))):
                if target != source:
                    _add(graph[source], target, f"{where}:{node.lineno}")
                for package in _packages_run(source, target, known):
                    _add(graph[source], package, f"{where}:{node.lineno} (importing {target} runs {package} first)")
    return graph


def _add(edges: dict[str, list[str]], target: str, place: str) -> None:
    places = edges.setdefault(target, [])
    if place not in places:  # `from p.e import a, b` names p.e's package once
        places.append(place)


def cycles(graph: Graph) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's, iterative), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = _pop_component(stack, on_stack, node)
                    if len(component) > 1:
                        found.append(sorted(component))
            elif child not in index:
                index[child] = low[child] = len(index)
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(graph[child]))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])
    return sorted(found)


def _pop_component(stack: list[str], on_stack: set[str], root: str) -> list[str]:
    component = []
    while True:
        member = stack.pop()
        on_stack.discard(member)
        component.append(member)
        if member == root:
            return component


def describe(graph: Graph, component: list[str]) -> str:
    """A cycle's modules and each of the edges between them, with the file and line that write it."""
    members = set(component)
    lines = [f"import cycle among {', '.join(component)}:"]
    for source in component:
        for target, places in sorted(graph[source].items()):
            if target in members:
                lines += [f"  {source} -> {target}  {place}" for place in places]
    return "\n".join(lines)


def test_no_import_cycle_among_the_projects_modules() -> None:
    """A cycle is fixed by design (a leaf module both sides import, or a function moved to where it
    belongs), never by hiding the import under TYPE_CHECKING or importlib."""
    graph = import_graph(ROOT, PACKAGES)
    assert {"service.settings", "service.client.embed_dataset"} <= graph.keys(), "the walk found no modules"
    found = cycles(graph)
    assert not found, "\n\n".join(describe(graph, component) for component in found)


def _write(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)


@pytest.mark.parametrize(
    ("files", "expected"),
    [
        # a lazy import inside a function closes a cycle; one under TYPE_CHECKING does not
        ({"p/a.py": "import p.b\n", "p/b.py": "def f():\n    from p import a\n"}, [["p.a", "p.b"]]),
        ({"p/a.py": "import p.b\n", "p/b.py": "import typing\nif typing.TYPE_CHECKING:\n    import p.a\n"}, []),
        (
            {"p/a.py": "import p.b\n", "p/b.py": "if TYPE_CHECKING:\n    pass\nelse:\n    import p.a\n"},
            [["p.a", "p.b"]],
        ),
        # importing a submodule runs its package's __init__, which imports the importer back
        (
            {"p/s.py": "def f():\n    from p.e import r\n", "p/e/__init__.py": "from p.e.sel import x\n"}
            | {"p/e/r.py": "", "p/e/sel.py": "from p.s import y\n"},
            [["p.e", "p.e.sel", "p.s"]],
        ),
        # the same with an __init__ that imports nothing, and a package importing its own submodules
        ({"p/s.py": "from p.e import r\n", "p/e/__init__.py": "", "p/e/r.py": "import p.s\n"}, [["p.e.r", "p.s"]]),
        ({"p/e/__init__.py": "from .sel import x\n", "p/e/sel.py": "from . import base\n", "p/e/base.py": ""}, []),
        # a folder without __init__.py (a namespace package) is no module
        ({"p/a.py": "from p.n import b\n", "p/n/b.py": "import p.a\n"}, [["p.a", "p.n.b"]]),
    ],
)
def test_the_graph_counts_what_runs(tmp_path: Path, files: dict[str, str], expected: list[list[str]]) -> None:
    _write(tmp_path, files)
    assert cycles(import_graph(tmp_path, ("p",))) == expected
