"""A demonstration folder on disk: its files' names and limits, the one reader of meta.json and
failed.json, the checks of its episode files, and the output folder made or refused.

What is on disk is not trusted: :func:`read_meta` types and ranges every field of ``meta.json``,
and :func:`read_folder` checks the episode files against it (regular files named by attempt,
holding that attempt) and reads ``failed.json``, for a resume (:mod:`labkit.demos`), a merge
(:mod:`labkit.shards`) and the loader (:mod:`labkit.dataset`) alike. Each refusal is a
:class:`labkit.rollouts.DemoFormatError` (or :class:`DemoFolderError`, when the system will not
let labkit read or write) that names the file, what is wrong and the fix. Apart from collection
(:mod:`labkit.demos`: settings, worker pool, the loop) so that the format can be read in one
place; like it, it imports no torch. The format is described in ``data/README.md``.
"""

from __future__ import annotations

import fnmatch
import inspect
import json
import math
import os
import shlex
import stat
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from labkit.argcheck import is_int, shown
from labkit.atomic import write_text
from labkit.env import PutInEnv, _check_env_settings
from labkit.episodes import EPISODE_GLOB, EPISODE_RE, episode_path, episode_seed
from labkit.rollouts import FORMAT_VERSION, DemoFormatError
from labkit.tasks import TASK_DEFAULTS, Task

__all__ = [
    "DemoFolderError",
    "FolderContents",
    "check_complete",
    "check_identity",
    "check_meta",
    "collect_command",
    "make_output_folder",
    "read_folder",
    "read_meta",
]

META_FILE = "meta.json"
FAILED_FILE = "failed.json"
#: Most demonstrations one folder may be asked for: 1000 at 128x256 take about 1.3 GB, this many 13 TB.
MAX_DEMOS = 10_000_000
#: Seeds are unsigned 64-bit integers.
MAX_SEED = 2**64 - 1
#: Most shards a collection may be split into (the jobs of one array).
MAX_SHARDS = 100_000
#: Largest meta.json read (labkit writes under 1 KiB): anything bigger is not one.
META_MAX_BYTES = 1 << 20
#: Largest failed.json read (about 120 bytes per failed attempt: a million of them).
FAILED_MAX_BYTES = 128 << 20
#: Attempts or files named in one message, then "…".
NAMED_AT_MOST = 5
#: What to do about a meta.json that is not one labkit wrote.
META_FIX = "labkit writes this file: put the folder's own meta.json back, or collect the data again into a new folder"


class DemoFolderError(OSError, ValueError):
    """A demonstration folder the system will not let labkit read or write (permissions, a name too long)."""




def write_json(path: Path, data: dict[str, Any]) -> None:
    """A folder's JSON file (meta.json, failed.json), sorted and indented, written atomically."""
    write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


# --------------------------------------------------------------------------- meta.json: the one reader

#: Fields of meta.json (and "shard", [K, N], in the folder of shard K of N > 1).
META_KEYS = ("settings", "n", "complete", "labkit_version")
#: Fields of its settings (and the task settings that are not the default, :data:`labkit.tasks.TASK_DEFAULTS`).
SETTINGS_KEYS = ("format_version", "seed", "n_distractors", "image_size", "action_budget", "move_step_budget",
                 "renderer", "oracle", "episode_seed")
ORACLE_KEYS = ("approach_height_m", "press_depth_m", "xy_noise_m", "z_noise_m", "yaw_noise_rad")


def _no_repeated_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    keys = [key for key, _ in pairs]
    repeated = sorted({key for key in keys if keys.count(key) > 1})
    if repeated:
        raise ValueError(f"field(s) {repeated} given more than once")
    return dict(pairs)


def _no_constant(name: str) -> None:
    raise ValueError(f"{name} is not a number labkit writes")


def _read_json(path: Path, max_bytes: int, what: str, fix: str) -> Any:
    """A JSON file labkit wrote: a regular file (not a link), at most ``max_bytes``, UTF-8, no repeated field, no NaN."""
    try:
        info = path.lstat()
    except FileNotFoundError:
        raise
    except OSError as error:
        raise DemoFolderError(f"{path}: cannot read it ({error.strerror or error})") from None
    if not stat.S_ISREG(info.st_mode):
        kind = "a symbolic link" if stat.S_ISLNK(info.st_mode) else "a folder" if stat.S_ISDIR(info.st_mode) else \
            "a special file"
        raise DemoFormatError(f"{path}: {kind}, not a regular file; the {what} is a file of the folder itself; {fix}")
    if info.st_size > max_bytes:
        raise DemoFormatError(f"{path}: {info.st_size} bytes, more than any {what} labkit writes "
                              f"(at most {max_bytes}); {fix}")
    try:
        raw = path.read_bytes()
    except OSError as error:
        raise DemoFolderError(f"{path}: cannot read it ({error.strerror or error})") from None
    try:
        return json.loads(raw.decode("utf-8"), object_pairs_hook=_no_repeated_keys, parse_constant=_no_constant)
    except ValueError as error:  # JSONDecodeError, UnicodeDecodeError, and the two hooks above
        raise DemoFormatError(f"{path}: corrupt {what} ({type(error).__name__}: {error}); {fix}") from None


