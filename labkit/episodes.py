"""One demonstration attempt: its seed, its file's name, whether it is kept, and the process that rolls attempts out.

Kept apart from :mod:`labkit.demos` so that a collection worker imports numpy and pybullet but
not torch (about 450 MiB less memory and a second less start-up per worker process). The file
format is :mod:`labkit.rollouts`' (:data:`labkit.rollouts.EPISODE_ARRAYS`, described for people in
``data/README.md``), the one every saved episode has.
"""

from __future__ import annotations

import contextlib
import multiprocessing.connection
import multiprocessing.context
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

try:
    import resource
except ImportError:  # Windows has no resource module: peak_rss_mib asks the Win32 API instead
    resource = None

from labkit.env import PutInEnv
from labkit.oracle import run_episode
from labkit.rollouts import ACTIONS_PER_EPISODE, episode_arrays, write_npz_atomic

EPISODE_GLOB = "episode_*.npz"
EPISODE_RE = re.compile(r"^episode_(\d{6,})\.npz$")


def episode_seed(seed: int, attempt: int) -> int:
    """The seed of attempt ``attempt`` of a collection started with ``seed``.

    A hash of the pair (``numpy.random.SeedSequence``), not ``seed + attempt``, so that the
    collections for seeds 0 and 1 share no episodes.
    """
    return int(np.random.SeedSequence([int(seed), int(attempt)]).generate_state(1)[0])


def episode_path(folder: Path, attempt: int) -> Path:
    """Where the episode of attempt ``attempt`` is stored (named by attempt, never renumbered)."""
    return Path(folder) / f"episode_{attempt:06d}.npz"


def failure_reason(actions: list[dict], infos: list[dict]) -> str | None:
    """Why an oracle episode is not kept (``None``: keep it). Kept episodes have exactly 4 actions."""
    last = infos[-1]
    if last["success"] and len(actions) == ACTIONS_PER_EPISODE:
        return None
    if last["failure"]:
        return str(last["failure"])
    if last["success"]:
        return f"succeeded after {len(actions)} actions instead of {ACTIONS_PER_EPISODE}"
    return "f_eval = 0: the object is not in the container"


#: The state of a collection process (its env, folder and seed), set once by :func:`init_worker`
#: so that each task sent to the process is just an attempt index.
_WORKER: dict[str, Any] = {}


def init_worker(env_kwargs: dict[str, Any], folder: str, seed: int) -> None:
    """Per process: one env reused for every attempt (reset rebuilds the scene from its seed)."""
    _WORKER.update(env=PutInEnv(**env_kwargs), folder=Path(folder), seed=seed)


