"""Gradescope autograder: a submission's notebook run cell by cell in a kernel, each cell's outcome kept.

Why this exists: a submission's code may loop, ignore an interrupt or kill its kernel, and grading
must still go on: every cell runs under a time limit (nbclient, ``interrupt_on_timeout``), and
every step ends with an :class:`Outcome` (ok, error, timeout, stuck, dead or not run), never an
exception. What the outcomes are worth is :mod:`labkit.course.results`' job; which answer to blame
for an incident, and the rerun without it, :mod:`labkit.course.gradescope`'s.
"""

from __future__ import annotations

import re
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import nbformat
from nbformat import NotebookNode

from labkit.course import cells, isolation

if TYPE_CHECKING:
    from labkit.course.submission import Answer

__all__ = [
    "KERNEL_NAME",
    "TIMEOUT_ENAME",
    "INTERRUPT_GRACE_S",
    "INCIDENTS",
    "Step",
    "Outcome",
    "Settings",
    "plan",
    "execute",
]

#: The kernel every notebook runs in (what ``python -m labkit notebooks --execute`` uses).
KERNEL_NAME = "python3"
#: The ename of the reply nbclient makes for a cell that ran past its limit.
TIMEOUT_ENAME = "CellTimeout"
#: Seconds a cell that ran past its limit gets to stop after the interrupt (at most its own limit),
#: before its kernel is killed (an answer that catches KeyboardInterrupt, e.g. with a bare ``except:``).
INTERRUPT_GRACE_S = 10


@dataclass(frozen=True)
class Step:
    """One cell run: an instructor cell, an answer, or one piece of a grade cell."""

    cell: int  # index in the instructor notebook
    kind: str  # "answer", "visible", "hidden" or "code"
    code: str
    grade_id: str = ""


@dataclass(frozen=True)
class Outcome:
    """How a step went: ``ok``, ``error``, ``timeout``, ``stuck``, ``dead`` or ``not run``."""

    status: str
    ename: str = ""
    evalue: str = ""
    stdout: str = ""


#: Outcomes after which a run stops (the kernel is gone or busy) or a culprit answer is taken out.
INCIDENTS = ("timeout", "stuck", "dead")


@dataclass(frozen=True)
class Settings:
    """How a submission's notebooks run: the kernels' environment and the time they have."""

    env: Mapping[str, str]
    cell_timeout_s: int
    deadline: float  # time.monotonic() after which nothing more runs


def plan(nb: NotebookNode, answers: Mapping[str, Answer]) -> list[Step]:
    """The cells to run: the instructor's, answers from ``answers`` (else stubs) bound apart
    (:func:`labkit.course.isolation.cell_code`), grade cells split."""
    steps = []
    for index, cell in enumerate(nb.cells):
        if cell.cell_type != "code" or not cell.source.strip():
            continue
        role = cells.recorded_role(cell)
        grade_id = str(role.get("grade_id", ""))
        if role.get("solution"):
            given = answers.get(grade_id)
            stub = cells.strip_solutions(cell.source)
            code = given.code if given is not None and given.code is not None else stub
            # the kernel runs the instructor's stub; the submitted code runs only in each call's sealed child
            steps.append(Step(index, "answer", isolation.cell_code(stub, grade_id, code), grade_id))
        elif role.get("grade"):
            steps += [Step(index, "hidden" if hidden else "visible", code, grade_id)
                      for hidden, code in cells.hidden_pieces(cell.source)]
        else:
            steps.append(Step(index, "code", cell.source, grade_id))
    return steps


def _text(outputs: Sequence[Mapping[str, Any]]) -> str:
    """What a cell printed (stdout and its value as text), without terminal colours or progress-bar rewrites."""
    parts = []
    for out in outputs:
        if out.get("output_type") == "stream" and out.get("name") == "stdout":
            parts.append(str(out.get("text", "")))
        elif out.get("output_type") == "execute_result":
            parts.append(str(out.get("data", {}).get("text/plain", "")) + "\n")
    return _clean("".join(parts))


