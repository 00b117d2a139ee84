"""Stage 3: demonstrations from the oracle (paper §4, Algorithm 1), collected into a folder on disk.

Algorithm 1 rolls the oracle out until N episodes pass ``f_eval`` and drops the others. Here,
*attempt* k (k = 0, 1, 2, …) is one oracle episode whose scene and oracle noise both come from
:func:`episode_seed` (seed, k); the dataset is **the first N successful attempts in attempt
order**. That definition is what makes the data independent of how it was computed:

* any number of worker processes gives the same kept set (workers may run a few attempts past
  the N-th success; those are discarded);
* a run that stops (Ctrl-C, SIGTERM, a kill, a crash, ``max_attempts``) and is started again on
  the same folder only runs the attempts that are not on disk yet, and ends with exactly the data
  an uninterrupted run keeps. Workers end with the process that started them, however it ends;
* two runs on one folder at once (two notebooks, two terminals) take turns: the second waits for
  the folder's lock (:mod:`labkit.folderlock`), then resumes and finds nothing left to do.

Every file is written to a temporary name and moved into place with ``os.replace``, so a crash
loses at most the episodes in flight. The on-disk format is described in ``data/README.md``;
what is on disk is not trusted: a resume reads the folder through :mod:`labkit.demofolder`
(:func:`labkit.demofolder.read_meta`, :func:`labkit.demofolder.read_folder`), as a merge
(:mod:`labkit.shards`) and the loader do. This module is collection: the settings, the worker
pool, SIGTERM, and the loop over attempts.

This module imports no torch (a collection worker should not pay for it); the torch Dataset
of a folder, and ``collect_demos`` (collect, then load), are in :mod:`labkit.dataset`.
"""

from __future__ import annotations

import collections
import contextlib
import inspect
import multiprocessing
import multiprocessing.context
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from labkit import __version__
from labkit.argcheck import is_int, seed_int, shown
from labkit import episodes
from labkit import oracle as oracle_module
from labkit.demofolder import (
    MAX_DEMOS,
    MAX_SHARDS,
    META_FILE,
    cannot_write,
    write_failed,
    write_json,
    make_output_folder,
    meta_shard,
    read_folder,
    read_meta,
)
from labkit.env import RENDERER, PutInEnv, _check_env_settings
from labkit.episodes import EPISODE_GLOB, EPISODE_RE, episode_path, episode_seed
from labkit.folderlock import folder_lock, is_bookkeeping, remove_stale_temporaries
from labkit.progress import note, progress
from labkit.rollouts import FORMAT_VERSION, OBSERVATIONS_PER_EPISODE
from labkit.tasks import TASK_DEFAULTS, Task, resolve_task

__all__ = [
    "FORMAT_VERSION",
    "OBSERVATIONS_PER_EPISODE",
    "CollectionSummary",
    "CollectionTerminated",
    "SettingsMismatchError",
    "WorkersDiedError",
    "check_shard",
    "collect",
    "episode_seed",
]

#: Demonstrations notebook 03 collects (a few seconds at the default image size).
QUICK_DEMOS = 20
#: Attempts queued per worker ahead of the one being waited for (keeps both cores busy).
QUEUE_PER_WORKER = 2
#: Env keyword arguments a dataset may be collected with (its task is its own argument).
ENV_SETTINGS = ("image_size", "action_budget", "move_step_budget")
#: Their values when not given: :class:`PutInEnv`'s defaults.
ENV_DEFAULTS: dict[str, Any] = {key: inspect.signature(PutInEnv).parameters[key].default for key in ENV_SETTINGS}
#: Worker processes allowed per CPU core (more only share the cores and the memory).
WORKERS_PER_CORE = 4
#: ProcessPoolExecutor's limit on Windows (WaitForMultipleObjects' 64 handles, less its own).
WINDOWS_MAX_WORKERS = 61
#: Exit status after SIGTERM, as a shell reports a process that SIGTERM ended (128 + 15).
SIGTERM_EXIT_STATUS = 128 + signal.SIGTERM


class SettingsMismatchError(ValueError):
    """``collect_demos`` on a folder collected with other settings."""


class WorkersDiedError(RuntimeError):
    """The worker processes of a ``collect_demos(..., workers=k)`` call died; the message says what to do."""


