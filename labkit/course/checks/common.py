"""What every check shares: the error a wrong answer raises, tolerances, how feedback is worded, a time limit.

Not a notebook's: the checks of every notebook (``labkit/course/checks/env.py`` … ``experiment.py``)
import from here. A check calls the student's function only through :func:`call_answer`, which
runs it under the check's time limit (:mod:`labkit.course.checks.guard`), turns whatever it
raises into feedback and says so when it changed its inputs in place
(:mod:`labkit.course.checks.kinds`).
"""

from __future__ import annotations

import contextvars
import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from labkit.catalog import Item
from labkit.course.checks import guard, kinds

__all__ = ["CheckFailed", "ATOL", "TENSOR_ATOL", "STAR", "PAN", "TIME_LIMIT_S", "time_limit", "call_answer", "passed",
           "fmt", "close", "item_text", "shown", "error_text", "answer_values"]

#: Absolute tolerance for answers in metres or unitless numbers (float64 round-off is far below).
ATOL = 1e-6
#: Tolerance for float32 tensors (images scaled to [0, 1], losses of values near 1).
TENSOR_ATOL = 1e-5
#: The most numbers :func:`fmt` writes out; a longer answer is shown by its first ones and its size.
FMT_NUMBERS_MAX = 24
#: The longest an exception's message is quoted in feedback (characters).
ERROR_CHARS_MAX = 300


class CheckFailed(AssertionError):
    """A wrong answer: the message names the input and what was expected in kind."""


#: Seconds a check's calls of the student's function may take together before it is stopped.
#: Every check's calls take milliseconds, except ``check_algorithm_1``'s (a few small episodes),
#: which has its own limit. The check's own work (its reference, a simulator) is not counted.
TIME_LIMIT_S = 30.0


@dataclass
class _CheckRun:
    """One run of a check: the time its calls of the answer have left, what they may still print."""

    limit_s: float
    spent_s: float = 0.0
    printed_left: list[int] = field(default_factory=lambda: [guard.PRINTED_CHARS_MAX])
    dropped_chars: int = 0

    def left_s(self) -> float:
        return self.limit_s - self.spent_s


_RUN: contextvars.ContextVar[_CheckRun | None] = contextvars.ContextVar("labkit_check_run", default=None)

C = TypeVar("C", bound=Callable[..., Any])


def time_limit(seconds: float | str | None = None) -> Callable[[C], C]:
    """Decorate a check so that its calls of the student's function stop after ``seconds`` in all.

    ``seconds`` is a number, the name of a constant of the check's module (read when the check
    runs, so a course or a test can change it), or None for :data:`TIME_LIMIT_S`. When the time is
    up, :func:`call_answer` raises :class:`CheckFailed` ("does it loop forever?"), on any platform
    and in any thread, however the answer loops (see :mod:`labkit.course.checks.guard`). What the
    answer printed beyond a screenful is reported in one line at the end.
    """

    def decorate(check: C) -> C:
        @functools.wraps(check)
        def limited(*args: Any, **kwargs: Any) -> Any:
            if seconds is None:
                limit = TIME_LIMIT_S
            elif isinstance(seconds, str):
                limit = check.__globals__[seconds]
            else:
                limit = seconds
            run = _CheckRun(float(limit))
            token = _RUN.set(run)
            try:
                return check(*args, **kwargs)
            finally:
                _RUN.reset(token)
                if run.dropped_chars:
                    print(f"… and {run.dropped_chars} more characters your function printed, left out")

        return limited  # type: ignore[return-value]

    return decorate


