"""nbgrader's autograde with every answer graded apart: the two preprocessors :func:`configure_nbgrader` adds.

Why this exists: nbgrader's autograde executes the submitted notebook as it is, with only its
locked cells put back, so a student's answer cell (or a cell the student added, or an unlocked
setup cell the student edited) ran in the kernel that runs the checks and the hidden tests, and
could patch them into passing. :class:`IsolateAnswers`, the first step of the autograde, replaces
the notebook nbgrader executes by the instructor's own (``source/<assignment>/<notebook>.ipynb``),
cell for cell, in which each answer cell is the instructor's stub followed by
:func:`labkit.course.isolation.answer` on the submitted answer's source: the submitted code then
runs only in the sealed child of each call (:mod:`labkit.course.isolation`), never in the kernel.
The answer is found as the Gradescope grader finds it (:func:`labkit.course.submission.answer`:
the cell with its grade_id, else the last that defines the function). After execution,
:class:`RestoreAnswers` puts the student's answer sources back into the autograded notebook (what
the formgrader and the feedback show) and appends the student's other cells that are not the
instructor's (written answers, cells of their own), unrun, after a note that says so.
"""

from __future__ import annotations

import copy
import functools
from pathlib import Path
from typing import Any

import nbformat
from nbformat import NotebookNode

from labkit.course import cells, isolation
from labkit.course.submission import answer

__all__ = ["ANSWER_KEY", "EXTRA_NOTE", "isolated_notebook", "restored_notebook", "isolate_answers",
           "restore_answers"]

#: The cell metadata key that carries a submitted answer's source through execution.
ANSWER_KEY = "labkit_answer"
#: The note before the submitted cells the grader did not run.
EXTRA_NOTE = ("**Cells of the submission that the grader did not run** (they are not the instructor's: written "
              "answers, cells of your own). Only the answer cells were graded, each on its own.")


def isolated_notebook(instructor: NotebookNode, submitted: NotebookNode) -> tuple[NotebookNode, list[NotebookNode]]:
    """The notebook to execute (the instructor's, answers bound apart) and the submission's other cells."""
    by_id: dict[str, NotebookNode] = {}
    for cell in submitted.cells:
        grade_id = cells.recorded_role(cell).get("grade_id")
        if grade_id is not None:
            by_id.setdefault(str(grade_id), cell)
    out = []
    for cell in instructor.cells:
        new = copy.deepcopy(cell)
        role = cells.recorded_role(cell)
        grade_id = str(role.get("grade_id", ""))
        if grade_id in by_id:  # its metadata as nbgrader checked it (checksum included)
            new.metadata = copy.deepcopy(by_id[grade_id].metadata)
        if cell.cell_type == "code":
            new.outputs, new.execution_count = [], None
            if role.get("solution"):
                stub = cells.strip_solutions(cell.source)
                given = answer(grade_id, cell.source, submitted.cells)
                code = given.code if given.code is not None else stub
                notes = "".join(f"print({note!r})\n" for note in given.notes)
                new.source = notes + isolation.cell_code(stub, grade_id, code)
                shown = by_id[grade_id].source if grade_id in by_id else (given.code or stub)
                new.metadata[ANSWER_KEY] = shown
        out.append(new)
    sources = {cell.source.strip() for cell in instructor.cells}
    extra = [copy.deepcopy(cell) for cell in submitted.cells if cell.cell_type in ("code", "markdown")
             and not cells.recorded_role(cell).get("grade_id") and cell.source.strip()
             and cell.source.strip() not in sources]
    for cell in extra:
        if cell.cell_type == "code":
            cell.outputs, cell.execution_count = [], None
    nb = copy.deepcopy(submitted)
    nb.cells = out
    return nb, extra


def restored_notebook(nb: NotebookNode, extra: list[NotebookNode]) -> NotebookNode:
    """``nb`` after execution, in place: each answer cell shows the submitted source; ``extra`` appended, unrun."""
    for cell in nb.cells:
        if ANSWER_KEY in cell.metadata:
            cell.source = cell.metadata.pop(ANSWER_KEY)
    if extra:
        nb.cells.append(nbformat.v4.new_markdown_cell(EXTRA_NOTE))
        nb.cells.extend(extra)
    return nb


def _instructor_path(preprocessor: Any, resources: dict) -> Path:
    """Where nbgrader keeps the instructor notebook of the notebook being autograded."""
    from nbgrader.coursedir import CourseDirectory  # nbgrader only while it autogrades

    coursedir = CourseDirectory(config=preprocessor.config)
    assignment, notebook = resources["nbgrader"]["assignment"], resources["nbgrader"]["notebook"]
    return Path(coursedir.format_path(coursedir.source_directory, ".", assignment)) / f"{notebook}.ipynb"


@functools.cache
def isolate_answers() -> type:
    """The preprocessor that makes :func:`isolated_notebook` the notebook nbgrader executes."""
    from nbgrader.preprocessors import NbGraderPreprocessor  # nbgrader only where a course configures it

    class IsolateAnswers(NbGraderPreprocessor):
        """Execute the instructor's cells, each answer bound apart (labkit's first autograde step)."""

        def preprocess(self, nb: NotebookNode, resources: dict) -> tuple[NotebookNode, dict]:
            isolation.require_sandbox()
            instructor = nbformat.read(_instructor_path(self, resources), as_version=4)
            nb, extra = isolated_notebook(instructor, nb)
            resources["labkit_extra_cells"] = extra
            return nb, resources

    return IsolateAnswers


@functools.cache
def restore_answers() -> type:
    """The preprocessor, right after execution, that applies :func:`restored_notebook`."""
    from nbgrader.preprocessors import NbGraderPreprocessor  # nbgrader only where a course configures it

    class RestoreAnswers(NbGraderPreprocessor):
        """Show the submitted answers and the submission's other cells again (after labkit's execution)."""

        def preprocess(self, nb: NotebookNode, resources: dict) -> tuple[NotebookNode, dict]:
            return restored_notebook(nb, resources.pop("labkit_extra_cells", [])), resources

    return RestoreAnswers
