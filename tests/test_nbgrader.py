"""The course with the real nbgrader: ``generate_assignment`` accepts solutions/, ``autograde`` scores.

A course directory in tmp holds one assignment per notebook, ``source/NN_name/NN_name.ipynb``: the
instructor notebook with the nbgrader metadata :func:`labkit.course.coursekit.add_nbgrader_metadata`
writes (applied here in memory, so the test does not depend on the committed solutions being
regenerated). Autograding executes notebooks, so only notebook 01 (about 6 s a submission) is
autograded; 04-06 train models for minutes. What grading a class needs is tested on it too: the
feedback shows no hidden test, an answer that loops forever is stopped and scored, and grading
reuses the notebooks' cache instead of training (on a tiny probe assignment that makes 04-06's
cache calls). ``benchmarks/nbgrader_class.py`` measures the same on every notebook at class scale.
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

from labkit.course import cache, coursekit

pytest.importorskip("nbgrader", reason="nbgrader is not installed (requirements.txt pins it)")

REPO = Path(__file__).resolve().parents[1]
COURSE = sorted((REPO / "solutions").glob(coursekit.NOTEBOOK_PATTERN))
COURSE_ID = "labkit"
#: The notebook autograded end to end: the quickest to run.
AUTOGRADED = "01_build_the_env"
#: Keys nbgrader adds to a cell's ``metadata.nbgrader`` in its release only: a checksum of the
#: cell and the cell's type, which it checks a submission against. labkit's copy has neither.
RELEASE_ONLY_KEYS = ("checksum", "cell_type")
#: The probe assignment of the cache test: the calls notebooks 04-06 make, on a tiny run.
CACHE_PROBE = "cache_probe"
PROBE_DEMOS = 2
PROBE_CONFIG = "no_embedding"
CACHE_PROBE_CELLS = (
    "from labkit.course import cache",
    f"demos = cache.cached_demos(n={PROBE_DEMOS}, workers=1)",
    f"run = cache.cached_train({PROBE_CONFIG!r}, demos, epochs=1, eval_every=0)",
)
#: The probe assignment of the looping answer: two exercises of a line each, graded by hidden tests.
LOOP_PROBE = "loop_probe"
LOOP_PROBE_CELLS = (
    'def my_double(x):\n    """Twice x."""\n    ### BEGIN SOLUTION\n    return 2 * x\n    ### END SOLUTION',
    "### BEGIN HIDDEN TESTS\nassert my_double(2) == 4\n### END HIDDEN TESTS",
    'def my_negate(x):\n    """Minus x."""\n    ### BEGIN SOLUTION\n    return -x\n    ### END SOLUTION',
    "### BEGIN HIDDEN TESTS\nassert my_negate(2) == -2\n### END HIDDEN TESTS",
)
#: The answer that never returns, in place of ``my_double``'s.
LOOPING_ANSWER = 'def my_double(x):\n    """Twice x."""\n    while True:\n        pass'
#: Per-cell time limit (s) of the autograde of the looping answer: the probe's other cells take
#: microseconds, so only the loop reaches it, even on a loaded machine (the course's own limit, for
#: cells that train, is ``coursekit.AUTOGRADE_CELL_TIMEOUT_S``).
LOOP_CELL_TIMEOUT_S = 5
#: What nbgrader 0.9.6 logs, as errors, when a cell reaches the timeout: it interrupts the kernel and goes on.
TIMEOUT_ERRORS = ("Timeout waiting for execute reply", "Interrupting kernel")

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


def nbgrader(root: Path, *args: str, expected_errors: tuple[str, ...] = ()) -> str:
    """Run ``nbgrader ARGS`` in the course directory; fail on a non-zero exit or a logged error.

    nbgrader logs some failures (a config file that raises, a notebook it cannot convert) and
    goes on, so its log is checked too: every ``ERROR`` line must hold one of ``expected_errors``.
    This checkout's labkit is put first on the path, for the config file and for the kernels;
    nbgrader calls ``alembic`` by name, found next to Python.
    """
    env = coursekit.notebook_env()
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    done = subprocess.run([sys.executable, "-m", "nbgrader", *args], cwd=root, env=env,
                          capture_output=True, text=True, timeout=600)
    log = done.stdout + done.stderr
    assert done.returncode == 0, log[-4000:]
    errors = [line for line in log.splitlines()
              if "| ERROR]" in line and not any(expected in line for expected in expected_errors)]
    assert not errors, log[-4000:]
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
    numbers = [p.name[:2] for p in COURSE]
    assert numbers == [f"{k:02d}" for k in range(1, 10)], [p.name for p in COURSE]  # 01 to 09, none missing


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


def _scores(course: Path, student: str) -> dict[str, float]:
    """grade_id: the score the gradebook holds for ``student``'s notebook 01; fails if it needs a human."""
    with gradebook(course) as gb:
        (notebook,) = gb.find_submission(AUTOGRADED, student).notebooks
        assert not notebook.needs_manual_grade, student
        return {grade.name: grade.score for grade in notebook.grades}


