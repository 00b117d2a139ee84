"""Stage 3: demonstrations from the oracle (paper §4, Algorithm 1), on disk and as a torch Dataset.

Algorithm 1 rolls the oracle out until N episodes pass ``f_eval`` and drops the others. Here,
*attempt* k (k = 0, 1, 2, …) is one oracle episode whose scene and oracle noise both come from
:func:`episode_seed` (seed, k); the dataset is **the first N successful attempts in attempt
order**. That definition is what makes the data independent of how it was computed:

* any number of worker processes gives the same kept set (workers may run a few attempts past
  the N-th success; those are discarded);
* a run that stops (Ctrl-C, a kill, a crash, ``max_attempts``) and is started again on the same
  folder only runs the attempts that are not on disk yet, and ends with exactly the data an
  uninterrupted run keeps.

Every file is written to a temporary name and moved into place with ``os.replace``, so a crash
loses at most the episodes in flight. The on-disk format is described in ``data/README.md``.
"""

from __future__ import annotations

import collections
import copy
import json
import multiprocessing
import multiprocessing.context
import time
from collections.abc import Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from labkit import __version__
from labkit import episodes as ep
from labkit import oracle as oracle_module
from labkit.atomic import write_text
from labkit.env import RENDERER, PutInEnv
from labkit.episodes import (
    ACTION_KEYS,
    EPISODE_ARRAYS,
    EPISODE_GLOB,
    EPISODE_RE,
    FORMAT_VERSION,
    OBS_KEYS,
    OBSERVATIONS_PER_EPISODE,
    DemoFormatError,
    episode_path,
    episode_seed,
    load_episode,
)
from labkit.oracle import ACTIONS_PER_EPISODE
from labkit.progress import note, progress
from labkit.tasks import TASK_DEFAULTS

__all__ = [
    "FORMAT_VERSION",
    "OBSERVATIONS_PER_EPISODE",
    "CollectionSummary",
    "DemoDataset",
    "DemoFormatError",
    "SettingsMismatchError",
    "WorkersDiedError",
    "check_shard",
    "collect",
    "collect_demos",
    "episode_seed",
]

META_FILE = "meta.json"
FAILED_FILE = "failed.json"
#: Demonstrations notebook 03 collects (a few seconds at the default image size).
QUICK_DEMOS = 20
#: Attempts queued per worker ahead of the one being waited for (keeps both cores busy).
QUEUE_PER_WORKER = 2
#: Observations shrunk at a time by :meth:`DemoDataset.shrunk` (bounds its temporary memory).
SHRINK_CHUNK = 500
#: Env keyword arguments a dataset may be collected with (n_distractors is its own argument).
ENV_SETTINGS = ("image_size", "action_budget", "move_step_budget")


class SettingsMismatchError(ValueError):
    """``collect_demos`` on a folder collected with other settings."""


class WorkersDiedError(RuntimeError):
    """The worker processes of a ``collect_demos(..., workers=k)`` call died; the message says what to do."""


#: What fixes a script that calls collect_demos at top level (said by both errors below).
GUARD_FIX = ('put the call under `if __name__ == "__main__":` (each process that multiprocessing '
             'starts with "spawn" runs the top level of the script again)')


# --------------------------------------------------------------------------- settings / meta


