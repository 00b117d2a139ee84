"""Gradescope autograder: what a notebook's graded cells become, from their outcomes to Gradescope's results JSON.

Why this exists: Gradescope grades tests, and a notebook has cells. Each grade cell of the
instructor notebook becomes one test (its nbgrader points, and the check's own feedback as
``output``); one with hidden tests becomes two, the hidden part a separate test with
``visibility: "after_published"`` whose output is one short line, never its source nor a
traceback. Gradescope's own helper, ``gradescope-utils`` (``JSONTestRunner`` and its decorators),
writes the JSON: each outcome is handed to it as a unittest method that replays it.
"""

from __future__ import annotations

import io
import json
import unittest
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from nbformat import NotebookNode

from labkit.course import cells
from labkit.course.runner import Outcome, Step
from labkit.course.submission import Answer

__all__ = [
    "HIDDEN_VISIBILITY",
    "MAX_OUTPUT_CHARS",
    "MIN_REDACTED_CHARS",
    "Exercise",
    "Test",
    "exercises_of",
    "redacted_lines",
    "notebook_tests",
    "failed_tests",
    "shown",
    "results_json",
]

#: Gradescope's visibility of a hidden test: shown once the instructor publishes the grades.
HIDDEN_VISIBILITY = "after_published"
#: The longest a test's output may be (characters); the rest is cut, with a note.
MAX_OUTPUT_CHARS = 3000
#: A hidden test's line at least this long is blanked from any output it appears in (a safety net:
#: no output is made from hidden sources, but a student's code could print what it read).
MIN_REDACTED_CHARS = 12


@dataclass(frozen=True)
class Exercise:
    """One grade cell of an instructor notebook: the Gradescope test(s) it becomes."""

    grade_id: str  # test_my_x
    function: str  # my_x: the answer it tests
    points: float
    cell: int  # index in the instructor notebook
    visible: bool  # has code outside its hidden-test regions
    hidden: bool  # has hidden-test regions


def exercises_of(nb: NotebookNode) -> list[Exercise]:
    """The grade cells of an instructor notebook (its nbgrader metadata), in order."""
    found = []
    for index, cell in enumerate(nb.cells):
        role = cells.recorded_role(cell)
        if cell.cell_type != "code" or not role.get("grade"):
            continue
        grade_id = str(role.get("grade_id", f"cell_{index}"))
        pieces = cells.hidden_pieces(cell.source)
        found.append(Exercise(grade_id, grade_id.removeprefix("test_"), float(role.get("points", 0) or 0), index,
                              visible=any(not hidden for hidden, _ in pieces), hidden=any(h for h, _ in pieces)))
    return found


def redacted_lines(nb: NotebookNode) -> set[str]:
    """Every line of a hidden-test region of ``nb`` long enough to be recognised (:data:`MIN_REDACTED_CHARS`)."""
    return {line.strip() for cell in nb.cells if cell.cell_type == "code" for line in cells.hidden_lines(cell.source)
            if len(line.strip()) >= MIN_REDACTED_CHARS}


@dataclass(frozen=True)
class Test:
    """One Gradescope test before gradescope-utils writes it."""

    name: str
    max_score: float
    passed: bool
    output: str
    hidden: bool = False
    number: str = ""


def _feedback(outcome: Outcome, cell_timeout_s: int) -> str:
    """What a visible test says: what its cell printed, then its exception's message (the check's feedback)."""
    said = {
        "ok": "",
        "timeout": f"stopped: the cell ran past the {cell_timeout_s} s it may take (does it loop forever?)",
        "stuck": f"stopped: the cell ran past the {cell_timeout_s} s it may take and did not stop when interrupted",
        "dead": "stopped: the Python kernel died in this cell",
        "not run": "not run: the notebook stopped before this cell (see the messages above, or the time limit)",
    }.get(outcome.status)
    if outcome.status == "error":
        if outcome.ename == "NotImplementedError":
            said = f"not answered yet: {outcome.evalue}"
        elif outcome.ename in ("CheckFailed", "AssertionError") and outcome.evalue:
            said = outcome.evalue
        else:
            said = f"{outcome.ename}: {outcome.evalue}" if outcome.evalue else outcome.ename
    return "\n\n".join(part for part in (outcome.stdout, said) if part) or "passed"


def _hidden_feedback(visible_ok: bool, outcomes: Sequence[Outcome]) -> str:
    """What a hidden test says: one line, never its source nor a traceback."""
    if not visible_ok:
        return "failed: the visible part of this test did not pass"
    bad = next((o for o in outcomes if o.status != "ok"), None)
    if bad is None:
        return "passed"
    return f"failed ({bad.ename})" if bad.status == "error" else f"failed ({bad.status})"


def _named(label: str, number: int, exercises: Sequence[Exercise], judged: Callable[[Exercise], tuple]) -> list[Test]:
    """A notebook's tests, each exercise's visible one (if any) then its hidden one (if any), numbered in order.

    ``judged(ex)``: ``(visible passed, visible output, hidden passed, hidden output)``.
    """
    tests = []
    for ex in exercises:
        visible_ok, visible_said, hidden_ok, hidden_said = judged(ex)
        if ex.visible:  # with hidden tests, the cell's points are theirs (they pass only after the visible part)
            tests.append(Test(f"{label}: {ex.function}", 0.0 if ex.hidden else ex.points, visible_ok, visible_said,
                              number=f"{number}.{len(tests) + 1}"))
        if ex.hidden:
            tests.append(Test(f"{label}: {ex.function} (hidden tests)", ex.points, hidden_ok, hidden_said, hidden=True,
                              number=f"{number}.{len(tests) + 1}"))
    return tests


