"""Checks of notebook 05, ``05_frame_stacking.ipynb``: frame stacking (§3.3.2), stage module :mod:`labkit.stacking`.

The reference functions a student replaces, each with its check:

- :func:`labkit.stacking.stack_frames` (the last n frames, oldest first): :func:`check_stack_frames`
- :func:`labkit.stacking.early_fusion` (n stacked frames as one image of n·C channels): :func:`check_early_fusion`

and the homework's hidden test, :func:`grade_clear_view_fraction` (``my_clear_view_fraction``), which
compares the answer with an independent computation on pixel-count tables the notebook does not
have: in the notebook's own table only the first observation gives a clear view, so a formula of n
alone gives its fractions.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from labkit.course.checks.common import CheckFailed, answer_values, call_answer, passed, time_limit

__all__ = ["check_stack_frames", "check_early_fusion", "grade_clear_view_fraction"]

#: Steps per episode: an action is taken in observations 0 … 3 (labkit.rollouts.ACTIONS_PER_EPISODE).
_STEPS = 4
#: Stack sizes the homework's hidden test asks about (the notebook's are 1 … 4).
GRADE_FRAMES = (1, 2, 3, 4, 6)


@time_limit()
def check_stack_frames(fn: Callable[[Sequence[Any], int], list[Any]]) -> None:
    """Check ``fn(history, n) -> the last n entries, oldest first, the first repeated where fewer exist``.

    The reference is :func:`labkit.stacking.stack_frames`.
    """
    from labkit.stacking import stack_frames  # labkit.stacking imports torch: notebooks 01-03 import the checks without it

    cases = 0
    for n in (4, 1, 3):
        for length in range(1, 7):
            history = [f"o{t}" for t in range(length)]
            on = f"history of {length} observation(s) {history} and n={n}"
            got = call_answer("stack_frames", fn, list(history), n, on=f"for a {on}")
            want = stack_frames(history, n)
            got = list(got) if isinstance(got, (list, tuple)) else got
            if isinstance(got, list) and _same_entries(got, want):
                cases += 1
                continue
            if not isinstance(got, list):
                mistake = f"it returned {type(got).__name__}; return a list of n entries of history"
            elif len(got) != n:
                mistake = f"it returned {len(got)} entries; the stack always holds n"
            elif _same_entries(got, want[::-1]):
                mistake = "the entries are newest first; the stack is oldest first, the current observation last"
            elif not _same_entry(got[-1], history[-1]):
                mistake = "the last entry must be the current observation, history[-1]"
            elif any(not any(_same_entry(entry, h) for h in history) for entry in got):
                mistake = "it holds something that is not an entry of history: repeat the first entry instead"
            elif length < n:
                mistake = "before n observations exist, the missing older ones are copies of the first, history[0]"
            else:
                mistake = "these are not the last n entries"
            raise CheckFailed(f"stack_frames is wrong for a {on}: {mistake}.")
    return passed("stack_frames", cases)


def _same_entry(got: Any, entry: str) -> bool:
    """An answer's entry is history's ``entry`` (the check's entries are strings; an array's ``==`` is not asked)."""
    return isinstance(got, str) and got == entry


def _same_entries(got: list, want: list[str]) -> bool:
    return len(got) == len(want) and all(_same_entry(g, w) for g, w in zip(got, want))


@time_limit()
def check_early_fusion(fn: Callable[[Any], Any]) -> None:
    """Check ``fn(frames) -> (B, n·C, H, W)`` for stacked frames (B, n, C, H, W).

    The reference is :func:`labkit.stacking.early_fusion`.
    """
    # torch when a check runs: the checks of notebooks 01-03 import without it
    import torch

    from labkit.stacking import early_fusion

    cases = [(2, 3, 2, 2, 3), (1, 4, 11, 2, 2), (3, 1, 3, 2, 4)]
    for shape in cases:
        frames = torch.arange(int(np.prod(shape)), dtype=torch.float32).reshape(shape)
        on = f"frames of shape (B, n, C, H, W) = {shape}"
        got = call_answer("early_fusion", fn, frames.clone(), on=f"for {on}")
        want = early_fusion(frames)
        if not isinstance(got, torch.Tensor) or tuple(got.shape) != tuple(want.shape):
            shape_got = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
            raise CheckFailed(f"early_fusion returned {shape_got} for {on}; the result is (B, n·C, H, W): "
                              "one image per batch element with n·C channels")
        if got.dtype != want.dtype:
            raise CheckFailed(f"early_fusion returned dtype {got.dtype} for {on}; keep the frames' dtype "
                              f"({want.dtype}): fusing only moves their numbers")
        got = answer_values("early_fusion", got, f"for {on}", "the frames' own numbers, (B, n·C, H, W)")
        if torch.equal(got, want):
            continue
        interleaved = frames.transpose(1, 2).reshape(want.shape)
        if torch.equal(got, interleaved):
            mistake = ("it interleaves the frames (channel 0 of every frame, then channel 1, …); keep each "
                       "frame's C channels together, frame 0's first")
        else:
            mistake = "its pixels are mixed up: only the frame and channel axes are merged, in that order"
        raise CheckFailed(f"early_fusion is wrong for {on}: {mistake}.")
    return passed("early_fusion", len(cases))


def _grade_tables() -> list[tuple[str, np.ndarray]]:
    """Pixel-count tables (episodes x 5 observations) the notebook never shows, each with its description."""
    rng = np.random.default_rng(2024)
    revealed = np.array([[120, 30, 40, 150, 160], [80, 10, 90, 20, 80], [60, 60, 5, 5, 0]])
    return [
        ("7 episodes of random counts", rng.integers(0, 300, size=(7, 5))),
        ("3 episodes where a later observation shows the object as clearly or more clearly", revealed),
        ("2 episodes whose object is never hidden (every count the same)", np.full((2, 5), 42)),
        ("1 episode whose object is hidden from observation 1 on", np.array([[90, 0, 0, 0, 0]])),
    ]


def _clear_view_fraction(counts: np.ndarray, n: int) -> float:
    """The reference: over steps t = 0 … 3 of every episode, whether the best count in the stack ending at t
    (observations max(0, t-n+1) … t) is at least the first observation's; the mean."""
    clear = [counts[:, [max(0, t - n + 1 + k) for k in range(n)]].max(axis=1) >= counts[:, 0] for t in range(_STEPS)]
    return float(np.mean(clear))


