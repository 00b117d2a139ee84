"""Atomic writes: a reader (or a crash) never sees a half-written file; JSON read back with care.

Every file labkit writes — assets, episodes, checkpoints, histories, notebooks —
goes through :func:`atomic_write`: the bytes go to a temporary file in the same
folder, are flushed to disk, and the temporary file is renamed over the target
in one step (``os.replace``). A run killed half-way leaves the old file (or
none), never a truncated one.

The same bytes on every platform: the temporary file is opened with ``O_BINARY`` (Windows
otherwise gives ``os.open`` a text-mode descriptor that turns every ``\n`` byte of a
checkpoint or episode into ``\r\n``), and text is written with ``\n`` line ends, not
``os.linesep``. On Windows ``os.replace`` fails while another program (a reader, an editor,
antivirus, a sync client) has the target open; it is retried a few times
(:data:`REPLACE_RETRY_DELAYS_S`), then :class:`PermissionError` names the file.

What labkit wrote as JSON (results tables, explanations) it reads back through :func:`read_json`,
which answers a folder, a huge file or broken bytes with one error that names the file and says
what to do, instead of a decoder's traceback.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import IO


#: Seconds slept before each retry of an ``os.replace`` that raised PermissionError (Windows: the
#: target is open elsewhere); one more attempt than delays, about 0.75 s in all, then the error.
REPLACE_RETRY_DELAYS_S = (0.05, 0.1, 0.2, 0.4)
#: Added to the flags of ``os.open``: binary mode on Windows (0, i.e. nothing, elsewhere).
O_BINARY = getattr(os, "O_BINARY", 0)


def _replace(tmp: Path, path: Path) -> None:
    """``os.replace(tmp, path)``, retried while it raises PermissionError; then an error naming ``path``."""
    for delay in (*REPLACE_RETRY_DELAYS_S, None):
        try:
            os.replace(tmp, path)
            return
        except PermissionError as error:
            if delay is None:
                raise PermissionError(
                    f"{path}: could not replace it with the newly written file after "
                    f"{len(REPLACE_RETRY_DELAYS_S) + 1} attempts over {sum(REPLACE_RETRY_DELAYS_S):.2f} s "
                    f"({error}); another program probably has it open (on Windows: a notebook or script "
                    f"reading it, an editor, antivirus or a sync client): close it and run again. The "
                    f"file was left as it was.") from error
            time.sleep(delay)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb", encoding: str | None = None) -> Iterator[IO]:
    """``with atomic_write(path) as f: f.write(...)``: the file appears whole when the block ends."""
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    # os.open with 0o666 lets the umask decide the mode, as a plain open() would
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | O_BINARY, 0o666)
    text = {"encoding": encoding, "newline": "\n"} if mode == "w" else {}
    try:
        with os.fdopen(fd, mode, **text) as file:
            yield file
            file.flush()
            os.fsync(file.fileno())
        _replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):  # (Windows: a scanner may hold it) the first error is the one to see
            tmp.unlink(missing_ok=True)
        raise


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write a text file atomically (UTF-8)."""
    with atomic_write(path, "w", encoding="utf-8") as file:
        file.write(text)


#: Largest JSON file labkit reads back (results, explanations, run records): far above any it writes.
MAX_JSON_BYTES = 64 * 2**20


class UnreadableFileError(ValueError):
    """A file that labkit wrote, read back, that is not what labkit writes there: named, with what to do."""


def read_json(path: str | os.PathLike, what: str, fix: str) -> object:
    """The JSON value in ``path``, a file labkit wrote (``what`` names it in errors; ``fix`` says what to do).

    Refused with :class:`UnreadableFileError`, never a raw decoding error: a folder or other
    non-file, a file over :data:`MAX_JSON_BYTES`, bytes that are not UTF-8 JSON (empty, cut off,
    nested beyond Python's recursion limit). A missing file is :class:`FileNotFoundError`.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no {what} at {path}: {fix}")
    if not path.is_file():
        raise UnreadableFileError(f"{path} is not a file, so not a {what}: {fix}")
    if path.stat().st_size > MAX_JSON_BYTES:
        raise UnreadableFileError(f"{path} is larger than any {what} ({MAX_JSON_BYTES // 2**20} MiB): {fix}")
    try:
        return json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as error:
        raise UnreadableFileError(f"{path} is not a readable {what} ({error.__class__.__name__}): {fix}") from None