@pytest.fixture(scope="module")
def autograded(course: Path) -> dict[str, dict[str, int]]:
    """Notebook 01 of four students, autograded in one run; returns the scores each should get.

    The instructor's answers; the untouched student copy; a partial copy (the first exercise
    right, the second wrong, the rest left: a wrong answer's check fails, so it scores like an
    unanswered one); and every answer right but the homework's, which returns a gap of 0, so
    that its hidden test fails (what the feedback test needs: a hidden test's traceback).
    """
    name = f"{AUTOGRADED}.ipynb"
    instructor = nbformat.read(course / "source" / AUTOGRADED / name, as_version=4)
    release = nbformat.read(course / "release" / AUTOGRADED / name, as_version=4)
    answers, tests = coursekit.answer_sources(instructor), coursekit.points_of_tests(instructor)
    first, second, *_, homework = answers
    wrong = answers[second].split("### BEGIN SOLUTION")[0] + "return None\n"
    no_gap = answers[homework].split("### BEGIN SOLUTION")[0] + "return 0.0, tuple(env.items[:2])\n"
    submissions = {
        "instructor": instructor,
        "untouched": release,
        "partial": _answered(release, {first: answers[first], second: wrong}),
        "hidden_fails": _answered(release, {**answers, homework: no_gap}),
    }
    for student, nb in submissions.items():
        submit(course, AUTOGRADED, student, nb)
    nbgrader(course, "autograde", AUTOGRADED, "--create", "--force")
    return {
        "instructor": tests,
        "untouched": dict.fromkeys(tests, 0),
        "partial": {grade_id: points if grade_id == f"test_{first}" else 0 for grade_id, points in tests.items()},
        "hidden_fails": {**tests, f"test_{homework}": 0},
    }


def test_autograde_scores_answers(course: Path, autograded: dict[str, dict[str, int]]) -> None:
    """The instructor's answers get full points, the untouched copy none, a partial one its part."""
    for student, expected in autograded.items():
        assert _scores(course, student) == expected, student


def test_feedback_shows_no_hidden_test(course: Path, autograded: dict[str, dict[str, int]]) -> None:
    """``generate_feedback`` shows the graded cells and scores, but no line of a hidden test.

    nbgrader's feedback is the autograded notebook, hidden tests put back, as HTML, by design
    (nbgrader#917, #1363); a failing hidden test's traceback quotes its line and the lines around
    it. Checked on the text a reader sees (the HTML highlights code token by token).
    """
    nbgrader(course, "generate_feedback", AUTOGRADED, "--force")
    instructor = nbformat.read(course / "source" / AUTOGRADED / f"{AUTOGRADED}.ipynb", as_version=4)
    hidden = coursekit.hidden_test_lines(instructor)
    assert hidden, "notebook 01 has no hidden tests to look for"
    (cell,) = [cell for cell in instructor.cells if cell.cell_type == "code" and coursekit.BEGIN_HIDDEN in cell.source]
    shown_line = cell.source.split("\n")[0].strip()  # the hidden tests' cell begins with visible code
    texts = {student: coursekit.feedback_text(course / "feedback" / student / AUTOGRADED / f"{AUTOGRADED}.html")
             for student in ("instructor", "hidden_fails")}
    for student, text in texts.items():
        assert shown_line in text, f"{student}: the feedback does not show the graded cell at all"
        leaked = [line for line in hidden if line in text]
        assert not leaked, f"{student}'s feedback shows hidden tests: {leaked}"
    assert "AssertionError" in texts["hidden_fails"], "the feedback no longer says that the hidden test failed"


def probe_assignment(course: Path, name: str, cells: tuple[str, ...]) -> nbformat.NotebookNode:
    """A one-notebook assignment ``name`` of these code cells, generated; returns nbgrader's release.

    The instructor notebook gets labkit's nbgrader metadata and the course's kernel, as
    ``solutions/`` notebooks do.
    """
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(source) for source in cells])
    course_metadata = instructor_notebook(COURSE[0]).metadata
    nb.metadata = {key: copy.deepcopy(course_metadata[key]) for key in ("kernelspec", "language_info")}
    coursekit.add_nbgrader_metadata(nb)
    (course / "source" / name).mkdir()
    nbformat.write(nb, course / "source" / name / f"{name}.ipynb")
    nbgrader(course, "generate_assignment", name, "--force")
    return nbformat.read(course / "release" / name / f"{name}.ipynb", as_version=4)