def _bad(path: Path, name: str, value: Any, valid: str) -> DemoFormatError:
    return DemoFormatError(f"{path}: {name} is {shown(value)}; valid: {valid}. {META_FIX}")


def _int_field(path: Path, name: str, value: Any, low: int, high: int | None = None) -> int:
    if not is_int(value) or value < low or (high is not None and value > high):
        raise _bad(path, name, value, f"an integer from {low}" + (f" to {high}" if high is not None else " up"))
    return int(value)


def _fields(path: Path, name: str, data: Any, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> None:
    """``data`` is an object with every ``required`` field and no field that is neither required nor optional."""
    if not isinstance(data, dict):
        raise _bad(path, name, data, "a JSON object")
    missing = [key for key in required if key not in data]
    unknown = sorted(set(data) - set(required) - set(optional))
    if missing or unknown:
        said = "; ".join(part for part in (f"lacks {missing}" if missing else "",
                                           f"has unknown field(s) {unknown}" if unknown else "") if part)
        raise DemoFormatError(f"{path}: {name} {said}; its fields are {', '.join(required)}"
                              + (f" (and optionally {', '.join(optional)})" if optional else "") + f". {META_FIX}")


def check_meta(meta: Any, path: str | Path = META_FILE) -> dict[str, Any]:
    """``meta`` (a parsed meta.json) if every field has its type and range; else DemoFormatError naming it."""
    path = Path(path)
    if not isinstance(meta, dict):
        raise _bad(path, "meta.json", meta, "a JSON object")
    settings = meta.get("settings")
    if not isinstance(settings, dict):
        raise _bad(path, "settings", settings, "a JSON object of the collection's settings")
    version = settings.get("format_version")
    if not is_int(version):
        raise _bad(path, "settings.format_version", version, f"the integer {FORMAT_VERSION}")
    if version != FORMAT_VERSION:
        raise DemoFormatError(f"{path}: format version {version}, this labkit reads "
                              f"version {FORMAT_VERSION}; collect the data again into a new folder")
    _fields(path, "meta.json", meta, META_KEYS, ("shard",))
    _fields(path, "settings", settings, SETTINGS_KEYS, tuple(TASK_DEFAULTS))
    _int_field(path, "settings.seed", settings["seed"], 0, MAX_SEED)
    size = settings["image_size"]
    if not (isinstance(size, list) and len(size) == 2 and all(is_int(v) for v in size)):
        raise _bad(path, "settings.image_size", size, "[height, width], two integers from 16 to 1024")
    for name in ("action_budget", "move_step_budget"):
        _int_field(path, f"settings.{name}", settings[name], 1)
    try:
        _check_env_settings(tuple(size), settings["action_budget"], settings["move_step_budget"], None)
        Task.from_json(settings)  # n_distractors, and the sampler, wording and split where not the default
    except (ValueError, TypeError) as error:
        raise DemoFormatError(f"{path}: settings: {error}. {META_FIX}") from None
    for name in ("renderer", "episode_seed"):
        if not isinstance(settings[name], str) or not settings[name]:
            raise _bad(path, f"settings.{name}", settings[name], "a non-empty string")
    _fields(path, "settings.oracle", settings["oracle"], ORACLE_KEYS)
    for name, value in settings["oracle"].items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise _bad(path, f"settings.oracle.{name}", value, "a finite number")
    _int_field(path, "n", meta["n"], 1, MAX_DEMOS)
    if not isinstance(meta["complete"], bool):
        raise _bad(path, "complete", meta["complete"], "true or false")
    if not isinstance(meta["labkit_version"], str) or not meta["labkit_version"]:
        raise _bad(path, "labkit_version", meta["labkit_version"], "a non-empty string")
    if "shard" in meta:
        shard = meta["shard"]
        if not (isinstance(shard, list) and len(shard) == 2 and all(is_int(v) for v in shard)
                and 0 <= shard[0] < shard[1] <= MAX_SHARDS):
            raise _bad(path, "shard", shard, f"[K, N], two integers with 0 <= K < N <= {MAX_SHARDS} (shard K of N)")
    return meta


def read_meta(folder: str | Path) -> dict[str, Any]:
    """The ``meta.json`` of a demonstration folder, every field checked (errors name the file, the field and what is valid)."""
    folder = Path(folder)
    path = folder / META_FILE
    if folder.exists() and not folder.is_dir():
        raise FileNotFoundError(f"{folder} is a file, not a demonstration folder (make one with labkit.collect_demos "
                                "or `python -m labkit collect`)")
    try:
        meta = _read_json(path, META_MAX_BYTES, "meta.json", META_FIX)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} not found: {folder} is not a demonstration folder "
                                "(make one with labkit.collect_demos or `python -m labkit collect`)") from None
    return check_meta(meta, path)