class CollectionTerminated(SystemExit):
    """SIGTERM during a collection: the workers were stopped, the episodes on disk kept; run it again to resume."""


#: What fixes a script that calls collect_demos at top level (said by both errors below).
GUARD_FIX = ('put the call under `if __name__ == "__main__":` (each process that multiprocessing '
             'starts with "spawn" runs the top level of the script again)')


# --------------------------------------------------------------------------- settings


def collection_settings(seed: int, task: Task, env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """Everything that decides what attempt k produces; a resumed run must match all of it.

    ``task``: what the episodes ask (checked when it was made); ``env_kwargs``: the env's other
    settings (:data:`ENV_SETTINGS`), checked here as :class:`PutInEnv` checks them.
    """
    task = resolve_task(task)  # a Task, as it is
    unknown = set(env_kwargs) - set(ENV_SETTINGS)
    if unknown:
        raise TypeError(f"unknown env setting(s) {sorted(unknown)}; valid: n_distractors, "
                        f"{', '.join((*ENV_SETTINGS, *TASK_DEFAULTS))}")
    seed_int(seed)
    env = {**ENV_DEFAULTS, **env_kwargs}
    image_size = env["image_size"]
    _check_env_settings(image_size, env["action_budget"], env["move_step_budget"], None)
    settings = {
        "format_version": FORMAT_VERSION,
        "seed": int(seed),
        # the sampler, wording and split only when not the default, so older folders resume as they are
        **task.to_json(omit_defaults=True),
        "image_size": [int(side) for side in image_size],
        "action_budget": int(env["action_budget"]),
        "move_step_budget": int(env["move_step_budget"]),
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
    return settings


def _env_kwargs(settings: dict[str, Any], task: Task) -> dict[str, Any]:
    """The keyword arguments of every worker's :class:`PutInEnv`: the collection's settings and its task."""
    kwargs = {key: settings[key] for key in ENV_SETTINGS}
    kwargs["image_size"] = tuple(kwargs["image_size"])
    return {**kwargs, "task": task}  # a Task is not checked again by the env (nor when a worker unpickles it)


def settings_differences(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """Each setting a folder holds that this run asks otherwise, one line each (nested keys dotted)."""
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key, "<missing>"), new.get(key, "<missing>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += settings_differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: folder has {a!r}, this run asks for {b!r}")
    return out


# --------------------------------------------------------------------------- what a stopped run leaves behind


def _kept_on_disk(folder: Path) -> set[int]:
    """Attempts with an episode file by name (what to clean up; :func:`read_folder` is what checks them)."""
    return {int(m.group(1)) for f in folder.glob(EPISODE_GLOB) if (m := EPISODE_RE.match(f.name))}


def _refuse_a_foreign_folder(folder: Path) -> None:
    """A folder that holds files but no meta.json is not a demonstration folder: refused (before its lock file is made)."""
    if folder.is_dir() and not os.path.lexists(folder / META_FILE) and any(
            not is_bookkeeping(entry) for entry in folder.iterdir()):
        raise FileExistsError(f"{folder} is not empty and has no {META_FILE}: not a demonstration folder; "
                              "give an empty or new folder")


@contextlib.contextmanager
def _writing(folder: Path) -> Iterator[None]:
    """The output folder made (or refused, untouched) and its lock held: one run at a time writes it."""
    make_output_folder(folder)  # (its checks say what is wrong with a path that is no folder to write)
    _refuse_a_foreign_folder(folder)
    with folder_lock(folder, "demonstration folder"):
        yield


# --------------------------------------------------------------------------- collection


def algorithm_1(env: PutInEnv, n: int, seed: int = 0) -> tuple[list[tuple[int, list, list]], list[int]]:
    """Algorithm 1 as the paper writes it: one process, in memory, nothing saved.

    Returns ``(kept, failed)``: ``kept`` the first ``n`` successful attempts as
    ``(attempt, observations, actions)``, ``failed`` the attempt indices ``f_eval`` rejected.
    :func:`collect` runs the same loop, keeps the same attempts, and adds files, resuming
    and workers.
    """
    kept: list[tuple[int, list, list]] = []
    failed: list[int] = []
    attempt = 0
    while len(kept) < n:
        observations, actions, infos = episodes.run_episode(env, seed=episode_seed(seed, attempt))
        if episodes.failure_reason(actions, infos) is None:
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


class _WorkerContext(multiprocessing.context.SpawnContext):
    """The spawn context, making :class:`labkit.episodes.WorkerProcess` es and keeping them to stop them."""

    def __init__(self) -> None:
        super().__init__()
        self.processes: list[episodes.WorkerProcess] = []

    def Process(self, *args: Any, **kwargs: Any) -> episodes.WorkerProcess:  # noqa: N802 (the context API's name)
        process = episodes.WorkerProcess(*args, **kwargs)
        self.processes.append(process)
        return process


def _attempt_results(todo: Iterator[int], env_kwargs: dict[str, Any], folder: Path, seed: int,
                     workers: int, rss: dict[int, float], started: set[int] | None = None) -> Iterator[tuple[int, str | None]]:
    """Results of the attempts ``todo`` yields, **in that order**, from ``workers`` processes.

    ``rss`` gets each process's peak memory as it reports, ``started`` the ids of the processes started.
    """
    if workers == 1:
        episodes.init_worker(env_kwargs, str(folder), seed)
        try:
            for attempt in todo:
                k, reason, pid, mib = episodes.run_attempt(attempt)
                rss[pid] = mib
                yield k, reason
        finally:
            episodes.close_worker()
        return
    # spawn: pybullet's C state does not survive fork reliably, and spawn works on every OS. Its
    # workers do not re-run the caller's script (episodes.WorkerProcess), so a script without the
    # __main__ guard and code piped to `python -` work too. A pool whose workers die raises
    # BrokenProcessPool (multiprocessing.Pool would start new ones forever), said as WorkersDiedError.
    # Each worker ends itself when this process is gone, however it ends (episodes.exit_with_parent).
    context = _WorkerContext()
    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=episodes.init_pool_worker,
                               initargs=(env_kwargs, str(folder), seed))
    pending: collections.deque[Future] = collections.deque()
    done = 0
    try:
        for attempt in todo:
            pending.append(pool.submit(episodes.run_attempt, attempt))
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


@contextlib.contextmanager
def _sigterm_ends_the_run(said: Callable[[], str]) -> Iterator[None]:
    """SIGTERM (``kill``, a scheduler's time limit) raises :class:`CollectionTerminated` instead of ending the process at once.

    So the workers are stopped and the progress closed as on Ctrl-C, ``said()`` is noted on
    stderr, and the process still ends (SystemExit, status :data:`SIGTERM_EXIT_STATUS`). Only
    where SIGTERM has its default action (a caller's own handler is left alone) and in the main
    thread (the only one that may set it).
    """
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL):
        yield
        return

    def terminated(signum: int, frame: Any) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # one is enough: the next waits for the cleanup
        raise CollectionTerminated(SIGTERM_EXIT_STATUS)

    signal.signal(signal.SIGTERM, terminated)
    try:
        yield
    except CollectionTerminated:
        note(said())
        raise
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def max_workers() -> int:
    """Most worker processes :func:`collect` starts on this machine (:data:`WORKERS_PER_CORE` per core)."""
    limit = WORKERS_PER_CORE * (os.cpu_count() or 1)
    return min(limit, WINDOWS_MAX_WORKERS) if sys.platform == "win32" else limit


