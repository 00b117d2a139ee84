"""Repository-wide pytest setup, so that ``pytest --nbval`` runs notebooks as they were recorded.

Why: nbval compares each cell's fresh output with the stored one. The stored outputs come from
``labkit.course.coursekit.execute_notebook``, which runs kernels in ``coursekit.notebook_env()``. nbval
starts its kernels with this process's environment, so the same pins go into ``os.environ`` here,
at import time, before any kernel starts.

stderr (warnings, library chatter) is not compared: nbval 0.11 keeps the list of output keys it
skips on the notebook collector (``IPyNbFile.skip_compare``, a tuple read by every cell's
``compare_outputs``), so "stderr" is added there, for notebook items only (nbval #88, #168).
"""

from __future__ import annotations

import os

import pytest

from labkit.course.coursekit import apply_notebook_env

apply_notebook_env(os.environ)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Add "stderr" to the output keys nbval skips when comparing notebook cells."""
    for item in items:
        if item.path.suffix != ".ipynb":
            continue
        for node in (item, item.parent):  # nbval 0.11: the collector; some versions: the item
            skip = getattr(node, "skip_compare", None)
            if skip is not None and "stderr" not in skip:
                node.skip_compare = tuple(skip) + ("stderr",)
