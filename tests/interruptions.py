"""A training run cut short right after its first epoch was saved, as a crash or a kill would cut it.

Shared by the tests that resume such a run (tests/test_training.py, test_val_loss.py,
test_devices.py, test_task_records.py): each must find in ``last.pt`` what a resume needs.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import pytest

import labkit.training as training


class Crash(Exception):
    """The run died."""


@contextlib.contextmanager
def crash_after_first_save(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Inside the block, ``train`` dies right after it saved epoch 1; the block expects that death."""
    real_save = training._save_run

    def save_then_crash(*args, **kwargs):
        real_save(*args, **kwargs)
        raise Crash

    monkeypatch.setattr(training, "_save_run", save_then_crash)
    try:
        with pytest.raises(Crash):
            yield
    finally:
        monkeypatch.setattr(training, "_save_run", real_save)
