"""The course kit: student notebooks made from the instructor's, and run the same way every time.

Why this exists: the instructor keeps one notebook per stage in ``solutions/`` with the answers
between nbgrader's ``### BEGIN SOLUTION`` / ``### END SOLUTION`` markers. Students get
``notebooks/``, generated from it here, never edited by hand, and a test
(``tests/test_coursekit.py::test_notebooks_in_sync``) fails when the two drift apart.

``pytest --nbval`` compares every cell's stored output with a fresh run, so the stored outputs must
come from a run under the same conditions as the test: the same kernel, the notebook's folder as
working directory and the same environment (:func:`notebook_env`, which ``conftest.py`` applies
too). :func:`execute_notebook` records outputs that way.

An unanswered exercise raises ``NotImplementedError`` with a hint: its check cell (a
``labkit.course.checks`` call, tagged :data:`RAISES_TAG`) shows it, and the notebook goes on. A notebook
calls exercise functions through ``checks.exercise`` (:func:`labkit.course.checks.exercise`), so the
rest of it still runs on labkit's reference implementation.

For nbgrader (``generate_assignment``, ``autograde``), :func:`write_student_notebooks` also writes
nbgrader's cell metadata into ``solutions/`` (:func:`add_nbgrader_metadata`: roles follow from the
course's structure, never typed by hand), and a course's ``nbgrader_config.py`` calls
:func:`configure_nbgrader`, so that nbgrader's release has the same cells as ``notebooks/``.

Command line: ``python -m labkit notebooks [--execute] [--only 01]``.
"""

from __future__ import annotations

import copy
import functools
import json
import os
import re
import sys
import time
from collections.abc import Mapping, MutableMapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import nbformat
from nbformat import NotebookNode

from labkit.argcheck import Parser, check_paths, cli_int, existing_folder, output_folder, refuse
from labkit.atomic import write_text

if TYPE_CHECKING:
    from traitlets.config import Config

__all__ = [
    "NOTEBOOK_ENV",
    "NOTEBOOK_ENV_UNSET",
    "DEFAULT_HINT",
    "RAISES_TAG",
    "NBGRADER_SCHEMA_VERSION",
    "EXERCISE_POINTS",
    "HOMEWORK_POINTS",
    "strip_solutions",
    "nbgrader_cell_metadata",
    "add_nbgrader_metadata",
    "answer_sources",
    "points_of_tests",
    "configure_nbgrader",
    "hide_hidden_tests",
    "hidden_test_lines",
    "feedback_text",
    "HIDDEN_TESTS_SHOWN",
    "student_notebook",
    "write_student_notebooks",
    "StudentCopyError",
    "not_a_student_copy",
    "apply_notebook_env",
    "notebook_threads",
    "THREADS_ENV",
    "notebook_env",
    "execute_notebook",
    "sync_check",
    "main",
]

BEGIN_SOLUTION = "### BEGIN SOLUTION"
END_SOLUTION = "### END SOLUTION"
BEGIN_HIDDEN = "### BEGIN HIDDEN TESTS"
END_HIDDEN = "### END HIDDEN TESTS"
HINT_PREFIX = "### HINT:"
#: The cell tag (nbclient, nbval and JupyterLab honour it) of a cell that may raise: an exercise's
#: check cell, which raises NotImplementedError with the hint while the exercise is unanswered.
RAISES_TAG = "raises-exception"
DEFAULT_HINT = "Exercise not answered yet: write your code where it says YOUR CODE HERE"

NOTEBOOK_PATTERN = "[0-9][0-9]_*.ipynb"

# Pinned for every notebook kernel: by execute_notebook (recording) and by conftest.py (testing).
# Two threads keep float results and timings independent of the machine's core count;
# a fixed hash seed keeps set/dict iteration order of strings stable between runs.
NOTEBOOK_ENV: dict[str, str] = {
    "OMP_NUM_THREADS": "2",
    "MKL_NUM_THREADS": "2",
    "OPENBLAS_NUM_THREADS": "2",
    "PYTHONHASHSEED": "0",
    # debugpy otherwise warns about frozen modules on stderr at kernel start.
    "PYDEVD_DISABLE_FILE_VALIDATION": "1",
}
# Removed, so that ipykernel picks its inline backend and figures are stored as images.
# LABKIT_NOTEBOOK_SCALE (how big the notebooks' runs are) is passed through untouched.
NOTEBOOK_ENV_UNSET: tuple[str, ...] = ("MPLBACKEND",)


# --------------------------------------------------------------------------- solutions -> student


