"""The course kit's old names: deprecated aliases (labkit 0.8 removes them) that still give the same modules.

Issue 17 moved the course kit into labkit/course/; issue 23 put it behind one door: a notebook needs
only ``from labkit.course import checks`` (and ``cache``). ``labkit.coursekit``, ``labkit.cache``,
``labkit.checks`` and ``labkit.course.coursekit.exercise`` still work for one release: each warns
(DeprecationWarning, naming the new path) and is the very same object, not a copy. Nothing in
labkit, its tests or its notebooks uses them any more.
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import nbformat
import pytest

import labkit
from labkit import course

REPO = Path(__file__).resolve().parents[1]
CHECK_MODULES = ("common", "env", "oracle", "demos", "embedding", "stacking", "language", "experiment", "generalization",
                 "guard", "kinds", "fallback")
#: old module -> the module it is now
MOVED = {"labkit.coursekit": "labkit.course.coursekit", "labkit.cache": "labkit.course.cache",
         "labkit.checks": "labkit.course.checks"}
#: Where the old names may still be written: the aliases themselves, labkit's own __getattr__, this test.
ALIAS_FILES = {REPO / "labkit" / "coursekit.py", REPO / "labkit" / "cache.py", REPO / "labkit" / "checks.py",
               REPO / "tests" / "test_course_aliases.py"}


def forget(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Make the next import of module ``name`` a first one (its alias module runs again, and warns); undone after the test."""
    monkeypatch.delitem(sys.modules, name, raising=False)
    parent, _, child = name.rpartition(".")
    if parent in sys.modules and child in vars(sys.modules[parent]):  # vars(): getattr would ask labkit's __getattr__
        monkeypatch.delattr(sys.modules[parent], child)


@pytest.mark.parametrize("old, new", [*MOVED.items(),
                                      *[(f"labkit.checks.{m}", f"labkit.course.checks.{m}") for m in CHECK_MODULES]])
def test_old_path_warns_and_is_the_new_module(old: str, new: str, monkeypatch: pytest.MonkeyPatch) -> None:
    package = ".".join(old.split(".")[:2])
    for name in (package, old):
        forget(name, monkeypatch)
    with pytest.warns(DeprecationWarning, match=rf"{package}.*labkit 0\.8.*{MOVED[package]}"):
        module = importlib.import_module(old)
    assert module is importlib.import_module(new)


def test_labkit_checks_as_an_attribute_warns(monkeypatch: pytest.MonkeyPatch) -> None:
    """``import labkit; labkit.checks`` (labkit's __getattr__) warns too, and is the same package."""
    forget("labkit.checks", monkeypatch)
    with pytest.warns(DeprecationWarning, match=r"labkit\.checks.*labkit\.course\.checks"):
        checks = labkit.checks
    assert checks is course.checks


def test_coursekit_exercise_is_the_checks_one() -> None:
    from labkit.course import checks, coursekit

    with pytest.warns(DeprecationWarning, match=r"labkit\.course\.checks\.exercise"):
        old = coursekit.exercise
    assert old is checks.exercise
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        coursekit.nothing  # noqa: B018 - the module's __getattr__ still refuses other names


def test_the_names_the_readme_used(monkeypatch: pytest.MonkeyPatch) -> None:
    """What labkit 0.4–0.6 notebooks wrote still works, warning, on the same objects."""
    for name in MOVED:
        forget(name, monkeypatch)
    with pytest.warns(DeprecationWarning) as caught:
        from labkit import cache, checks, coursekit
        from labkit.checks.common import CheckFailed

    assert {str(w.message).split()[0] for w in caught} == set(MOVED)
    assert cache.cached_train is course.cache.cached_train
    assert cache.CLEAR_MARGIN == course.cache.CLEAR_MARGIN
    assert coursekit.configure_nbgrader is course.coursekit.configure_nbgrader
    assert checks.CheckFailed is course.checks.CheckFailed is CheckFailed
    assert checks.check_release_rule is course.checks.check_release_rule