def init_pool_worker(env_kwargs: dict[str, Any], folder: str, seed: int) -> None:
    """:func:`init_worker` in a worker process: Ctrl-C is left to the parent, which stops the workers.

    (Otherwise each worker prints its own KeyboardInterrupt traceback.) The worker also ends
    itself when the parent is gone (:func:`exit_with_parent`).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    exit_with_parent()
    init_worker(env_kwargs, folder, seed)


#: Exit status of a worker that ended itself because its parent was gone.
PARENT_GONE_EXIT_STATUS = 3
#: Seconds between looks at the parent's process id, where there is no sentinel to wait on.
PARENT_POLL_S = 0.5
#: Held while a worker writes an episode file: a worker whose parent is gone first lets it finish,
#: so that it leaves a whole file or none, never a temporary one.
_WRITING = threading.Lock()


def exit_with_parent() -> None:
    """End this process (``os._exit``) as soon as its parent is gone, however the parent ended.

    A parent killed with SIGKILL (or TerminateProcess) cannot stop its workers; they would keep
    rolling out and writing episodes. A daemon thread waits on the parent's sentinel
    (``multiprocessing.parent_process()``: a pipe on POSIX, a process handle on Windows, closed or
    signalled when the parent ends), or where there is none polls the parent's pid. Once the
    workers are gone, multiprocessing's resource tracker sees its last client go and exits too.
    """
    parent = multiprocessing.parent_process()
    try:
        sentinel = parent.sentinel if parent is not None else None
    except ValueError:  # (a parent process object without one)
        sentinel = None
    threading.Thread(target=_exit_when_parent_gone, args=(sentinel, os.getppid()), name="labkit-exit-with-parent",
                     daemon=True).start()


def _exit_when_parent_gone(sentinel: Any, parent_pid: int) -> None:
    _wait_for_parent(sentinel, parent_pid)
    with _WRITING:  # a write in progress finishes (a fraction of a second); none starts after it
        os._exit(PARENT_GONE_EXIT_STATUS)


def _wait_for_parent(sentinel: Any, parent_pid: int) -> None:
    """Return once the parent is gone: its sentinel is ready or, without one, this process has another parent."""
    if sentinel is not None:
        try:
            multiprocessing.connection.wait([sentinel])
            return
        except OSError:  # a sentinel that cannot be waited on: look at the parent's pid instead
            pass
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_S)


#: Serialises the moments a :class:`WorkerProcess` hides ``__main__`` (one start at a time).
_MAIN_HIDDEN = threading.Lock()


@contextlib.contextmanager
def main_not_rerun() -> Iterator[None]:
    """While processes start: ``__main__`` without a file or spec, so spawn does not re-run it in them.

    A spawned process normally runs the caller's script again (as ``__mp_main__``) before its
    task. A collection worker needs none of it (its code is in this module), and re-running it is
    what breaks: a script with no ``if __name__ == "__main__":`` guard calls collect_demos again
    in every worker; code piped on stdin has no file to run; and a script that imports torch
    costs each worker the memory this module avoids. Jupyter's ``__main__`` has neither already.
    """
    main = sys.modules.get("__main__")
    with _MAIN_HIDDEN:
        saved = {key: vars(main)[key] for key in ("__file__", "__spec__")
                 if main is not None and vars(main).get(key) is not None}
        for key in saved:
            setattr(main, key, None)
        try:
            yield
        finally:
            for key, value in saved.items():
                setattr(main, key, value)


class WorkerProcess(multiprocessing.context.SpawnProcess):
    """A spawned collection worker that does not re-run the caller's ``__main__`` (:func:`main_not_rerun`).

    Defined here, not in :mod:`labkit.demos`, because the new process unpickles it by name, and
    importing this module does not import torch.
    """

    def start(self) -> None:
        with main_not_rerun():
            super().start()


def close_worker() -> None:
    """Close the env of :func:`init_worker` (in-process collection)."""
    env = _WORKER.pop("env", None)
    if env is not None:
        env.close()


def run_attempt(attempt: int) -> tuple[int, str | None, int, float]:
    """Roll out attempt ``attempt``; write its file if it succeeded.

    Returns ``(attempt, failure reason or None, process id, peak RSS of this process in MiB)``.
    """
    env, folder, seed = _WORKER["env"], _WORKER["folder"], _WORKER["seed"]
    s = episode_seed(seed, attempt)
    observations, actions, infos = run_episode(env, seed=s)
    reason = failure_reason(actions, infos)
    if reason is None:
        with _WRITING:
            write_npz_atomic(episode_path(folder, attempt), episode_arrays(observations, actions, infos, attempt, s))
    return attempt, reason, os.getpid(), peak_rss_mib()


def peak_rss_mib() -> float:
    """Peak resident memory of this process in MiB.

    Linux: ``VmHWM`` of /proc/self/status, because ``ru_maxrss`` survives the exec of a spawned
    worker and would report the parent's peak. macOS and other Unixes: ``ru_maxrss``. Windows (no
    ``resource`` module): the process's peak working set. NaN where none of these can be read.
    """
    if sys.platform.startswith("linux"):
        try:
            for line in Path("/proc/self/status").read_text(encoding="ascii", errors="replace").splitlines():
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
        except (OSError, ValueError, IndexError):
            pass
    if resource is not None:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
        return peak / 2**20 if sys.platform == "darwin" else peak / 1024.0
    if sys.platform == "win32":
        try:
            return _windows_peak_working_set() / 2**20
        except (ImportError, OSError, AttributeError, ValueError):
            pass
    return float("nan")


def _windows_peak_working_set() -> int:
    """Bytes: ``PeakWorkingSetSize`` of this process (Win32 ``GetProcessMemoryInfo``)."""
    import ctypes
    from ctypes import wintypes

    class Counters(ctypes.Structure):  # PROCESS_MEMORY_COUNTERS
        _fields_ = [("cb", wintypes.DWORD), ("PageFaultCount", wintypes.DWORD),
                    *((name, ctypes.c_size_t) for name in (
                        "PeakWorkingSetSize", "WorkingSetSize", "QuotaPeakPagedPoolUsage", "QuotaPagedPoolUsage",
                        "QuotaPeakNonPagedPoolUsage", "QuotaNonPagedPoolUsage", "PagefileUsage",
                        "PeakPagefileUsage"))]

    kernel32 = ctypes.WinDLL("kernel32")  # own instances: argtypes set here touch no one else's
    psapi = ctypes.WinDLL("psapi")
    kernel32.GetCurrentProcess.restype = wintypes.HANDLE
    psapi.GetProcessMemoryInfo.argtypes = [wintypes.HANDLE, ctypes.POINTER(Counters), wintypes.DWORD]
    psapi.GetProcessMemoryInfo.restype = wintypes.BOOL
    counters = Counters()
    counters.cb = ctypes.sizeof(Counters)
    if not psapi.GetProcessMemoryInfo(kernel32.GetCurrentProcess(), ctypes.byref(counters), counters.cb):
        raise OSError("GetProcessMemoryInfo failed")
    return int(counters.PeakWorkingSetSize)