@time_limit()
def grade_clear_view_fraction(fn: Callable[[np.ndarray, int], float]) -> None:
    """Grade ``fn(counts, n) -> fraction of transitions with a clear view`` (notebook 05's homework, hidden test).

    The reference is :func:`_clear_view_fraction`, on tables of :func:`_grade_tables` and stack sizes
    :data:`GRADE_FRAMES`. Raises :class:`CheckFailed` naming what is wrong; prints nothing.
    """
    for described, counts in _grade_tables():
        for n in GRADE_FRAMES:
            on = f"for n={n} and counts {counts.tolist()} ({described})"
            got = call_answer("clear_view_fraction", fn, counts.copy(), n, on=on)
            want = _clear_view_fraction(counts, n)
            try:
                value = float(got)
            except (TypeError, ValueError):
                raise CheckFailed(f"clear_view_fraction returned {shown(got)} {on}; return one number, a fraction "
                                  "in [0, 1]") from None
            if abs(value - want) <= 1e-9:
                continue
            steps = range(_STEPS)
            if abs(value - 100 * want) <= 1e-6:
                mistake = "it is in percent; return a fraction in [0, 1]"
            elif abs(value - min(n / _STEPS, 1.0)) <= 1e-9:
                mistake = ("it depends on n alone; a clear view depends on the counts: any frame of the stack may "
                           "show the object as clearly as the first observation")
            elif abs(value - float(np.mean([counts[:, t] >= counts[:, 0] for t in steps]))) <= 1e-9:
                mistake = "it looks at the newest frame only; the stack holds n frames, and the best of them counts"
            elif abs(value - float(np.mean([counts[:, [max(0, t - n + 1 + k) for k in range(n)]].max(axis=1)
                                            > counts[:, 0] for t in steps]))) <= 1e-9:
                mistake = "a view as clear as the first observation's counts too: at least, not more than"
            elif abs(value - float(np.mean([counts[:, [max(0, t - n + 1 + k) for k in range(n)]].max(axis=1)
                                            >= counts[:, 0] for t in range(counts.shape[1])]))) <= 1e-9:
                mistake = ("it counts 5 steps per episode; an action is taken in observations 0 to 3, so there "
                           f"are {_STEPS} transitions per episode (the last observation has no action)")
            else:
                mistake = ("for every step t = 0 … 3 of every episode, take the largest count among the frames of "
                           "the stack ending at t (stacking.frame_indices(t, n)), compare it with the episode's "
                           "first count (>=), and average over all transitions")
            raise CheckFailed(f"clear_view_fraction returned {value:.4f} {on}: {mistake}.")
