"""The grammar of the course's cells: the marker lines, the regions they open, and what a cell is for.

Why this exists: the student copy (:mod:`labkit.course.coursekit`), nbgrader's metadata, release and
feedback (:mod:`labkit.course.nbgrader`) and the Gradescope autograder (:mod:`labkit.course.gradescope`)
all read the same cells. Each of them once scanned the markers itself, with its own idea of what a
stray or nested one means; here is the one reader, so they cannot disagree.

The grammar. A marker is a line whose text, stripped of surrounding blanks, is exactly one of:

- ``### BEGIN SOLUTION`` … ``### END SOLUTION``: an answer. The student copy has a stub in its
  place (``# YOUR CODE HERE`` and ``raise NotImplementedError("<hint>")``, at the BEGIN line's
  indentation).
- ``### HINT: text``, the first line inside a solution region: the hint the stub raises (else
  :data:`DEFAULT_HINT`).
- ``### BEGIN HIDDEN TESTS`` … ``### END HIDDEN TESTS``: the instructor's tests, dropped from the
  student copy, run by the graders.

Regions do not nest, each one is closed, and an END closes a BEGIN of its own kind; an instructor
cell that breaks a rule is refused (:class:`MarkerError`, naming the line). Cells that arrive from
elsewhere (a submission, nbgrader's autograded copy) are read leniently (``strict=False``): a
BEGIN opens a region even inside another, an unclosed region runs to the end of the cell, an END
outside any region is dropped (and one of another kind inside a region is one of its lines); so
what follows a BEGIN of hidden tests is hidden, whatever else the cell holds.

What a code cell is for follows from what it holds (:func:`cell_parts`): an **answer** has a solution
region (inside ``def my_...``), a **check** calls ``checks.check_...(my_...)`` (tagged
:data:`RAISES_TAG`), a **hidden test** has a hidden-tests region, and a cell that **uses** an answer
runs it through ``checks.exercise(my_..., ...)``. nbgrader records those roles in the cell's
metadata (:func:`recorded_role` reads them back).
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = [
    "BEGIN_SOLUTION",
    "END_SOLUTION",
    "BEGIN_HIDDEN",
    "END_HIDDEN",
    "HINT_PREFIX",
    "MARKERS",
    "DEFAULT_HINT",
    "STUB_COMMENT",
    "RAISES_TAG",
    "SOLUTION",
    "HIDDEN",
    "CODE",
    "MarkerError",
    "Region",
    "CellParts",
    "marker_of",
    "markers_in",
    "has_marker",
    "regions",
    "strip_solutions",
    "solution_regions",
    "hidden_pieces",
    "hidden_lines",
    "replace_hidden_tests",
    "cell_parts",
    "recorded_role",
]

BEGIN_SOLUTION = "### BEGIN SOLUTION"
END_SOLUTION = "### END SOLUTION"
BEGIN_HIDDEN = "### BEGIN HIDDEN TESTS"
END_HIDDEN = "### END HIDDEN TESTS"
HINT_PREFIX = "### HINT:"
#: Every marker line, in the order a message about an instructor notebook names them.
MARKERS = (BEGIN_SOLUTION, END_SOLUTION, BEGIN_HIDDEN, END_HIDDEN)
#: What an unanswered exercise raises when its solution region has no ``### HINT:`` line.
DEFAULT_HINT = "Exercise not answered yet: write your code where it says YOUR CODE HERE"
#: The first line of a solution region's stub, where the student writes.
STUB_COMMENT = "# YOUR CODE HERE"
#: The cell tag (nbclient, nbval and JupyterLab honour it) of a cell that may raise: an exercise's
#: check cell, which raises NotImplementedError with the hint while the exercise is unanswered.
RAISES_TAG = "raises-exception"

#: The kinds of :class:`Region`.
SOLUTION, HIDDEN, CODE = "solution", "hidden", "code"
#: Each region kind's BEGIN and END marker.
_PAIRS = {SOLUTION: (BEGIN_SOLUTION, END_SOLUTION), HIDDEN: (BEGIN_HIDDEN, END_HIDDEN)}

_FIRST_DEF = re.compile(r"^def\s+(\w+)", re.MULTILINE)
_CHECK_CALL = re.compile(r"checks\.check_\w+\(\s*(\w+)")
_EXERCISE_CALL = re.compile(r"(?:checks|coursekit)\.exercise\(\s*(\w+)")  # coursekit.: notebooks of labkit <= 0.6


class MarkerError(ValueError):
    """An instructor cell's markers break the grammar: a nested, unclosed or unmatched region."""