def notebook_tests(label: str, number: int, exercises: Sequence[Exercise], steps: Sequence[Step],
                   outcomes: Sequence[Outcome], answers: Mapping[str, Answer], cell_timeout_s: int) -> list[Test]:
    """The Gradescope tests of one graded notebook, from what each of its cells did."""
    ran: dict[int, list[tuple[Step, Outcome]]] = {}
    for step, outcome in zip(steps, outcomes):
        ran.setdefault(step.cell, []).append((step, outcome))
    answer_outcome = {s.grade_id: o for s, o in zip(steps, outcomes) if s.kind == "answer"}

    def judged(ex: Exercise) -> tuple[bool, str, bool, str]:
        answer = answers.get(ex.function, Answer(""))  # a graded function that is no exercise: nothing to stub
        visible = [o for s, o in ran.get(ex.cell, []) if s.kind == "visible"]
        hidden = [o for s, o in ran.get(ex.cell, []) if s.kind == "hidden"]
        notes = list(answer.notes)
        if answer.code is None:  # stubbed: the notes say why
            return False, "\n\n".join(notes), False, "failed: graded as unanswered (see its visible test)"
        own = answer_outcome.get(ex.function)
        if own is not None and own.status == "error":
            notes.append(f"your answer cell raised {own.ename}" + (f": {own.evalue}" if own.evalue else ""))
        bad = next((o for o in visible if o.status != "ok"), None)
        if bad is not None:
            said = _feedback(bad, cell_timeout_s)
        else:  # every visible part of the cell passed: what they printed (the check's own line)
            said = "\n\n".join(o.stdout for o in visible if o.stdout) or "passed"
        hidden_said = _hidden_feedback(bad is None, hidden)
        if not ex.visible and notes:
            hidden_said = "\n\n".join(notes + [hidden_said])
        hidden_ok = bad is None and all(o.status == "ok" for o in hidden)
        return bad is None, "\n\n".join(notes + [said]), hidden_ok, hidden_said

    return _named(label, number, exercises, judged)


def failed_tests(label: str, number: int, exercises: Sequence[Exercise], why: str) -> list[Test]:
    """Every test of a notebook that could not be graded: 0 points, and why."""
    return _named(label, number, exercises, lambda ex: (False, why, False, why))


def _redact(text: str, hidden: set[str]) -> str:
    """``text`` with every line holding a hidden test's line blanked out."""
    if not hidden:
        return text
    return "\n".join("[a line of a hidden test: not shown]" if any(h in line for h in hidden) else line
                     for line in text.split("\n"))


def _cut(text: str) -> str:
    """``text``, cut to :data:`MAX_OUTPUT_CHARS` with a note of how much more there was."""
    if len(text) <= MAX_OUTPUT_CHARS:
        return text
    return f"{text[:MAX_OUTPUT_CHARS]}\n... ({len(text) - MAX_OUTPUT_CHARS} characters more)"


def shown(text: str, hidden: set[str]) -> str:
    """What a student may read of ``text``: hidden tests' lines blanked out, at most :data:`MAX_OUTPUT_CHARS` long."""
    return _cut(_redact(text, hidden))


def results_json(tests: Sequence[Test], extra: Sequence[dict], leaderboard: Sequence[dict], output: str,
                 elapsed_s: float) -> dict[str, Any]:
    """Gradescope's results JSON, written by gradescope-utils' JSONTestRunner from one replayed test per outcome."""
    # Gradescope's own helper: its runner and decorators make the results' tests (weights, visibility, status)
    from gradescope_utils.autograder_utils.decorators import hide_errors, number, visibility, weight
    from gradescope_utils.autograder_utils.json_test_runner import JSONTestRunner

    class Replay(unittest.TestCase):
        """Each method replays one graded outcome (the cells ran before): prints its feedback, fails if it failed."""

    for k, test in enumerate(tests):
        def replay(self: unittest.TestCase, test: Test = test) -> None:
            if test.passed:
                print(test.output)  # JSONTestRunner buffers it: the test's output
            elif not test.hidden:
                self.fail(test.output)
            else:
                self.fail()  # its message is hide_errors': one line, never the hidden test's source

        replay.__doc__ = test.name  # the runner names a test by its docstring's first line
        replay = weight(test.max_score)(number(test.number)(replay))
        replay = visibility(HIDDEN_VISIBILITY if test.hidden else "visible")(replay)
        if test.hidden:
            replay = hide_errors(test.output)(replay)
        setattr(Replay, f"test_{k:05d}", replay)

    def merge(data: dict[str, Any]) -> None:
        data["tests"] += list(extra)
        data["leaderboard"] += list(leaderboard)
        data["score"] = round(sum(t.get("score", 0.0) for t in data["tests"]), 4)
        data["execution_time"] = round(elapsed_s)
        data["output"] = output

    stream = io.StringIO()
    JSONTestRunner(stream=stream, failure_prefix="", post_processor=merge).run(
        unittest.defaultTestLoader.loadTestsFromTestCase(Replay))
    results = json.loads(stream.getvalue())
    for entry in results["tests"]:
        entry["output"] = entry.get("output", "").rstrip("\n") or entry.get("status", "failed")
    return results
