"""The one place labkit makes progress bars and timing notes.

Why one helper: ``pytest --nbval`` compares a notebook's stored outputs with a fresh run, and a
progress bar or a speed figure is different every time. Everything that varies run to run goes
to **stderr** here (``conftest.py`` tells nbval not to compare stderr), and behaves the same when
outputs are recorded and when they are tested. Results that do not vary go to stdout.

The bar is plain ``tqdm`` (text on stderr), never ``tqdm.auto``'s widget: nbval compares a
widget's ``text/plain``.
"""

from __future__ import annotations

import sys

from tqdm import tqdm

__all__ = ["progress", "note"]


def progress(total: int, desc: str, initial: int = 0, unit: str = "it", shown: bool = True) -> tqdm:
    """A text progress bar on stderr; use it as a context manager and call ``.update(k)``.

    ``shown=False``: a bar that prints nothing (the other processes of a torchrun training).
    """
    return tqdm(total=total, desc=desc, initial=initial, unit=unit, file=sys.stderr,
                dynamic_ncols=False, ncols=88, leave=True, disable=not shown)


def note(message: str) -> None:
    """One line on stderr: for figures that vary between runs (times, rates, new-vs-resumed)."""
    print(message, file=sys.stderr, flush=True)