def strip_solutions(source: str, drop_hidden_tests: bool = True) -> str:
    """Return ``source`` with solution regions replaced by a stub and hidden tests removed.

    Each ``### BEGIN SOLUTION`` … ``### END SOLUTION`` region becomes ``# YOUR CODE HERE`` and
    ``raise NotImplementedError("<hint>")`` at the BEGIN line's indentation. The hint is taken from
    a ``### HINT: text`` line when it is the first line inside the region, else
    :data:`DEFAULT_HINT`. ``### BEGIN HIDDEN TESTS`` … ``### END HIDDEN TESTS`` regions are dropped,
    unless ``drop_hidden_tests`` is false: nbgrader must see them in its grade cells, to store them
    before its own ClearHiddenTests removes them (:func:`configure_nbgrader`).

    Raises:
        ValueError: a nested or unclosed region or a stray END marker; the message names the
            (1-based) line.
    """
    out: list[str] = []
    region: str | None = None  # None, "solution" or "hidden"
    begin_line = 0
    indent = ""
    region_lines: list[str] = []

    for number, line in enumerate(source.split("\n"), start=1):
        marker = line.strip()
        if marker in (BEGIN_SOLUTION, BEGIN_HIDDEN):
            if region is not None:
                raise ValueError(
                    f"line {number}: {marker!r} inside the region opened on line {begin_line}"
                    " (regions cannot be nested)"
                )
            region = "solution" if marker == BEGIN_SOLUTION else "hidden"
            begin_line = number
            indent = line[: len(line) - len(line.lstrip())]
            region_lines = []
            if region == "hidden" and not drop_hidden_tests:
                out.append(line)
        elif marker in (END_SOLUTION, END_HIDDEN):
            expected = END_SOLUTION if region == "solution" else END_HIDDEN
            if region is None or marker != expected:
                raise ValueError(f"line {number}: {marker!r} without a matching BEGIN marker")
            if region == "solution":
                out.append(f"{indent}# YOUR CODE HERE")
                out.append(f"{indent}raise NotImplementedError({_hint(region_lines)})")
            elif not drop_hidden_tests:
                out.extend(region_lines + [line])
            region = None
        elif region is not None:
            region_lines.append(line)
        else:
            out.append(line)

    if region is not None:
        opened = BEGIN_SOLUTION if region == "solution" else BEGIN_HIDDEN
        raise ValueError(f"line {begin_line}: {opened!r} is never closed")
    return "\n".join(out)


def solution_regions(source: str) -> list[tuple[str, str]]:
    """``(hint, answer)`` of every solution region of a cell: the hint text ("" if none) and the code.

    What :func:`strip_solutions` replaces, for the tests that read hints against their answers.
    """
    regions, lines, inside = [], [], False
    for line in source.split("\n"):
        marker = line.strip()
        if marker == BEGIN_SOLUTION:
            inside, lines = True, []
        elif marker == END_SOLUTION and inside:
            first = lines[0].strip() if lines else ""
            hint = first[len(HINT_PREFIX):].strip() if first.startswith(HINT_PREFIX) else ""
            regions.append((hint, "\n".join(lines[1:] if hint else lines)))
            inside = False
        elif inside:
            lines.append(line)
    return regions


def _hint(region_lines: list[str]) -> str:
    """The hint of a solution region as a Python string literal."""
    first = region_lines[0].strip() if region_lines else ""
    hint = first[len(HINT_PREFIX):].strip() if first.startswith(HINT_PREFIX) else ""
    # A JSON string is also a valid Python string literal, in double quotes.
    return json.dumps(hint or DEFAULT_HINT, ensure_ascii=False)


def student_notebook(nb: NotebookNode) -> NotebookNode:
    """Return a student copy of an instructor notebook: solutions stripped, no outputs.

    Code cells lose their outputs, execution counts and execution timestamps; markdown and
    notebook metadata are kept, nbgrader's cell metadata too (autograding a submission finds its
    cells by their grade_id). Cells with an nbgrader role get the :data:`LOCK_FLAGS` that
    ``nbgrader generate_assignment`` sets, so that both make the same copy. ``nb`` itself is not
    modified.

    Raises:
        ValueError: bad solution markers; the message names the cell and the line.
    """
    student = copy.deepcopy(nb)
    for index, cell in enumerate(student.cells):
        if cell.cell_type != "code":
            continue
        try:
            cell.source = strip_solutions(cell.source)
        except ValueError as error:
            raise ValueError(f"code cell {index}: {error}") from None
        cell.outputs = []
        cell.execution_count = None
        cell.metadata.pop("execution", None)
        role = _cell_role(cell)
        if role is not None:
            cell.metadata.update(LOCK_FLAGS[role])
    return student