def call_answer(name: str, fn: Callable[..., Any], *args: Any, on: str, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)`` under the check's time limit; whatever goes wrong becomes feedback.

    ``NotImplementedError`` goes through (unanswered: the student sees the exercise's hint). Any
    other exception, running out of time, or changing an argument in place (the notebook goes on
    using it) raises :class:`CheckFailed`, which names the input (``on``).
    """
    run = _RUN.get() or _CheckRun(TIME_LIMIT_S)  # outside a check (a test calling it): the default limit
    before = ([kinds.snapshot(a) for a in args], {k: kinds.snapshot(v) for k, v in kwargs.items()})
    answer = guard.run_answer(fn, args, kwargs, run.left_s(), run.printed_left)
    run.spent_s += answer.elapsed_s
    run.dropped_chars += answer.dropped_chars
    if answer.timed_out:
        still = (" (it is still running, stuck in one long call: restart the kernel to stop it)"
                 if answer.still_running else "")
        raise CheckFailed(f"your function ran for more than {run.limit_s:g} s: does it loop forever?{still}")
    error = answer.error
    if isinstance(error, NotImplementedError):
        raise error  # unanswered: the student sees the exercise's hint
    if isinstance(error, (Exception, SystemExit)):
        raise CheckFailed(f"{name} raised {type(error).__name__}: {error_text(error)} — {on}") from error
    if error is not None:
        raise error  # KeyboardInterrupt raised by the answer itself: an interrupt is an interrupt
    argument = kinds.changed_argument(fn, args, kwargs, before)
    if argument is not None:
        raise CheckFailed(f"{name} changed its argument {argument!r} in place — {on}; leave what it is given as "
                          "it was and return a new value (the caller goes on using its own)")
    return answer.value


def error_text(error: BaseException) -> str:
    """An exception's message, cut to :data:`ERROR_CHARS_MAX`; one whose ``str()`` fails is shown by its type."""
    try:
        text = str(error)
    except Exception:  # noqa: BLE001 - an answer's exception class may break str()
        text = f"<{type(error).__name__} whose message cannot be shown>"
    return text if len(text) <= ERROR_CHARS_MAX else text[: ERROR_CHARS_MAX - 1] + "…"


def answer_values(name: str, got: Any, on: str, holds: str) -> Any:
    """A tensor answer's values (float32, on the CPU) for comparing; feedback when it has none or holds NaN.

    ``holds`` says what the tensor should hold, for the feedback ("one number in [-1, 1] per coordinate").
    """
    try:
        values = kinds.tensor_values(got)
    except kinds.WrongKind as wrong:
        raise CheckFailed(f"{name} returned {wrong} {on}; {holds}, on the CPU like its inputs") from None
    problem = kinds.not_finite(values)
    if problem:
        raise CheckFailed(f"{name} returned a tensor holding {problem} {on}; {holds}")
    return values


def finite_numbers(got: Any, shape: tuple[int, ...], wrong_kind: str, wrong_shape: str, not_finite: str) -> np.ndarray:
    """An answer as finite numbers of ``shape``; else feedback from the check's own three sentences.

    The sentences are templates: ``{wrong}`` (what kind of value came back), ``{shape}``, ``{values}``,
    ``{shown}`` (the answer, cut short) and ``{problem}`` (NaN, infinity) are filled in.
    """
    try:
        values = kinds.numbers(got)
    except kinds.WrongKind as wrong:
        raise CheckFailed(wrong_kind.format(wrong=wrong)) from None
    if values.shape != shape:
        raise CheckFailed(wrong_shape.format(shape=values.shape, shown=shown(got)))
    problem = kinds.not_finite(values)
    if problem:
        raise CheckFailed(not_finite.format(values=fmt(values), problem=problem))
    return values


def passed(name: str, cases: int) -> None:
    """The one line a right answer prints (docs/instructors.md counts these when grading)."""
    print(f"✓ {name}: all {cases} cases pass")


def fmt(values: Any) -> str:
    """Numbers for people: a short vector with 3 decimals (a long one by its first numbers and its size)."""
    array = np.asarray(values, dtype=float).reshape(-1)
    text = ", ".join(f"{v:.3f}" for v in array[:FMT_NUMBERS_MAX])
    return f"({text})" if array.size <= FMT_NUMBERS_MAX else f"({text}, … {array.size} numbers)"


def shown(value: Any) -> str:
    """A value as feedback quotes it: ``repr``, cut short for a huge one."""
    return kinds.shown(value)


def close(a: Any, b: Any, atol: float = ATOL) -> bool:
    """Same shape and within ``atol`` everywhere; False for anything that is not numbers."""
    try:
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    except (TypeError, ValueError):
        return False
    return a.shape == b.shape and bool(np.allclose(a, b, atol=atol, rtol=0.0))


def item_text(item: Item | None) -> str:
    """An item as a sentence says it: "the cyan star", or "nothing"."""
    return "nothing" if item is None else f"the {item[0]} {item[1]}"


#: The example items most checks use.
STAR: Item = ("cyan", "star")
PAN: Item = ("pink", "pan")
