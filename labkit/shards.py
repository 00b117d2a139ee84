"""Collection split across machines: shard K of N collects attempts K, K + N, ..., and
:func:`merge_shards` joins the N folders into the dataset one unsharded run would have made.

Why this is exact: attempt k's scene and oracle noise come from (seed, k) alone
(:func:`labkit.demos.episode_seed`), whoever rolls it out, and Algorithm 1 keeps the first n
successful attempts in attempt order. So the union of the shards' successes, cut after the n-th,
is the unsharded dataset, file for file, provided every attempt up to that cut was decided by its
shard. :func:`merge_shards` checks that and, where a shard stopped short (its share ran out before
the cut: more failures there), prints the command that runs it further; run it, merge again.

Nothing on disk is taken on trust: each shard's meta.json is typed (:func:`labkit.demofolder.read_meta`),
its episode files must be regular files of its folder holding the attempt their name says, and a
shard marked complete must hold what it claims. All of it is checked before anything is written.

On a cluster: ``python -m labkit collect --shard $SLURM_ARRAY_TASK_ID/N --n 1000 --out shards/$K``
in a job array, then ``python -m labkit collect --merge shards/* --out data/demos``.
"""

from __future__ import annotations

import filecmp
import os
import shutil
from pathlib import Path

from labkit import __version__
from labkit.atomic import O_BINARY, atomic_write
from labkit.demofolder import (
    META_FILE,
    FolderContents,
    write_failed,
    write_json,
    collect_command,
    make_output_folder,
    read_folder,
)
from labkit.demos import SettingsMismatchError, settings_differences
from labkit.episodes import episode_path
from labkit.folderlock import LOCK_FILE, folder_lock, is_bookkeeping
from labkit.progress import note

__all__ = ["ShardsIncompleteError", "merge_shards"]

#: Opens an episode file to copy it without following a symbolic link put there since it was checked.
O_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)


class ShardsIncompleteError(ValueError):
    """The shards do not decide every attempt up to the dataset's n-th success; the message says what to run."""


def _one_collection(contents: dict[Path, FolderContents]) -> tuple[dict[int, FolderContents], int]:
    """The shards by index, and N; refused unless they are shards 0..N-1 of one collection (n may differ)."""
    shards = {folder: c.shard for folder, c in contents.items()}
    counts = {count for _, count in shards.values()}
    if len(counts) != 1:
        raise ValueError(f"these folders are shards of different splits: {_listing(shards)}")
    (count,) = counts
    by_index = {index: contents[folder] for folder, (index, _) in shards.items()}
    if sorted(by_index) != list(range(count)) or len(by_index) != len(contents):
        raise ValueError(f"need each shard 0..{count - 1} of {count} exactly once, got {_listing(shards)}")
    first = by_index[0]
    for shard in by_index.values():
        diffs = settings_differences(first.meta["settings"], shard.meta["settings"])
        if diffs:
            raise SettingsMismatchError(f"{shard.path} was collected with other settings than {first.path}:\n  "
                                        + "\n  ".join(diffs))
    return by_index, count


def _rerun(shard: FolderContents, n: int) -> str:
    """The command that runs ``shard`` again for ``n`` (never below its own n: collect refuses to shrink it)."""
    return collect_command(shard.path, shard.meta["settings"], max(n, shard.meta["n"]), shard.shard)


def _check_decided(by_index: dict[int, FolderContents], count: int, n: int) -> int:
    """The attempt of the n-th success of the shards' union, once every attempt up to it is decided; else what to run."""
    successes = sorted(k for shard in by_index.values() for k in shard.episodes)
    if len(successes) < n:
        short = [s for s in by_index.values() if not s.meta["complete"] or s.disagreement() is not None]
        raise ShardsIncompleteError(
            f"the shards hold {len(successes)} successes, the dataset needs {n}; not complete: "
            f"{', '.join(f'{s.path} (shard {s.shard[0]}/{count})' for s in short) or 'none'}: run those again "
            "(same command) and merge again: " + "; ".join(f"`{_rerun(s, s.meta['n'])}`" for s in short))
    cut = successes[n - 1]
    advice = []
    for index, shard in by_index.items():
        needed = range(index, cut + 1, count)
        undecided = [k for k in needed if k not in shard.episodes and k not in shard.failed]
        if undecided:
            more = sum(1 for k in needed if k in shard.episodes) + len(undecided)
            command = _rerun(shard, more * count)
            advice.append(f"shard {index}/{count} ({shard.path}) has not rolled out attempt {undecided[0]}, and the "
                          f"dataset's {n}th success is attempt {cut}: run that shard again with --n "
                          f"{max(more * count, shard.meta['n'])} (same --shard and --out), then merge again: `{command}`")
    if advice:
        raise ShardsIncompleteError("\n".join(advice))
    return cut


