"""What every check shares: the error a wrong answer raises, tolerances, and how feedback is worded."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from labkit.catalog import Item

__all__ = ["CheckFailed", "ATOL", "TENSOR_ATOL", "STAR", "PAN", "call_answer", "passed", "fmt", "close", "item_text"]

#: Absolute tolerance for answers in metres or unitless numbers (float64 round-off is far below).
ATOL = 1e-6
#: Tolerance for float32 tensors (images scaled to [0, 1], losses of values near 1).
TENSOR_ATOL = 1e-5


class CheckFailed(AssertionError):
    """A wrong answer: the message names the input and what was expected in kind."""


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