# --------------------------------------------------------------------------- nbgrader

#: The version of nbgrader's cell metadata (``metadata.nbgrader``) that nbgrader 0.9 reads and writes.
NBGRADER_SCHEMA_VERSION = 3
#: Points of an exercise's check cell (a ``labkit.course.checks`` call): all or nothing, like the check.
EXERCISE_POINTS = 1
#: Points of a cell whose test is the instructor's hidden asserts (the homework's last cell).
HOMEWORK_POINTS = 1
#: Jupyter's own cell flags that nbgrader's LockCells sets in a student copy, by the cell's role.
LOCK_FLAGS: dict[str, dict[str, bool]] = {
    "answer": {"deletable": False},
    "test": {"deletable": False, "editable": False},
    "read-only": {"deletable": False, "editable": False},
}
#: Cell metadata keys that grading depends on, compared by :func:`sync_check`.
GRADING_KEYS = ("nbgrader", "deletable", "editable")
#: nbgrader per-cell timeout in seconds when autograding: the course's cells train models (nbgrader's default is 30 s).
AUTOGRADE_CELL_TIMEOUT_S = 600

_FIRST_DEF = re.compile(r"^def\s+(\w+)", re.MULTILINE)
_CHECK_CALL = re.compile(r"checks\.check_\w+\(\s*(\w+)")
_EXERCISE_CALL = re.compile(r"(?:checks|coursekit)\.exercise\(\s*(\w+)")  # coursekit.: notebooks of labkit <= 0.6


def _has_marker(source: str, marker: str) -> bool:
    """Whether a line of ``source`` is ``marker`` (what :func:`strip_solutions` acts on)."""
    return any(line.strip() == marker for line in source.split("\n"))


def nbgrader_cell_metadata(nb: NotebookNode) -> list[dict[str, Any] | None]:
    """The ``metadata.nbgrader`` each cell of an instructor notebook needs (``None``: none).

    Why: ``nbgrader generate_assignment`` refuses a solution region outside a solution cell and
    hidden tests outside a grade cell; the roles follow from the course's structure, so they are
    computed here and never typed by hand. A code cell with a solution region is an answer cell
    (grade_id: the first function it defines), one that calls ``labkit.course.checks`` or holds hidden
    tests is an autograded test (``test_<function>``: the checked function, else the answer
    before it), and one that calls ``checks.exercise`` is read-only (``use_<function>``), so that
    autograding restores it and the rest of the notebook runs on what the check judged.

    Raises:
        ValueError: a cell that is both answer and test, an answer that defines no function,
            hidden tests before any answer, or two cells with the same grade_id.
    """
    roles: list[dict[str, Any] | None] = []
    owners: dict[str, int] = {}
    last_answer: str | None = None
    for index, cell in enumerate(nb.cells):
        meta: dict[str, Any] | None = None
        source = cell.source if cell.cell_type == "code" else ""
        answer = _has_marker(source, BEGIN_SOLUTION)
        hidden = _has_marker(source, BEGIN_HIDDEN)
        check = _CHECK_CALL.search(source)
        use = _EXERCISE_CALL.search(source)
        if answer and (check or hidden):
            raise ValueError(f"code cell {index}: a solution region and a test in one cell (split them: "
                             "nbgrader restores a test cell from the instructor's copy, answer included)")
        if answer:
            definition = _FIRST_DEF.search(source)
            if definition is None:
                raise ValueError(f"code cell {index}: a solution region outside a function "
                                 "(an exercise is a function `def my_...`, whose name is the cell's grade_id)")
            last_answer = definition.group(1)
            meta = {"grade": False, "grade_id": last_answer, "locked": False, "solution": True}
        elif check or hidden:
            tested = check.group(1) if check else last_answer
            if tested is None:
                raise ValueError(f"code cell {index}: hidden tests before any solution cell")
            meta = {"grade": True, "grade_id": f"test_{tested}", "locked": True, "solution": False,
                    "points": EXERCISE_POINTS if check else HOMEWORK_POINTS}
        elif use:
            meta = {"grade": False, "grade_id": f"use_{use.group(1)}", "locked": True, "solution": False}
        if meta is not None:
            meta["schema_version"] = NBGRADER_SCHEMA_VERSION
            if meta["grade_id"] in owners:
                raise ValueError(f"code cells {owners[meta['grade_id']]} and {index}: both have nbgrader "
                                 f"grade_id {meta['grade_id']!r}")
            owners[meta["grade_id"]] = index
        roles.append(meta)
    return roles