def collection_settings(seed: int, n_distractors: int, env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """Everything that decides what attempt k produces; a resumed run must match all of it."""
    unknown = set(env_kwargs) - set(ENV_SETTINGS) - set(TASK_DEFAULTS)
    if unknown:
        raise TypeError(f"unknown env setting(s) {sorted(unknown)}; valid: n_distractors, "
                        f"{', '.join((*ENV_SETTINGS, *TASK_DEFAULTS))}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    env = PutInEnv(n_distractors=n_distractors, **env_kwargs)  # validates the values
    settings = {
        "format_version": FORMAT_VERSION,
        "seed": int(seed),
        "n_distractors": list(env.n_distractors) if isinstance(env.n_distractors, tuple) else env.n_distractors,
        # recorded only when not the default, so folders collected before these existed resume as they are
        **{key: getattr(env, key) for key, default in TASK_DEFAULTS.items() if getattr(env, key) != default},
        "image_size": list(env.image_size),
        "action_budget": env.action_budget,
        "move_step_budget": env.move_step_budget,
        "renderer": RENDERER,
        "oracle": {
            "approach_height_m": oracle_module.APPROACH_HEIGHT_M,
            "press_depth_m": oracle_module.PRESS_DEPTH_M,
            "xy_noise_m": oracle_module.XY_NOISE_M,
            "z_noise_m": oracle_module.Z_NOISE_M,
            "yaw_noise_rad": oracle_module.YAW_NOISE_RAD,
        },
        "episode_seed": "numpy.random.SeedSequence([seed, attempt]).generate_state(1)[0]",
    }
    env.close()
    return settings


def _env_kwargs(settings: dict[str, Any]) -> dict[str, Any]:
    kwargs = {key: settings[key] for key in ENV_SETTINGS}
    kwargs["image_size"] = tuple(kwargs["image_size"])
    kwargs.update({key: settings.get(key, default) for key, default in TASK_DEFAULTS.items()})
    return {"n_distractors": settings["n_distractors"], **kwargs}  # the env reads a [low, high] range as it is


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def read_meta(folder: str | Path) -> dict[str, Any]:
    """The ``meta.json`` of a demonstration folder (errors name the file and say what to do)."""
    path = Path(folder) / META_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: {folder} is not a demonstration folder "
                                "(make one with labkit.collect_demos or `python -m labkit collect`)")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
        meta["settings"]["format_version"]
    except (ValueError, KeyError, TypeError) as error:
        raise DemoFormatError(f"{path}: corrupt meta.json ({type(error).__name__}: {error})") from None
    if meta["settings"]["format_version"] != FORMAT_VERSION:
        raise DemoFormatError(f"{path}: format version {meta['settings']['format_version']}, this labkit reads "
                              f"version {FORMAT_VERSION}; collect the data again into a new folder")
    return meta


def _differences(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key, "<missing>"), new.get(key, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: folder has {a!r}, this run asks for {b!r}")
    return out


def _read_failed(folder: Path) -> dict[int, str]:
    path = folder / FAILED_FILE
    if not path.exists():
        return {}
    try:
        return {int(row["attempt"]): str(row["reason"]) for row in json.loads(path.read_text("utf-8"))["failed"]}
    except (ValueError, KeyError, TypeError) as error:
        raise DemoFormatError(f"{path}: corrupt record of failed attempts ({error}); delete it to "
                              "re-run those attempts") from None


def _write_failed(folder: Path, failed: dict[int, str], seed: int) -> None:
    rows = [{"attempt": k, "seed": episode_seed(seed, k), "reason": failed[k]} for k in sorted(failed)]
    _write_json_atomic(folder / FAILED_FILE, {"failed": rows})


def _kept_on_disk(folder: Path) -> set[int]:
    return {int(m.group(1)) for f in folder.glob(EPISODE_GLOB) if (m := EPISODE_RE.match(f.name))}


def _remove_stale_temporaries(folder: Path) -> None:
    """Temporary files of writes a crash interrupted (never visible under a real name)."""
    for tmp in folder.glob(".*.tmp"):
        tmp.unlink(missing_ok=True)


# --------------------------------------------------------------------------- collection


def algorithm_1(env: PutInEnv, n: int, seed: int = 0) -> tuple[list[tuple[int, list, list]], list[int]]:
    """Algorithm 1 as the paper writes it: one process, in memory, nothing saved.

    Returns ``(kept, failed)``: ``kept`` the first ``n`` successful attempts as
    ``(attempt, observations, actions)``, ``failed`` the attempt indices ``f_eval`` rejected.
    :func:`collect_demos` runs the same loop, keeps the same attempts, and adds files, resuming
    and workers.
    """
    kept: list[tuple[int, list, list]] = []
    failed: list[int] = []
    attempt = 0
    while len(kept) < n:
        observations, actions, infos = ep.run_episode(env, seed=episode_seed(seed, attempt))
        if ep.failure_reason(actions, infos) is None:
            kept.append((attempt, observations, actions))
        else:
            failed.append(attempt)
        attempt += 1
    return kept, failed


@dataclass
class CollectionSummary:
    """What a :func:`collect_demos` call did. ``line()`` is stable; ``timing_line()`` is not."""

    path: str
    n: int
    kept: int
    failed: int
    attempts: int
    new_attempts: int
    seconds: float
    workers: int
    complete: bool
    new_failed: int = 0
    worker_peak_rss_mib: list[float] = field(default_factory=list)  # of the workers that rolled an attempt out
    failures: dict[int, str] = field(default_factory=dict)
    shard: tuple[int, int] = (0, 1)
    worker_processes: int = 0  # processes started (0: in this process); a fast run may leave one idle

    @property
    def demos_per_s(self) -> float:
        """Kept episodes per second of this call, counting only attempts it ran itself."""
        new_kept = self.new_attempts - self.new_failed
        return new_kept / self.seconds if self.seconds > 0 else float("nan")

    def line(self) -> str:
        """Totals of the folder: the same whether the data was collected now or resumed."""
        state = "complete" if self.complete else f"incomplete, run again to resume ({self.kept}/{self.n})"
        index, count = self.shard
        walked = (f"attempts 0..{self.attempts - 1}" if count == 1 else
                  f"shard {index}/{count}: attempts {index}, {index + count}, ... below {self.attempts}")
        return f"{self.path}: {self.kept} demos kept, {self.failed} failed attempt(s) dropped, {walked} ({state})"

    def timing_line(self) -> str:
        """This call's work and speed (varies run to run)."""
        if self.new_attempts == 0:
            return "this run: nothing new to roll out (everything needed was on disk)"
        rss = ", ".join(f"{m:.0f}" for m in self.worker_peak_rss_mib) or "-"
        return (f"this run: {self.new_attempts} new attempt(s), {self.seconds:.1f} s, {self.demos_per_s:.2f} demos/s "
                f"with {self.workers} worker(s); peak RSS per worker {rss} MiB")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class _WorkerContext(multiprocessing.context.SpawnContext):
    """The spawn context, making :class:`labkit.episodes.WorkerProcess` es and keeping them to stop them."""

    def __init__(self) -> None:
        super().__init__()
        self.processes: list[ep.WorkerProcess] = []

    def Process(self, *args: Any, **kwargs: Any) -> ep.WorkerProcess:  # noqa: N802 (the context API's name)
        process = ep.WorkerProcess(*args, **kwargs)
        self.processes.append(process)
        return process


def _attempt_results(todo: Iterator[int], env_kwargs: dict[str, Any], folder: Path, seed: int,
                     workers: int, rss: dict[int, float], started: set[int] | None = None) -> Iterator[tuple[int, str | None]]:
    """Results of the attempts ``todo`` yields, **in that order**, from ``workers`` processes.

    ``rss`` gets each process's peak memory as it reports, ``started`` the ids of the processes started.
    """
    if workers == 1:
        ep.init_worker(env_kwargs, str(folder), seed)
        try:
            for attempt in todo:
                k, reason, pid, mib = ep.run_attempt(attempt)
                rss[pid] = mib
                yield k, reason
        finally:
            ep.close_worker()
        return
    # spawn: pybullet's C state does not survive fork reliably, and spawn works on every OS. Its
    # workers do not re-run the caller's script (episodes.WorkerProcess), so a script without the
    # __main__ guard and code piped to `python -` work too. A pool whose workers die raises
    # BrokenProcessPool (multiprocessing.Pool would start new ones forever), said as WorkersDiedError.
    context = _WorkerContext()
    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=ep.init_pool_worker,
                               initargs=(env_kwargs, str(folder), seed))
    pending: collections.deque[Future] = collections.deque()
    done = 0
    try:
        for attempt in todo:
            pending.append(pool.submit(ep.run_attempt, attempt))
            if len(pending) < workers * QUEUE_PER_WORKER:
                continue
            yield _take(pending, rss)
            done += 1
        while pending:
            yield _take(pending, rss)
            done += 1
    except BrokenProcessPool:
        _stop(pool, context.processes)
        raise WorkersDiedError(_died_message(context.processes, done)) from None
    finally:
        if started is not None:
            started.update(process.pid for process in context.processes if process.pid is not None)
        _stop(pool, context.processes)  # attempts past the N-th success are not waited for


def _take(pending: collections.deque, rss: dict[int, float]) -> tuple[int, str | None]:
    k, reason, pid, mib = pending.popleft().result()
    rss[pid] = max(mib, rss.get(pid, 0.0))
    return k, reason


def _stop(pool: ProcessPoolExecutor, processes: list[multiprocessing.context.SpawnProcess]) -> None:
    """End the workers now (attempts in flight are not waited for) and shut the pool down."""
    started = [p for p in processes if p.pid is not None]
    for process in started:
        if process.is_alive():
            process.terminate()
    for process in started:
        process.join(5)
        if process.is_alive():
            process.kill()
            process.join()
    pool.shutdown(wait=True, cancel_futures=True)  # its manager thread ends: it sees the workers gone


def _died_message(processes: list[multiprocessing.context.SpawnProcess], done: int) -> str:
    codes = ", ".join(str(p.exitcode) for p in processes if p.pid is not None and p.exitcode) or "unknown"
    when = "before the first attempt came back" if done == 0 else f"after {done} attempt(s) came back"
    return (f"collect_demos: its worker processes died {when} (exit code(s) {codes}). If a worker's "
            f"traceback runs through your script, the script calls collect_demos at top level: {GUARD_FIX}, "
            f"or use workers=1. Otherwise workers=1 rolls the attempts out in this process and shows the "
            f"error itself; a negative exit code is a signal (-9: killed, often for lack of memory: use "
            f"fewer workers or a smaller image_size).")


def _refuse_in_a_starting_process() -> None:
    """collect_demos called while a spawned process re-runs the caller's script: say how to fix it."""
    if getattr(multiprocessing.current_process(), "_inheriting", False):
        raise WorkersDiedError(
            "collect_demos was called while a new process was starting: the script calls it at top "
            f"level, and Python runs that again in each process it spawns; {GUARD_FIX}, or use workers=1")


def collect_demos(path: str | Path, n: int, seed: int = 0, workers: int = 1, n_distractors: int = 1,
                  *, max_attempts: int | None = None, **env_kwargs: Any) -> DemoDataset:
    """Algorithm 1 into ``path`` (see :func:`collect`), then the folder loaded as a :class:`DemoDataset`.

    The dataset's ``summary`` is the :class:`CollectionSummary` of the run.
    """
    summary = collect(path, n, seed=seed, workers=workers, n_distractors=n_distractors,
                      max_attempts=max_attempts, **env_kwargs)
    dataset = DemoDataset(path)
    dataset.summary = summary
    return dataset


def collect(path: str | Path, n: int, seed: int = 0, workers: int = 1, n_distractors: int = 1,
            *, max_attempts: int | None = None, shard: tuple[int, int] = (0, 1),
            **env_kwargs: Any) -> CollectionSummary:
    """Algorithm 1: keep the first ``n`` successful oracle attempts in ``path``; resumable.

    Writes files only (the command line uses it: no need to load 1.3 GB at the end).

    Args:
        path: the dataset folder (created if missing). A folder that already holds data
            collected with the same settings is resumed; other settings raise
            :class:`SettingsMismatchError` naming each setting that differs.
        n: how many successful episodes to keep (growing ``n`` on a finished folder extends it).
        seed: attempt k uses :func:`episode_seed` (seed, k) for the scene and the oracle's noise.
        workers: processes rolling out attempts; the kept data does not depend on it. They do
            not run the calling script again, so a script needs no ``if __name__ == "__main__":``
            guard for them, and code piped to ``python -`` works too.
        n_distractors: distractors per scene (0 to :data:`labkit.env.MAX_DISTRACTORS`), or a
            ``(low, high)`` range drawn per episode.
        max_attempts: stop after this many new attempts (a time box); run again to resume.
        shard: ``(K, N)``: only attempts K, K + N, K + 2N, ... (one job of an array on a cluster),
            keeping its share, ceil(n / N) successes; :func:`labkit.shards.merge_shards` joins the
            N folders into the dataset one unsharded run would have made.
        **env_kwargs: ``image_size``, ``action_budget``, ``move_step_budget`` of :class:`PutInEnv`,
            and what the episodes ask (:mod:`labkit.tasks`): ``distractor_sampler``, ``wording``, ``split``.

    Prints one stable summary line to stdout and the progress bar and timing to stderr, and
    returns the figures.
    """
    # stays whole (about 45 lines under this docstring): the walk over attempts and the summary share its state
    _refuse_in_a_starting_process()
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n (episodes to keep) must be a positive integer, got {n!r}")
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    index, count = check_shard(shard)
    share = -(-int(n) // count)  # this shard's successes: ceil(n / N)
    folder = Path(path)
    settings = collection_settings(seed, n_distractors, env_kwargs)
    meta = _open_folder(folder, settings, int(n), (index, count))
    kept, failed = _kept_on_disk(folder), _read_failed(folder)

    start = time.perf_counter()
    rss: dict[int, float] = {}
    plan_kept: list[int] = []
    new_attempts = new_failed = 0
    next_attempt = index
    bar = progress(total=share, desc="collecting demos" if count == 1 else f"collecting shard {index}/{count}",
                   unit="demo")
    started: set[int] = set()
    decisions = _decisions(folder, settings, int(seed), int(workers), (index, count), kept, failed, rss, started,
                           max_attempts)
    try:
        for attempt, reason, new in decisions:
            next_attempt = attempt + count
            new_attempts += new
            if reason is None:
                kept.add(attempt)
                plan_kept.append(attempt)
                bar.update(1)
            elif new:
                failed[attempt] = reason
                new_failed += 1
                _write_failed(folder, failed, int(seed))
                bar.set_postfix_str(f"{len(failed)} failed")
            if len(plan_kept) == share:
                break  # (else the attempt budget ran out: next_attempt is the first one left undecided)
    finally:
        decisions.close()  # stops the workers (attempts past the last success are not waited for)
        bar.close()
    complete = _finish(folder, meta, plan_kept, share, kept, failed, int(seed))
    summary = CollectionSummary(
        path=str(path), n=share, kept=len(plan_kept), failed=sum(1 for k in failed if k < next_attempt),
        attempts=next_attempt, new_attempts=new_attempts, new_failed=new_failed, seconds=time.perf_counter() - start,
        workers=int(workers), complete=complete, worker_peak_rss_mib=sorted(rss.values()),
        failures={k: v for k, v in sorted(failed.items()) if k < next_attempt}, shard=(index, count),
        worker_processes=len(started),
    )
    print(summary.line())
    note(summary.timing_line())
    return summary


def _open_folder(folder: Path, settings: dict[str, Any], n: int, shard: tuple[int, int]) -> dict[str, Any]:
    """Make or reopen a dataset folder for these settings; its meta (written, marked unfinished).

    A folder of other settings, of a larger ``n``, of another shard, or that is not a dataset is refused
    with an error naming what differs; stale temporaries of a killed run are removed.
    """
    folder.mkdir(parents=True, exist_ok=True)
    meta_path = folder / META_FILE
    if meta_path.exists():
        old = read_meta(folder)
        diffs = _differences(old["settings"], settings)
        if diffs:
            raise SettingsMismatchError(
                f"{folder} was collected with other settings:\n  " + "\n  ".join(diffs)
                + "\nuse those settings to resume it, or a new folder for the new ones")
        if old["n"] > n:
            raise ValueError(f"{folder} was collected for n={old['n']} episodes; n may grow on resume but "
                             f"not shrink (got n={n}): load it with DemoDataset, or use a new folder")
        if tuple(old.get("shard", (0, 1))) != shard:
            raise SettingsMismatchError(f"{folder} holds shard {_shard_text(old.get('shard', (0, 1)))}, this run asks "
                                        f"for shard {_shard_text(shard)}; use a folder per shard")
    elif any(folder.iterdir()):
        raise FileExistsError(f"{folder} is not empty and has no {META_FILE}: not a demonstration folder; "
                              "give an empty or new folder")
    _remove_stale_temporaries(folder)
    meta = {"settings": settings, "n": n, "labkit_version": __version__}
    if shard[1] > 1:
        meta["shard"] = list(shard)
    _write_json_atomic(meta_path, {**meta, "complete": False})
    return meta


def _decisions(folder: Path, settings: dict[str, Any], seed: int, workers: int, shard: tuple[int, int],
               kept: set[int], failed: dict[int, str], rss: dict[int, float], started: set[int],
               max_attempts: int | None) -> Iterator[tuple[int, str | None, bool]]:
    """This shard's attempts in order, each decided: (attempt, why it failed or None, whether it ran now).

    Attempts already decided on disk (kept files, failed.json) are read, not rerun; the others come
    from the workers, in order. It ends only when ``max_attempts`` new attempts have run and the next
    one is undecided; otherwise the caller stops it, and closing it stops the workers.
    """
    index, count = shard

    def todo() -> Iterator[int]:
        """Attempts of this shard not yet decided, in order (endless: the pool pulls what it needs)."""
        k = index
        while True:
            if k not in kept and k not in failed:
                yield k
            k += count

    results = None
    new = 0
    attempt = index
    try:
        while True:
            if attempt in kept or attempt in failed:
                yield attempt, None if attempt in kept else failed[attempt], False
            else:
                if max_attempts is not None and new >= max_attempts:
                    return
                if results is None:
                    results = _attempt_results(todo(), _env_kwargs(settings), folder, seed, workers, rss, started)
                k, reason = next(results)
                assert k == attempt, (k, attempt)  # results come back in attempt order
                new += 1
                yield attempt, reason, True
            attempt += count
    finally:
        if results is not None:
            results.close()


def _finish(folder: Path, meta: dict[str, Any], plan_kept: list[int], share: int, kept: set[int],
            failed: dict[int, str], seed: int) -> bool:
    """A run that kept its share: files past its last success removed, meta marked complete. Whether it is."""
    complete = len(plan_kept) == share
    if complete:
        _discard_beyond(folder, plan_kept[-1], kept, failed, seed)
        _write_json_atomic(folder / META_FILE, {**meta, "complete": True})
    return complete


def check_shard(shard: Any) -> tuple[int, int]:
    """``(K, N)`` with 0 <= K < N, or a ValueError that says what a shard is."""
    try:
        index, count = (int(v) for v in shard)
        valid = 0 <= index < count and all(not isinstance(v, bool) and float(v) == int(v) for v in shard)
    except (TypeError, ValueError):
        valid = False
    if not valid:
        raise ValueError(f"shard must be (K, N) with 0 <= K < N (shard K of N, e.g. 0/3, 1/3, 2/3), got {shard!r}")
    return index, count


def _shard_text(shard: Any) -> str:
    return f"{shard[0]}/{shard[1]}"


def _discard_beyond(folder: Path, last: int, kept: set[int], failed: dict[int, str], seed: int) -> None:
    """Drop what workers computed past the N-th success: it is not part of this dataset."""
    for k in sorted(kept | _kept_on_disk(folder)):  # workers may have written some main never saw
        if k > last:
            episode_path(folder, k).unlink(missing_ok=True)
    if any(k > last for k in failed):
        _write_failed(folder, {k: v for k, v in failed.items() if k <= last}, seed)
    _remove_stale_temporaries(folder)


# --------------------------------------------------------------------------- loading


class DemoDataset(Dataset):
    """The transitions of a demonstration folder, all in memory, as torch tensors.

    ``len(ds)`` is the number of transitions (4 per episode). ``ds[i]`` is a dict:

    * ``rgb_top``, ``rgb_front``: uint8 ``(frames, H, W, 3)``; ``seg_top``, ``seg_front``: uint8
      ``(frames, H, W)`` semantic ids. The last entry is the observation the action was taken
      in; earlier entries are the frames before it, the episode's first frame repeated where
      there are none (paper §3.3.2).
    * ``ee_state``: float32 ``(2,)`` of that observation ([1, 0] empty, [0, 1] holding).
    * ``pos`` float32 ``(3,)`` metres, ``rot`` float32 ``(4,)`` quaternion (x, y, z, w),
      ``release`` float32 ``(1,)``: the oracle's action.
    * ``instruction`` (str), ``episode``, ``step``, ``attempt`` (int64 scalars).

    Every observation is stored **once** (``self.obs``, uint8); frame stacking is a table of
    frame ids (``self.frame_index``, one row per transition), so ``frames=4`` costs the index
    table, not four copies of the images.
    """

    summary: CollectionSummary | None = None

    def __init__(self, path: str | Path, frames: int = 1) -> None:
        if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
            raise ValueError(f"frames (observations stacked per item) must be a positive integer, got {frames!r}")
        self.path = Path(path)
        self.frames = int(frames)
        self.meta = read_meta(self.path)
        settings = self.meta["settings"]
        height, width = settings["image_size"]
        self.image_size = (int(height), int(width))
        files = sorted(self.path.glob(EPISODE_GLOB))
        files = [f for f in files if EPISODE_RE.match(f.name)]
        if self.meta.get("complete"):
            files = files[: self.meta["n"]]  # never more than a finished collection kept
        n_ep = len(files)
        self.obs: dict[str, np.ndarray] = {}
        self.actions: dict[str, np.ndarray] = {}
        for name in OBS_KEYS + ACTION_KEYS + ("pos_error_m", "physics_steps"):
            dtype, shape = EPISODE_ARRAYS[name]
            per = tuple({"H": height, "W": width}.get(d, d) for d in shape)
            target = self.obs if name in OBS_KEYS else self.actions
            target[name] = np.empty((n_ep * per[0], *per[1:]), dtype=dtype)
        self.instructions: list[str] = []
        self.attempts = np.empty(n_ep, np.int64)
        self.seeds = np.empty(n_ep, np.int64)
        for e, file in enumerate(files):
            arrays = load_episode(file, height, width)
            for store in (self.obs, self.actions):
                for name, array in store.items():
                    rows = len(arrays[name])
                    array[e * rows:(e + 1) * rows] = arrays[name]
            self.instructions.append(str(arrays["instruction"]))
            self.attempts[e], self.seeds[e] = arrays["attempt"], arrays["seed"]
        self.episodes = n_ep
        self.frame_index = self._frame_index(n_ep, self.frames)
        self._shrunk: dict[tuple[int, int], dict[str, np.ndarray]] = {}

    @staticmethod
    def _frame_index(n_episodes: int, frames: int) -> np.ndarray:
        """Row i: the ids in ``self.obs`` of the frames stacked for transition i, oldest first."""
        step = np.arange(ACTIONS_PER_EPISODE)[:, None] + np.arange(-frames + 1, 1)[None, :]  # (4, frames)
        within = np.clip(step, 0, None)  # the first frame repeated before the episode starts
        base = np.arange(n_episodes)[:, None, None] * OBSERVATIONS_PER_EPISODE
        return (base + within[None]).reshape(-1, frames).astype(np.int64)

    def __len__(self) -> int:
        return self.episodes * ACTIONS_PER_EPISODE

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"transition {index} out of range for {len(self)} transitions")
        index = int(index) % len(self)
        episode, step = divmod(index, ACTIONS_PER_EPISODE)
        item: dict[str, Any] = {key: value[0] for key, value in self.batch(np.array([index])).items()}
        item["release"] = item["release"].reshape(1)
        item["instruction"] = self.instructions[episode]
        item["step"] = torch.tensor(step, dtype=torch.int64)
        item["attempt"] = torch.tensor(int(self.attempts[episode]), dtype=torch.int64)
        return item

    def batch(self, index: np.ndarray, image_size: tuple[int, int] | None = None) -> dict[str, torch.Tensor]:
        """Transitions ``index`` (an integer array) as one batch, gathered with one fancy index per array.

        What training consumes (``ds[i]`` is one row of it): ``rgb_*`` (B, frames, h, w, 3) and
        ``seg_*`` (B, frames, h, w), uint8 at the data's size or, with ``image_size``, shrunk once to it
        (:meth:`shrunk`: RGB float32 area averages, masks uint8); ``ee_state`` (B, 2) float32;
        ``pos`` (B, 3) metres, ``rot`` (B, 4), ``release`` (B,) float32; ``episode`` (B,) int64.
        """
        index = np.asarray(index, dtype=np.int64)
        frames = self.frame_index[index]  # (B, n) observation ids, the last one the action was taken in
        images = self.obs if image_size is None else self.shrunk(image_size)
        batch = {key: torch.from_numpy(images[key][frames]) for key in OBS_KEYS[:4]}
        batch["ee_state"] = torch.from_numpy(self.obs["ee_state"][frames[:, -1]])
        batch["pos"] = torch.from_numpy(self.actions["action_pos"][index])
        batch["rot"] = torch.from_numpy(self.actions["action_rot"][index])
        batch["release"] = torch.from_numpy(self.actions["action_release"][index].astype(np.float32))
        batch["episode"] = torch.from_numpy(index // ACTIONS_PER_EPISODE)
        return batch

    def shrunk(self, image_size: tuple[int, int]) -> dict[str, np.ndarray]:
        """Every observation shrunk to ``image_size`` as a policy shrinks it (computed once, then kept).

        RGB becomes float32 area averages and masks keep their centre pixels
        (:func:`labkit.policy.shrink`), so a batch of them is exactly what the network makes of the
        full-size images, without redoing it at every step.
        """
        size = tuple(int(s) for s in image_size)
        if size == self.image_size:
            return self.obs
        if size not in self._shrunk:
            from labkit.policy import shrink

            out = {}
            for key in OBS_KEYS[:4]:
                parts = []
                for first in range(0, len(self.obs[key]), SHRINK_CHUNK):  # bounded temporary memory
                    images = torch.from_numpy(self.obs[key][first:first + SHRINK_CHUNK])
                    if key.startswith("rgb"):
                        parts.append(shrink(images.movedim(-1, 1).float(), size, masks=False).movedim(1, -1))
                    else:
                        parts.append(shrink(images.unsqueeze(1), size, masks=True)[:, 0])
                out[key] = torch.cat(parts).contiguous().numpy()
            self._shrunk[size] = out
        return self._shrunk[size]

    def with_frames(self, frames: int) -> "DemoDataset":
        """The same data stacking ``frames`` observations (shares the arrays; nothing is read again)."""
        if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
            raise ValueError(f"frames (observations stacked per item) must be a positive integer, got {frames!r}")
        other = copy.copy(self)
        other.frames = int(frames)
        other.frame_index = self._frame_index(self.episodes, other.frames)
        return other

    @property
    def nbytes(self) -> int:
        """Bytes held for observations and actions (the index table excluded)."""
        return sum(a.nbytes for a in self.obs.values()) + sum(a.nbytes for a in self.actions.values())

    def episode(self, e: int) -> tuple[list[dict[str, np.ndarray]], list[dict[str, np.ndarray]]]:
        """Episode ``e`` as ``(observations, actions)`` (views, not copies), e.g. for a film strip."""
        if not 0 <= e < self.episodes:
            raise IndexError(f"episode {e} out of range for {self.episodes} episodes")
        o, a = e * OBSERVATIONS_PER_EPISODE, e * ACTIONS_PER_EPISODE
        observations = [{k: v[o + t] for k, v in self.obs.items()} for t in range(OBSERVATIONS_PER_EPISODE)]
        actions = [{"pos": self.actions["action_pos"][a + t], "rot": self.actions["action_rot"][a + t],
                    "release": self.actions["action_release"][a + t]} for t in range(ACTIONS_PER_EPISODE)]
        return observations, actions

    def actions_by_step(self) -> dict[str, np.ndarray]:
        """The oracle's actions as (episodes, 4, …) arrays: ``pos``, ``rot``, ``release``."""
        shape = (self.episodes, ACTIONS_PER_EPISODE)
        return {"pos": self.actions["action_pos"].reshape(*shape, 3),
                "rot": self.actions["action_rot"].reshape(*shape, 4),
                "release": self.actions["action_release"].reshape(shape)}

    def __repr__(self) -> str:
        h, w = self.image_size
        return (f"DemoDataset({str(self.path)!r}, frames={self.frames}): {self.episodes} episodes, "
                f"{len(self)} transitions, {h}x{w} images, {self.nbytes / 2**20:.1f} MiB")
