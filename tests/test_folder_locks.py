"""One folder, many writers: two processes on one folder take turns, and end as one run alone.

Every folder labkit writes (a demonstration folder, a training run, a DAgger run, the notebooks'
cache entries made of them) is written holding its lock (labkit/folderlock.py). These tests start
real processes, pause the first inside its run (a file it waits for says when to go on), start the
second, and see it wait, say so once, then find the work done: the folder holds the bytes one run
gives. A process killed while it holds the lock makes no one wait, and the next run removes its
temporaries; a live process's temporary is never removed. Each child is a function of this module
(``CHILDREN``), run as ``python -c``; every time limit is a generous bound, not a race.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from filelock import FileLock

from labkit.folderlock import LOCK_FILE, folder_lock
from dagger_loops import without_times  # tests/dagger_loops.py

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="kills its children's sessions (POSIX)")

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
#: Demonstrations of the collection tests (tests/test_attacks_collection.py's tiny scale).
N = 4
SIZE = (16, 32)
#: Bound on a child reaching its pause (it imports labkit, maybe torch, on a loaded 2-core machine).
PAUSED_WITHIN_S = 180
#: Bound on a child's whole run once told to go on (a tiny DAgger comparison takes about 25 s).
DONE_WITHIN_S = 400
#: Bound on the second run saying that it waits.
SAYS_IT_WAITS_WITHIN_S = 120
#: How long a paused child waits to be told to go on before it gives up (it never should).
PAUSED_AT_MOST_S = 600
#: One thread per child: two of them (and the tests beside them) share the cores, and torch's threads would
#: spin in wait for one another while another process has the core.
CHILD_THREADS = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
#: What the waiting run says (labkit.folderlock.folder_lock).
WAITING = "waiting for another run of this"


# --------------------------------------------------------------------------- what the children share


def digest(folder: str | Path) -> dict[str, str]:
    """Every file under ``folder`` with a hash of its bytes."""
    folder = Path(folder)
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def files(folder: Path) -> dict[str, bytes]:
    """Every file of a demonstration folder (its lock file and meta.json included), by name."""
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def temporaries(folder: Path) -> list[Path]:
    """The temporary files of labkit.atomic.atomic_write anywhere under ``folder``."""
    return sorted(folder.rglob(".*.tmp"))


def _pause(flags: str | Path, name: str) -> None:
    """In a child: say it is paused (``<name>.paused``), then wait for ``<name>.go``."""
    flags = Path(flags)
    (flags / f"{name}.paused").touch()
    deadline = time.monotonic() + PAUSED_AT_MOST_S
    while not (flags / f"{name}.go").exists():
        if time.monotonic() > deadline:
            raise RuntimeError(f"paused at {name} and never told to go on")
        time.sleep(0.05)


def _pause_inside_the_write_of(file_name: str, flags: str, name: str) -> None:
    """In a child: its first atomic write of ``file_name`` pauses with its bytes in the temporary file, not yet renamed."""
    from labkit import atomic

    real = atomic.atomic_write
    paused = []

    @contextlib.contextmanager
    def pausing(path, *args, **kwargs):
        with real(path, *args, **kwargs) as file:
            yield file
            if Path(path).name == file_name and not paused:
                paused.append(path)
                file.flush()
                _pause(flags, name)

    atomic.atomic_write = pausing  # write_text (meta.json, history.json, state.json) writes through it


def child_collect(flags: str, name: str, folder: str, workers: int, pause: str | None) -> None:
    """``labkit.demos.collect`` of the tiny collection; ``pause``: "first demo" (its workers still rolling out),
    "meta.json" (inside its first write of meta.json), or None."""
    import labkit.demos as demos

    if pause == "first demo":
        real_progress = demos.progress

        def pausing_progress(*args, **kwargs):
            bar = real_progress(*args, **kwargs)
            update = bar.update

            def update_then_pause(k=1):
                result = update(k)
                if bar.n == 1:
                    _pause(flags, name)
                return result

            bar.update = update_then_pause
            return bar

        demos.progress = pausing_progress
    elif pause is not None:
        _pause_inside_the_write_of(pause, flags, name)
    demos.collect(folder, N, seed=0, workers=workers, image_size=SIZE)


def tiny_recipe():
    from labkit.training import Recipe

    return Recipe("tiny", epochs=2, image_size=(16, 32), eval_every=0, batch_size=4)  # as tests/test_cache.py


def tiny_scale():
    from labkit.dagger import Settings
    from labkit.training import Recipe

    recipe = Recipe("tiny", epochs=2, image_size=(16, 32), eval_every=0, batch_size=4, observation_size=(32, 64))
    return Settings("tiny", budgets=(12,), rounds=2, eval_episodes=2, train_samples=48, recipe=recipe)  # tests/test_dagger.py's


def child_train(flags: str, name: str, cache_dir: str, demos: str, pause: bool) -> None:
    """``cached_train`` of one key (the tiny recipe); ``pause``: after its first epoch is saved. Prints the epochs it
    trained, its history and weights, and its folder's files as it left them, before letting the lock go."""
    import torch

    from labkit.course import cache
    from labkit.dataset import DemoDataset
    import labkit.training as training

    os.environ[cache.CACHE_ENV] = cache_dir
    trained = []
    real_epoch, real_save, real_fit = training._train_epoch, training._save_run, training._fit

    def counted_epoch(*args, **kwargs):
        trained.append(1)
        return real_epoch(*args, **kwargs)

    def save_then_pause(*args, **kwargs):
        real_save(*args, **kwargs)
        if pause and len(trained) == 1:
            _pause(flags, name)

    def fit_then_show(run, out_dir, *args):
        result = real_fit(run, out_dir, *args)
        print(json.dumps({"left": digest(out_dir)}), flush=True)  # the lock still held
        return result

    training._train_epoch, training._save_run, training._fit = counted_epoch, save_then_pause, fit_then_show
    result = cache.cached_train("no_stacking", DemoDataset(demos), recipe=tiny_recipe(), device="cpu")
    weights = hashlib.sha256(b"".join(v.reshape(-1).contiguous().view(torch.uint8).numpy().tobytes()
                                      for v in result.policy.state_dict().values())).hexdigest()
    history = [{k: v for k, v in h.items() if k != "train_s"} for h in result.history]
    print(json.dumps({"trained": len(trained), "history": history, "weights": weights}), flush=True)


