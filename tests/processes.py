"""What the tests that kill a collection's parent share: which of its processes are still alive."""

from __future__ import annotations

from pathlib import Path


def session_processes(sid: int) -> list[int]:
    """Live processes of session ``sid`` (Linux /proc): a collection's parent, workers and resource tracker."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] not in ("Z", "X"):  # after the name: state, ppid, pgrp, session
            pids.append(int(stat.parent.name))
    return pids