# --------------------------------------------------------------------------- lines


def marker_of(line: str) -> str | None:
    """The marker ``line`` is (one of :data:`MARKERS`), or None: a line of code."""
    text = line.strip()
    return text if text in MARKERS else None


def markers_in(source: str) -> list[str]:
    """The markers that appear in ``source``, in :data:`MARKERS`' order (a student copy has none)."""
    found = {marker_of(line) for line in source.split("\n")}
    return [marker for marker in MARKERS if marker in found]


def has_marker(source: str, marker: str) -> bool:
    """Whether a line of ``source`` is ``marker``."""
    return marker in markers_in(source)


# --------------------------------------------------------------------------- regions


@dataclass(frozen=True)
class Region:
    """A run of a cell's lines: code, or a solution or hidden-tests region with its marker lines.

    ``begin`` and ``end`` are the marker lines as written ("" for code, for a region a lenient
    read left unclosed, and ``begin`` "" for a stray END it kept); ``lines`` are those between.
    """

    kind: str  # CODE, SOLUTION or HIDDEN
    lines: tuple[str, ...]
    begin: str = ""
    end: str = ""

    @property
    def indent(self) -> str:
        """The BEGIN line's indentation, where a stub or placeholder goes."""
        return self.begin[: len(self.begin) - len(self.begin.lstrip())]

    @property
    def text(self) -> str:
        """The lines between the markers."""
        return "\n".join(self.lines)

    @property
    def hint(self) -> str:
        """A solution region's hint: its first line's text after ``### HINT:`` ("" when there is none)."""
        first = self.lines[0].strip() if self.lines else ""
        return first[len(HINT_PREFIX):].strip() if first.startswith(HINT_PREFIX) else ""

    @property
    def answer(self) -> str:
        """A solution region's code: its lines without the hint line."""
        return "\n".join(self.lines[1:] if self.hint else self.lines)

    def stub(self) -> list[str]:
        """What a solution region becomes in the student copy: the comment, then the raise of its hint."""
        # A JSON string is also a valid Python string literal, in double quotes.
        hint = json.dumps(self.hint or DEFAULT_HINT, ensure_ascii=False)
        return [f"{self.indent}{STUB_COMMENT}", f"{self.indent}raise NotImplementedError({hint})"]

    def source_lines(self) -> list[str]:
        """The region as written, markers included."""
        return ([self.begin] if self.begin else []) + list(self.lines) + ([self.end] if self.end else [])


def regions(source: str, kinds: tuple[str, ...] = (SOLUTION, HIDDEN), strict: bool = True) -> list[Region]:
    """``source`` as its regions, in order: every line in exactly one (joined, they are ``source``).

    Only the markers of ``kinds`` open and close regions; other marker lines are code. ``strict``
    (an instructor's cell) refuses a broken grammar; lenient (a cell from elsewhere) reads it as
    the module docstring says, never raising.

    Raises:
        MarkerError: (strict) a nested or unclosed region or a stray END marker; the message names
            the (1-based) line.
    """
    begins = {_PAIRS[kind][0]: kind for kind in kinds}
    ends = {_PAIRS[kind][1]: kind for kind in kinds}
    found: list[Region] = []
    kind, begin, begin_number, lines = CODE, "", 0, []

    def close(end: str = "") -> None:
        if lines or begin or end:
            found.append(Region(kind, tuple(lines), begin, end))

    for number, line in enumerate(source.split("\n"), start=1):
        marker = marker_of(line)
        if marker in begins:
            if kind != CODE and strict:
                raise MarkerError(f"line {number}: {marker!r} inside the region opened on line {begin_number}"
                                  " (regions cannot be nested)")
            close()
            kind, begin, begin_number, lines = begins[marker], line, number, []
        elif marker in ends and ends[marker] == kind:
            close(line)
            kind, begin, lines = CODE, "", []
        elif marker in ends and strict:
            raise MarkerError(f"line {number}: {marker!r} without a matching BEGIN marker")
        elif marker in ends and kind == CODE:  # lenient, a stray END: an empty region of its own, kept apart
            close()
            found.append(Region(ends[marker], (), "", line))
            lines = []
        else:  # code, or (lenient) another kind's END inside an open region: one of its lines
            lines.append(line)
    if kind != CODE and strict:
        raise MarkerError(f"line {begin_number}: {_PAIRS[kind][0]!r} is never closed")
    close()
    return found