def answer_sources(nb: NotebookNode) -> dict[str, str]:
    """grade_id: source of each answer cell of an instructor notebook, in notebook order (its roles as
    :func:`nbgrader_cell_metadata` computes them)."""
    roles = nbgrader_cell_metadata(nb)
    return {meta["grade_id"]: cell.source for cell, meta in zip(nb.cells, roles) if meta and meta["solution"]}


def points_of_tests(nb: NotebookNode) -> dict[str, int]:
    """grade_id: points of each autograded test cell of an instructor notebook, in notebook order."""
    return {meta["grade_id"]: meta["points"] for meta in nbgrader_cell_metadata(nb) if meta and meta["grade"]}


def add_nbgrader_metadata(nb: NotebookNode) -> bool:
    """Set every cell's ``metadata.nbgrader`` to :func:`nbgrader_cell_metadata`, in place.

    A cell without a role loses any ``nbgrader`` entry it had (e.g. from an earlier role).
    Returns whether anything changed, so that an unchanged instructor notebook is not rewritten.
    """
    changed = False
    for cell, meta in zip(nb.cells, nbgrader_cell_metadata(nb)):
        if cell.metadata.get("nbgrader") == meta:
            continue
        if meta is None:
            del cell.metadata["nbgrader"]
        else:
            cell.metadata["nbgrader"] = nbformat.from_dict(meta)
        changed = True
    return changed


def _cell_role(cell: NotebookNode) -> str | None:
    """``"answer"``, ``"test"`` or ``"read-only"`` from a cell's nbgrader metadata, else None."""
    meta = cell.metadata.get("nbgrader")
    if not meta:
        return None
    if meta.get("solution"):
        return "answer"
    if meta.get("grade"):
        return "test"
    return "read-only" if meta.get("locked") else None


def configure_nbgrader(c: Config) -> None:
    """Settings for nbgrader in a course's ``nbgrader_config.py``: ``configure_nbgrader(get_config())``.

    Why: nbgrader's own ClearSolutions replaces every solution region by one fixed stub, and the
    exercise's hint (the ``### HINT:`` line) would be lost; labkit's replaces it by the same stub
    as ``python -m labkit notebooks`` (:func:`strip_solutions`), so nbgrader's release and
    ``notebooks/`` have the same cells. Autograding also gets a per-cell timeout long enough for
    the course's cells, and feedback loses the hidden tests' source (:func:`hide_hidden_tests`).
    nbgrader must be installed (it is imported here).
    """
    from nbgrader.converters import GenerateAssignment
    from nbgrader.preprocessors import ClearSolutions

    preprocessors = GenerateAssignment.class_traits()["preprocessors"].default()
    if ClearSolutions not in preprocessors:
        raise RuntimeError("this nbgrader's generate_assignment has no ClearSolutions step to replace")
    hinted = _hinted_clear_solutions()
    c.GenerateAssignment.preprocessors = [hinted if step is ClearSolutions else step for step in preprocessors]
    c.Execute.timeout = AUTOGRADE_CELL_TIMEOUT_S
    # nbgrader's feedback is the autograded notebook as HTML, hidden tests and their tracebacks
    # included, by design (nbgrader#917, #1363): labkit's first feedback step takes them out.
    from nbgrader.converters import GenerateFeedback

    feedback = GenerateFeedback.class_traits()["preprocessors"].default()
    c.GenerateFeedback.preprocessors = [_feedback_without_hidden_tests(), *feedback]


@functools.cache
def _hinted_clear_solutions() -> type:
    """nbgrader's ClearSolutions, with :func:`strip_solutions`'s stub (hint included) in code cells.

    It overrides a private method of nbgrader's (``_replace_solution_region``, nbgrader 0.9.6 as
    pinned): ``tests/test_nbgrader.py`` fails if another nbgrader stops calling it.
    """
    from nbgrader.preprocessors import ClearSolutions

    class HintedClearSolutions(ClearSolutions):
        """ClearSolutions whose code stub is labkit's ``raise NotImplementedError("<hint>")``."""

        def _replace_solution_region(self, cell: NotebookNode, language: str) -> bool:
            if cell.cell_type != "code" or language != "python":
                return super()._replace_solution_region(cell, language)
            # Hidden tests stay: nbgrader stores grade cells with them, then clears them itself.
            stripped = strip_solutions(cell.source, drop_hidden_tests=False)
            replaced = stripped != cell.source
            cell.source = stripped
            return replaced

    return HintedClearSolutions