def child_dagger(flags: str, name: str, out: str, pause: bool) -> None:
    """``dagger.compare`` of the tiny scale on ``out``; ``pause``: right after it took the folder's lock. Prints its
    folder's files as it left them (the lock still held) and its results."""
    import labkit.dagger as dagger

    real_demos, real_compare = dagger._demos, dagger._compare

    def pause_then_demos(*args, **kwargs):
        if pause:
            _pause(flags, name)
        return real_demos(*args, **kwargs)

    def compare_then_show(folder, *args):
        results = real_compare(folder, *args)
        print(json.dumps({"left": digest(folder)}), flush=True)
        return results

    dagger._demos, dagger._compare = pause_then_demos, compare_then_show
    results = dagger.compare(out, tiny_scale(), device="cpu")
    print(json.dumps({"results": without_times(results)}), flush=True)


def child_hold(flags: str, name: str, folder: str, names: list[str]) -> None:
    """Hold ``folder``'s lock with a live temporary of each of ``names`` (paths in it), then pause: to be killed."""
    from labkit.atomic import atomic_write

    with folder_lock(folder, "folder"), contextlib.ExitStack() as writes:
        for relative in names:
            path = Path(folder) / relative
            path.parent.mkdir(parents=True, exist_ok=True)
            file = writes.enter_context(atomic_write(path))
            file.write(b"half a file")
            file.flush()
        _pause(flags, name)


def child_merge(flags: str, name: str, out: str, shards: list[str]) -> None:
    """``labkit.shards.merge_shards`` of ``shards`` into ``out``."""
    from labkit.shards import merge_shards

    merge_shards(shards, out)


#: What a child process runs: ``CHILDREN[kind](flags, name, *args)``.
CHILDREN = {"collect": child_collect, "train": child_train, "dagger": child_dagger, "hold": child_hold,
            "merge": child_merge}


# --------------------------------------------------------------------------- the test's side