def submit(course: Path, name: str, student: str, nb: nbformat.NotebookNode) -> None:
    """Put ``nb`` where nbgrader collects ``student``'s notebook of assignment ``name``."""
    folder = course / "submitted" / student / name
    folder.mkdir(parents=True)
    nbformat.write(nb, folder / f"{name}.ipynb")


def test_autograde_stops_an_answer_that_loops(course: Path) -> None:
    """An answer that never returns scores 0 on its test, the next exercise its points, and autograding ends.

    The probe's first answer loops in its hidden test's cell (no check's time limit runs there),
    so nbgrader's per-cell timeout interrupts the kernel; the notebook goes on to the second
    exercise and the grade is saved. ``benchmarks/nbgrader_class.py`` does the same in every
    notebook, where a check's own time limit stops a loop first.
    """
    release = probe_assignment(course, LOOP_PROBE, LOOP_PROBE_CELLS)
    submit(course, LOOP_PROBE, "loops", _answered(release, {"my_double": LOOPING_ANSWER, "my_negate": LOOP_PROBE_CELLS[2]}))
    log = nbgrader(course, "autograde", LOOP_PROBE, "--student=loops", "--force", f"--Execute.timeout={LOOP_CELL_TIMEOUT_S}",
                   expected_errors=TIMEOUT_ERRORS)
    assert TIMEOUT_ERRORS[0] in log, "the loop did not reach nbgrader's timeout"
    with gradebook(course) as gb:
        (notebook,) = gb.find_submission(LOOP_PROBE, "loops").notebooks
        assert {grade.name: grade.score for grade in notebook.grades} == {
            "test_my_double": 0, "test_my_negate": coursekit.HOMEWORK_POINTS}


def cache_files(folder: Path) -> dict[str, tuple[int, int]]:
    """Every file of the notebooks' cache ``folder`` but the demonstrations' ``meta.json``: size and mtime (ns).

    ``cache.cached_demos`` resumes the collection (``collect_demos``) even when it is complete,
    and a resume rewrites ``meta.json`` (marked incomplete, then complete again) with the same
    content: that write is no new work. Any other file added or rewritten is.
    """
    return {str(path.relative_to(folder)): (path.stat().st_size, path.stat().st_mtime_ns)
            for path in sorted(folder.rglob("*"))
            if path.is_file() and not (path.name == "meta.json" and path.parent.name.startswith("demos-"))}


def test_grading_reuses_the_warm_cache(course: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Autograding loads what the instructor's run left in the notebooks' cache: nothing is trained again.

    Notebooks 01-03 use no cache and 04-06 train for minutes, so a probe assignment makes the
    calls 04-06 make (``cache.cached_demos``, ``cache.cached_train``) on a tiny run. The
    instructor's run (here, in this process) fills a cache in tmp; autograding a student's copy, in
    nbgrader's kernel with the course's environment, must find the same folders (same settings
    hash) and add nothing: no episode, checkpoint or history added or rewritten, and
    ``cached_train`` says it loaded. ``benchmarks/nbgrader_class.py`` checks notebooks 04-06 themselves on the full cache.
    """
    folder = tmp_path / "cache"
    monkeypatch.setenv(cache.CACHE_ENV, str(folder))  # the kernels nbgrader starts inherit it
    demos = cache.cached_demos(n=PROBE_DEMOS, workers=1)
    cache.cached_train(PROBE_CONFIG, demos, epochs=1, eval_every=0)
    before = cache_files(folder)
    assert any(name.startswith("train-") for name in before), sorted(before)

    submit(course, CACHE_PROBE, "student", probe_assignment(course, CACHE_PROBE, CACHE_PROBE_CELLS))
    nbgrader(course, "autograde", CACHE_PROBE, "--student=student", "--force")

    assert cache_files(folder) == before, "grading collected or trained into the notebooks' cache"
    graded = nbformat.read(course / "autograded" / "student" / CACHE_PROBE / f"{CACHE_PROBE}.ipynb", as_version=4)
    outputs = [output for cell in graded.cells for output in cell.outputs]
    assert not [output for output in outputs if output.output_type == "error"], outputs
    said = "".join(output.get("text", "") for output in outputs if output.output_type == "stream")
    assert "loading " in said and "training " not in said, said