#: What a feedback shows in place of a hidden-test region: that one was there, not its lines.
HIDDEN_TESTS_SHOWN = "# (hidden tests: not shown)"


def hide_hidden_tests(cell: NotebookNode) -> bool:
    """Take a code cell's hidden tests out of its source and its tracebacks, in place; whether it had any.

    Each ``### BEGIN HIDDEN TESTS`` … ``### END HIDDEN TESTS`` region becomes one
    :data:`HIDDEN_TESTS_SHOWN` line, and each error output of the cell keeps only
    ``<error>: <message>``: IPython's traceback quotes the failing line and the lines around it,
    so it would show a failing hidden test's source. The message is the instructor's (``assert
    ..., message``), what a student may see. Printed output is kept.
    """
    if cell.cell_type != "code" or not _has_marker(cell.source, BEGIN_HIDDEN):
        return False
    lines, hidden = [], False
    for line in cell.source.split("\n"):
        marker = line.strip()
        if marker == BEGIN_HIDDEN:
            hidden = True
            lines.append(line[: len(line) - len(line.lstrip())] + HIDDEN_TESTS_SHOWN)
        elif marker == END_HIDDEN:
            hidden = False
        elif not hidden:
            lines.append(line)
    cell.source = "\n".join(lines)
    for output in cell.get("outputs", []):
        if output.get("output_type") == "error":
            output["traceback"] = [f"{output.get('ename', 'Error')}: {output.get('evalue', '')}"]
    return True


@functools.cache
def _feedback_without_hidden_tests() -> type:
    """An nbgrader preprocessor that applies :func:`hide_hidden_tests` to every cell of a feedback."""
    from nbgrader.preprocessors import NbGraderPreprocessor

    class HideHiddenTests(NbGraderPreprocessor):
        """Feedback without the hidden tests' source (labkit's first GenerateFeedback step)."""

        def preprocess_cell(self, cell: NotebookNode, resources: dict, index: int) -> tuple[NotebookNode, dict]:
            hide_hidden_tests(cell)
            return cell, resources

    return HideHiddenTests


def hidden_test_lines(nb: NotebookNode) -> list[str]:
    """Every line of code inside a ``### BEGIN HIDDEN TESTS`` region of ``nb``, stripped, and without its comment.

    Both forms are returned, so that a feedback that kept the code but lost the comment is caught
    (what ``tests/test_nbgrader.py`` and ``benchmarks/nbgrader_class.py`` look for in a feedback).
    """
    lines, inside = [], False
    for cell in nb.cells:
        for line in cell.source.split("\n") if cell.cell_type == "code" else []:
            marker = line.strip()
            if marker in (BEGIN_HIDDEN, END_HIDDEN):
                inside = marker == BEGIN_HIDDEN
            elif inside and marker:
                lines += [marker, marker.split("  #")[0].strip()]
    return sorted(set(lines))


def feedback_text(path: str | Path) -> str:
    """What the HTML page at ``path`` (an nbgrader feedback) shows a reader: code highlighted token by
    token reads as the code; tags, scripts and styles are gone, ``&gt;`` and the like are characters."""
    from html.parser import HTMLParser

    class Text(HTMLParser):
        def __init__(self) -> None:
            super().__init__()  # convert_charrefs
            self.parts: list[str] = []
            self.hidden = 0

        def handle_starttag(self, tag: str, attrs: list) -> None:
            self.hidden += tag in ("script", "style")

        def handle_endtag(self, tag: str) -> None:
            self.hidden -= tag in ("script", "style")

        def handle_data(self, data: str) -> None:
            if not self.hidden:
                self.parts.append(data)

    parser = Text()
    parser.feed(Path(path).read_text(encoding="utf-8"))
    return "".join(parser.parts)


def _notebooks_in(folder: Path, only: str | None = None) -> list[Path]:
    """The numbered notebooks ``NN_*.ipynb`` of ``folder``, sorted, optionally by prefix."""
    paths = sorted(folder.glob(NOTEBOOK_PATTERN))
    if only is not None:
        paths = [path for path in paths if path.name.startswith(only)]
    return paths


def _write_atomic(nb: NotebookNode, path: Path) -> None:
    """Write ``nb`` to ``path`` so that a reader never sees a half-written file."""
    text = nbformat.writes(nb)
    write_text(path, text if text.endswith("\n") else text + "\n")


class StudentCopyError(ValueError):
    """A student copy would replace its own instructor notebook, or a notebook that is no student copy."""


