"""A student copy holds no answer: no line of any solution region of solutions/ is in its notebooks/ copy.

Why: the student copy is made by replacing each solution region with a stub (labkit.course.cells).
A line of an answer outside the markers (a value set above the function, a helper beside it) ships
to students and lets an untouched homework pass its hidden test; a stub that leaks part of its
answer does the same. Every line counts, however short: none of today's answers shares even a
`return` line with its student copy, and a new one should not either.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest

from labkit.course.cells import solution_regions

REPO = Path(__file__).resolve().parents[1]
SOLUTIONS = sorted((REPO / "solutions").glob("[0-9][0-9]_*.ipynb"))


def answer_lines(path: Path) -> list[str]:
    """Every line of every solution region of an instructor notebook, stripped, but blanks and comments."""
    lines = []
    for cell in nbformat.read(path, as_version=4).cells:
        if cell.cell_type == "code":
            for _hint, answer in solution_regions(cell.source):
                lines += [line.strip() for line in answer.splitlines() if line.strip() and not line.strip().startswith("#")]
    return lines


def test_the_answers_are_found():
    assert all(answer_lines(path) for path in SOLUTIONS), "a notebook without an answer to look for"


@pytest.mark.parametrize("path", SOLUTIONS, ids=lambda p: p.stem)
def test_no_student_copy_holds_a_line_of_an_answer(path: Path):
    student = nbformat.read(REPO / "notebooks" / path.name, as_version=4)
    shipped = {line.strip() for cell in student.cells for line in cell.source.splitlines()}
    leaked = [line for line in answer_lines(path) if line in shipped]
    assert not leaked, f"notebooks/{path.name} holds lines of the answers in solutions/{path.name}: {leaked}"
