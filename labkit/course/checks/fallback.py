"""``checks.exercise(my_fn, labkit_fn)``: a notebook runs on whether or not an exercise is answered.

Why here, beside the checks: it is the one course-kit name a notebook calls besides a check, so a
notebook needs only ``from labkit.course import checks``; and it costs nothing to import, where
:mod:`labkit.course.coursekit` (which makes the student notebooks) pulls nbformat in.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

__all__ = ["exercise", "whose"]

R = TypeVar("R")


def exercise(student_fn: Callable[..., R], reference_fn: Callable[..., R]) -> Callable[..., R]:
    """Wrap a student's exercise function so the notebook runs whether or not it is answered.

    The first call tries ``student_fn``. If it raises ``NotImplementedError``, one line is printed
    (it names neither the hint, which the check cell already showed, nor the reference function,
    whose source would give the answer away), and ``reference_fn`` answers this call and every
    later one. Otherwise ``student_fn`` is used.
    Any other exception from ``student_fn`` propagates: a wrong answer should be seen.
    Whose answer a call gave, :func:`whose` says (so a cell's printout never calls labkit's "yours").
    While graded (``student_fn`` is a :class:`labkit.course.isolation.Isolated`), ``reference_fn``
    answers every call.
    """
    # graded apart (labkit.course.isolation): the cells after an exercise use labkit's version, so
    # that no exercise's grade rests on another's answer
    use_reference = bool(getattr(student_fn, "isolated", False))
    if use_reference:
        print("Graded apart: the cells below use labkit's own version of this exercise.")

    @functools.wraps(student_fn)
    def call(*args: Any, **kwargs: Any) -> R:
        nonlocal use_reference
        if not use_reference:
            try:
                result = student_fn(*args, **kwargs)
                call.answered = True
                return result
            except NotImplementedError:
                use_reference = True
                call.answered = False
                print("Exercise not answered yet: the cells below use labkit's own version until you answer it.")
        return reference_fn(*args, **kwargs)

    call.answered = False if use_reference else None  # None: not known before its first call
    return call


def whose(fn: Callable[..., Any], what: str) -> str:
    """``"your <what>"`` if :func:`exercise`'s ``fn`` answered with the student's function, else
    ``"labkit's <what> (yours is not answered yet)"``: what a printout calls the answer it shows.
    Call it after ``fn``: before its first call nobody knows whose answer it gives."""
    answered = getattr(fn, "answered", True)  # a plain function is the student's own
    if answered is None:
        raise ValueError(f"call {getattr(fn, '__name__', 'the exercise')} before asking whose answer it gave")
    return f"your {what}" if answered else f"labkit's {what} (yours is not answered yet)"
