"""labkit's imports: no circle among its modules, every import put off into a function says why,
and the collection path stays torch-free.

Why: a circle of imports works only while one of its edges sits inside a function, and breaks the
day someone hoists that one (``oracle.run_episode`` imported ``evaluation.rollout`` while
``evaluation`` imported ``oracle.waypoint``). An import inside a function with no reason next to
it is either such a circle being hidden or a cost being saved that no one can check. The graph is
read from the source with :mod:`ast`, not by importing, so it sees the imports inside functions
too, and every module under ``labkit/`` (``labkit/course/`` included).
"""

from __future__ import annotations

import ast
import io
import subprocess
import sys
import tokenize
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "labkit"
#: Third-party packages whose import inside a function must say why, like a labkit module's.
HEAVY_PACKAGES = ("torch", "nbformat", "ipywidgets", "matplotlib")
#: Modules a collection worker imports, and the torch-free ones beside them (a folder's reader, failure
#: analysis, success statistics): none of them may pull torch in (about 450 MiB per worker).
TORCH_FREE = ("labkit", "labkit.env", "labkit.rollouts", "labkit.oracle", "labkit.episodes", "labkit.catalog",
              "labkit.tasks", "labkit.kinematics", "labkit.assets", "labkit.atomic", "labkit.demos", "labkit.shards",
              "labkit.demofolder", "labkit.failures", "labkit.stats", "labkit.folderlock")
SUBPROCESS_TIMEOUT_S = 120


@dataclass(frozen=True)
class Import:
    """One import statement of a labkit module, resolved to what it imports."""

    module: str  # the importer
    target: str  # the labkit module imported, or a third-party top-level name
    line: int
    in_function: bool
    commented: bool  # a why-comment on its line, or on the line above it or above its run of imports

    def where(self) -> str:
        return f"{self.module.replace('.', '/')}.py:{self.line}"


def module_name(path: Path, root: Path = PACKAGE) -> str:
    """``labkit/course/cache.py`` -> ``labkit.course.cache``; a package's ``__init__.py`` -> the package."""
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def package_modules(root: Path = PACKAGE) -> dict[str, Path]:
    """Every module under ``root``, by name."""
    return {module_name(path, root): path for path in sorted(root.rglob("*.py"))}


def comment_lines(source: str) -> set[int]:
    """Lines that hold a comment with words in it (not only ``noqa`` or ``type: ignore``)."""
    lines = set()
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            text = token.string.lstrip("#").strip()
            for marker in ("noqa", "type: ignore", "pragma"):
                text = text.split(marker)[0].strip()
            if any(c.isalpha() for c in text):
                lines.add(token.start[0])
    return lines


def _resolve(node: ast.Import | ast.ImportFrom, importer: str, is_package: bool, known: set[str]) -> list[str]:
    """What a statement imports: labkit module names where it imports labkit, else top-level names."""
    if isinstance(node, ast.Import):
        return [alias.name if alias.name in known else alias.name.split(".")[0] for alias in node.names]
    base = node.module or ""
    if node.level:  # relative: from the importer's package, one level up per extra dot
        package = importer.split(".") if is_package else importer.split(".")[:-1]
        package = package[: len(package) - (node.level - 1)]
        base = ".".join(package + ([base] if base else []))
    if base not in known:
        return [base.split(".")[0]]
    return sorted({f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base for alias in node.names})


def _literal_import_module(node: ast.AST) -> str | None:
    """``importlib.import_module("labkit.x")`` (what the alias modules run at import time) -> its name."""
    if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "import_module"
            and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
        return node.args[0].value
    return None


