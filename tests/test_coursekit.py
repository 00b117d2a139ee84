"""Tests of labkit.course.coursekit: student notebooks from solutions, sync check, execution, exercise()."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import nbformat
import pytest
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

from labkit.course import coursekit
from labkit.course.checks import exercise
from labkit.course.coursekit import (
    DEFAULT_HINT,
    strip_solutions,
    student_notebook,
    sync_check,
    write_student_notebooks,
)

REPO = Path(__file__).resolve().parents[1]

SOLVED = """\
def area(w, h):
    \"\"\"Area of a w x h rectangle.\"\"\"
    ### BEGIN SOLUTION
    ### HINT: multiply the two sides
    return w * h
    ### END SOLUTION

assert area(2, 3) == 6
### BEGIN HIDDEN TESTS
assert area(0, 3) == 0
### END HIDDEN TESTS"""
#: SOLVED as an exercise is written in a notebook: the answer cell, then the cell that tests it.
ANSWER, TEST = SOLVED.split("\n\n", 1)


# --------------------------------------------------------------------------- strip_solutions


def test_strip_keeps_indentation_and_uses_the_hint() -> None:
    assert strip_solutions(SOLVED) == """\
def area(w, h):
    \"\"\"Area of a w x h rectangle.\"\"\"
    # YOUR CODE HERE
    raise NotImplementedError("multiply the two sides")

assert area(2, 3) == 6"""


def test_strip_without_hint_uses_the_default() -> None:
    source = "x = 1\n### BEGIN SOLUTION\ny = 2\n### END SOLUTION\nprint(x)\n"
    assert strip_solutions(source) == (
        f'x = 1\n# YOUR CODE HERE\nraise NotImplementedError("{DEFAULT_HINT}")\nprint(x)\n'
    )


def test_strip_leaves_unmarked_code_alone() -> None:
    source = "import numpy as np\n# BEGIN SOLUTION is only a marker on its own line\n"
    assert strip_solutions(source) == source


def test_stripped_code_raises_the_hint() -> None:
    namespace: dict = {}
    exec(strip_solutions(SOLVED.split("\n\n")[0]), namespace)
    with pytest.raises(NotImplementedError, match="multiply the two sides"):
        namespace["area"](2, 3)


def test_hint_with_quotes_is_a_valid_literal() -> None:
    source = '### BEGIN SOLUTION\n### HINT: use "np.sum" \\ axis=0\n### END SOLUTION'
    with pytest.raises(NotImplementedError, match=re.escape('use "np.sum" \\ axis=0')):
        exec(strip_solutions(source), {})


