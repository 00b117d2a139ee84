"""The course with the real nbgrader: ``generate_assignment`` accepts solutions/, ``autograde`` scores.

A course directory in tmp holds one assignment per notebook, ``source/NN_name/NN_name.ipynb``: the
instructor notebook with the nbgrader metadata :func:`labkit.course.coursekit.add_nbgrader_metadata`
writes (applied here in memory, so the test does not depend on the committed solutions being
regenerated). Autograding executes notebooks, so only notebook 01 (about 20 s for three
submissions) is autograded; 04-06 train models for minutes.
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import nbformat
import pytest

from labkit.course import coursekit

pytest.importorskip("nbgrader", reason="nbgrader is not installed (requirements.txt pins it)")

REPO = Path(__file__).resolve().parents[1]
COURSE = sorted((REPO / "solutions").glob(coursekit.NOTEBOOK_PATTERN))
COURSE_ID = "labkit"
#: The notebook autograded end to end: the quickest to run.
AUTOGRADED = "01_build_the_env"
#: Keys nbgrader adds to a cell's ``metadata.nbgrader`` in its release only: a checksum of the
#: cell and the cell's type, which it checks a submission against. labkit's copy has neither.
RELEASE_ONLY_KEYS = ("checksum", "cell_type")

CONFIG = """\
from labkit.course.coursekit import configure_nbgrader

c = get_config()
c.CourseDirectory.root = {root!r}
c.CourseDirectory.course_id = {course_id!r}
c.CourseDirectory.db_url = {db_url!r}
configure_nbgrader(c)
"""


def instructor_notebook(path: Path) -> nbformat.NotebookNode:
    """A solutions notebook with the nbgrader metadata that `python -m labkit notebooks` writes."""
    nb = nbformat.read(path, as_version=4)
    coursekit.add_nbgrader_metadata(nb)
    return nb


def db_url(root: Path) -> str:
    """The course's gradebook: an sqlite file in the test's tmp folder."""
    return f"sqlite:///{root / 'gradebook.sqlite'}"


def gradebook(root: Path) -> Any:
    """nbgrader's gradebook of the course at ``root``, to open with ``with``."""
    from nbgrader.api import Gradebook

    return Gradebook(db_url(root), COURSE_ID)


def nbgrader(root: Path, *args: str) -> str:
    """Run ``nbgrader ARGS`` in the course directory; fail on a non-zero exit or a logged error.

    nbgrader logs some failures (a config file that raises, a notebook it cannot convert) and
    goes on, so its log is checked too. This checkout's labkit is put first on the path, for the
    config file and for the kernels; nbgrader calls ``alembic`` by name, found next to Python.
    """
    env = coursekit.notebook_env()
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    done = subprocess.run([sys.executable, "-m", "nbgrader", *args], cwd=root, env=env,
                          capture_output=True, text=True, timeout=600)
    log = done.stdout + done.stderr
    assert done.returncode == 0, log[-4000:]
    assert "| ERROR]" not in log, log[-4000:]
    return log