def module_imports(name: str, path: Path, known: set[str]) -> list[Import]:
    """Every import of one module: at its top, inside functions, and literal ``import_module`` calls that
    run when it is imported (the alias modules'). Imports under ``if TYPE_CHECKING:`` never run: left out."""
    source = path.read_text(encoding="utf-8")
    tree = ast.parse(source, str(path))
    said_once = states_why_it_defers(ast.get_docstring(tree))
    comments = comment_lines(source)
    lines = source.splitlines()
    is_package = path.name == "__init__.py"
    found: list[Import] = []

    def own_comment(statement: ast.stmt) -> bool:
        if any(line in comments for line in range(statement.lineno, statement.end_lineno + 1)):
            return True
        above = statement.lineno - 1
        return above in comments and lines[above - 1].lstrip().startswith("#")

    def visit(body: list[ast.stmt], in_function: bool) -> None:
        previous, group_commented = None, False
        for statement in body:
            if isinstance(statement, (ast.Import, ast.ImportFrom)):
                in_group = isinstance(previous, (ast.Import, ast.ImportFrom))  # only blank lines between
                group_commented = own_comment(statement) or (in_group and group_commented)
                for target in _resolve(statement, name, is_package, known):
                    found.append(Import(name, target, statement.lineno, in_function,
                                        group_commented or (in_function and said_once)))
            elif isinstance(statement, ast.If) and _is_type_checking(statement.test):
                visit(statement.orelse, in_function)
            else:
                nested = in_function or isinstance(statement, (ast.FunctionDef, ast.AsyncFunctionDef))
                for _, value in ast.iter_fields(statement):
                    values = value if isinstance(value, list) else [value]
                    if values and isinstance(values[0], ast.stmt):
                        visit(values, nested)
                    elif values and isinstance(values[0], (ast.excepthandler, ast.match_case)):
                        for clause in values:
                            visit(clause.body, nested)
                    elif not in_function:
                        for node in values:
                            for call in _calls_outside_functions(node):
                                target = _literal_import_module(call)
                                if target is not None:
                                    found.append(Import(name, target, call.lineno, False, True))
            previous = statement

    visit(tree.body, False)
    return found


#: How a module's docstring says once why its functions import what they import (``__main__``'s
#: commands: torch only for those that need it), instead of one comment per import.
DEFERRED_IMPORTS_PARAGRAPH = "Imports inside functions:"


def states_why_it_defers(docstring: str | None) -> bool:
    """Whether a module's docstring has a paragraph that starts with :data:`DEFERRED_IMPORTS_PARAGRAPH` and says why."""
    paragraphs = (docstring or "").split("\n\n")
    return any(part.strip().startswith(DEFERRED_IMPORTS_PARAGRAPH)
               and any(c.isalpha() for c in part.strip()[len(DEFERRED_IMPORTS_PARAGRAPH):]) for part in paragraphs)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _calls_outside_functions(node: object):
    """The calls under ``node`` that run when it does (not those of a lambda defined there)."""
    if not isinstance(node, ast.AST) or isinstance(node, ast.Lambda):
        return
    if isinstance(node, ast.Call):
        yield node
    for child in ast.iter_child_nodes(node):
        yield from _calls_outside_functions(child)


def import_graph(root: Path = PACKAGE) -> dict[str, list[Import]]:
    """Each labkit module -> its imports of other labkit modules (top-level and inside functions)."""
    modules = package_modules(root)
    known = set(modules)
    return {name: [i for i in module_imports(name, path, known) if i.target in known and i.target != name]
            for name, path in modules.items()}


def cycles(graph: dict[str, list[Import]]) -> list[list[Import]]:
    """One circle of imports per strongly connected group of modules, as the imports that close it."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[list[str]] = []

    def connect(node: str) -> None:  # Tarjan's algorithm
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for edge in graph.get(node, []):
            if edge.target not in index:
                connect(edge.target)
                low[node] = min(low[node], low[edge.target])
            elif edge.target in on_stack:
                low[node] = min(low[node], index[edge.target])
        if low[node] == index[node]:
            group = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                group.append(member)
                if member == node:
                    break
            if len(group) > 1:
                groups.append(group)

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10 * len(graph) + 100))
    for node in sorted(graph):
        if node not in index:
            connect(node)
    return [_one_circle(graph, sorted(group)) for group in groups]


def _one_circle(graph: dict[str, list[Import]], group: list[str]) -> list[Import]:
    """A shortest path of imports from the group's first module back to itself, inside the group."""
    members, start = set(group), group[0]
    paths: dict[str, list[Import]] = {start: []}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for edge in graph[node]:
                if edge.target == start:
                    return paths[node] + [edge]
                if edge.target in members and edge.target not in paths:
                    paths[edge.target] = paths[node] + [edge]
                    following.append(edge.target)
        frontier = following
    raise AssertionError(f"no circle in the group {group}")  # Tarjan's groups always hold one


def describe(circle: list[Import]) -> str:
    steps = [f"{e.module} -> {e.target} ({e.where()}{', in a function' if e.in_function else ''})" for e in circle]
    return "; ".join(steps)


# --------------------------------------------------------------------------- the tests


def test_no_labkit_module_imports_itself_in_a_circle():
    found = cycles(import_graph())
    assert not found, "import circles:\n" + "\n".join(describe(c) for c in found)