class Child:
    """A child process of this module (``CHILDREN[kind](tmp, name, *args)``) in a session of its own, its output in
    files ``tmp/<name>.out`` and ``.err``, its pause flags ``tmp/<name>.paused`` and ``.go``."""

    def __init__(self, tmp: Path, name: str, kind: str, *args) -> None:
        self.name, self.flags = name, tmp
        self.out, self.err = tmp / f"{name}.out", tmp / f"{name}.err"
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), str(REPO), os.environ.get("PYTHONPATH", "")]),
               **CHILD_THREADS}
        code = "import json, sys, test_folder_locks as t; t.CHILDREN[sys.argv[1]](*json.loads(sys.argv[2]))"
        with open(self.out, "w") as out, open(self.err, "w") as err:
            self.proc = subprocess.Popen([sys.executable, "-c", code, kind, json.dumps([str(tmp), name, *map(_plain, args)])],
                                         cwd=tmp, env=env, stdout=out, stderr=err, start_new_session=True)

    def log(self) -> str:
        return f"--- {self.name} stdout:\n{self.out.read_text()[-3000:]}\n--- stderr:\n{self.err.read_text()[-3000:]}"

    def wait_until(self, done, what: str, within_s: float) -> None:
        deadline = time.monotonic() + within_s
        while not done():
            assert self.proc.poll() is None, f"{self.name} ended before {what}\n{self.log()}"
            assert time.monotonic() < deadline, f"{self.name}: no {what} within {within_s} s\n{self.log()}"
            time.sleep(0.05)

    def paused(self) -> None:
        self.wait_until((self.flags / f"{self.name}.paused").exists, "pause", PAUSED_WITHIN_S)

    def says_it_waits(self) -> None:
        self.wait_until(lambda: WAITING in self.err.read_text(), "note that it waits", SAYS_IT_WAITS_WITHIN_S)

    def go(self) -> None:
        (self.flags / f"{self.name}.go").touch()

    def finished(self) -> str:
        """Its exit status 0, within the bound; its stdout."""
        try:
            code = self.proc.wait(timeout=DONE_WITHIN_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{self.name} did not finish within {DONE_WITHIN_S} s\n{self.log()}")
        assert code == 0, f"{self.name} exited {code}\n{self.log()}"
        return self.out.read_text()

    def killed(self) -> None:
        os.killpg(self.proc.pid, signal.SIGKILL)
        assert self.proc.wait(timeout=60) == -signal.SIGKILL

    def end(self) -> None:
        """Whatever the test saw: nothing of it left running."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()

    def waits_said(self) -> int:
        return self.err.read_text().count(WAITING)


def _plain(value):
    return str(value) if isinstance(value, Path) else value


def json_lines(stdout: str) -> dict:
    """The JSON objects a child printed, merged."""
    merged: dict = {}
    for line in stdout.splitlines():
        if line.startswith("{"):
            merged.update(json.loads(line))
    return merged


@pytest.fixture
def children(tmp_path):
    started: list[Child] = []

    def start(name: str, kind: str, *args) -> Child:
        child = Child(tmp_path, name, kind, *args)
        started.append(child)
        return child

    yield start
    for child in started:
        child.end()


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The tiny collection, one run alone in this process: what every folder below must end as, byte for byte."""
    from labkit.demos import collect

    folder = tmp_path_factory.mktemp("reference") / "demos"
    collect(folder, N, seed=0, image_size=SIZE)
    return folder


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    """Three demonstrations at 32x64, what the tiny training runs train on (tests/test_training.py's)."""
    from labkit.demos import collect

    folder = tmp_path_factory.mktemp("demos")
    collect(folder, 3, seed=0, image_size=(32, 64))
    return folder


def kill_a_holder(children, folder: Path, names: list[str], name: str = "dead") -> list[Path]:
    """A process that held ``folder``'s lock with live temporaries of ``names``, killed (SIGKILL); its temporaries."""
    holder = children(name.replace(" ", "_"), "hold", folder, names)
    holder.paused()
    holder.killed()
    left = temporaries(folder)
    assert len(left) == len(names), left
    return left


# --------------------------------------------------------------------------- the tests


def test_two_collections_of_one_folder_end_as_one_run(children, reference, tmp_path):
    folder = tmp_path / "demos"
    first = children("first", "collect", folder, 2, "first demo")  # two workers, writing while the second waits
    first.paused()
    second = children("second", "collect", folder, 1, None)
    second.says_it_waits()
    assert str(folder) in second.err.read_text()  # the note names the folder
    first.go()
    line = first.finished()
    assert second.finished() == line  # the same summary of the folder
    assert "nothing new to roll out" in second.err.read_text()
    assert (first.waits_said(), second.waits_said()) == (0, 1)
    assert files(folder) == files(reference)
    assert "FileNotFoundError" not in first.err.read_text() + second.err.read_text()


def test_a_live_runs_temporary_is_never_removed(children, reference, tmp_path):
    """The issue's failure: the second run removed the first's meta.json temporary before the first renamed it."""
    folder = tmp_path / "demos"
    first = children("first", "collect", folder, 1, "meta.json")  # paused inside its write of meta.json
    first.paused()
    (live,) = temporaries(folder)
    second = children("second", "collect", folder, 1, None)
    second.says_it_waits()
    time.sleep(1.0)  # the waiting run polls the lock a few times meanwhile
    assert live.exists(), "a waiting run removed a live run's temporary file"
    first.go()
    first.finished()
    second.finished()
    assert files(folder) == files(reference) and not temporaries(folder)


def test_a_run_killed_holding_the_lock_makes_no_one_wait_and_its_temporaries_go(children, reference, tmp_path):
    from labkit.demos import collect

    folder = tmp_path / "demos"
    dead = children("dead", "collect", folder, 2, "meta.json")
    dead.paused()
    dead.killed()  # SIGKILL: nothing of it ran on
    assert temporaries(folder), "the killed run should have left its temporary of meta.json"
    lock = FileLock(folder / LOCK_FILE)
    lock.acquire(timeout=30)  # at once, in fact: the kernel let go of the dead process's lock
    lock.release()
    collect(folder, N, seed=0, image_size=SIZE)
    assert files(folder) == files(reference) and not temporaries(folder)


def test_two_merges_into_one_folder_end_as_one_merge(children, reference, tmp_path):
    from labkit.demos import collect
    from labkit.shards import merge_shards

    shards = [tmp_path / f"shard{k}" for k in range(2)]
    for k, folder in enumerate(shards):
        collect(folder, N, seed=0, shard=(k, 2), image_size=SIZE)
    out = tmp_path / "merged"
    with folder_lock(out, "demonstration folder"):  # this process merges; the other waits meanwhile
        second = children("second", "merge", out, [str(folder) for folder in shards])
        second.says_it_waits()
        merge_shards(shards, out)
        left = digest(out)
    second.finished()  # it found this merge there, file for file, and wrote nothing
    assert digest(out) == left and files(out) == files(reference)


def test_two_trainings_of_one_cache_entry_end_as_one_run(children, demos, tmp_path, monkeypatch):
    from labkit.course import cache
    from labkit.dataset import DemoDataset

    cache_dir = tmp_path / "cache"
    monkeypatch.setenv(cache.CACHE_ENV, str(cache_dir))
    folder = cache.train_folder("no_stacking", DemoDataset(demos), recipe=tiny_recipe(), device="cpu")
    stale = kill_a_holder(children, folder, ["last.pt", "history.json"])  # a training run killed mid-write
    first = children("first", "train", cache_dir, demos, True)  # pauses after its first epoch's save
    first.paused()
    second = children("second", "train", cache_dir, demos, False)
    second.says_it_waits()
    first.go()
    a, b = json_lines(first.finished()), json_lines(second.finished())
    assert (a["trained"], b["trained"]) == (2, 0)  # the second found the run done
    assert (a["history"], a["weights"]) == (b["history"], b["weights"])
    assert a["left"] == b["left"] == digest(folder)  # the second wrote nothing
    assert not any(path.exists() for path in stale) and not temporaries(folder)
    assert (first.waits_said(), second.waits_said()) == (0, 1)


def test_two_comparisons_of_one_dagger_folder_end_as_one_run(children, tmp_path):
    import labkit.dagger as dagger

    out = tmp_path / "dagger"
    first_stale = kill_a_holder(children, out, ["state.json"], "killed at its first write")
    first = children("first", "dagger", out, True)  # pauses right after it took the lock
    first.paused()
    second = children("second", "dagger", out, False)
    second.says_it_waits()
    first.go()
    a, b = json_lines(first.finished()), json_lines(second.finished())
    assert a["results"] == b["results"]
    assert a["left"] == b["left"] == digest(out)  # the second read the folder and wrote nothing new
    assert "dagger: BC on" in first.err.read_text() and "dagger: BC on" not in second.err.read_text()
    assert not any(path.exists() for path in first_stale) and not temporaries(out)
    assert (first.waits_said(), second.waits_said()) == (0, 1)
    # a run killed in a round (its learner episodes' folder is the DAgger run's own): the next one tidies both
    kill_a_holder(children, out, ["state.json", "dagger/budget_00012/round_01/episodes/episode_000001.npz"],
                  "killed in a round")
    assert without_times(dagger.compare(out, tiny_scale(), device="cpu")) == a["results"]
    assert digest(out) == a["left"] and not temporaries(out)


def test_one_process_may_lock_a_folder_again(tmp_path):
    """Re-entrant: compare -> train -> a folder locked twice in one process (by any path to it) is one hold."""
    with folder_lock(tmp_path / "run", "training run"):
        with folder_lock(os.path.join(tmp_path, "run", "..", "run"), "training run"):
            (tmp_path / "run" / ".a.1.ab.tmp").write_bytes(b"")  # a re-entered lock removes nothing
        assert (tmp_path / "run" / ".a.1.ab.tmp").exists()
    with folder_lock(tmp_path / "run"):  # taken again: the temporary is of no live writer now
        assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [LOCK_FILE]