@pytest.fixture(scope="module")
def course(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A course directory with every notebook of solutions/ as an assignment, generated."""
    root = tmp_path_factory.mktemp("course")
    (root / "nbgrader_config.py").write_text(CONFIG.format(root=str(root), course_id=COURSE_ID, db_url=db_url(root)))
    for path in COURSE:
        folder = root / "source" / path.stem
        folder.mkdir(parents=True)
        nbformat.write(instructor_notebook(path), folder / path.name)
    nbgrader(root, "generate_assignment", "*", "--force")
    return root


def test_the_course_has_notebooks() -> None:
    assert len(COURSE) == 8, [p.name for p in COURSE]


@pytest.mark.parametrize("path", COURSE, ids=lambda p: p.stem)
def test_generate_assignment_accepts_the_notebook(course: Path, path: Path) -> None:
    """The release exists and the gradebook holds every test cell with its points."""
    assert (course / "release" / path.stem / path.name).exists()
    roles = [meta for meta in coursekit.nbgrader_cell_metadata(instructor_notebook(path)) if meta]
    points = {meta["grade_id"]: meta["points"] for meta in roles if meta["grade"]}
    assert len(points) >= 3, points  # 2-4 exercises and the homework
    with gradebook(course) as gb:
        notebook = gb.find_notebook(path.stem, path.stem)
        assert {cell.name: cell.max_score for cell in notebook.grade_cells} == points
        assert {cell.name for cell in notebook.solution_cells} == {
            meta["grade_id"] for meta in roles if meta["solution"]}


def _normalised(nb: nbformat.NotebookNode) -> list[dict[str, Any]]:
    """Each cell's type, source and metadata, without :data:`RELEASE_ONLY_KEYS`."""
    cells = []
    for cell in nb.cells:
        metadata = dict(cell.metadata)
        if "nbgrader" in metadata:
            metadata["nbgrader"] = {key: value for key, value in metadata["nbgrader"].items()
                                    if key not in RELEASE_ONLY_KEYS}
        cells.append({"cell_type": cell.cell_type, "source": cell.source, "metadata": metadata,
                      "outputs": cell.get("outputs", [])})
    return cells


@pytest.mark.parametrize("path", COURSE, ids=lambda p: p.stem)
def test_release_is_labkits_student_copy(course: Path, path: Path) -> None:
    """nbgrader's release and `python -m labkit notebooks`'s copy have the same cells, hints included."""
    release = nbformat.read(course / "release" / path.stem / path.name, as_version=4)
    student = coursekit.student_notebook(instructor_notebook(path))
    assert release.metadata == student.metadata
    assert _normalised(release) == _normalised(student)
    assert all(key in cell.metadata["nbgrader"] for cell in release.cells if "nbgrader" in cell.metadata
               for key in RELEASE_ONLY_KEYS)
    hints = [hint for cell in instructor_notebook(path).cells if cell.cell_type == "code"
             for hint, _ in coursekit.solution_regions(cell.source) if hint]
    stubs = "\n".join(cell.source for cell in release.cells)
    assert hints and all(hint in stubs for hint in hints), "nbgrader's release lost an exercise's hint"


def _answered(release: nbformat.NotebookNode, answers: dict[str, str]) -> nbformat.NotebookNode:
    """``release`` with the answer cells named in ``answers`` (grade_id: source) filled in."""
    nb = copy.deepcopy(release)
    for cell in nb.cells:
        grade_id = cell.metadata.get("nbgrader", {}).get("grade_id")
        if grade_id in answers:
            cell.source = answers[grade_id]
    return nb


def test_autograde_scores_answers(course: Path) -> None:
    """The instructor's answers get full points, the untouched copy none, a partial one its part.

    The partial copy answers the first exercise right, the second wrong and leaves the rest:
    a wrong answer's check fails, so it scores like an unanswered one.
    """
    name = f"{AUTOGRADED}.ipynb"
    instructor = nbformat.read(course / "source" / AUTOGRADED / name, as_version=4)
    release = nbformat.read(course / "release" / AUTOGRADED / name, as_version=4)
    metadata = coursekit.nbgrader_cell_metadata(instructor)
    answers = {meta["grade_id"]: cell.source for cell, meta in zip(instructor.cells, metadata)
               if meta and meta["solution"]}
    first, second, *_ = answers
    wrong = answers[second].split("### BEGIN SOLUTION")[0] + "return None\n"
    submissions = {
        "instructor": instructor,
        "untouched": release,
        "partial": _answered(release, {first: answers[first], second: wrong}),
    }
    for student, nb in submissions.items():
        folder = course / "submitted" / student / AUTOGRADED
        folder.mkdir(parents=True)
        nbformat.write(nb, folder / name)
    nbgrader(course, "autograde", AUTOGRADED, "--create", "--force")

    tests = {meta["grade_id"]: meta["points"] for meta in metadata if meta and meta["grade"]}
    expected = {
        "instructor": tests,
        "untouched": dict.fromkeys(tests, 0),
        "partial": {grade_id: points if grade_id == f"test_{first}" else 0 for grade_id, points in tests.items()},
    }
    with gradebook(course) as gb:
        for student, scores in expected.items():
            (notebook,) = gb.find_submission(AUTOGRADED, student).notebooks
            got = {grade.name: grade.score for grade in notebook.grades}
            assert got == scores, student
            assert not notebook.needs_manual_grade, student