def meta_shard(meta: dict[str, Any]) -> tuple[int, int]:
    """(K, N) of a checked meta: the folder holds shard K of N ((0, 1): the whole collection)."""
    index, count = meta.get("shard", (0, 1))
    return int(index), int(count)


def meta_share(meta: dict[str, Any]) -> int:
    """The successes a checked meta's folder keeps when complete: ceil(n / N) for shard K of N."""
    return -(-int(meta["n"]) // meta_shard(meta)[1])


# --------------------------------------------------------------------------- the folder's files, checked


def _read_failed(folder: Path, seed: int | None = None, shard: tuple[int, int] = (0, 1)) -> dict[int, str]:
    """failed.json as {attempt: reason}; each row typed, of this shard, with its attempt's seed (when ``seed`` is given)."""
    path = folder / FAILED_FILE
    if not os.path.lexists(path):
        return {}
    fix = "delete it to re-run those attempts"
    data = _read_json(path, FAILED_MAX_BYTES, "record of failed attempts", fix)
    rows = data.get("failed") if isinstance(data, dict) and set(data) == {"failed"} else None
    if not isinstance(rows, list):
        raise DemoFormatError(f"{path}: corrupt record of failed attempts (expected {{\"failed\": [rows]}}); {fix}")
    index, count = shard
    failed: dict[int, str] = {}
    for row in rows:
        valid = (isinstance(row, dict) and set(row) == {"attempt", "seed", "reason"} and is_int(row["attempt"])
                 and row["attempt"] >= 0 and is_int(row["seed"]) and isinstance(row["reason"], str))
        if not valid:
            raise DemoFormatError(f"{path}: corrupt record of failed attempts (row {shown(row)}: each row is "
                                  "{\"attempt\": integer >= 0, \"seed\": integer, \"reason\": string}); " + fix)
        attempt = int(row["attempt"])
        if attempt in failed or attempt % count != index or (
                seed is not None and row["seed"] != episode_seed(seed, attempt)):
            why = ("is listed twice" if attempt in failed else
                   f"is not one of shard {index}/{count}'s" if attempt % count != index else
                   f"has seed {row['seed']}, not its seed in this collection, {episode_seed(seed, attempt)}")
            raise DemoFormatError(f"{path}: corrupt record of failed attempts (attempt {attempt} {why}); {fix}")
        failed[attempt] = row["reason"]
    return failed


def write_failed(folder: Path, failed: dict[int, str], seed: int) -> None:
    """failed.json: each dropped attempt with its episode seed and why f_eval refused it."""
    rows = [{"attempt": k, "seed": episode_seed(seed, k), "reason": failed[k]} for k in sorted(failed)]
    write_json(folder / FAILED_FILE, {"failed": rows})


def _episode_files(folder: Path, shard: tuple[int, int] = (0, 1)) -> dict[int, Path]:
    """The folder's episode files by attempt, in attempt order.

    Each must be a regular file of the folder itself (no symbolic link, nothing outside it), named
    as :func:`labkit.episodes.episode_path` names its attempt, and of this shard.
    """
    index, count = shard
    found: dict[int, Path] = {}
    try:
        entries = sorted(os.scandir(folder), key=lambda entry: entry.name)
    except OSError as error:
        raise DemoFolderError(f"{folder}: cannot list its files ({error.strerror or error})") from None
    for entry in entries:
        if not fnmatch.fnmatchcase(entry.name, EPISODE_GLOB):
            continue
        path = Path(folder) / entry.name
        match = EPISODE_RE.match(entry.name)
        if match is None or episode_path(folder, int(match.group(1))).name != entry.name:
            raise DemoFormatError(f"{path}: not a name labkit gives an episode file (episode_, the attempt number "
                                  "in 6 or more digits with no extra leading zeros, .npz: e.g. episode_000012.npz); "
                                  "rename it to its attempt's name or move it out of the folder")
        if entry.is_symlink() or not entry.is_file(follow_symlinks=False):
            kind = ("a symbolic link" if entry.is_symlink() else
                    "a folder" if entry.is_dir(follow_symlinks=False) else "a special file")
            raise DemoFormatError(f"{path}: {kind}, not a regular file; an episode file must be the file itself, "
                                  "inside the folder: put a copy of the file in its place, or delete it and run the "
                                  "collection again to re-collect that attempt")
        attempt = int(match.group(1))
        if attempt % count != index:
            raise DemoFormatError(f"{path}: attempt {attempt} is not one of shard {index}/{count}'s (attempts "
                                  f"{index}, {index + count}, {index + 2 * count}, ...): it belongs in the folder of "
                                  f"shard {attempt % count}/{count}; move it there")
        found[attempt] = path
    return found


def check_identity(path: Path, attempt: int, seed: int, arrays: Mapping[str, np.ndarray] | None = None) -> None:
    """The episode file ``path`` holds attempt ``attempt`` of the collection of ``seed`` (not another file put in its place).

    ``arrays``: the file's arrays when they are loaded already; else only its two small ones are read.
    """
    advice = f"delete it and run the collection again on the folder to re-collect attempt {attempt}"
    if arrays is None:
        try:
            with np.load(path, allow_pickle=False) as archive:
                arrays = {name: archive[name] for name in ("attempt", "seed")}
        except KeyError as error:
            raise DemoFormatError(f"{path}: episode file lacks array {error}; {advice}") from None
        except Exception as error:  # BadZipFile, bad CRC, EOFError, not-a-zip ValueError, …
            raise DemoFormatError(f"{path}: corrupt or truncated episode file ({type(error).__name__}: {error}); "
                                  f"{advice}") from None
    want = episode_seed(seed, attempt)
    try:
        got = (int(arrays["attempt"]), int(arrays["seed"]))
    except (KeyError, TypeError, ValueError) as error:
        raise DemoFormatError(f"{path}: episode file lacks a scalar attempt and seed ({error}); {advice}") from None
    if got != (attempt, want):
        raise DemoFormatError(f"{path}: holds attempt {got[0]} (episode seed {got[1]}), not attempt {attempt} of this "
                              f"collection (episode seed {want}): a file put in another's place; {advice}")


def _listing(attempts: list[int]) -> str:
    names = [f"attempt {k} ({episode_path(Path(), k).name})" for k in attempts[:NAMED_AT_MOST]]
    return ", ".join(names) + (f" and {len(attempts) - NAMED_AT_MOST} more" if len(attempts) > NAMED_AT_MOST else "")


@dataclass(frozen=True)
class FolderContents:
    """What a demonstration folder holds (:func:`read_folder`): its checked meta, episode files and failed attempts."""

    path: Path
    meta: dict[str, Any]
    episodes: dict[int, Path]  # attempt -> its file, in attempt order
    failed: dict[int, str]  # attempt -> why f_eval rejected it

    @property
    def shard(self) -> tuple[int, int]:
        return meta_shard(self.meta)

    @property
    def share(self) -> int:
        """Successes the folder keeps when complete."""
        return meta_share(self.meta)

    def disagreement(self) -> str | None:
        """How the files contradict a meta.json that says complete (None: they agree, or it does not say so)."""
        if not self.meta["complete"]:
            return None
        index, count = self.shard
        kept, share = list(self.episodes), self.share
        cut = kept[min(len(kept), share) - 1] if kept else index - count
        gaps = [k for k in range(index, cut + 1, count) if k not in self.episodes and k not in self.failed]
        said = f"meta.json says it is complete with {share} episode(s), but it holds {len(kept)}"
        if len(kept) > share:
            return f"{said}: files past its last success, {_listing(kept[share:])}"
        if gaps or len(kept) < share:
            after = share - len(kept) - len(gaps)
            missing = ([f"{_listing(gaps)} (neither an episode file nor a failed attempt)"] if gaps else []) + (
                [f"its last {after} episode(s), after attempt {cut}" if kept else f"all {after} episode(s)"]
                if after > 0 else [])
            return f"{said}; missing: {' and '.join(missing)}"
        return None


def read_folder(folder: str | Path, meta: dict[str, Any] | None = None, identities: bool = True) -> FolderContents:
    """A demonstration folder's meta, episode files and failed attempts, each checked (DemoFormatError names what is wrong).

    ``identities``: also open each episode file to check it holds its attempt (:func:`check_identity`);
    a caller that loads the files anyway checks that from what it loads.
    """
    folder = Path(folder)
    meta = read_meta(folder) if meta is None else meta
    shard, seed = meta_shard(meta), int(meta["settings"]["seed"])
    episodes = _episode_files(folder, shard)
    failed = _read_failed(folder, seed, shard)
    both = sorted(set(episodes) & set(failed))
    if both:
        raise DemoFormatError(f"{folder}: {_listing(both)} both kept (an episode file) and failed (in {FAILED_FILE}); "
                              f"delete {FAILED_FILE} and run the collection again (it re-runs the failed attempts, "
                              "which end the same way)")
    if identities:
        for attempt, path in episodes.items():
            check_identity(path, attempt, seed)
    return FolderContents(folder, meta, episodes, failed)


def collect_command(folder: str | Path, settings: dict[str, Any], n: int, shard: tuple[int, int] = (0, 1)) -> str:
    """The command that collects (or resumes) ``folder`` with these settings; a Python call where the command has no option.

    The command line has no option for ``action_budget`` or ``move_step_budget``: a folder of
    other budgets gets a ``labkit.demos.collect(...)`` call instead.
    """
    defaults = inspect.signature(PutInEnv).parameters
    budgets = {key: settings[key] for key in ("action_budget", "move_step_budget")
               if settings[key] != defaults[key].default}
    asked = Task.from_json(settings)
    count = asked.n_distractors  # a count, or a (low, high) tuple
    task = {key: value for key, value in asked.to_json(omit_defaults=True).items() if key != "n_distractors"}
    (height, width), (index, total) = settings["image_size"], shard
    if budgets:
        kwargs = [f"seed={settings['seed']}", f"n_distractors={count!r}",
                  f"image_size=({height}, {width})", *(f"{k}={v!r}" for k, v in {**budgets, **task}.items())]
        if total > 1:
            kwargs.append(f"shard=({index}, {total})")
        return f"labkit.demos.collect({str(folder)!r}, {n}, {', '.join(kwargs)})"
    words = ["python", "-m", "labkit", "collect", "--out", str(folder), "--n", str(n), "--seed", str(settings["seed"]),
             "--distractors", "-".join(map(str, count)) if isinstance(count, tuple) else str(count),
             "--image-size", f"{height}x{width}"]
    for key, value in task.items():
        words += [f"--{key.replace('_', '-')}", str(value)]
    if total > 1:
        words += ["--shard", f"{index}/{total}"]
    return shlex.join(words)


def check_complete(contents: FolderContents) -> None:
    """Refuse a folder whose meta.json says complete but whose files say otherwise (which is missing, and the fix)."""
    problem = contents.disagreement()
    if problem is not None:
        command = collect_command(contents.path, contents.meta["settings"], contents.meta["n"], contents.shard)
        raise DemoFormatError(f"{contents.path}: {problem}. Run the collection again on it: it rolls out only what "
                              f"is missing, with the same result, and removes what is past its last success: `{command}`")


# --------------------------------------------------------------------------- the output folder


def _in_the_way(folder: Path) -> FileExistsError | None:
    """What stands where the folder ``folder`` should be or be made (a file, a link to nothing), said."""
    valid = "give a folder (new, empty, or one collect wrote, to resume it)"
    for place in (folder, *folder.parents):
        where = str(place) if place == folder else f"{folder}: {place}"
        if place.is_dir():
            return None
        if place.is_symlink() and not place.exists():
            return FileExistsError(f"{where} is a symbolic link to {os.readlink(place)}, which does not exist; {valid}")
        if place.exists():
            return FileExistsError(f"{where} is a file, not a folder; {valid}")
    return None


def cannot_write(folder: Path, error: OSError) -> DemoFolderError:
    """The error for a folder the system will not let labkit write to, saying what to give instead."""
    return DemoFolderError(f"{folder}: cannot write the demonstrations there ({error.strerror or error}); "
                           "give a folder this user may write to")


def make_output_folder(folder: Path) -> None:
    """Create ``folder`` (and its parents) to write into, or say clearly why it cannot be."""
    blocker = _in_the_way(folder)
    if blocker is not None:
        raise blocker
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if not os.access(folder, os.W_OK | os.X_OK):
            raise PermissionError(13, "Permission denied")
    except OSError as error:
        raise cannot_write(folder, error) from None
