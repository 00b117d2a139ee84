"""nbgrader for the course: the cell metadata its roles need, and the preprocessors its settings swap in.

Why this exists: ``nbgrader generate_assignment`` refuses a solution region outside a solution
cell and hidden tests outside a grade cell, so every instructor cell needs its role in
``metadata.nbgrader``; the roles follow from what the cells hold (:func:`labkit.course.cells.cell_parts`),
so they are computed here (:func:`nbgrader_cell_metadata`) and never typed by hand. A course's
``nbgrader_config.py`` calls :func:`configure_nbgrader`, so that nbgrader's release has the same cells
as ``python -m labkit notebooks`` makes, and its feedback never shows the hidden tests.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import TYPE_CHECKING, Any

import nbformat
from nbformat import NotebookNode

from labkit.course import cells

if TYPE_CHECKING:
    from traitlets.config import Config

__all__ = [
    "NBGRADER_SCHEMA_VERSION",
    "EXERCISE_POINTS",
    "HOMEWORK_POINTS",
    "LOCK_FLAGS",
    "GRADING_KEYS",
    "AUTOGRADE_CELL_TIMEOUT_S",
    "HIDDEN_TESTS_SHOWN",
    "nbgrader_cell_metadata",
    "add_nbgrader_metadata",
    "answer_sources",
    "points_of_tests",
    "lock_role",
    "configure_nbgrader",
    "hide_hidden_tests",
    "hidden_test_lines",
    "feedback_text",
]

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
#: Cell metadata keys that grading depends on, compared by :func:`labkit.course.coursekit.sync_check`.
GRADING_KEYS = ("nbgrader", "deletable", "editable")
#: nbgrader per-cell timeout in seconds when autograding: the course's cells train models (nbgrader's default is 30 s).
AUTOGRADE_CELL_TIMEOUT_S = 600
#: What a feedback shows in place of a hidden-test region: that one was there, not its lines.
HIDDEN_TESTS_SHOWN = "# (hidden tests: not shown)"


# --------------------------------------------------------------------------- metadata


def nbgrader_cell_metadata(nb: NotebookNode) -> list[dict[str, Any] | None]:
    """The ``metadata.nbgrader`` each cell of an instructor notebook needs (``None``: none).

    A code cell with a solution region is an answer cell (grade_id: the first function it
    defines), one that calls ``labkit.course.checks`` or holds hidden tests is an autograded test
    (``test_<function>``: the checked function, else the answer before it), and one that calls
    ``checks.exercise`` is read-only (``use_<function>``), so that autograding restores it and the
    rest of the notebook runs on what the check judged.

    Raises:
        ValueError: a cell that is both answer and test, an answer that defines no function,
            hidden tests before any answer, or two cells with the same grade_id.
    """
    roles: list[dict[str, Any] | None] = []
    owners: dict[str, int] = {}
    last_answer: str | None = None
    for index, cell in enumerate(nb.cells):
        meta: dict[str, Any] | None = None
        parts = cells.cell_parts(cell.source if cell.cell_type == "code" else "")
        tested = parts.checked is not None or parts.hidden_tests
        if parts.answer and tested:
            raise ValueError(f"code cell {index}: a solution region and a test in one cell (split them: "
                             "nbgrader restores a test cell from the instructor's copy, answer included)")
        if parts.answer:
            if parts.first_function is None:
                raise ValueError(f"code cell {index}: a solution region outside a function "
                                 "(an exercise is a function `def my_...`, whose name is the cell's grade_id)")
            last_answer = parts.first_function
            meta = {"grade": False, "grade_id": last_answer, "locked": False, "solution": True}
        elif tested:
            function = parts.checked if parts.checked is not None else last_answer
            if function is None:
                raise ValueError(f"code cell {index}: hidden tests before any solution cell")
            meta = {"grade": True, "grade_id": f"test_{function}", "locked": True, "solution": False,
                    "points": EXERCISE_POINTS if parts.checked is not None else HOMEWORK_POINTS}
        elif parts.used is not None:
            meta = {"grade": False, "grade_id": f"use_{parts.used}", "locked": True, "solution": False}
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


def lock_role(cell: NotebookNode) -> str | None:
    """``"answer"``, ``"test"`` or ``"read-only"`` (a key of :data:`LOCK_FLAGS`) from a cell's nbgrader
    metadata, else None."""
    meta = cells.recorded_role(cell)
    if not meta:
        return None
    if meta.get("solution"):
        return "answer"
    if meta.get("grade"):
        return "test"
    return "read-only" if meta.get("locked") else None


# --------------------------------------------------------------------------- nbgrader's settings


def configure_nbgrader(c: Config) -> None:
    """Settings for nbgrader in a course's ``nbgrader_config.py``: ``configure_nbgrader(get_config())``.

    Why: nbgrader's own ClearSolutions replaces every solution region by one fixed stub, and the
    exercise's hint (the ``### HINT:`` line) would be lost; labkit's replaces it by the same stub
    as ``python -m labkit notebooks`` (:func:`labkit.course.cells.strip_solutions`), so nbgrader's
    release and ``notebooks/`` have the same cells. Autograding also gets a per-cell timeout long
    enough for the course's cells, executes the instructor's cells with each answer run apart
    (:mod:`labkit.course.autograde`), and feedback loses the hidden tests' source
    (:func:`hide_hidden_tests`). nbgrader must be installed (it is imported here).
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
    # autograde executes the instructor's cells, each answer run apart in a sealed child
    # (labkit.course.autograde, labkit.course.isolation), then shows the submission's cells again
    from nbgrader.converters import Autograde  # nbgrader only where a course configures it
    from nbgrader.preprocessors import Execute  # nbgrader only where a course configures it

    from labkit.course.autograde import isolate_answers, restore_answers  # it imports nbgrader's pieces

    steps = Autograde.class_traits()["autograde_preprocessors"].default()
    if Execute not in steps:
        raise RuntimeError("this nbgrader's autograde has no Execute step to grade the answers around")
    at = steps.index(Execute)
    c.Autograde.autograde_preprocessors = [*steps[:at], isolate_answers(), Execute, restore_answers(), *steps[at + 1:]]