#: The marker lines of an instructor notebook; a student copy has none (:func:`student_notebook` strips them).
SOLUTION_MARKERS = (BEGIN_SOLUTION, END_SOLUTION, BEGIN_HIDDEN, END_HIDDEN)


def not_a_student_copy(target: Path, source: Path) -> str:
    """Why writing ``source``'s student copy at ``target`` would destroy something; "" if it would not.

    A generated student copy is what :func:`student_notebook` makes: a notebook with no
    :data:`SOLUTION_MARKERS` line in any code cell (outputs or not). Nothing there, or such a copy,
    may be replaced; the instructor notebook itself (the same file, e.g. through a link), another
    instructor notebook, a folder or a file that is no notebook may not.
    """
    if not target.exists():
        return ""  # nothing there (or a dangling link, which the atomic write replaces)
    if target.is_dir():
        return f"{target} is a folder"
    if os.path.samefile(source, target):
        return f"{target} is the instructor notebook {source} itself"
    try:
        nb = nbformat.read(target, as_version=4)
    except Exception as error:  # not JSON, not a notebook, …
        return f"{target} is not a notebook ({type(error).__name__})"
    for index, cell in enumerate(nb.cells):
        markers = [m for m in SOLUTION_MARKERS if cell.cell_type == "code" and _has_marker(cell.source, m)]
        if markers:
            return f"{target} is an instructor notebook, not a student copy (code cell {index} has {markers[0]!r})"
    return ""


def write_student_notebooks(
    solutions_dir: str | Path = "solutions",
    notebooks_dir: str | Path = "notebooks",
    only: str | None = None,
) -> list[Path]:
    """Write ``notebooks/NN_*.ipynb`` from each ``solutions/NN_*.ipynb``; return the paths written.

    Each instructor notebook first gets its nbgrader cell metadata (:func:`add_nbgrader_metadata`),
    written back into ``solutions/`` when it changed (outputs kept), so that ``nbgrader
    generate_assignment`` accepts it. The student copies have no outputs: run
    :func:`execute_notebook` on them afterwards. ``only`` restricts the work to notebooks whose
    name starts with it (e.g. ``"01"``).

    Every notebook is checked before any is written: bad solution markers (ValueError) and a
    target that is not a student copy (:class:`StudentCopyError`, :func:`not_a_student_copy`;
    ``notebooks_dir`` the solutions folder itself, too) leave every file as it was.
    """
    solutions, notebooks = Path(solutions_dir), Path(notebooks_dir)
    if not solutions.is_dir():
        raise FileNotFoundError(f"no solutions folder at {solutions}")
    output_folder(notebooks, "notebooks_dir")
    if notebooks.resolve() == solutions.resolve():
        raise StudentCopyError(f"the notebooks folder {notebooks} is the solutions folder {solutions}: the student "
                               "copies would replace the instructor notebooks; give another folder")
    planned = []
    for source in _notebooks_in(solutions, only):
        nb = nbformat.read(source, as_version=4)
        try:
            changed = add_nbgrader_metadata(nb)
            student = student_notebook(nb)
        except ValueError as error:
            raise ValueError(f"{source}: {error}") from None
        target = notebooks / source.name
        problem = not_a_student_copy(target, source)
        if problem:
            raise StudentCopyError(f"{problem}: refusing to write the student copy of {source} over it; "
                                   "give a folder of student copies, or a new one")
        planned.append((source, nb if changed else None, target, student))
    notebooks.mkdir(parents=True, exist_ok=True)
    written = []
    for source, instructor, target, student in planned:
        if instructor is not None:
            _write_atomic(instructor, source)
        _write_atomic(student, target)
        written.append(target)
    return written


# --------------------------------------------------------------------------- execution


#: Overrides the kernels' thread count (``NOTEBOOK_ENV``'s two), for two runs side by side on two
#: cores: ``LABKIT_NOTEBOOK_THREADS=1`` each, so that neither run's OpenMP team waits at every
#: operation for a thread the other run holds the core of (``.ci/run`` does so). Training results
#: are not bit-for-bit the same at another thread count; the notebooks assert their substance.
THREADS_ENV = "LABKIT_NOTEBOOK_THREADS"
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
MAX_NOTEBOOK_THREADS = 256


