"""One writer per folder: every folder labkit writes is written only while its process holds the folder's lock.

Why: two notebooks open at once, two CI streams, or two terminals resuming one ``python -m labkit
collect`` wrote the same folder at the same time, and one run's clean-up of temporary files deleted
the other's live temporary file (``FileNotFoundError`` on its ``os.replace``). Now a demonstration
folder (:func:`labkit.demos.collect`, and :func:`labkit.shards.merge_shards`' output), a training run
(:func:`labkit.training.train`'s ``out``), a DAgger run (:func:`labkit.dagger.compare`) and so every
entry of the notebooks' cache is written inside ``with folder_lock(folder, what)``: a second process
says once on stderr that it waits, waits, then resumes the folder and finds the work done, and the
folder ends with the bytes one run alone gives.

The lock is :mod:`filelock`'s on :data:`LOCK_FILE` inside the folder (it moves with the folder;
readers of a folder's contents ignore it, :func:`is_bookkeeping`). On Linux and macOS that is
``flock``, which the kernel releases when its holder dies however it dies (SIGKILL included), so a
killed run never makes the next one wait; Windows releases its ``LockFileEx`` lock likewise. Only
the process that called :func:`folder_lock` holds it: a collection's worker processes (spawned,
they inherit no descriptor) write episode files into the folder on their parent's behalf and take
no lock. Within one process the lock is re-entrant: a folder locked again (``cached_train`` calling
``train`` on its folder) is the same hold, counted.

Since every writer of a folder holds its lock, a temporary file of :func:`labkit.atomic.atomic_write`
(``.<name>.<pid>.<random>.tmp``) that the holder finds there was left by a run that died:
:func:`folder_lock` removes them when it takes the lock (:func:`remove_stale_temporaries`), and a
writer whose own worker processes it stopped mid-write calls it again.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from filelock import FileLock, Timeout

from labkit.progress import note

__all__ = ["LOCK_FILE", "LOCK_POLL_S", "folder_lock", "is_bookkeeping", "is_temporary", "remove_stale_temporaries"]

#: The lock file inside every folder labkit writes (empty; it stays there, and readers ignore it).
LOCK_FILE = ".lock"
#: Seconds between two tries of a waiting run (bounded: a released lock is taken within this).
LOCK_POLL_S = 0.2


def is_temporary(path: Path) -> bool:
    """A temporary file of :func:`labkit.atomic.atomic_write` (``.<name>.<pid>.<random>.tmp``)."""
    return path.name.startswith(".") and path.name.endswith(".tmp") and not path.is_dir()


def is_bookkeeping(path: Path) -> bool:
    """The folder's lock file or a temporary file: what a reader of a folder's contents ignores."""
    return path.name == LOCK_FILE or is_temporary(path)


def remove_stale_temporaries(folder: str | os.PathLike) -> None:
    """Remove the temporary files in ``folder`` (not below it). Call it only while holding the folder's lock:
    then every temporary there is of a run that died (or of this run's own workers, once stopped)."""
    for tmp in Path(folder).glob(".*.tmp"):
        if is_temporary(tmp):
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()


def _lock(folder: Path) -> FileLock:
    """The process's one lock object of ``folder`` (filelock's singleton: re-entrant across calls and threads)."""
    return FileLock(folder.resolve() / LOCK_FILE, thread_local=False, is_singleton=True)  # one path: one object


@contextlib.contextmanager
def folder_lock(folder: str | os.PathLike, what: str = "folder") -> Iterator[Path]:
    """Hold ``folder``'s lock inside the block (the folder is made if missing); yields the folder.

    Another process holding it: notes once on stderr that this run waits for the other run of the
    same ``what`` (e.g. "demonstration folder") and the folder, then waits, trying every
    :data:`LOCK_POLL_S` seconds, for as long as that process holds it (Ctrl-C stops the wait). Taken
    first by this process (not re-entered), the dead runs' temporary files are removed.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lock = _lock(folder)
    try:
        lock.acquire(blocking=False)
    except Timeout:
        note(f"{folder}: waiting for another run of this {what} (another process is writing it); "
             "this run goes on from what that one leaves")
        lock.acquire(poll_interval=LOCK_POLL_S)
    try:
        if lock.lock_counter == 1:
            remove_stale_temporaries(folder)
        yield folder
    finally:
        lock.release()