def _check_counts(n: Any, workers: Any, max_attempts: Any) -> None:
    """The counts :func:`collect` is given, or a ValueError saying what is valid."""
    if not is_int(n) or not 1 <= n <= MAX_DEMOS:
        raise ValueError(f"n (episodes to keep) must be a positive integer, at most {MAX_DEMOS}, got {shown(n)}")
    if not is_int(workers) or not 1 <= workers <= max_workers():
        raise ValueError(f"workers must be a positive integer, at most {max_workers()} on this machine "
                         f"({WORKERS_PER_CORE} per CPU core), got {shown(workers)}")
    if max_attempts is not None and (not is_int(max_attempts) or max_attempts < 1):
        raise ValueError(f"max_attempts (new attempts before stopping) must be a positive integer or None, "
                         f"got {shown(max_attempts)}")


def collect(path: str | Path, n: int, seed: int = 0, workers: int = 1,
            n_distractors: int | tuple[int, int] | None = None, *, task: Task | None = None,
            max_attempts: int | None = None, shard: tuple[int, int] = (0, 1), **env_kwargs: Any) -> CollectionSummary:
    """Algorithm 1: keep the first ``n`` successful oracle attempts in ``path``; resumable.

    Writes files only (the command line uses it: no need to load 1.3 GB at the end).

    Args:
        path: the dataset folder (created if missing). A folder that already holds data
            collected with the same settings is resumed; other settings raise
            :class:`SettingsMismatchError` naming each setting that differs. While another process
            collects into it, this call waits for that one (saying so on stderr), then resumes.
        n: how many successful episodes to keep (growing ``n`` on a finished folder extends it).
        seed: attempt k uses :func:`episode_seed` (seed, k) for the scene and the oracle's noise.
        workers: processes rolling out attempts; the kept data does not depend on it. They do
            not run the calling script again, so a script needs no ``if __name__ == "__main__":``
            guard for them, and code piped to ``python -`` works too. They end with this process.
        n_distractors: distractors per scene (0 to :data:`labkit.env.MAX_DISTRACTORS`), or a
            ``(low, high)`` range drawn per episode (default :data:`labkit.tasks.DEFAULT_DISTRACTORS`).
        task: what every episode asks, as one :class:`labkit.tasks.Task`; or give its settings
            (``n_distractors``, and ``distractor_sampler``, ``wording``, ``split`` below), not both.
        max_attempts: stop after this many new attempts (a time box); run again to resume.
        shard: ``(K, N)``: only attempts K, K + N, K + 2N, ... (one job of an array on a cluster),
            keeping its share, ceil(n / N) successes; :func:`labkit.shards.merge_shards` joins the
            N folders into the dataset one unsharded run would have made.
        **env_kwargs: ``image_size``, ``action_budget``, ``move_step_budget`` of :class:`PutInEnv`,
            and the task's other settings (:mod:`labkit.tasks`): ``distractor_sampler``, ``wording``, ``split``.

    Prints one stable summary line to stdout and the progress bar and timing to stderr, and
    returns the figures. SIGTERM stops it as Ctrl-C does (workers stopped, the files kept), says
    so on stderr and raises :class:`CollectionTerminated` (exit status 143).
    """
    # stays whole (about 50 lines under this docstring): the walk over attempts and the summary share its state
    _refuse_in_a_starting_process()
    _check_counts(n, workers, max_attempts)
    index, count = check_shard(shard)
    share = -(-int(n) // count)  # this shard's successes: ceil(n / N)
    folder = Path(path)
    given = {key: env_kwargs.pop(key) for key in TASK_DEFAULTS if key in env_kwargs}
    task = resolve_task(task, n_distractors=n_distractors, **given)  # checked once, here; the workers' envs take it
    settings = collection_settings(seed, task, env_kwargs)
    plan_kept: list[int] = []

    def stopped() -> str:
        return (f"collect: stopped by SIGTERM, {len(plan_kept)} of {share} demos kept in {folder}; the workers are "
                "stopped and the files on disk are whole: run the same command again to resume")

    with _sigterm_ends_the_run(stopped), _writing(folder):
        meta, episode_files, failed = _open_folder(folder, settings, int(n), (index, count))
        kept = set(episode_files)
        start = time.perf_counter()
        rss: dict[int, float] = {}
        new_attempts = new_failed = 0
        next_attempt = index
        # the episodes already on disk start the bar, so that its rate is of the ones rolled out now
        bar = progress(total=share, desc="collecting demos" if count == 1 else f"collecting shard {index}/{count}",
                       unit="demo", initial=min(share, len(kept)))
        started: set[int] = set()
        decisions = _decisions(folder, _env_kwargs(settings, task), int(seed), int(workers), (index, count), kept,
                               failed, rss, started, max_attempts)
        try:
            for attempt, reason, new in decisions:
                next_attempt = attempt + count
                new_attempts += new
                if reason is None:
                    kept.add(attempt)
                    plan_kept.append(attempt)
                    bar.update(int(new))
                elif new:
                    failed[attempt] = reason
                    new_failed += 1
                    write_failed(folder, failed, int(seed))
                    bar.set_postfix_str(f"{len(failed)} failed")
                if len(plan_kept) == share:
                    break  # (else the attempt budget ran out: next_attempt is the first one left undecided)
        finally:
            decisions.close()  # stops the workers (attempts past the last success are not waited for)
            if bar.n != len(plan_kept):  # an episode on disk that the plan did not take
                bar.n = len(plan_kept)
                bar.refresh()
            bar.close()
            remove_stale_temporaries(folder)  # of a worker stopped mid-write (all are stopped now)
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


def _open_folder(folder: Path, settings: dict[str, Any], n: int,
                 shard: tuple[int, int]) -> tuple[dict[str, Any], dict[int, Path], dict[int, str]]:
    """Reopen a dataset folder, made and locked (:func:`_writing`), for these settings: its meta (written, marked
    unfinished), episode files, failures.

    A folder of other settings, of a larger ``n``, of another shard, that is not a dataset, or whose
    files are not what labkit writes is refused with an error naming what differs (the stale
    temporaries of a killed run went when the lock was taken). Missing episodes of a folder marked
    complete are not an error here: resuming re-collects them.
    """
    meta_path = folder / META_FILE
    episode_files: dict[int, Path] = {}
    failed: dict[int, str] = {}
    if os.path.lexists(meta_path):
        old = read_meta(folder)
        diffs = settings_differences(old["settings"], settings)
        if diffs:
            raise SettingsMismatchError(
                f"{folder} was collected with other settings:\n  " + "\n  ".join(diffs)
                + "\nuse those settings to resume it, or a new folder for the new ones")
        if old["n"] > n:
            raise ValueError(f"{folder} was collected for n={old['n']} episodes; n may grow on resume but "
                             f"not shrink (got n={n}): load it with DemoDataset, or use a new folder")
        if meta_shard(old) != shard:
            raise SettingsMismatchError(f"{folder} holds shard {_shard_text(meta_shard(old))}, this run asks "
                                        f"for shard {_shard_text(shard)}; use a folder per shard")
        contents = read_folder(folder, old)
        episode_files, failed = dict(contents.episodes), dict(contents.failed)
    else:
        _refuse_a_foreign_folder(folder)  # again, now that no other run writes it
    meta = {"settings": settings, "n": n, "labkit_version": __version__}
    if shard[1] > 1:
        meta["shard"] = list(shard)
    try:
        write_json(meta_path, {**meta, "complete": False})
    except OSError as error:
        raise cannot_write(folder, error) from None
    return meta, episode_files, failed


def _decisions(folder: Path, env_kwargs: dict[str, Any], seed: int, workers: int, shard: tuple[int, int],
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
                    results = _attempt_results(todo(), env_kwargs, folder, seed, workers, rss, started)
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
        write_json(folder / META_FILE, {**meta, "complete": True})
    return complete


def check_shard(shard: Any) -> tuple[int, int]:
    """``(K, N)`` with 0 <= K < N <= :data:`MAX_SHARDS`, or a ValueError that says what a shard is."""
    try:
        index, count = (int(v) for v in shard)
        valid = (0 <= index < count <= MAX_SHARDS
                 and all(not isinstance(v, bool) and float(v) == int(v) for v in shard))
    except (TypeError, ValueError, OverflowError):
        valid = False
    if not valid:
        raise ValueError(f"shard must be (K, N) with 0 <= K < N (shard K of N, e.g. 0/3, 1/3, 2/3; N at most "
                         f"{MAX_SHARDS}), got {shown(shard)}")
    return index, count


def _shard_text(shard: Any) -> str:
    return f"{shard[0]}/{shard[1]}"


def _discard_beyond(folder: Path, last: int, kept: set[int], failed: dict[int, str], seed: int) -> None:
    """Drop what workers computed past the N-th success: it is not part of this dataset."""
    for k in sorted(kept | _kept_on_disk(folder)):  # workers may have written some main never saw
        if k > last:
            episode_path(folder, k).unlink(missing_ok=True)
    if any(k > last for k in failed):
        write_failed(folder, {k: v for k, v in failed.items() if k <= last}, seed)
    remove_stale_temporaries(folder)