def notebook_threads(environ: Mapping[str, str]) -> str:
    """The kernels' thread count: ``$LABKIT_NOTEBOOK_THREADS`` when set, else :data:`NOTEBOOK_ENV`'s.

    Raises:
        ValueError: the variable is set to anything but a whole number from 1 to 256.
    """
    asked = environ.get(THREADS_ENV, "").strip()
    if not asked:
        return NOTEBOOK_ENV["OMP_NUM_THREADS"]
    if not asked.isdigit() or not 1 <= int(asked) <= MAX_NOTEBOOK_THREADS:
        raise ValueError(f"{THREADS_ENV}={asked!r} is not a thread count;"
                         f" valid: a whole number from 1 to {MAX_NOTEBOOK_THREADS} (unset: 2)")
    return str(int(asked))


def apply_notebook_env(environ: MutableMapping[str, str]) -> None:
    """Pin :data:`NOTEBOOK_ENV` and drop :data:`NOTEBOOK_ENV_UNSET` in ``environ``, in place.

    The thread counts follow ``$LABKIT_NOTEBOOK_THREADS`` where it is set (:func:`notebook_threads`).
    """
    threads = notebook_threads(environ)
    for name in NOTEBOOK_ENV_UNSET:
        environ.pop(name, None)
    environ.update(NOTEBOOK_ENV)
    environ.update({name: threads for name in THREAD_VARIABLES})


def notebook_env() -> dict[str, str]:
    """The environment notebook kernels run in: this process's, with the course's pins applied."""
    env = dict(os.environ)
    apply_notebook_env(env)
    return env


def execute_notebook(path: str | Path, timeout_s: int = 600) -> None:
    """Run the notebook at ``path`` top to bottom and store its outputs in place.

    Runs like ``pytest --nbval`` will: kernel ``python3``, the notebook's folder as working
    directory, :func:`notebook_env`. Execution counts are kept (nbval skips cells without one);
    per-cell timestamps are dropped, and so is the widgets' state (notebook metadata
    ``"widgets"``): a replay's state holds every frame as a PNG (about 100 KB in notebook 06),
    would change on every run, and nbval never reads it; each widget's output keeps its film
    strip and summary (:mod:`labkit.widgets`). The file is replaced atomically, and left as it was
    when a cell fails (``nbclient.exceptions.CellExecutionError``) or times out.
    """
    from nbclient import NotebookClient  # imported here: only this function needs a kernel

    path = Path(path)
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(
        nb,
        timeout=timeout_s,
        kernel_name="python3",
        record_timing=False,
        store_widget_state=False,
        resources={"metadata": {"path": str(path.parent.resolve())}},
    )
    client.execute(env=notebook_env())
    nb.metadata.pop("widgets", None)  # also a state saved by Jupyter before
    for cell in nb.cells:
        cell.metadata.pop("execution", None)
        for output in cell.get("outputs", []):
            if output.get("output_type") == "error":
                output["traceback"] = [relative_paths(line) for line in output["traceback"]]
    _write_atomic(nb, path)


#: The folder that holds the ``labkit`` package (the repository root of a checkout).
PACKAGE_ROOT = Path(__file__).resolve().parents[2]


def relative_paths(text: str, root: Path = PACKAGE_ROOT) -> str:
    """``text`` with this machine's checkout path removed (``/home/me/labkit/labkit/x.py`` → ``labkit/x.py``).

    Stored tracebacks then read the same on every machine and leak no one's home folder.
    """
    return text.replace(f"{root}{os.sep}", "")


# --------------------------------------------------------------------------- sync check


def sync_check(
    solutions_dir: str | Path = "solutions", notebooks_dir: str | Path = "notebooks"
) -> list[str]:
    """List how ``notebooks/`` differs from what ``solutions/`` would generate; ``[]`` if in sync.

    Reports a missing student notebook, a student notebook without a solution, an instructor
    notebook whose nbgrader metadata is not what :func:`add_nbgrader_metadata` writes, and cells
    whose type, code source (compared with :func:`strip_solutions`), markdown, tags (a check
    cell's :data:`RAISES_TAG` is what lets an unanswered notebook run on) or nbgrader metadata and
    :data:`LOCK_FLAGS` differ. Outputs and other metadata are not compared.
    """
    solutions, notebooks = Path(solutions_dir), Path(notebooks_dir)
    problems: list[str] = []
    for source in _notebooks_in(solutions):
        target = notebooks / source.name
        if not target.exists():
            problems.append(f"{target}: missing (generate it from {source})")
            continue
        try:
            instructor = nbformat.read(source, as_version=4)
            if add_nbgrader_metadata(instructor):  # so is its student copy: one line says both
                problems.append(f"{source}: nbgrader metadata out of date")
                continue
            expected = student_notebook(instructor)
        except ValueError as error:
            problems.append(f"{source}: {error}")
            continue
        try:
            actual = nbformat.read(target, as_version=4)
        except Exception as error:  # not JSON, not a notebook, …
            problems.append(f"{target}: unreadable ({type(error).__name__}: {error})")
            continue
        problems.extend(_cell_differences(expected, actual, target))
    solution_names = {path.name for path in _notebooks_in(solutions)}
    for target in _notebooks_in(notebooks):
        if target.name not in solution_names:
            problems.append(f"{target}: has no instructor notebook in {solutions}")
    return problems