def test_the_walk_sees_every_module_and_the_imports_inside_functions():
    graph = import_graph()
    assert {"labkit", "labkit.rollouts", "labkit.course.checks", "labkit.course.checks.env"} <= set(graph)
    assert any(e.target == "labkit.rollouts" and not e.in_function for e in graph["labkit.oracle"])
    assert any(e.in_function for edges in graph.values() for e in edges)


def test_an_import_module_call_at_import_time_is_an_edge(tmp_path):
    """An alias module's ``sys.modules[__name__] = importlib.import_module("labkit.b")`` imports labkit.b."""
    root = tmp_path / "labkit"
    root.mkdir()
    (root / "__init__.py").write_text("")
    (root / "b.py").write_text("")
    (root / "alias.py").write_text('import importlib\nimport sys\n\nsys.modules[__name__] = importlib.import_module("labkit.b")\n')
    assert [e.target for e in import_graph(root)["labkit.alias"]] == ["labkit.b"]


def test_a_circle_is_found_and_named(tmp_path):
    """The check can fail: a planted circle, one edge inside a function, is reported with its lines."""
    root = tmp_path / "labkit"
    (root / "sub").mkdir(parents=True)
    (root / "__init__.py").write_text("")
    (root / "a.py").write_text("from labkit import b\n")
    (root / "b.py").write_text("import numpy\nfrom labkit.sub import c\n")
    (root / "sub" / "__init__.py").write_text("")
    (root / "sub" / "c.py").write_text("def f():\n    from ..a import x  # planted\n    return x\n")
    (root / "d.py").write_text("from labkit import a\n")  # leads into the circle, is not in it
    found = cycles(import_graph(root))
    assert len(found) == 1
    assert [e.module for e in found[0]] == ["labkit.a", "labkit.b", "labkit.sub.c"]
    text = describe(found[0])
    assert "labkit.sub.c -> labkit.a (labkit/sub/c.py:2, in a function)" in text


def deferred_imports(root: Path = PACKAGE) -> list[Import]:
    """Imports inside functions of a labkit module or of :data:`HEAVY_PACKAGES`."""
    modules = package_modules(root)
    known = set(modules)
    return [i for name, path in modules.items() for i in module_imports(name, path, known)
            if i.in_function and (i.target in known or i.target in HEAVY_PACKAGES)]


def test_every_import_inside_a_function_says_why():
    """e.g. ``from labkit.devices import resolve_device  # torch only when a device is asked for``."""
    silent = sorted({(i.where(), i.target) for i in deferred_imports() if not i.commented})
    assert not silent, ("imports inside functions without a comment saying why (on the line or the line above; "
                        "hoist them to the top where nothing is gained by waiting):\n"
                        + "\n".join(f"{where}: {target}" for where, target in silent))


def test_the_why_check_reads_comments_where_they_are(tmp_path):
    root = tmp_path / "labkit"
    root.mkdir()
    (root / "__init__.py").write_text("")
    (root / "m.py").write_text(
        "def silent():\n    import torch\n\n"
        "def same_line():\n    import torch  # torch only here: importing m stays light\n\n"
        "def above():\n    # the group's reason\n    import torch\n\n    from labkit import m\n    x = 1\n    import nbformat\n\n"
        "def noqa_only():\n    import matplotlib  # noqa: F401\n\n"
        "def not_heavy():\n    import json\n")
    found = {(i.line, i.target): i.commented for i in deferred_imports(root)}
    assert found == {(2, "torch"): False, (5, "torch"): True, (9, "torch"): True, (11, "labkit.m"): True,
                     (13, "nbformat"): False, (16, "matplotlib"): False}
    (root / "once.py").write_text('"""A module.\n\nImports inside functions: torch only where it is used.\n"""\n\n'
                                  "def f():\n    import torch\n")
    (root / "empty.py").write_text('"""Imports inside functions:\n"""\n\ndef f():\n    import torch\n')
    said = {i.module: i.commented for i in deferred_imports(root) if i.module in ("labkit.once", "labkit.empty")}
    assert said == {"labkit.once": True, "labkit.empty": False}  # once, in the docstring, with a reason


@pytest.mark.parametrize("module", TORCH_FREE)
def test_the_collection_path_imports_no_torch(module):
    """A collection worker imports labkit.episodes (and so these): none may pull torch in."""
    code = f"import sys, {module}\nheavy = [m for m in ('torch', 'torchvision') if m in sys.modules]\nassert not heavy, heavy\n"
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                          timeout=SUBPROCESS_TIMEOUT_S)
    assert done.returncode == 0, done.stderr[-2000:]
