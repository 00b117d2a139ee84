"""The grammar of the course's cells (labkit.course.cells): markers, regions, hints, and what a cell is for.

Why: the student copy, nbgrader and the Gradescope autograder all read cells through this one module;
these tests pin what it reads, and that no other module of labkit scans the markers itself.
"""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

from labkit.course import cells
from labkit.course.cells import (BEGIN_HIDDEN, BEGIN_SOLUTION, DEFAULT_HINT, END_HIDDEN, END_SOLUTION, MarkerError,
                                 cell_parts, hidden_lines, hidden_pieces, recorded_role, regions,
                                 replace_hidden_tests, solution_regions, strip_solutions)

PACKAGE = Path(__file__).resolve().parents[1] / "labkit"

ANSWER = ("def my_area(w, h):\n"
          "    ### BEGIN SOLUTION\n"
          "    ### HINT: multiply the two sides\n"
          "    return w * h\n"
          "    ### END SOLUTION")
GRADE = ("print(my_area(2, 3))\n"
         "### BEGIN HIDDEN TESTS\n"
         "assert my_area(0, 3) == 0, 'a side of 0'\n"
         "### END HIDDEN TESTS\n"
         "print('done')")


def raised(code: str) -> str:
    """The message of the NotImplementedError that ``code`` raises."""
    with pytest.raises(NotImplementedError) as caught:
        exec(code, {})
    return str(caught.value)


# --------------------------------------------------------------------------- markers and regions


@pytest.mark.parametrize("line", [BEGIN_SOLUTION, "    ### BEGIN SOLUTION", "### BEGIN SOLUTION  \t"])
def test_a_marker_is_a_line_of_its_own_whatever_its_indentation(line: str) -> None:
    assert cells.marker_of(line) == BEGIN_SOLUTION


@pytest.mark.parametrize("line", ["x = 1  ### BEGIN SOLUTION", "# BEGIN SOLUTION", "### begin solution",
                                  "### BEGIN SOLUTIONS", '"### BEGIN SOLUTION"'])
def test_anything_else_is_code(line: str) -> None:
    assert cells.marker_of(line) is None
    assert strip_solutions(line) == line


@pytest.mark.parametrize("source", ["", "x = 1\n", ANSWER, GRADE, ANSWER + "\n\n" + GRADE + "\n"])
def test_regions_hold_every_line_once(source: str) -> None:
    found = regions(source)
    assert "\n".join(line for region in found for line in region.source_lines()) == source


def test_regions_are_code_solution_and_hidden_tests_in_order() -> None:
    kinds = [(r.kind, r.text) for r in regions(ANSWER + "\n" + GRADE)]
    assert kinds == [
        (cells.CODE, "def my_area(w, h):"),
        (cells.SOLUTION, "    ### HINT: multiply the two sides\n    return w * h"),
        (cells.CODE, "print(my_area(2, 3))"),
        (cells.HIDDEN, "assert my_area(0, 3) == 0, 'a side of 0'"),
        (cells.CODE, "print('done')"),
    ]


# --------------------------------------------------------------------------- the student copy and hints


def test_a_solution_becomes_the_stub_at_its_indentation_raising_its_hint() -> None:
    stripped = strip_solutions(ANSWER)
    assert stripped == ('def my_area(w, h):\n'
                        '    # YOUR CODE HERE\n'
                        '    raise NotImplementedError("multiply the two sides")')
    namespace: dict = {}
    exec(stripped, namespace)
    with pytest.raises(NotImplementedError, match="multiply the two sides"):
        namespace["my_area"](2, 3)


@pytest.mark.parametrize(("hint_line", "expected"), [
    ("### HINT: use \"np.sum\" \\ axis=0 ⟂", "use \"np.sum\" \\ axis=0 ⟂"),  # quotes, backslash, non-ASCII
    ("### HINT:   spaces around   ", "spaces around"),
    ("### HINT:", DEFAULT_HINT),  # an empty hint is none
    ("x = 1", DEFAULT_HINT),  # no hint line
])
def test_the_hint_is_the_first_line_of_a_solution(hint_line: str, expected: str) -> None:
    source = f"{BEGIN_SOLUTION}\n{hint_line}\n{END_SOLUTION}"
    assert raised(strip_solutions(source)) == expected


def test_a_hint_line_later_in_the_region_is_part_of_the_answer() -> None:
    source = f"{BEGIN_SOLUTION}\nx = 1\n### HINT: too late\n{END_SOLUTION}"
    assert solution_regions(source) == [("", "x = 1\n### HINT: too late")]
    assert raised(strip_solutions(source)) == DEFAULT_HINT


def test_solution_regions_give_each_hint_and_its_answer() -> None:
    two = ANSWER + f"\n\ndef my_b():\n    {BEGIN_SOLUTION}\n    return 2\n    {END_SOLUTION}"
    assert solution_regions(two) == [("multiply the two sides", "    return w * h"), ("", "    return 2")]


def test_the_stub_is_a_valid_python_literal_of_the_hint() -> None:
    (region,) = [r for r in regions(ANSWER) if r.kind == cells.SOLUTION]
    comment, stub = region.stub()
    assert comment == "    # YOUR CODE HERE"
    assert stub == f"    raise NotImplementedError({json.dumps('multiply the two sides')})"