@functools.cache
def _hinted_clear_solutions() -> type:
    """nbgrader's ClearSolutions, with labkit's stub (hint included, :func:`~labkit.course.cells.strip_solutions`).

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
            stripped = cells.strip_solutions(cell.source, drop_hidden_tests=False)
            replaced = stripped != cell.source
            cell.source = stripped
            return replaced

    return HintedClearSolutions


# --------------------------------------------------------------------------- feedback without hidden tests


def hide_hidden_tests(cell: NotebookNode) -> bool:
    """Take a code cell's hidden tests out of its source and its tracebacks, in place; whether it had any.

    Each ``### BEGIN HIDDEN TESTS`` … ``### END HIDDEN TESTS`` region becomes one
    :data:`HIDDEN_TESTS_SHOWN` line (:func:`labkit.course.cells.replace_hidden_tests`), and each
    error output of the cell keeps only ``<error>: <message>``: IPython's traceback quotes the
    failing line and the lines around it, so it would show a failing hidden test's source. The
    message is the instructor's (``assert ..., message``), what a student may see. Printed output
    is kept.
    """
    if cell.cell_type != "code" or not cells.has_marker(cell.source, cells.BEGIN_HIDDEN):
        return False
    cell.source = cells.replace_hidden_tests(cell.source, HIDDEN_TESTS_SHOWN)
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
    lines = []
    for cell in nb.cells:
        for line in cells.hidden_lines(cell.source) if cell.cell_type == "code" else []:
            if line.strip():
                lines += [line.strip(), line.strip().split("  #")[0].strip()]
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
