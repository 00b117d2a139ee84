"""One demonstration episode: its file format, and the process that rolls attempts out.

Kept apart from :mod:`labkit.demos` so that a collection worker imports numpy and pybullet but
not torch (about 450 MiB less memory and a second less start-up per worker process). The format
is described for people in ``data/README.md``; :data:`EPISODE_ARRAYS` is its definition here.
"""

from __future__ import annotations

import contextlib
import io
import multiprocessing.context
import os
import re
import signal
import sys
import threading
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

try:
    import resource
except ImportError:  # Windows has no resource module: peak_rss_mib asks the Win32 API instead
    resource = None

from labkit.atomic import atomic_write
from labkit.env import PutInEnv
from labkit.oracle import ACTIONS_PER_EPISODE, run_episode

#: Version of the on-disk format (data/README.md); bump it when a file's layout changes.
FORMAT_VERSION = 1
#: Observations per kept episode: the initial one and one after each action.
OBSERVATIONS_PER_EPISODE = ACTIONS_PER_EPISODE + 1
EPISODE_GLOB = "episode_*.npz"
EPISODE_RE = re.compile(r"^episode_(\d{6,})\.npz$")
#: Fixed zip timestamp: the same attempt gives the same file, byte for byte.
ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
#: zlib level for episode files: 1 is several times faster than 6 and barely larger for renders.
ZIP_COMPRESS_LEVEL = 1

#: Arrays of one episode file: name -> (dtype, shape; "H", "W" from the image size).
EPISODE_ARRAYS: dict[str, tuple[str, tuple[Any, ...]]] = {
    "rgb_top": ("uint8", (OBSERVATIONS_PER_EPISODE, "H", "W", 3)),
    "rgb_front": ("uint8", (OBSERVATIONS_PER_EPISODE, "H", "W", 3)),
    "seg_top": ("uint8", (OBSERVATIONS_PER_EPISODE, "H", "W")),
    "seg_front": ("uint8", (OBSERVATIONS_PER_EPISODE, "H", "W")),
    "ee_state": ("float32", (OBSERVATIONS_PER_EPISODE, 2)),
    "action_pos": ("float32", (ACTIONS_PER_EPISODE, 3)),
    "action_rot": ("float32", (ACTIONS_PER_EPISODE, 4)),
    "action_release": ("uint8", (ACTIONS_PER_EPISODE,)),
    "pos_error_m": ("float32", (ACTIONS_PER_EPISODE,)),
    "physics_steps": ("int32", (ACTIONS_PER_EPISODE,)),
    "instruction": ("str", ()),
    "attempt": ("int64", ()),
    "seed": ("int64", ()),
}
OBS_KEYS = ("rgb_top", "rgb_front", "seg_top", "seg_front", "ee_state")
ACTION_KEYS = ("action_pos", "action_rot", "action_release")


class DemoFormatError(ValueError):
    """An episode file or ``meta.json`` that cannot be read as labkit demonstrations."""


def episode_seed(seed: int, attempt: int) -> int:
    """The seed of attempt ``attempt`` of a collection started with ``seed``.

    A hash of the pair (``numpy.random.SeedSequence``), not ``seed + attempt``, so that the
    collections for seeds 0 and 1 share no episodes.
    """
    return int(np.random.SeedSequence([int(seed), int(attempt)]).generate_state(1)[0])


def episode_path(folder: Path, attempt: int) -> Path:
    """Where the episode of attempt ``attempt`` is stored (named by attempt, never renumbered)."""
    return Path(folder) / f"episode_{attempt:06d}.npz"


def write_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """An ``.npz`` that ``numpy.load`` reads, with fixed timestamps, written atomically."""
    with atomic_write(path) as raw, zipfile.ZipFile(raw, "w", allowZip64=True) as archive:
        for key in sorted(arrays):
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asarray(arrays[key], order="C"), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=ZIP_EPOCH)
            info.external_attr = 0o644 << 16
            archive.writestr(info, buffer.getvalue(), compress_type=zipfile.ZIP_DEFLATED,
                             compresslevel=ZIP_COMPRESS_LEVEL)


def episode_arrays(observations: list[dict], actions: list[dict], infos: list[dict],
                    attempt: int, seed: int) -> dict[str, np.ndarray]:
    """The arrays of one episode file (:data:`EPISODE_ARRAYS`) from a :func:`run_episode` result."""
    arrays = {key: np.stack([obs[key] for obs in observations]) for key in OBS_KEYS}
    arrays["action_pos"] = np.stack([np.asarray(a["pos"], np.float32) for a in actions])
    arrays["action_rot"] = np.stack([np.asarray(a["rot"], np.float32) for a in actions])
    arrays["action_release"] = np.array([int(a["release"]) for a in actions], np.uint8)
    arrays["pos_error_m"] = np.array([i["pos_error_m"] for i in infos[1:]], np.float32)
    arrays["physics_steps"] = np.array([i["physics_steps"] for i in infos[1:]], np.int32)
    arrays["instruction"] = np.array(infos[0]["instruction"])
    arrays["attempt"] = np.array(attempt, np.int64)
    arrays["seed"] = np.array(seed, np.int64)
    return arrays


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

    (Otherwise each worker prints its own KeyboardInterrupt traceback.)
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    init_worker(env_kwargs, folder, seed)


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


def load_episode(path: Path, height: int, width: int) -> dict[str, np.ndarray]:
    """One episode file, checked against :data:`EPISODE_ARRAYS`; errors name the file."""
    advice = "delete it and run collect_demos on the folder again to re-collect that attempt"
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name.removesuffix(".npy"): archive[name] for name in archive.files}
    except Exception as error:  # BadZipFile, bad CRC, EOFError, not-a-zip ValueError, …
        raise DemoFormatError(f"{path}: corrupt or truncated episode file ({type(error).__name__}: {error}); "
                              f"{advice}") from None
    missing = set(EPISODE_ARRAYS) - set(arrays)
    if missing:
        raise DemoFormatError(f"{path}: episode file lacks array(s) {sorted(missing)}; {advice}")
    sizes = {"H": height, "W": width}
    for name, (dtype, shape) in EPISODE_ARRAYS.items():
        want = tuple(sizes.get(d, d) for d in shape)
        got = arrays[name]
        ok_dtype = got.dtype.kind == "U" if dtype == "str" else got.dtype == np.dtype(dtype)
        if not ok_dtype or got.shape != want:
            raise DemoFormatError(f"{path}: array {name!r} is {got.dtype}{list(got.shape)}, expected "
                                  f"{dtype}{list(want)} (image size {height}x{width} from meta.json); {advice}")
    return arrays