def test_hidden_tests_are_dropped_or_kept_with_their_markers() -> None:
    assert strip_solutions(GRADE) == "print(my_area(2, 3))\nprint('done')"
    assert strip_solutions(GRADE, drop_hidden_tests=False) == GRADE


# --------------------------------------------------------------------------- a broken grammar


@pytest.mark.parametrize(("source", "message"), [
    (f"a\n{BEGIN_SOLUTION}\n{BEGIN_SOLUTION}\n{END_SOLUTION}",
     "line 3: '### BEGIN SOLUTION' inside the region opened on line 2 (regions cannot be nested)"),
    (f"{BEGIN_HIDDEN}\n{BEGIN_SOLUTION}", "line 2: '### BEGIN SOLUTION' inside the region opened on line 1"),
    (f"a\nb\n    {BEGIN_SOLUTION}\nc", "line 3: '### BEGIN SOLUTION' is never closed"),
    (f"{BEGIN_HIDDEN}\nassert True", "line 1: '### BEGIN HIDDEN TESTS' is never closed"),
    (f"a\n{END_SOLUTION}", "line 2: '### END SOLUTION' without a matching BEGIN marker"),
    (f"{BEGIN_SOLUTION}\n{END_HIDDEN}", "line 2: '### END HIDDEN TESTS' without a matching BEGIN marker"),
])
def test_a_broken_grammar_is_refused_naming_the_line(source: str, message: str) -> None:
    with pytest.raises(MarkerError) as caught:
        strip_solutions(source)
    assert str(caught.value).startswith(message)
    assert isinstance(caught.value, ValueError)  # what callers that predate MarkerError catch


def test_a_lenient_read_never_raises_and_hides_what_follows_a_begin() -> None:
    unclosed = f"x = 1\n  {BEGIN_HIDDEN}\n  assert secret\n{BEGIN_HIDDEN}\nassert other"
    assert replace_hidden_tests(unclosed, "# hidden") == "x = 1\n  # hidden\n# hidden"
    assert hidden_lines(unclosed) == ["  assert secret", "assert other"]
    stray = f"a\n{END_HIDDEN}\nb"
    assert replace_hidden_tests(stray, "# hidden") == "a\nb"
    assert hidden_pieces(stray) == [(False, "a"), (False, "b")]
    mixed = f"{BEGIN_SOLUTION}\nx\n{END_HIDDEN}\n{END_SOLUTION}"  # another kind's END inside a region: a line of it
    assert [(r.kind, r.lines) for r in regions(mixed, strict=False)] == [(cells.SOLUTION, ("x", END_HIDDEN))]


# --------------------------------------------------------------------------- grade cells


def test_a_grade_cell_splits_into_visible_and_hidden_pieces() -> None:
    assert hidden_pieces(GRADE) == [(False, "print(my_area(2, 3))"),
                                    (True, "assert my_area(0, 3) == 0, 'a side of 0'"),
                                    (False, "print('done')")]
    assert hidden_pieces(f"{BEGIN_HIDDEN}\nassert x\n{END_HIDDEN}\n\n") == [(True, "assert x")]  # blanks: no piece


def test_hidden_tests_shown_as_one_line_at_their_indentation() -> None:
    cell = f"def f():\n    {BEGIN_HIDDEN}\n    assert g()\n    {END_HIDDEN}\n    return 1"
    assert replace_hidden_tests(cell, "# (not shown)") == "def f():\n    # (not shown)\n    return 1"


# --------------------------------------------------------------------------- what a cell is for


def test_each_role_is_recognised() -> None:
    answer = cell_parts(ANSWER)
    assert (answer.answer, answer.hidden_tests, answer.first_function) == (True, False, "my_area")
    check = cell_parts("checks.check_area(my_area)")
    assert (check.answer, check.checked, check.hidden_tests) == (False, "my_area", False)
    hidden = cell_parts(GRADE)
    assert (hidden.hidden_tests, hidden.checked, hidden.answer) == (True, None, False)
    use = cell_parts("area = checks.exercise(my_area, reference_area)")
    assert (use.used, use.checked, use.answer) == ("my_area", None, False)
    assert cell_parts("area = coursekit.exercise(my_area, ref)").used == "my_area"  # notebooks of labkit <= 0.6
    plain = cell_parts("import numpy as np")
    assert plain == cells.CellParts(False, False, None, None, None)


def test_the_recorded_role_tolerates_any_metadata() -> None:
    assert recorded_role({"metadata": {"nbgrader": {"grade_id": "my_x", "solution": True}}})["grade_id"] == "my_x"
    for cell in ({}, {"metadata": None}, {"metadata": {"nbgrader": ["not", "a", "role"]}}, {"metadata": []}):
        assert recorded_role(cell) == {}


# --------------------------------------------------------------------------- one reader


def test_no_other_module_spells_a_marker() -> None:
    """Marker strings live in cells.py only (docstrings may quote them): every reader goes through it."""
    spelled = (*cells.MARKERS, cells.HINT_PREFIX)
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.name == "cells.py" and path.parent.name == "course":
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        docstrings = {id(node.body[0].value) for node in ast.walk(tree)
                      if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
                      and node.body and isinstance(node.body[0], ast.Expr)
                      and isinstance(node.body[0].value, ast.Constant)}
        for node in ast.walk(tree):
            if (isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings
                    and any(marker in node.value for marker in spelled)):
                found.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno}")
    assert found == [], f"marker strings outside labkit/course/cells.py: {found}"
