"""What every check shares: the error a wrong answer raises, tolerances, how feedback is worded, a time limit.

Not a notebook's: the checks of every notebook (``labkit/course/checks/env.py`` … ``experiment.py``)
import from here.
"""

from __future__ import annotations

import functools
import signal
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from labkit.catalog import Item

__all__ = ["CheckFailed", "ATOL", "TENSOR_ATOL", "STAR", "PAN", "TIME_LIMIT_S", "time_limit", "call_answer", "passed",
           "fmt", "close", "item_text"]

#: Absolute tolerance for answers in metres or unitless numbers (float64 round-off is far below).
ATOL = 1e-6
#: Tolerance for float32 tensors (images scaled to [0, 1], losses of values near 1).
TENSOR_ATOL = 1e-5


class CheckFailed(AssertionError):
    """A wrong answer: the message names the input and what was expected in kind."""


#: Seconds a check may run (its own work and the student's calls) before it is stopped. Every check
#: takes milliseconds, except ``check_algorithm_1`` (a few small episodes), which has its own limit.
TIME_LIMIT_S = 30.0


class _TimeUp(BaseException):
    """Raised by the alarm inside a check: a BaseException, so a student's ``except Exception`` cannot swallow it."""


C = TypeVar("C", bound=Callable[..., Any])


def time_limit(seconds: float | None = None) -> Callable[[C], C]:
    """Decorate a check so that it stops, with a clear :class:`CheckFailed`, after ``seconds`` (default :data:`TIME_LIMIT_S`).

    Why: a student's function that loops forever would otherwise hang the notebook's check cell
    with no word of why. The limit is an alarm (``SIGALRM``), so it only applies where one can be
    set: in the main thread, on platforms that have the signal (not Windows), and when no other
    alarm is pending (e.g. a test runner's timeout, left alone). Elsewhere the check runs without a
    limit. The previous handler is restored afterwards. The simulator itself is never limited.
    """

    def decorate(check: C) -> C:
        @functools.wraps(check)
        def limited(*args: Any, **kwargs: Any) -> Any:
            limit = TIME_LIMIT_S if seconds is None else seconds
            if (not hasattr(signal, "SIGALRM") or threading.current_thread() is not threading.main_thread()
                    or signal.getitimer(signal.ITIMER_REAL)[0] > 0):
                return check(*args, **kwargs)

            def stop(signum: int, frame: Any) -> None:
                raise _TimeUp

            previous = signal.signal(signal.SIGALRM, stop)
            try:
                signal.setitimer(signal.ITIMER_REAL, limit)
                try:
                    return check(*args, **kwargs)
                finally:
                    signal.setitimer(signal.ITIMER_REAL, 0)
            except _TimeUp:
                raise CheckFailed(f"your function ran for more than {limit:g} s: does it loop forever?") from None
            finally:
                signal.signal(signal.SIGALRM, previous)

        return limited  # type: ignore[return-value]

    return decorate


def call_answer(name: str, fn: Callable[..., Any], *args: Any, on: str, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)``; an exception other than NotImplementedError becomes feedback."""
    try:
        return fn(*args, **kwargs)
    except NotImplementedError:
        raise  # unanswered: the student sees the exercise's hint
    except Exception as error:
        raise CheckFailed(f"{name} raised {type(error).__name__}: {error} — {on}") from error


def passed(name: str, cases: int) -> None:
    """The one line a right answer prints (docs/instructors.md counts these when grading)."""
    print(f"✓ {name}: all {cases} cases pass")


def fmt(values: Any) -> str:
    """Numbers for people: a short vector with 3 decimals."""
    array = np.asarray(values, dtype=float).reshape(-1)
    return "(" + ", ".join(f"{v:.3f}" for v in array) + ")"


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