def _cell_differences(expected: NotebookNode, actual: NotebookNode, target: Path) -> list[str]:
    """Differences in cell types and sources between two notebooks."""
    if len(expected.cells) != len(actual.cells):
        return [f"{target}: {len(actual.cells)} cells, expected {len(expected.cells)}"]
    problems = []
    for index, (want, got) in enumerate(zip(expected.cells, actual.cells)):
        if want.cell_type != got.cell_type:
            problems.append(f"{target}: cell {index} is {got.cell_type}, expected {want.cell_type}")
        elif want.source != got.source:
            what = "code" if want.cell_type == "code" else want.cell_type
            problems.append(f"{target}: cell {index} {what} differs from the solutions notebook")
        elif want.metadata.get("tags", []) != got.metadata.get("tags", []):
            problems.append(f"{target}: cell {index} tags {got.metadata.get('tags', [])} differ from the "
                            f"solutions notebook's {want.metadata.get('tags', [])}")
        elif _grading_metadata(want) != _grading_metadata(got):
            problems.append(f"{target}: cell {index} nbgrader metadata {_grading_metadata(got)} differs from "
                            f"the expected {_grading_metadata(want)}")
    return problems



def _grading_metadata(cell: NotebookNode) -> dict[str, Any]:
    """The part of a cell's metadata that nbgrader reads or writes (see :data:`GRADING_KEYS`)."""
    return {key: cell.metadata[key] for key in GRADING_KEYS if key in cell.metadata}


# --------------------------------------------------------------------------- moved: exercise


def __getattr__(name: str) -> Any:
    """``coursekit.exercise``, deprecated: it is :func:`labkit.course.checks.exercise` (labkit 0.8 drops this name)."""
    if name == "exercise":
        import warnings

        # the checks load only when the old name is used: making notebooks needs none of them
        from labkit.course.checks import exercise

        warnings.warn("labkit.course.coursekit.exercise is deprecated and will be removed in labkit 0.8: use "
                      "labkit.course.checks.exercise (checks.exercise in a notebook)", DeprecationWarning, stacklevel=2)
        return exercise
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# --------------------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    """``python -m labkit notebooks``: write the student notebooks, optionally execute all."""
    parser = Parser(
        prog="python -m labkit notebooks",
        description="Generate notebooks/ from solutions/ (solutions stripped) and, with "
        "--execute, run the solutions and then the student notebooks to store their outputs.",
    )
    parser.add_argument("--execute", action="store_true",
                        help="execute solutions, then student notebooks, storing outputs")
    parser.add_argument("--only", metavar="NN",
                        help="only notebooks whose name starts with this, e.g. 01")
    parser.add_argument("--solutions", default="solutions", help="default: %(default)s")
    parser.add_argument("--notebooks", default="notebooks",
                        help="a folder of student copies, never the solutions (default: %(default)s)")
    parser.add_argument("--timeout", type=cli_int(1), default=600, metavar="S",
                        help="per-cell timeout in seconds (default: %(default)s)")
    args = parser.parse_args(argv)
    check_paths(parser, args, solutions=existing_folder, notebooks=output_folder)

    try:
        written = write_student_notebooks(args.solutions, args.notebooks, only=args.only)
        if not written:
            print(f"no {NOTEBOOK_PATTERN} in {args.solutions}"
                  + (f" starting with {args.only!r}" if args.only else ""), file=sys.stderr)
            return 1
        for path in written:
            print(f"wrote {path}")
        if args.execute:
            solutions = [Path(args.solutions) / path.name for path in written]
            for path in solutions + written:
                start = time.monotonic()
                execute_notebook(path, timeout_s=args.timeout)
                print(f"executed {path} in {time.monotonic() - start:.0f} s")
    except StudentCopyError as error:  # a setting that would destroy an instructor's notebook: nothing written
        return refuse(error)
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except Exception as error:  # a failing cell: nbclient's message shows the cell and traceback
        if type(error).__module__.startswith("nbclient"):
            print(f"error: {error}", file=sys.stderr)
            return 1
        raise
    return 0