def test_an_old_submodule_imported_first_is_not_a_second_copy() -> None:
    """``import labkit.checks.env`` in a fresh interpreter, before anything else: still one module, one warning."""
    code = ("import sys, warnings\n"
            "with warnings.catch_warnings(record=True) as caught:\n"
            "    warnings.simplefilter('always')\n"
            "    import labkit.checks.env as old, labkit.course.checks.env as new\n"
            "assert old is new; assert sys.modules['labkit.checks'] is sys.modules['labkit.course.checks']\n"
            "deprecated = [w for w in caught if issubclass(w.category, DeprecationWarning) and 'labkit' in str(w.message)]\n"
            "assert len(deprecated) == 1, [str(w.message) for w in deprecated]\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_the_new_paths_import_without_a_warning() -> None:
    code = ("import warnings; warnings.simplefilter('error', DeprecationWarning)\n"
            "import labkit\n"
            "from labkit.course import cache, checks, coursekit\n"
            "assert checks.exercise and checks.check_release_rule and cache.cached_train and coursekit.sync_check\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]


def test_package_root_is_the_checkout() -> None:
    assert (course.coursekit.PACKAGE_ROOT / "labkit" / "__init__.py").exists()
    assert course.cache.data_dir() == course.coursekit.PACKAGE_ROOT / "data"


# --------------------------------------------------------------------------- nothing uses the old names


def old_names_used(source: str) -> list[str]:
    """The deprecated names a piece of Python code imports or reads (docstrings and comments are prose: not read)."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.module:
            if node.module == "labkit":
                found += [f"labkit.{a.name}" for a in node.names if f"labkit.{a.name}" in MOVED]
            elif any(node.module == old or node.module.startswith(old + ".") for old in MOVED):
                found.append(node.module)
            elif node.module == "labkit.course.coursekit" and any(a.name == "exercise" for a in node.names):
                found.append("labkit.course.coursekit.exercise")
        elif isinstance(node, ast.Import):
            found += [a.name for a in node.names if any(a.name == old or a.name.startswith(old + ".") for old in MOVED)]
        elif isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
            if node.value.id == "labkit" and f"labkit.{node.attr}" in MOVED:
                found.append(f"labkit.{node.attr}")
            elif node.value.id == "coursekit" and node.attr == "exercise":
                found.append("coursekit.exercise")
    return found


def notebook_code(path: Path) -> str:
    """A notebook's code cells as one module (IPython's % and ! lines left out)."""
    cells = [c.source for c in nbformat.read(path, as_version=4).cells if c.cell_type == "code"]
    return "\n".join(line for cell in cells for line in cell.splitlines() if not line.lstrip().startswith(("%", "!")))


def test_the_old_name_finder_finds_them() -> None:
    """The scan below can fail: each way of writing an old name is seen, prose is not."""
    code = ('"""labkit.checks in prose"""\nimport labkit.cache\nfrom labkit import checks\n'
            "from labkit.coursekit import sync_check\nx = labkit.coursekit\ny = coursekit.exercise(f, g)\n"
            "from labkit.course.coursekit import exercise\n")
    assert sorted(old_names_used(code)) == sorted(["labkit.cache", "labkit.checks", "labkit.coursekit", "labkit.coursekit",
                                                   "coursekit.exercise", "labkit.course.coursekit.exercise"])


@pytest.mark.parametrize("path", sorted({*REPO.glob("labkit/**/*.py"), *REPO.glob("tests/*.py"), REPO / "conftest.py",
                                         *REPO.glob("benchmarks/*.py")} - ALIAS_FILES),
                         ids=lambda p: str(p.relative_to(REPO)))
def test_no_code_uses_the_old_names(path: Path) -> None:
    assert old_names_used(path.read_text(encoding="utf-8")) == []


@pytest.mark.parametrize("path", sorted([*REPO.glob("solutions/[0-9][0-9]_*.ipynb"), *REPO.glob("notebooks/[0-9][0-9]_*.ipynb")]),
                         ids=lambda p: str(p.relative_to(REPO)))
def test_no_notebook_uses_the_old_names(path: Path) -> None:
    """Nor shows a deprecation warning among its stored outputs."""
    assert old_names_used(notebook_code(path)) == []
    nb = nbformat.read(path, as_version=4)
    warned = [o.get("text", "") for c in nb.cells for o in c.get("outputs", [])
              if o.get("name") == "stderr" and "DeprecationWarning" in o.get("text", "")]
    assert warned == []


def test_the_instructors_guide_names_the_new_paths() -> None:
    guide = (REPO / "docs" / "instructors.md").read_text(encoding="utf-8")
    assert "coursekit.exercise" not in guide and "checks.exercise(my_x" in guide
    assert "from labkit.course.coursekit import configure_nbgrader" in guide

