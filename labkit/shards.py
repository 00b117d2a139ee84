"""Collection split across machines: shard K of N collects attempts K, K + N, ..., and
:func:`merge_shards` joins the N folders into the dataset one unsharded run would have made.

Why this is exact: attempt k's scene and oracle noise come from (seed, k) alone
(:func:`labkit.demos.episode_seed`), whoever rolls it out, and Algorithm 1 keeps the first n
successful attempts in attempt order. So the union of the shards' successes, cut after the n-th,
is the unsharded dataset, file for file, provided every attempt up to that cut was decided by its
shard. :func:`merge_shards` checks that and, where a shard stopped short (its share ran out before
the cut: more failures there), says which one to run further and with what ``--n``.

On a cluster: ``python -m labkit collect --shard $SLURM_ARRAY_TASK_ID/N --n 1000 --out shards/$K``
in a job array, then ``python -m labkit collect --merge shards/* --out data/demos``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from labkit import __version__
from labkit.demos import (
    META_FILE,
    SettingsMismatchError,
    _differences,
    _kept_on_disk,
    _read_failed,
    _write_failed,
    _write_json_atomic,
    read_meta,
)
from labkit.atomic import atomic_write
from labkit.episodes import episode_path

__all__ = ["merge_shards"]


def _one_collection(folders: list[Path]) -> tuple[dict[Path, dict], dict[int, Path], int]:
    """The shards' metas, their folders by shard index, and N; refused unless they are shards 0..N-1 of one collection."""
    metas = {folder: read_meta(folder) for folder in folders}
    shards = {folder: tuple(meta.get("shard", (0, 1))) for folder, meta in metas.items()}
    counts = {count for _, count in shards.values()}
    if len(counts) != 1:
        raise ValueError(f"these folders are shards of different splits: {_listing(shards)}")
    (count,) = counts
    by_index = {index: folder for folder, (index, _) in shards.items()}
    if sorted(by_index) != list(range(count)) or len(by_index) != len(folders):
        raise ValueError(f"need each shard 0..{count - 1} of {count} exactly once, got {_listing(shards)}")
    first = metas[folders[0]]
    for folder, meta in metas.items():
        diffs = _differences(first["settings"], meta["settings"])
        if diffs or meta["n"] != first["n"]:
            raise SettingsMismatchError(f"{folder} was collected with other settings than {folders[0]}:\n  "
                                        + "\n  ".join(diffs or [f"n: {first['n']} vs {meta['n']}"]))
    return metas, by_index, count


def merge_shards(shard_folders: list[str | Path], out: str | Path) -> Path:
    """Join the folders of shards 0..N-1 of one collection into the dataset folder ``out``.

    ``out`` must be new or empty; it gets the first n successes of the shards' union (episode
    files copied byte for byte), their failed attempts before the cut, and a ``meta.json`` with the
    shards' settings: the folder an unsharded ``collect`` with the same settings and seed writes.

    Raises:
        ValueError: not the N shards of one collection (missing, repeated or of other counts), or
            a shard that stopped before the cut (the message names it and the ``--n`` to resume with).
        SettingsMismatchError: shards collected with different settings.
        FileExistsError: ``out`` holds files.
    """
    metas, by_index, count = _one_collection([Path(f) for f in shard_folders])
    first = metas[by_index[0]]
    n, seed = int(first["n"]), int(first["settings"]["seed"])

    kept = {index: _kept_on_disk(folder) for index, folder in by_index.items()}
    failed = {index: _read_failed(folder) for index, folder in by_index.items()}
    successes = sorted(k for ks in kept.values() for k in ks)
    if len(successes) < n:
        unfinished = [f"{by_index[i]} (shard {i}/{count})" for i in by_index if not metas[by_index[i]].get("complete")]
        raise ValueError(f"the shards hold {len(successes)} successes, the dataset needs {n}; not complete: "
                         f"{', '.join(unfinished) or 'none'}: run those again (same command) and merge again")
    cut = successes[n - 1]
    for index, folder in by_index.items():
        needed = range(index, cut + 1, count)
        undecided = [k for k in needed if k not in kept[index] and k not in failed[index]]
        if undecided:
            more = sum(1 for k in needed if k in kept[index]) + len(undecided)
            raise ValueError(f"shard {index}/{count} ({folder}) has not rolled out attempt {undecided[0]}, and the "
                             f"dataset's {n}th success is attempt {cut}: run that shard again with --n "
                             f"{more * count} (same --shard and --out), then merge again")

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if any(out.iterdir()):
        raise FileExistsError(f"{out} is not empty: merge into a new or empty folder")
    for k in successes[:n]:
        source = episode_path(by_index[k % count], k)
        with atomic_write(episode_path(out, k)) as target, open(source, "rb") as data:
            shutil.copyfileobj(data, target)
    dropped = {k: reason for index in failed for k, reason in failed[index].items() if k <= cut}
    if dropped:
        _write_failed(out, dropped, seed)
    _write_json_atomic(out / META_FILE, {"settings": first["settings"], "n": n, "complete": True,
                                         "labkit_version": __version__})
    return out


def _listing(shards: dict[Path, tuple[int, int]]) -> str:
    return ", ".join(f"{folder} (shard {index}/{count})" for folder, (index, count) in shards.items())