@pytest.mark.parametrize(
    ("source", "message"),
    [
        ("a\n### BEGIN SOLUTION\n### BEGIN SOLUTION\n### END SOLUTION", r"line 3: .*nested"),
        ("### BEGIN SOLUTION\n### BEGIN HIDDEN TESTS\n", r"line 2: .*nested"),
        ("a\nb\n    ### BEGIN SOLUTION\nc", r"line 3: .*never closed"),
        ("### BEGIN HIDDEN TESTS\nassert True", r"line 1: .*never closed"),
        ("a\n### END SOLUTION", r"line 2: .*without a matching BEGIN"),
        ("### BEGIN SOLUTION\n### END HIDDEN TESTS", r"line 2: .*without a matching BEGIN"),
    ],
)
def test_bad_markers_name_the_line(source: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        strip_solutions(source)


# --------------------------------------------------------------------------- notebooks


def solutions_notebook() -> nbformat.NotebookNode:
    """A tiny executed-looking instructor notebook: a markdown cell, an answer cell, its test."""
    code = new_code_cell(ANSWER, execution_count=1, outputs=[
        nbformat.v4.new_output("stream", name="stdout", text="6\n")])
    code.metadata["execution"] = {"iopub.execute_input": "2024-01-01T00:00:00Z"}
    return new_notebook(cells=[new_markdown_cell("# Areas"), code, new_code_cell(TEST)])


def test_student_notebook_strips_and_clears() -> None:
    nb = solutions_notebook()
    student = student_notebook(nb)
    markdown, code, test = student.cells
    assert markdown.source == "# Areas"
    assert "return w * h" not in code.source and "# YOUR CODE HERE" in code.source
    assert "HIDDEN" not in test.source and "assert area(2, 3) == 6" in test.source
    assert code.outputs == [] and code.execution_count is None
    assert "execution" not in code.metadata
    assert nb.cells[1].source == ANSWER and nb.cells[1].outputs  # the original is untouched
    nbformat.validate(student)


def test_student_notebook_error_names_the_cell() -> None:
    nb = new_notebook(cells=[new_code_cell("ok = 1"), new_code_cell("### END SOLUTION")])
    with pytest.raises(ValueError, match="code cell 1: line 1"):
        student_notebook(nb)


def make_course(tmp_path: Path) -> tuple[Path, Path]:
    solutions, notebooks = tmp_path / "solutions", tmp_path / "notebooks"
    solutions.mkdir()
    nbformat.write(solutions_notebook(), solutions / "01_areas.ipynb")
    nbformat.write(new_notebook(cells=[new_code_cell("print(2)")]), solutions / "02_more.ipynb")
    (solutions / "scratch.ipynb").write_text("not a course notebook")
    return solutions, notebooks


def test_write_student_notebooks(tmp_path: Path) -> None:
    solutions, notebooks = make_course(tmp_path)
    written = write_student_notebooks(solutions, notebooks)
    assert written == [notebooks / "01_areas.ipynb", notebooks / "02_more.ipynb"]
    assert sorted(p.name for p in notebooks.iterdir()) == ["01_areas.ipynb", "02_more.ipynb"]
    student = nbformat.read(written[0], as_version=4)
    assert student.cells[1].source == strip_solutions(ANSWER)
    # Rewriting replaces the file and leaves no temporary file behind.
    assert write_student_notebooks(solutions, notebooks, only="02") == [written[1]]
    assert sorted(p.name for p in notebooks.iterdir()) == ["01_areas.ipynb", "02_more.ipynb"]
    assert written[0].stat().st_mode & 0o044  # readable by others, like a normal file


def test_write_failure_keeps_the_old_file(tmp_path: Path) -> None:
    solutions, notebooks = make_course(tmp_path)
    write_student_notebooks(solutions, notebooks)
    before = (notebooks / "01_areas.ipynb").read_text()
    bad = nbformat.read(solutions / "01_areas.ipynb", as_version=4)
    bad.cells[1].source += "\n### BEGIN SOLUTION"
    nbformat.write(bad, solutions / "01_areas.ipynb")
    with pytest.raises(ValueError, match="01_areas.ipynb: code cell 1: line 7"):
        write_student_notebooks(solutions, notebooks)
    assert (notebooks / "01_areas.ipynb").read_text() == before
    assert sorted(p.name for p in notebooks.iterdir()) == ["01_areas.ipynb", "02_more.ipynb"]


def test_sync_check_detects_drift(tmp_path: Path) -> None:
    solutions, notebooks = make_course(tmp_path)
    assert any("01_areas.ipynb: missing" in p for p in sync_check(solutions, notebooks))
    write_student_notebooks(solutions, notebooks)
    assert sync_check(solutions, notebooks) == []

    # Outputs in the student copy are fine; an edited code cell or markdown cell is not.
    student = nbformat.read(notebooks / "01_areas.ipynb", as_version=4)
    student.cells[1].outputs = [nbformat.v4.new_output("stream", name="stdout", text="x\n")]
    student.cells[1].execution_count = 1
    nbformat.write(student, notebooks / "01_areas.ipynb")
    assert sync_check(solutions, notebooks) == []
    student.cells[0].source = "# Areas!"
    student.cells[1].source = ANSWER  # the answer leaked into the student copy
    nbformat.write(student, notebooks / "01_areas.ipynb")
    problems = sync_check(solutions, notebooks)
    assert len(problems) == 2
    assert "cell 0 markdown differs" in problems[0] and "cell 1 code differs" in problems[1]

    (notebooks / "03_orphan.ipynb").write_text(nbformat.writes(new_notebook()))
    assert any("03_orphan.ipynb: has no instructor notebook" in p
               for p in sync_check(solutions, notebooks))


def test_sync_check_compares_tags(tmp_path: Path) -> None:
    """A check cell's raises-exception tag is what lets an unanswered student notebook run on."""
    solutions, notebooks = make_course(tmp_path)
    nb = nbformat.read(solutions / "01_areas.ipynb", as_version=4)
    nb.cells[2].metadata["tags"] = [coursekit.RAISES_TAG]
    nbformat.write(nb, solutions / "01_areas.ipynb")
    write_student_notebooks(solutions, notebooks)
    assert nbformat.read(notebooks / "01_areas.ipynb", as_version=4).cells[2].metadata["tags"] == [
        coursekit.RAISES_TAG]
    assert sync_check(solutions, notebooks) == []
    student = nbformat.read(notebooks / "01_areas.ipynb", as_version=4)
    del student.cells[2].metadata["tags"]
    nbformat.write(student, notebooks / "01_areas.ipynb")
    expected = (f"{notebooks / '01_areas.ipynb'}: cell 2 tags [] differ from the solutions notebook's "
                "['raises-exception']")
    assert sync_check(solutions, notebooks) == [expected]


def test_notebooks_in_sync() -> None:
    """notebooks/ is what `python -m labkit notebooks` makes from solutions/."""
    solutions, notebooks = REPO / "solutions", REPO / "notebooks"
    missing = [p.name for p in sorted(solutions.glob("*.ipynb"))
               if not (notebooks / p.name).exists()]
    assert missing == [], "run `python -m labkit notebooks --execute`"
    assert sync_check(solutions, notebooks) == [], "run `python -m labkit notebooks --execute`"


def test_main_writes_and_reports(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    solutions, notebooks = make_course(tmp_path)
    argv = ["--solutions", str(solutions), "--notebooks", str(notebooks), "--only", "01"]
    assert coursekit.main(argv) == 0
    assert capsys.readouterr().out == f"wrote {notebooks / '01_areas.ipynb'}\n"
    assert coursekit.main(argv[:-1] + ["09"]) == 1
    assert "no [0-9][0-9]_*.ipynb" in capsys.readouterr().err


# --------------------------------------------------------------------------- nbgrader metadata


def test_strip_can_keep_hidden_tests_for_nbgrader() -> None:
    kept = strip_solutions(SOLVED, drop_hidden_tests=False)
    assert kept == strip_solutions(SOLVED) + "\n### BEGIN HIDDEN TESTS\nassert area(0, 3) == 0\n### END HIDDEN TESTS"
    with pytest.raises(ValueError, match="line 2: .*nested"):
        strip_solutions("### BEGIN HIDDEN TESTS\n### BEGIN SOLUTION", drop_hidden_tests=False)


def exercise_notebook() -> nbformat.NotebookNode:
    """An exercise as the course writes one, then a homework whose test is hidden."""
    return new_notebook(cells=[
        new_markdown_cell("## Exercise: areas"),
        new_code_cell("import numpy as np"),
        new_code_cell(ANSWER.replace("def area", "def my_area")),
        new_code_cell("checks.check_area(my_area)"),
        new_code_cell("area = checks.exercise(my_area, reference_area)\nprint(area(2, 3))"),
        new_markdown_cell("## Homework"),
        new_code_cell("def my_volume(w, h, d):\n    ### BEGIN SOLUTION\n    return w * h * d\n    ### END SOLUTION"),
        new_code_cell("print(my_volume(1, 2, 3))\n### BEGIN HIDDEN TESTS\nassert my_volume(1, 2, 3) == 6\n"
                      "### END HIDDEN TESTS"),
    ])


def test_nbgrader_roles_follow_the_course_structure() -> None:
    def cell(grade_id: str, **role: Any) -> dict[str, Any]:
        return {"grade_id": grade_id, "schema_version": coursekit.NBGRADER_SCHEMA_VERSION, **role}

    assert coursekit.nbgrader_cell_metadata(exercise_notebook()) == [
        None,
        None,
        cell("my_area", grade=False, locked=False, solution=True),
        cell("test_my_area", grade=True, locked=True, solution=False, points=coursekit.EXERCISE_POINTS),
        cell("use_my_area", grade=False, locked=True, solution=False),
        None,
        cell("my_volume", grade=False, locked=False, solution=True),
        cell("test_my_volume", grade=True, locked=True, solution=False, points=coursekit.HOMEWORK_POINTS),
    ]


@pytest.mark.parametrize(("cells", "message"), [
    ([SOLVED], r"code cell 0: a solution region and a test in one cell"),
    (["x = 1\n### BEGIN SOLUTION\nx = 2\n### END SOLUTION"], r"code cell 0: a solution region outside a function"),
    (["print(1)\n### BEGIN HIDDEN TESTS\nassert True\n### END HIDDEN TESTS"], r"code cell 0: hidden tests before"),
    ([ANSWER, "checks.check_area(area)", "checks.check_other(area)"], r"code cells 1 and 2: .*'test_area'"),
])
def test_nbgrader_roles_refuse_what_nbgrader_cannot_grade(cells: list[str], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        coursekit.nbgrader_cell_metadata(new_notebook(cells=[new_code_cell(c) for c in cells]))


def test_add_nbgrader_metadata_is_idempotent_and_drops_stale_roles() -> None:
    nb = exercise_notebook()
    assert coursekit.add_nbgrader_metadata(nb) is True
    assert nb.cells[3].metadata["nbgrader"]["grade_id"] == "test_my_area"
    assert coursekit.add_nbgrader_metadata(nb) is False
    nb.cells[1].metadata["nbgrader"] = {"grade": True, "grade_id": "old", "locked": True, "solution": False,
                                        "points": 3, "schema_version": 3}  # a cell that had a role once
    assert coursekit.add_nbgrader_metadata(nb) is True
    assert "nbgrader" not in nb.cells[1].metadata
    nbformat.validate(nb)


def test_student_notebook_locks_like_nbgrader() -> None:
    nb = exercise_notebook()
    coursekit.add_nbgrader_metadata(nb)
    student = student_notebook(nb)
    flags = [{k: c.metadata[k] for k in ("deletable", "editable") if k in c.metadata} for c in student.cells]
    assert flags == [{}, {}, {"deletable": False}, {"deletable": False, "editable": False},
                     {"deletable": False, "editable": False}, {}, {"deletable": False},
                     {"deletable": False, "editable": False}]
    assert [c.metadata.get("nbgrader") for c in student.cells] == [c.metadata.get("nbgrader") for c in nb.cells]
    assert all("editable" not in c.metadata for c in nb.cells)  # the instructor can still edit every cell


def test_write_student_notebooks_writes_nbgrader_metadata_into_solutions(tmp_path: Path) -> None:
    solutions, notebooks = make_course(tmp_path)
    nbformat.write(exercise_notebook(), solutions / "01_areas.ipynb")
    write_student_notebooks(solutions, notebooks)
    instructor = nbformat.read(solutions / "01_areas.ipynb", as_version=4)
    assert [c.metadata.get("nbgrader") for c in instructor.cells] == coursekit.nbgrader_cell_metadata(instructor)
    assert instructor.cells[2].source == exercise_notebook().cells[2].source  # only metadata changed
    unchanged = (solutions / "02_more.ipynb").read_text()
    write_student_notebooks(solutions, notebooks)
    assert (solutions / "02_more.ipynb").read_text() == unchanged


def test_sync_check_reports_nbgrader_metadata(tmp_path: Path) -> None:
    solutions, notebooks = make_course(tmp_path)
    nbformat.write(exercise_notebook(), solutions / "01_areas.ipynb")
    write_student_notebooks(solutions, notebooks)
    assert sync_check(solutions, notebooks) == []

    student = nbformat.read(notebooks / "01_areas.ipynb", as_version=4)
    del student.cells[3].metadata["nbgrader"]  # autograde would not find this test in a submission
    nbformat.write(student, notebooks / "01_areas.ipynb")
    (problem,) = sync_check(solutions, notebooks)
    assert "cell 3 nbgrader metadata" in problem

    instructor = nbformat.read(solutions / "01_areas.ipynb", as_version=4)
    del instructor.cells[2].metadata["nbgrader"]
    nbformat.write(instructor, solutions / "01_areas.ipynb")
    assert sync_check(solutions, notebooks) == [f"{solutions / '01_areas.ipynb'}: nbgrader metadata out of date"]


@pytest.mark.parametrize("path", sorted((REPO / "solutions").glob("[0-9][0-9]_*.ipynb")), ids=lambda p: p.stem)
def test_solutions_carry_nbgrader_metadata(path: Path) -> None:
    """solutions/ holds exactly the nbgrader metadata `python -m labkit notebooks` writes."""
    nb = nbformat.read(path, as_version=4)
    assert [c.metadata.get("nbgrader") for c in nb.cells] == coursekit.nbgrader_cell_metadata(nb), (
        "run `python -m labkit notebooks --execute`")


# --------------------------------------------------------------------------- exercise()


def reference_area(w: float, h: float) -> float:
    return w * h


def test_exercise_falls_back_to_the_reference(capsys: pytest.CaptureFixture[str]) -> None:
    calls = []

    def area(w: float, h: float) -> float:
        calls.append((w, h))
        raise NotImplementedError("multiply the two sides")

    solved = exercise(area, reference_area)
    assert solved(2, 3) == 6 and solved(w=4, h=5) == 20
    assert calls == [(2, 3)]  # tried once only
    out = capsys.readouterr().out
    assert out == "Exercise not answered yet: the cells below use labkit's own version until you answer it.\n"
    assert "reference_area" not in out and "multiply" not in out  # neither the reference's name nor the hint again


def test_exercise_default_hint_reads_well(capsys: pytest.CaptureFixture[str]) -> None:
    namespace: dict = {}
    exec(strip_solutions("def area(w, h):\n    ### BEGIN SOLUTION\n    ### END SOLUTION"),
         namespace)
    with pytest.raises(NotImplementedError, match="write your code where it says YOUR CODE HERE"):
        namespace["area"](2, 3)
    assert exercise(namespace["area"], reference_area)(2, 3) == 6
    assert capsys.readouterr().out.startswith("Exercise not answered yet: the cells below use labkit's own version")


# --------------------------------------------------------------------------- hints guide, never answer

#: A hint may share this many consecutive code tokens with its answer, no more ("x.sum(dim" is 5).
HINT_SHARED_TOKENS_MAX = 4


def _code_tokens(text: str) -> list[str]:
    """Names, numbers and operators of a text, as a tokenizer would cut code (case kept)."""
    return re.findall(r"[A-Za-z_][A-Za-z_0-9]*|\d+(?:\.\d*)?|\*\*|==|!=|<=|>=|//|[^\sA-Za-z_0-9]", text)


def _shared_run(hint: str, answer: str) -> list[str]:
    """The longest run of consecutive tokens the hint copies from the answer."""
    a, h = _code_tokens(answer), _code_tokens(hint)
    best: list[str] = []
    for i in range(len(h)):
        for j in range(len(a)):
            k = 0
            while i + k < len(h) and j + k < len(a) and h[i + k] == a[j + k]:
                k += 1
            if k > len(best):
                best = h[i:i + k]
    return best


def test_a_hint_that_copies_the_answer_is_caught() -> None:
    answer = "image = rgb.movedim(-1, -3).float() / 255.0"
    assert len(_shared_run("rgb.movedim(-1, -3).float() / 255", answer)) > HINT_SHARED_TOKENS_MAX
    assert len(_shared_run("channels go first; scale to [0, 1]", answer)) <= HINT_SHARED_TOKENS_MAX


@pytest.mark.parametrize("path", sorted((REPO / "solutions").glob("*.ipynb")), ids=lambda p: p.stem)
def test_hints_name_the_idea_not_the_code(path: Path) -> None:
    """No hint (the text a student sees before answering) holds a run of its answer's code."""
    nb = nbformat.read(path, as_version=4)
    regions = [(hint, answer) for cell in nb.cells if cell.cell_type == "code"
               for hint, answer in coursekit.solution_regions(cell.source) if hint]
    assert regions, f"{path.name} has no hinted exercise"
    for hint, answer in regions:
        shared = _shared_run(hint, answer)
        assert len(shared) <= HINT_SHARED_TOKENS_MAX, f"{path.name}: hint {hint!r} copies {' '.join(shared)!r}"


def test_exercise_uses_an_answer(capsys: pytest.CaptureFixture[str]) -> None:
    assert exercise(lambda w, h: w * h + 1, reference_area)(2, 3) == 7
    assert capsys.readouterr().out == ""
    with pytest.raises(ZeroDivisionError):  # a wrong answer is not hidden
        exercise(lambda w, h: w / 0, reference_area)(2, 3)


# --------------------------------------------------------------------------- sanitizers


def test_sanitizers() -> None:
    from nbval.plugin import get_sanitize_patterns

    patterns = get_sanitize_patterns((REPO / "tests" / "nbval_sanitize.cfg").read_text())

    def sanitize(text: str) -> str:
        for regex, replace in patterns:
            text = re.sub(regex, replace, text)
        return text

    assert sanitize("<Foo object at 0x7f3a2c1d4e50>") == "<Foo object at 0xADDR>"
    assert sanitize("/tmp/ipykernel_812/3161.py:3: UserWarning") == "<ipykernel-cell>:3: UserWarning"
    assert sanitize("wrote /work/main/data/a.npz and /home/kim/x") == "wrote <PATH> and <PATH>"
    assert sanitize("(/root/.cache/hf)") == "(<PATH>)"
    assert sanitize("https://example.org/home/x") == "https://example.org/home/x"
    assert sanitize("12.3 s, 0.52 ms, 1.2 it/s, 5s/it") == "<TIME>, <TIME>, <RATE>, <RATE>"
    assert sanitize("[00:01<00:00]") == "[<CLOCK><<CLOCK>]"
    assert sanitize("success_rate: 0.87 (87/100), 3 shapes") == "success_rate: 0.87 (87/100), 3 shapes"


# --------------------------------------------------------------------------- execution + nbval

VOLATILE = [
    'import os\nprint(os.environ.get("PYTHONHASHSEED"), os.environ.get("OMP_NUM_THREADS"),'
    ' os.environ.get("MPLBACKEND"))',
    "import os\nprint(os.getcwd() == os.path.dirname(os.path.abspath('probe.ipynb')))",
    "print(object())",
    "import os, sys\nprint('pid', os.getpid(), file=sys.stderr)",
]


def test_execute_notebook_then_nbval(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Outputs recorded by execute_notebook pass `pytest --nbval` only thanks to conftest.py."""
    monkeypatch.setenv("MPLBACKEND", "Agg")  # must not leak into the kernel
    path = tmp_path / "probe.ipynb"
    nbformat.write(new_notebook(cells=[new_code_cell(s) for s in VOLATILE]), path)
    coursekit.execute_notebook(path, timeout_s=60)

    nb = nbformat.read(path, as_version=4)
    assert [c.execution_count for c in nb.cells] == [1, 2, 3, 4]
    assert all("execution" not in c.metadata for c in nb.cells)
    threads = coursekit.notebook_threads(os.environ)  # 2 unless $LABKIT_NOTEBOOK_THREADS says otherwise
    assert nb.cells[0].outputs[0].text == f"0 {threads} module://matplotlib_inline.backend_inline\n"
    assert nb.cells[1].outputs[0].text == "True\n"
    assert [p.name for p in tmp_path.iterdir()] == ["probe.ipynb"]

    # Run nbval the way .ci/run does, in an environment without the pins.
    env = {k: v for k, v in os.environ.items() if k not in coursekit.NOTEBOOK_ENV}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    command = [sys.executable, "-m", "pytest", "--nbval", "probe.ipynb", "-q",
               "-p", "no:cacheprovider", "--nbval-current-env",
               f"--nbval-sanitize-with={REPO / 'tests' / 'nbval_sanitize.cfg'}"]

    def nbval() -> subprocess.CompletedProcess[str]:
        return subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True,
                              timeout=300)

    without = nbval()
    assert without.returncode == 1, without.stdout
    # Cell 0 (the pins) and Cell 3 (stderr: the pid) differ; Cell 2's address is sanitized.
    assert "2 failed, 2 passed" in without.stdout, without.stdout
    assert "probe.ipynb::Cell 3" in without.stdout

    shutil.copy(REPO / "conftest.py", tmp_path / "conftest.py")
    with_conftest = nbval()
    assert with_conftest.returncode == 0, with_conftest.stdout + with_conftest.stderr


def test_execute_notebook_drops_widget_state(tmp_path: Path) -> None:
    """A widget's output keeps its view; the widgets' state (large, new on every run) leaves the notebook."""
    path = tmp_path / "widget.ipynb"
    nb = new_notebook(cells=[new_code_cell("import ipywidgets\nipywidgets.IntSlider(3)")])
    nb.metadata["widgets"] = {"application/vnd.jupyter.widget-state+json": {"state": {}}}  # as Jupyter saves it
    nbformat.write(nb, path)
    coursekit.execute_notebook(path, timeout_s=60)
    nb = nbformat.read(path, as_version=4)
    assert "widgets" not in nb.metadata
    (output,) = nb.cells[0].outputs
    assert "application/vnd.jupyter.widget-view+json" in output.data and "IntSlider" in output.data["text/plain"]


# --------------------------------------------------------------------------- the course's notebooks

COURSE = sorted((REPO / "solutions").glob("[0-9][0-9]_*.ipynb"))


def _structure(nb: nbformat.NotebookNode) -> tuple[list[str], list[str], bool]:
    """(exercise checks called, problems, has homework) of an instructor notebook."""
    problems, called, homework = [], [], False
    pending_exercise = None
    for index, cell in enumerate(nb.cells):
        if cell.cell_type == "markdown" and cell.source.startswith("## Homework"):
            homework = True
        if cell.cell_type != "code":
            continue
        tags = cell.metadata.get("tags", [])
        if "### BEGIN SOLUTION" in cell.source:
            if homework:
                if coursekit.RAISES_TAG not in tags and not any(
                        coursekit.RAISES_TAG in c.metadata.get("tags", []) for c in nb.cells[index + 1:]):
                    problems.append(f"homework cell {index}: no cell after it may raise")
                continue
            if pending_exercise is not None:
                problems.append(f"exercise cell {pending_exercise} has no check cell after it")
            pending_exercise = index
        match = re.search(r"checks\.(check_\w+)\(", cell.source)
        if match:
            called.append(match.group(1))
            if coursekit.RAISES_TAG not in tags:
                problems.append(f"check cell {index} is not tagged {coursekit.RAISES_TAG!r}")
            pending_exercise = None
    if pending_exercise is not None:
        problems.append(f"exercise cell {pending_exercise} has no check cell after it")
    return called, problems, homework


@pytest.mark.parametrize("path", COURSE, ids=[p.name for p in COURSE])
def test_notebook_has_checked_exercises_and_homework(path: Path) -> None:
    """2-4 exercises, each followed by its labkit.course.checks cell (tagged to raise), then a homework."""
    called, problems, homework = _structure(nbformat.read(path, as_version=4))
    assert problems == []
    assert 2 <= len(called) <= 4, called
    assert homework, "a '## Homework' section at the end"


def test_every_check_is_used() -> None:
    from labkit.course import checks

    used = {name for path in COURSE for name in _structure(nbformat.read(path, as_version=4))[0]}
    assert {name for name in checks.__all__ if name.startswith("check_")} <= used


@pytest.mark.parametrize("path", COURSE, ids=lambda p: p.name)
def test_stored_outputs_raise_only_where_expected(path: Path) -> None:
    """Solutions pass every check; an unanswered student copy raises only the exercises' hints."""
    for folder, allowed in ((REPO / "solutions", set()), (REPO / "notebooks", {"NotImplementedError"})):
        nb = nbformat.read(folder / path.name, as_version=4)
        for index, cell in enumerate(nb.cells):
            for output in cell.get("outputs", []):
                if output.output_type == "error":
                    where = f"{folder.name}/{path.name} cell {index}"
                    assert output.ename in allowed, f"{where}: {output.ename}: {output.evalue}"
                    assert coursekit.RAISES_TAG in cell.metadata.get("tags", []), where
                    leaked = [line for line in output.traceback if re.search(r"/\S*/labkit/[\w/]+\.py", line)]
                    assert leaked == [], f"{where}: a machine path in the stored traceback: {leaked[0][:120]}"


def test_relative_paths_drops_the_checkout() -> None:
    root = Path("/home/student/course")
    line = f"File {root}/labkit/course/checks/common.py:27, in call_answer"
    assert coursekit.relative_paths(line, root) == "File labkit/course/checks/common.py:27, in call_answer"
    assert coursekit.relative_paths("File /elsewhere/x.py:1", root) == "File /elsewhere/x.py:1"


def test_execute_notebook_stores_relative_tracebacks(tmp_path: Path) -> None:
    """An error raised inside labkit is stored with labkit/… paths, not this machine's checkout."""
    path = tmp_path / "raises.ipynb"
    nbformat.write(new_notebook(cells=[new_code_cell("from labkit.course import checks\nchecks.check_success_interval(None)")]),
                   path)
    nb = nbformat.read(path, as_version=4)
    nb.cells[0].metadata["tags"] = [coursekit.RAISES_TAG]
    nbformat.write(nb, path)
    coursekit.execute_notebook(path, timeout_s=60)
    (output,) = nbformat.read(path, as_version=4).cells[0].outputs
    traceback = "\n".join(output.traceback)
    assert "labkit/course/checks/" in traceback
    assert str(coursekit.PACKAGE_ROOT) not in traceback


GRADE_PASS_LINE = re.compile(r"✓ [a-z_ 0-9]*: all [0-9]* cases pass")  # docs/instructors.md's grep


@pytest.mark.parametrize("copy, passes", [("solutions", 3), ("notebooks", 0)])
def test_grading_recipe_of_the_guide_counts_passed_checks(tmp_path: Path, copy: str, passes: int) -> None:
    """docs/instructors.md grades with ``jupyter nbconvert --execute --allow-errors`` and a grep of
    the ✓ lines: the answered notebook 01 passes its three checks, the unanswered student copy none."""
    name = "01_build_the_env.ipynb"
    shutil.copy(REPO / copy / name, tmp_path / name)
    subprocess.run([sys.executable, "-m", "jupyter", "nbconvert", "--to", "notebook", "--execute", "--allow-errors",
                    "--output", "graded.ipynb", name], cwd=tmp_path, check=True, capture_output=True,
                   env=coursekit.notebook_env())
    assert len(GRADE_PASS_LINE.findall((tmp_path / "graded.ipynb").read_text(encoding="utf-8"))) == passes


def test_notebook_threads_override() -> None:
    """$LABKIT_NOTEBOOK_THREADS sets every thread variable the kernels get; unset, the two of NOTEBOOK_ENV."""
    pinned = {"OMP_NUM_THREADS": "8"}
    coursekit.apply_notebook_env(pinned)
    assert {pinned[name] for name in coursekit.THREAD_VARIABLES} == {"2"}
    one = {coursekit.THREADS_ENV: " 1 "}
    coursekit.apply_notebook_env(one)
    assert {one[name] for name in coursekit.THREAD_VARIABLES} == {"1"}


@pytest.mark.parametrize("bad", ["0", "-1", "two", "1.5", "257"])
def test_notebook_threads_rejects_bad_counts(bad: str) -> None:
    with pytest.raises(ValueError, match="valid: a whole number from 1 to 256"):
        coursekit.notebook_threads({coursekit.THREADS_ENV: bad})
