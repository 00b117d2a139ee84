"""The Gradescope autograder on every course notebook: full points, zero, and exactly one exercise's points.

Each notebook of ``solutions/`` is bundled (:func:`labkit.course.gradescope.build_bundle`) and
three submissions of it are graded by :func:`labkit.course.gradescope.grade`, what the bundle's
``run_autograder`` runs, in a folder laid out as Gradescope's: the instructor's answers (full
points on every test), the untouched student copy (0: every test fails, homework included) and a
copy with only its first answer filled in (exactly the points of that exercise's test, 0 for every
other). ``tests/test_grading_attacks.py`` grades attacks on notebook 01's untouched copy.

The kernels use the repository's own notebook cache (``data/cache``, or ``$LABKIT_NOTEBOOK_CACHE``
as set outside): with the cache the notebooks filled, nothing trains, as on Gradescope after
``setup.sh``. Every case runs a whole notebook, from seconds (01) to a minute or more (04-06 on a
warm cache); ``-k "01 or 03"`` picks the quick ones.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import nbformat
import pytest

from labkit.course import coursekit, gradescope

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "solutions").glob(coursekit.NOTEBOOK_PATTERN))
COPIES = ("instructor", "untouched", "partial")


def instructor(path: Path) -> nbformat.NotebookNode:
    """The instructor notebook with its nbgrader metadata (applied here, as tests/test_nbgrader.py does)."""
    nb = nbformat.read(path, as_version=4)
    coursekit.add_nbgrader_metadata(nb)
    return nb


def answer_cells(nb: nbformat.NotebookNode) -> list[nbformat.NotebookNode]:
    return [c for c in nb.cells if c.cell_type == "code" and c.metadata.get("nbgrader", {}).get("solution")]


def make_copy(nb: nbformat.NotebookNode, copy: str) -> nbformat.NotebookNode:
    """The submission: the instructor's answers, the untouched student copy, or it with the first answer filled in."""
    if copy == "instructor":
        return nb
    student = coursekit.student_notebook(nb)
    if copy == "partial":
        answer_cells(student)[0].source = answer_cells(nb)[0].source
    return student


@pytest.fixture(scope="module")
def bundled(tmp_path_factory):
    """notebook -> its bundle, unzipped (built once per notebook)."""
    made: dict[Path, Path] = {}

    def source(notebook: Path) -> Path:
        if notebook not in made:
            tmp = tmp_path_factory.mktemp(notebook.stem)
            bundle = gradescope.build_bundle([notebook], tmp / "autograder.zip", data_folders=())
            with zipfile.ZipFile(bundle) as archive:
                archive.extractall(tmp / "source")
            made[notebook] = tmp / "source"
        return made[notebook]

    return source


#: (notebook, copy) pairs graded: every notebook's three copies.
CASES = [(notebook, copy) for notebook in NOTEBOOKS for copy in COPIES]


@pytest.mark.parametrize("notebook, copy", CASES, ids=[f"{n.stem}-{c}" for n, c in CASES])
def test_grading_a_course_notebook(notebook, copy, bundled, tmp_path, monkeypatch):
    # the kernels import this checkout's labkit, whose data/ holds the cache the notebooks filled
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    nb = instructor(notebook)
    (tmp_path / "source").symlink_to(bundled(notebook), target_is_directory=True)
    (tmp_path / "submission").mkdir()
    nbformat.write(make_copy(nb, copy), tmp_path / "submission" / notebook.name)

    data = gradescope.grade(tmp_path)

    tests = data["tests"]
    said = "\n".join(f"{t['name']}: {t['score']}/{t['max_score']} {t['output'][:300]}" for t in tests)
    total = sum(t["max_score"] for t in tests)
    assert tests and total > 0 and data["output"].startswith(f"{notebook.name}: graded"), said
    first = answer_cells(nb)[0].metadata["nbgrader"]["grade_id"]
    if copy == "instructor":
        assert all(t["status"] == "passed" for t in tests) and data["score"] == total, said
    elif copy == "untouched":
        assert data["score"] == 0 and all(t["status"] == "failed" for t in tests), said
    else:
        mine = [t for t in tests if t["name"].split(": ", 1)[1].removesuffix(" (hidden tests)") == first]
        others = [t for t in tests if t not in mine]
        assert mine and all(t["status"] == "passed" for t in mine), said
        assert all(t["score"] == 0 for t in others), said
        assert data["score"] == sum(t["max_score"] for t in mine) > 0, said
    for test in tests:
        if test["visibility"] == gradescope.HIDDEN_VISIBILITY:
            assert "\n" not in test["output"] and "BEGIN HIDDEN" not in test["output"], test