def _clean(text: str) -> str:
    """``text`` as a terminal showed it: colour codes gone, each line as its last carriage return left it."""
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", text)
    return "\n".join(line.rsplit("\r", 1)[-1] for line in text.split("\n")).strip()


def _responsive(client: Any, grace_s: float) -> bool:
    """Whether the kernel answers within ``grace_s`` (after a time-out: did the interrupt stop the cell?)."""
    saved = client.timeout
    client.timeout = max(1, int(grace_s))
    try:
        return client.wait_for_reply(client.kc.execute("", store_history=False, silent=True)) is not None
    except Exception:  # the kernel died meanwhile (DeadKernelError) or its channels broke
        return False
    finally:
        client.timeout = saved


def execute(steps: Sequence[Step], cwd: Path, settings: Settings, stops: Callable[[int, str], bool]) -> list[Outcome]:
    """Run ``steps`` in one fresh kernel; every step gets an outcome. ``stops(i, status)``: end the run there."""
    # nbclient runs the kernels; only grading needs it
    from nbclient import NotebookClient
    from nbclient.exceptions import DeadKernelError

    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(s.code) for s in steps])
    nb.metadata["kernelspec"] = {"name": KERNEL_NAME, "display_name": "Python 3", "language": "python"}
    replies: dict[int, Mapping[str, Any]] = {}
    client = NotebookClient(
        nb, kernel_name=KERNEL_NAME, timeout=settings.cell_timeout_s, allow_errors=True, interrupt_on_timeout=True,
        error_on_timeout={"ename": TIMEOUT_ENAME, "evalue": "", "traceback": []}, record_timing=False,
        store_widget_state=False, shutdown_kernel="immediate", shell_timeout_interval=1,
        on_cell_error=lambda cell, cell_index, execute_reply: replies.__setitem__(cell_index, execute_reply["content"]),
        resources={"metadata": {"path": str(cwd)}})
    outcomes: list[Outcome] = []
    started = False
    try:
        with client.setup_kernel(env=dict(settings.env)):
            started = True
            _run_cells(client, nb, replies, outcomes, settings, stops, DeadKernelError)
    except Exception:
        if not started:
            raise  # no kernel: the caller says so
        traceback.print_exc()  # trouble after the cells ran (stopping a dead kernel): their outcomes stand
    return outcomes + [Outcome("not run")] * (len(steps) - len(outcomes))


def _run_cells(client: Any, nb: NotebookNode, replies: Mapping[int, Mapping[str, Any]], outcomes: list[Outcome],
               settings: Settings, stops: Callable[[int, str], bool], dead: type[Exception]) -> None:
    """Run ``nb``'s cells in ``client``'s kernel, appending each one's outcome, until one stops the run."""
    for index, cell in enumerate(nb.cells):
        left_s = settings.deadline - time.monotonic()
        if left_s < 1:
            break
        client.timeout = max(1, int(min(settings.cell_timeout_s, left_s)))
        try:
            client.execute_cell(cell, index)
        except dead:
            outcomes.append(Outcome("dead", stdout=_text(cell.outputs)))
            break
        reply = replies.get(index)
        if reply is None:
            outcomes.append(Outcome("ok", stdout=_text(cell.outputs)))
            continue
        if reply.get("ename") != TIMEOUT_ENAME:
            outcomes.append(Outcome("error", str(reply.get("ename", "")), _clean(str(reply.get("evalue", ""))),
                                    _text(cell.outputs)))
            continue
        if client.timeout < settings.cell_timeout_s:  # cut by the submission's time limit, not its own
            outcomes.append(Outcome("not run", stdout=_text(cell.outputs)))
            break
        status = "timeout" if _responsive(client, min(INTERRUPT_GRACE_S, settings.cell_timeout_s)) else "stuck"
        outcomes.append(Outcome(status, stdout=_text(cell.outputs)))
        if status == "stuck" or stops(index, status):
            break