def strip_solutions(source: str, drop_hidden_tests: bool = True) -> str:
    """``source`` with each solution region replaced by its stub (:meth:`Region.stub`) and hidden tests removed.

    ``drop_hidden_tests`` false keeps the hidden-test regions, markers included: nbgrader must see
    them in its grade cells, to store them before its own ClearHiddenTests removes them.

    Raises:
        MarkerError: a nested or unclosed region or a stray END marker; the message names the line.
    """
    out: list[str] = []
    for region in regions(source):
        if region.kind == SOLUTION:
            out += region.stub()
        elif region.kind == CODE or not drop_hidden_tests:
            out += region.source_lines()
    return "\n".join(out)


def solution_regions(source: str) -> list[tuple[str, str]]:
    """``(hint, answer)`` of every solution region of an instructor cell: the hint ("" if none) and the code.

    What :func:`strip_solutions` replaces, for the tests that read hints against their answers. Read
    leniently (only solution markers count): a region left unclosed is none.
    """
    return [(region.hint, region.answer) for region in regions(source, (SOLUTION,), strict=False)
            if region.kind == SOLUTION and region.begin and region.end]


def hidden_pieces(source: str) -> list[tuple[bool, str]]:
    """``(hidden, code)`` pieces of a grade cell, in order: its hidden-test regions apart from the rest.

    Pieces of nothing but blanks are left out. Read leniently (only hidden-test markers count):
    the autograder runs each piece as a cell of its own.
    """
    pieces = [(region.kind == HIDDEN, region.text) for region in regions(source, (HIDDEN,), strict=False)]
    return [(hidden, code) for hidden, code in pieces if code.strip()]


def hidden_lines(source: str) -> list[str]:
    """The lines of ``source`` inside hidden-test regions, as written (read leniently)."""
    return [line for region in regions(source, (HIDDEN,), strict=False) if region.kind == HIDDEN
            for line in region.lines]


def replace_hidden_tests(source: str, shown: str) -> str:
    """``source`` with each hidden-test region replaced by the one line ``shown``, at its BEGIN line's indentation.

    Read leniently: an unclosed region hides the rest of the cell, and a stray END line goes.
    """
    out: list[str] = []
    for region in regions(source, (HIDDEN,), strict=False):
        if region.kind == CODE:
            out += region.lines
        elif region.begin:
            out.append(region.indent + shown)
    return "\n".join(out)


# --------------------------------------------------------------------------- what a cell is for


@dataclass(frozen=True)
class CellParts:
    """What a code cell holds that decides its role: an answer, a check, hidden tests, a use of an answer."""

    answer: bool  # a solution region
    hidden_tests: bool  # a hidden-tests region
    checked: str | None  # the function a ``checks.check_...(f)`` call checks
    used: str | None  # the answer a ``checks.exercise(f, ...)`` call runs
    first_function: str | None  # the first ``def`` at the cell's top level: an answer's name


def cell_parts(source: str) -> CellParts:
    """The parts of a code cell's ``source`` (markers found leniently: refusing is :func:`regions`' job)."""
    markers = markers_in(source)
    check, use, definition = _CHECK_CALL.search(source), _EXERCISE_CALL.search(source), _FIRST_DEF.search(source)
    return CellParts(answer=BEGIN_SOLUTION in markers, hidden_tests=BEGIN_HIDDEN in markers,
                     checked=check.group(1) if check else None, used=use.group(1) if use else None,
                     first_function=definition.group(1) if definition else None)


def recorded_role(cell: Mapping[str, Any]) -> Mapping[str, Any]:
    """The role nbgrader recorded in a cell (its ``metadata.nbgrader``); empty when none, or not an object.

    Tolerant: a submitted notebook's cells may hold anything.
    """
    meta = cell.get("metadata", {})
    role = meta.get("nbgrader") if isinstance(meta, Mapping) else None
    return role if isinstance(role, Mapping) else {}