def merge_shards(shard_folders: list[str | Path], out: str | Path) -> Path:
    """Join the folders of shards 0..N-1 of one collection into the dataset folder ``out``.

    ``out`` must be new or empty; it gets the first n successes of the shards' union (episode
    files copied byte for byte), their failed attempts before the cut, and a ``meta.json`` with the
    shards' settings: the folder an unsharded ``collect`` with the same settings and seed writes.
    It is written holding its lock (:mod:`labkit.folderlock`): a second merge into it at the same
    time waits, then finds this merge there, file for file, and writes nothing.
    n is the shards' n; where a shard was run further with a larger ``--n`` (as a refused merge
    advises), the smallest n, which every shard reaches.

    Every shard is checked before anything is written: its meta.json (:func:`labkit.demofolder.read_meta`),
    its episode files (regular files of the folder, each holding the attempt its name says) and
    failed attempts, and, where it says it is complete, that it holds what it claims.

    Raises:
        ValueError: not the N shards of one collection (missing, repeated or of other counts).
        ShardsIncompleteError: a shard stopped before the cut (the message prints the command to run).
        DemoFormatError: a shard's files are not what labkit writes (the message names the file and the fix).
        SettingsMismatchError: shards collected with different settings.
        FileExistsError: ``out`` holds files, is a file, or is one of the shard folders.
    """
    if isinstance(shard_folders, (str, os.PathLike)):
        raise TypeError(f"shard_folders is a list of the N shard folders, got one path {str(shard_folders)!r}")
    folders = [Path(f) for f in shard_folders]
    if not folders:
        raise ValueError("no shard folders given: pass the N folders of shards 0..N-1")
    contents = {folder: read_folder(folder) for folder in folders}
    by_index, count = _one_collection(contents)
    ns = sorted({shard.meta["n"] for shard in by_index.values()})
    n, seed = ns[0], int(by_index[0].meta["settings"]["seed"])
    cut = _check_decided(by_index, count, n)
    for shard in by_index.values():
        problem = shard.disagreement()
        if problem is not None:
            raise ShardsIncompleteError(f"shard {shard.shard[0]}/{count} ({shard.path}): {problem}; run it again "
                                        f"(it re-collects what is missing), then merge again: `{_rerun(shard, n)}`")
    out = Path(out)
    _check_out(out, folders)
    if len(ns) > 1:
        note(f"merge: the shards were collected for n = {', '.join(map(str, ns))}; the merged dataset has n = {n}, "
             "which every shard reaches")

    successes = sorted(k for shard in by_index.values() for k in shard.episodes)
    sources = {k: by_index[k % count].episodes[k] for k in successes[:n]}
    dropped = {k: reason for shard in by_index.values() for k, reason in shard.failed.items() if k <= cut}
    meta = {"settings": by_index[0].meta["settings"], "n": n, "complete": True}
    with folder_lock(out, "demonstration folder"):  # another merge into it: this one waits, then finds it done
        if _merged(out, meta, sources, dropped):
            return out
        _check_empty(out)
        for k, source in sources.items():
            with atomic_write(episode_path(out, k)) as target, os.fdopen(
                    os.open(source, os.O_RDONLY | O_BINARY | O_NOFOLLOW), "rb") as data:
                shutil.copyfileobj(data, target)
        if dropped:
            write_failed(out, dropped, seed)
        write_json(out / META_FILE, {**meta, "labkit_version": __version__})  # last: only a whole merge is a dataset
    return out


def _merged(out: Path, meta: dict, sources: dict[int, Path], dropped: dict[int, str]) -> bool:
    """Whether ``out`` holds this merge already, file for file (a merge that ran while this one waited)."""
    if not os.path.lexists(out / META_FILE):
        return False
    try:
        done = read_folder(out)
    except (ValueError, OSError):  # DemoFormatError, DemoFolderError: not this merge (said by _check_empty)
        return False
    same_meta = {key: done.meta.get(key) for key in meta} == meta and "shard" not in done.meta
    return (same_meta and done.failed == dropped and list(done.episodes) == list(sources)
            and all(filecmp.cmp(done.episodes[k], source, shallow=False) for k, source in sources.items()))


def _check_out(out: Path, shard_folders: list[Path]) -> None:
    """``out`` is not a shard folder nor inside one, may be written to (made if missing), and is new or empty.

    Empty: but for the lock file, where it has one, and temporaries (:func:`labkit.folderlock.is_bookkeeping`).
    A folder with a lock file may be one another merge is writing: it is judged once its lock is held.
    """
    resolved = out.resolve()
    for folder in shard_folders:
        if resolved == folder.resolve() or folder.resolve() in resolved.parents:
            where = "a shard folder" if resolved == folder.resolve() else f"inside the shard folder {folder}"
            raise FileExistsError(f"{out} is {where}: merge into a new or empty folder of its own")
    make_output_folder(out)
    if not (out / LOCK_FILE).exists():
        _check_empty(out)  # refused before any lock file is made in it


def _check_empty(out: Path) -> None:
    """``out`` holds nothing but bookkeeping (its lock file, temporaries); else FileExistsError saying what to do."""
    if any(not is_bookkeeping(entry) for entry in out.iterdir()):
        raise FileExistsError(f"{out} is not empty: merge into a new or empty folder (a merge that was stopped "
                              f"leaves one without {META_FILE}: delete it and merge again)")


def _listing(shards: dict[Path, tuple[int, int]]) -> str:
    return ", ".join(f"{folder} (shard {index}/{count})" for folder, (index, count) in shards.items())
