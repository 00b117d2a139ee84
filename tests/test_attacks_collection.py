"""Attacks on collection and merge (issue 24): every surface given what it should refuse.

Surfaces: ``labkit.demos.collect``, ``labkit.dataset.collect_demos``, ``labkit.shards.merge_shards``,
``labkit.demofolder.read_meta``, ``labkit.dataset.DemoDataset`` and the ``collect`` / ``collect --merge``
commands. Attacks: paths (missing, a file, a symbolic link, not writable), numbers (0, negative,
bool, float, huge, NaN, a string), the types of every field of meta.json and failed.json, episode
files that are not what they claim, interruption (SIGKILL, SIGTERM, stale temporaries, a merge
cut short) and sizes. Each refusal must be a clear error naming what is wrong and what is valid
(on the command line: exit status 2, one ``error:`` line, no traceback), and must leave what is on
disk as it was. Good input must still collect the same bytes (tests/test_demos.py, test_shards.py).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from labkit import demofolder, demos
from labkit.__main__ import main
from labkit.dataset import DemoDataset, collect_demos
from labkit.demofolder import (
    DemoFolderError,
    read_folder,
    read_meta,
)
from labkit.demos import (
    collect,
    episode_seed,
)
from labkit.rollouts import DemoFormatError
from labkit.shards import ShardsIncompleteError, merge_shards
from processes import session_processes  # tests/processes.py

REPO = Path(__file__).resolve().parents[1]
SIZE = (16, 32)
SIZE_TEXT = "16x32"
N = 4
#: How long the workers of a killed collection may take to notice and end (they poll nothing: they wait).
WORKERS_GONE_WITHIN_S = 10
#: Bound on waiting for a subprocess collection to write its first episode.
FIRST_EPISODE_WITHIN_S = 120


# --------------------------------------------------------------------------- helpers


def files(folder: Path) -> dict[str, bytes]:
    """Every file but meta.json (its version field varies), by name."""
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.name != "meta.json"}


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file of ``folder``, meta.json included: to show a refusal touched nothing."""
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file() and not p.is_symlink()}


def copy(folder: Path, to: Path) -> Path:
    shutil.copytree(folder, to, symlinks=True)
    return to


def set_field(data: dict, dotted: str, value) -> None:
    *parents, last = dotted.split(".")
    for key in parents:
        data = data[key]
    if value is DROP:
        del data[last]
    else:
        data[last] = value


DROP = object()


def edit_meta(folder: Path, **changes) -> None:
    """Set fields of meta.json (``settings__seed=-1`` sets settings.seed; DROP removes one)."""
    path = folder / "meta.json"
    meta = json.loads(path.read_text())
    for key, value in changes.items():
        set_field(meta, key.replace("__", "."), value)
    path.write_text(json.dumps(meta, indent=2))


def cli(args: list[str], capsys) -> tuple[int, str, str]:
    """``python -m labkit`` in this process: (exit status, stdout, stderr); a traceback would raise here."""
    try:
        code = main(args)
    except SystemExit as exit_:
        code = exit_.code
    out, err = capsys.readouterr()
    return code, out, err


def assert_refused(code: int, err: str, *fragments: str) -> None:
    assert code == 2, (code, err[-2000:])
    assert "Traceback" not in err, err[-3000:]
    assert "error" in err, err
    for fragment in fragments:
        assert fragment in err, (fragment, err[-2000:])


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def whole(tmp_path_factory) -> Path:
    """The reference: n=4 collected in one process."""
    folder = tmp_path_factory.mktemp("whole") / "d"
    collect(folder, N, seed=0, image_size=SIZE)
    return folder


@pytest.fixture(scope="module")
def longer(whole, tmp_path_factory) -> Path:
    """The same collection grown to n=5: its attempt 4 is a genuine episode the n=4 one has not kept."""
    folder = copy(whole, tmp_path_factory.mktemp("longer") / "d")
    collect(folder, N + 1, seed=0, image_size=SIZE)
    return folder


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> list[Path]:
    """Shards 0/2 and 1/2 of the same n=4 collection."""
    root = tmp_path_factory.mktemp("shards")
    for k in range(2):
        collect(root / f"s{k}", N, seed=0, shard=(k, 2), image_size=SIZE)
    return [root / "s0", root / "s1"]


@pytest.fixture
def shard_copies(shards, tmp_path) -> list[Path]:
    return [copy(folder, tmp_path / folder.name) for folder in shards]


# --------------------------------------------------------------------------- numbers given to collect


@pytest.mark.parametrize("name, value, says", [
    ("n", 0, "n (episodes to keep) must be a positive integer"),
    ("n", -1, "n (episodes to keep) must be a positive integer"),
    ("n", True, "n (episodes to keep) must be a positive integer"),
    ("n", 2.5, "n (episodes to keep) must be a positive integer"),
    ("n", 4.0, "n (episodes to keep) must be a positive integer"),
    ("n", float("nan"), "n (episodes to keep) must be a positive integer"),
    ("n", "4", "n (episodes to keep) must be a positive integer"),
    ("n", None, "n (episodes to keep) must be a positive integer"),
    ("n", 10**12, "at most 10000000"),
    ("workers", 0, "workers must be a positive integer"),
    ("workers", -2, "workers must be a positive integer"),
    ("workers", True, "workers must be a positive integer"),
    ("workers", 1.5, "workers must be a positive integer"),
    ("workers", "2", "workers must be a positive integer"),
    ("workers", 10**6, "per CPU core"),
    ("seed", -1, "seed must be an integer from 0 to 2**64 - 1"),
    ("seed", True, "seed must be an integer from 0 to 2**64 - 1"),
    ("seed", 0.5, "seed must be an integer from 0 to 2**64 - 1"),
    ("seed", float("nan"), "seed must be an integer from 0 to 2**64 - 1"),
    ("seed", "0", "seed must be an integer from 0 to 2**64 - 1"),
    ("seed", 2**64, "seed must be an integer from 0 to 2**64 - 1"),
    ("max_attempts", 0, "max_attempts"),
    ("max_attempts", -1, "max_attempts"),
    ("max_attempts", True, "max_attempts"),
    ("max_attempts", 1.5, "max_attempts"),
    ("max_attempts", "3", "max_attempts"),
    ("image_size", (16.5, 32), "image_size"),
    ("image_size", (float("nan"), 32), "image_size"),
    ("image_size", ("16", "32"), "image_size"),
    ("image_size", (16,), "image_size"),
    ("image_size", "16x32", "image_size"),
    ("image_size", (True, 32), "image_size"),
    ("image_size", (4096, 4096), "image_size"),
    ("image_size", (0, 32), "image_size"),
    ("n_distractors", 9, "n_distractors"),
    ("n_distractors", -1, "n_distractors"),
    ("n_distractors", True, "n_distractors"),
    ("n_distractors", "1", "n_distractors"),
    ("n_distractors", (3, 1), "n_distractors"),
    ("n_distractors", 1.5, "n_distractors"),
    ("shard", (0, 10**6), "N at most"),
    ("shard", (0, float("inf")), "0 <= K < N"),
])
def test_collect_refuses_a_bad_number_before_touching_disk(tmp_path, name, value, says):
    kwargs = {"n": N, "image_size": SIZE, name: value}
    with pytest.raises((ValueError, TypeError)) as error:
        collect(tmp_path / "d", **kwargs)
    assert says in str(error.value)
    assert not (tmp_path / "d").exists()  # refused before anything was made


# --------------------------------------------------------------------------- paths given to collect


def test_collect_into_a_file_says_it_is_a_file(tmp_path):
    (tmp_path / "notes").write_text("mine")
    with pytest.raises(FileExistsError, match="is a file, not a folder"):
        collect(tmp_path / "notes", N, image_size=SIZE)
    with pytest.raises(FileExistsError, match="notes is a file, not a folder"):
        collect(tmp_path / "notes" / "d", N, image_size=SIZE)  # a parent is the file
    assert (tmp_path / "notes").read_text() == "mine"


def test_collect_into_a_link_to_nothing_says_so(tmp_path):
    (tmp_path / "d").symlink_to(tmp_path / "gone")
    with pytest.raises(FileExistsError, match="symbolic link to .*gone, which does not exist"):
        collect(tmp_path / "d", N, image_size=SIZE)


@pytest.mark.skipif(not Path("/sys/kernel").is_dir(), reason="writes under /sys, which nobody may (Linux)")
def test_collect_where_nothing_may_be_written_says_so(tmp_path):
    with pytest.raises(DemoFolderError, match="cannot write the demonstrations there"):
        collect("/sys/labkit-demos", N, image_size=SIZE)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="permissions do not bind root (or off POSIX)")
def test_collect_into_a_read_only_folder_says_so(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        with pytest.raises(DemoFolderError, match="cannot write the demonstrations there"):
            collect(folder, N, image_size=SIZE)
    finally:
        folder.chmod(0o755)


def test_a_folder_of_only_stale_temporaries_is_an_empty_folder(whole, tmp_path):
    """A run killed while it wrote its first meta.json leaves only a temporary: the next run starts."""
    folder = tmp_path / "d"
    folder.mkdir()
    (folder / ".meta.json.123.deadbeef.tmp").write_text("{")
    collect(folder, N, seed=0, image_size=SIZE)
    assert files(folder) == files(whole)


# --------------------------------------------------------------------------- meta.json, field by field

META_ATTACKS = [
    ({"n": -1}, "n is -1; valid: an integer from 1 to 10000000"),
    ({"n": 0}, "n is 0; valid: an integer from 1"),
    ({"n": True}, "n is True; valid: an integer"),
    ({"n": 4.0}, "n is 4.0; valid: an integer"),
    ({"n": "4"}, "n is '4'; valid: an integer"),
    ({"n": None}, "n is None; valid: an integer"),
    ({"n": 10**30}, "n is 1000000000000000000000000000000; valid: an integer from 1 to 10000000"),
    ({"n": DROP}, "meta.json lacks ['n']"),
    ({"complete": "yes"}, "complete is 'yes'; valid: true or false"),
    ({"complete": 1}, "complete is 1; valid: true or false"),
    ({"shard": "0/2"}, "shard is '0/2'; valid: [K, N]"),
    ({"shard": [0]}, "shard is [0]; valid: [K, N]"),
    ({"shard": [2, 2]}, "shard is [2, 2]; valid: [K, N]"),
    ({"shard": [True, 2]}, "shard is [True, 2]; valid: [K, N]"),
    ({"shard": [0, 2.0]}, "shard is [0, 2.0]; valid: [K, N]"),
    ({"labkit_version": 6}, "labkit_version is 6; valid: a non-empty string"),
    ({"compete": True}, "has unknown field(s) ['compete']"),
    ({"settings": []}, "settings is []; valid: a JSON object"),
    ({"settings__format_version": 2}, "format version 2, this labkit reads version 1"),
    ({"settings__format_version": "1"}, "settings.format_version is '1'"),
    ({"settings__seed": -1}, "settings.seed is -1; valid: an integer from 0 to"),
    ({"settings__seed": "0"}, "settings.seed is '0'"),
    ({"settings__seed": 0.5}, "settings.seed is 0.5"),
    ({"settings__seed": 2**64}, "settings.seed is 18446744073709551616"),
    ({"settings__image_size": [16]}, "settings.image_size is [16]; valid: [height, width]"),
    ({"settings__image_size": "16x32"}, "settings.image_size is '16x32'"),
    ({"settings__image_size": [16, 32.0]}, "settings.image_size is [16, 32.0]"),
    ({"settings__image_size": [True, 32]}, "settings.image_size is [True, 32]"),
    ({"settings__image_size": [8, 8]}, "settings: image_size is (height, width)"),
    ({"settings__image_size": [10**6, 32]}, "settings: image_size is (height, width)"),
    ({"settings__action_budget": 0}, "settings.action_budget is 0"),
    ({"settings__move_step_budget": True}, "settings.move_step_budget is True"),
    ({"settings__n_distractors": 9}, "settings: n_distractors must be an integer from 0 to 4"),
    ({"settings__n_distractors": "1"}, "settings: n_distractors must be"),
    ({"settings__n_distractors": [3, 1]}, "settings: n_distractors must be"),
    ({"settings__wording": 5}, "settings: wording must be one of"),
    ({"settings__split": "nope"}, "settings: split must be one of"),
    ({"settings__renderer": 5}, "settings.renderer is 5; valid: a non-empty string"),
    ({"settings__episode_seed": DROP}, "settings lacks ['episode_seed']"),
    ({"settings__colour": "red"}, "settings has unknown field(s) ['colour']"),
    ({"settings__oracle": "x"}, "settings.oracle is 'x'; valid: a JSON object"),
    ({"settings__oracle__xy_noise_m": "0.003"}, "settings.oracle.xy_noise_m is '0.003'; valid: a finite number"),
]
RAW_ATTACKS = [
    (lambda text: text.replace('"n": 4', '"n": 1e400'), "n is inf; valid: an integer"),
    (lambda text: text.replace('"n": 4', '"n": NaN'), "NaN is not a number labkit writes"),
    (lambda text: text.replace('"n": 4', '"n": -Infinity'), "-Infinity is not a number labkit writes"),
    (lambda text: text.replace('"n": 4', '"n": 4, "n": 40'), "field(s) ['n'] given more than once"),
    (lambda text: "[1, 2]", "meta.json is [1, 2]; valid: a JSON object"),
    (lambda text: text[: len(text) // 2], "corrupt meta.json"),
    (lambda text: "", "corrupt meta.json"),
    (lambda text: text + " " * (1 << 21), "more than any meta.json labkit writes"),
]


def _attack_meta(folder: Path, attack) -> None:
    if isinstance(attack, dict):
        edit_meta(folder, **attack)
    else:
        path = folder / "meta.json"
        path.write_text(attack(json.dumps(json.loads(path.read_text()))))


@pytest.mark.parametrize("attack, says", META_ATTACKS + RAW_ATTACKS,
                         ids=[str(i) for i in range(len(META_ATTACKS) + len(RAW_ATTACKS))])
def test_a_bad_meta_json_is_refused_by_every_reader(whole, tmp_path, attack, says, capsys):
    folder = copy(whole, tmp_path / "d")
    _attack_meta(folder, attack)
    before = snapshot(folder)
    for read in (read_meta, DemoDataset, read_folder):
        with pytest.raises(DemoFormatError) as error:
            read(folder)
        assert says in str(error.value) and "meta.json" in str(error.value)
    with pytest.raises(DemoFormatError, match=re.escape(says)):  # a resume refuses it too, touching nothing
        collect(folder, N, seed=0, image_size=SIZE)
    code, _, err = cli(["collect", "--n", str(N), "--out", str(folder), "--image-size", SIZE_TEXT], capsys)
    assert_refused(code, err, says)
    assert snapshot(folder) == before


def test_meta_json_as_a_link_or_a_folder_is_refused(whole, tmp_path):
    linked = copy(whole, tmp_path / "linked")
    (tmp_path / "elsewhere.json").write_bytes((linked / "meta.json").read_bytes())
    (linked / "meta.json").unlink()
    (linked / "meta.json").symlink_to(tmp_path / "elsewhere.json")
    with pytest.raises(DemoFormatError, match="a symbolic link, not a regular file"):
        DemoDataset(linked)
    folder = copy(whole, tmp_path / "folder")
    (folder / "meta.json").unlink()
    (folder / "meta.json").mkdir()
    with pytest.raises(DemoFormatError, match="a folder, not a regular file"):
        read_meta(folder)


def test_reading_a_missing_folder_or_a_file_says_what_it_is(tmp_path):
    with pytest.raises(FileNotFoundError, match="meta.json not found"):
        DemoDataset(tmp_path / "nowhere")
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileNotFoundError, match="is a file, not a demonstration folder"):
        DemoDataset(tmp_path / "file")


# --------------------------------------------------------------------------- failed.json


def _failed_row(attempt, seed=None, reason="f_eval = 0"):
    return {"attempt": attempt, "seed": episode_seed(0, attempt) if seed is None else seed, "reason": reason}


@pytest.mark.parametrize("rows, says", [
    ([{"attempt": "9", "seed": 1, "reason": "x"}], "each row is"),
    ([{"attempt": 9.0, "seed": 1, "reason": "x"}], "each row is"),
    ([{"attempt": True, "seed": 1, "reason": "x"}], "each row is"),
    ([{"attempt": -1, "seed": 1, "reason": "x"}], "each row is"),
    ([_failed_row(9, reason=3)], "each row is"),
    ([{**_failed_row(9), "note": "mine"}], "each row is"),
    ([_failed_row(9), _failed_row(9)], "attempt 9 is listed twice"),
    ([_failed_row(9, seed=5)], "attempt 9 has seed 5, not its seed in this collection"),
    ([_failed_row(1)], "attempt 1 (episode_000001.npz) both kept (an episode file) and failed"),
    ("none", "expected {\"failed\": [rows]}"),
])
def test_a_bad_record_of_failed_attempts_is_refused(whole, tmp_path, rows, says):
    folder = copy(whole, tmp_path / "d")
    (folder / "failed.json").write_text(json.dumps({"failed": rows}))
    for read in (DemoDataset, read_folder):
        with pytest.raises(DemoFormatError, match=re.escape(says)):
            read(folder)
    with pytest.raises(DemoFormatError, match=re.escape(says)):
        collect(folder, N, seed=0, image_size=SIZE)


def test_a_failed_record_that_is_too_large_or_a_link_is_refused(whole, tmp_path, monkeypatch):
    folder = copy(whole, tmp_path / "d")
    (folder / "failed.json").write_text(json.dumps({"failed": [_failed_row(9)]}))
    monkeypatch.setattr(demofolder, "FAILED_MAX_BYTES", 10)
    with pytest.raises(DemoFormatError, match="more than any record of failed attempts labkit writes"):
        read_folder(folder)
    monkeypatch.undo()
    (tmp_path / "real.json").write_bytes((folder / "failed.json").read_bytes())
    (folder / "failed.json").unlink()
    (folder / "failed.json").symlink_to(tmp_path / "real.json")
    with pytest.raises(DemoFormatError, match="a symbolic link, not a regular file"):
        DemoDataset(folder)


# --------------------------------------------------------------------------- episode files


def _link_to_sibling(folder: Path) -> str:
    (folder / "episode_000001.npz").unlink()
    (folder / "episode_000001.npz").symlink_to(folder / "episode_000000.npz")
    return "episode_000001.npz: a symbolic link, not a regular file"


def _link_outside(folder: Path) -> str:
    outside = folder.parent / "outside.npz"
    shutil.move(folder / "episode_000002.npz", outside)
    (folder / "episode_000002.npz").symlink_to(outside)
    return "episode_000002.npz: a symbolic link, not a regular file"


def _a_folder(folder: Path) -> str:
    (folder / "episode_000003.npz").unlink()
    (folder / "episode_000003.npz").mkdir()
    return "episode_000003.npz: a folder, not a regular file"


def _extra_zeros(folder: Path) -> str:
    (folder / "episode_000001.npz").rename(folder / "episode_0000001.npz")
    return "episode_0000001.npz: not a name labkit gives an episode file"


def _short_name(folder: Path) -> str:
    (folder / "episode_000001.npz").rename(folder / "episode_1.npz")
    return "episode_1.npz: not a name labkit gives an episode file"


def _put_in_anothers_place(folder: Path) -> str:
    shutil.copy(folder / "episode_000000.npz", folder / "episode_000002.npz")
    return "episode_000002.npz: holds attempt 0"


def _truncated(folder: Path) -> str:
    path = folder / "episode_000001.npz"
    path.write_bytes(path.read_bytes()[:100])
    return "episode_000001.npz: corrupt or truncated episode file"


EPISODE_ATTACKS = [_link_to_sibling, _link_outside, _a_folder, _extra_zeros, _short_name, _put_in_anothers_place,
                   _truncated]


@pytest.mark.parametrize("attack", EPISODE_ATTACKS, ids=[a.__name__ for a in EPISODE_ATTACKS])
def test_an_episode_file_that_is_not_what_it_claims_is_refused(whole, tmp_path, attack, capsys):
    folder = copy(whole, tmp_path / "d")
    says = attack(folder)
    for read in (DemoDataset, read_folder):
        with pytest.raises(DemoFormatError, match=re.escape(says)):
            read(folder)
    meta_before = (folder / "meta.json").read_bytes()
    with pytest.raises(DemoFormatError, match=re.escape(says)):
        collect(folder, N, seed=0, image_size=SIZE)  # a resume does not build on it either
    assert (folder / "meta.json").read_bytes() == meta_before
    code, _, err = cli(["collect", "--n", str(N), "--out", str(folder), "--image-size", SIZE_TEXT], capsys)
    assert_refused(code, err, says)


# --------------------------------------------------------------------------- counts against what is on disk


def _command_in(message: str) -> list[str]:
    """The command a refusal prints (between backticks), as argv for labkit.__main__.main."""
    found = re.findall(r"`(python -m labkit collect [^`]*)`", message)
    assert found, message
    return [shlex.split(command)[3:] for command in found]


def test_a_complete_dataset_with_a_missing_episode_says_which_and_its_advice_works(whole, tmp_path, capsys):
    folder = copy(whole, tmp_path / "d")
    (folder / "episode_000001.npz").unlink()  # e.g. moved elsewhere by hand
    with pytest.raises(DemoFormatError) as error:
        DemoDataset(folder)
    message = str(error.value)
    assert "complete with 4 episode(s), but it holds 3; missing: attempt 1 (episode_000001.npz)" in message
    (argv,) = _command_in(message)
    code, _, err = cli(argv, capsys)
    assert code == 0, err
    assert files(folder) == files(whole)
    assert DemoDataset(folder).attempts.tolist() == [0, 1, 2, 3]


def test_a_complete_dataset_missing_its_last_episode_says_so(whole, tmp_path):
    folder = copy(whole, tmp_path / "d")
    (folder / "episode_000003.npz").unlink()
    with pytest.raises(DemoFormatError, match=r"missing: its last 1 episode\(s\), after attempt 2"):
        DemoDataset(folder)


def test_a_complete_dataset_with_an_extra_episode_is_refused_and_a_resume_tidies_it(whole, longer, tmp_path):
    folder = copy(whole, tmp_path / "d")
    shutil.copy(longer / "episode_000004.npz", folder)  # a genuine episode, past the n-th success
    with pytest.raises(DemoFormatError, match=r"files past its last success, attempt 4 \(episode_000004.npz\)"):
        DemoDataset(folder)
    collect(folder, N, seed=0, image_size=SIZE)
    assert files(folder) == files(whole)


def test_a_resume_removes_stale_temporaries_and_ends_as_an_uninterrupted_run(whole, tmp_path):
    folder = copy(whole, tmp_path / "d")
    (folder / "episode_000003.npz").unlink()
    edit_meta(folder, complete=False)
    for name in (".episode_000003.npz.4242.deadbeef.tmp", ".meta.json.4242.0badf00d.tmp",
                 ".failed.json.4242.12345678.tmp"):
        (folder / name).write_bytes(b"half a file")
    collect(folder, N, seed=0, image_size=SIZE)
    assert not list(folder.glob(".*.tmp"))
    assert files(folder) == files(whole)


# --------------------------------------------------------------------------- merge


def test_merge_refuses_a_linked_episode_and_writes_nothing(shard_copies, tmp_path, capsys):
    s0 = shard_copies[0]
    (tmp_path / "other.npz").write_bytes((s0 / "episode_000002.npz").read_bytes())
    (s0 / "episode_000002.npz").unlink()
    (s0 / "episode_000002.npz").symlink_to(tmp_path / "other.npz")
    with pytest.raises(DemoFormatError, match="episode_000002.npz: a symbolic link, not a regular file"):
        merge_shards(shard_copies, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    code, _, err = cli(["collect", "--merge", *map(str, shard_copies), "--out", str(tmp_path / "out")], capsys)
    assert_refused(code, err, "a symbolic link, not a regular file")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("attack, says", [
    ({"n": -1}, "n is -1"),
    ({"n": 1.5}, "n is 1.5"),
    ({"shard": "1/2"}, "shard is '1/2'"),
    ({"shard": [1, 2.5]}, "shard is [1, 2.5]"),
    ({"complete": "true"}, "complete is 'true'"),
    (lambda text: text.replace('"n": 4', '"n": 1e400'), "n is inf"),
])
def test_merge_refuses_a_shard_with_a_bad_meta_and_writes_nothing(shard_copies, tmp_path, attack, says, capsys):
    _attack_meta(shard_copies[1], attack)
    with pytest.raises(DemoFormatError, match=re.escape(says)):
        merge_shards(shard_copies, tmp_path / "out")
    code, _, err = cli(["collect", "--merge", *map(str, shard_copies), "--out", str(tmp_path / "out")], capsys)
    assert_refused(code, err, says)
    assert not (tmp_path / "out").exists()


def test_merge_refuses_an_episode_of_another_shard(shard_copies, tmp_path):
    shutil.copy(shard_copies[1] / "episode_000001.npz", shard_copies[0])
    with pytest.raises(DemoFormatError, match=r"attempt 1 is not one of shard 0/2's .* belongs in the folder of shard 1/2"):
        merge_shards(shard_copies, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_merge_refuses_an_episode_put_in_anothers_place(shard_copies, tmp_path):
    shutil.copy(shard_copies[0] / "episode_000000.npz", shard_copies[0] / "episode_000002.npz")
    with pytest.raises(DemoFormatError, match="episode_000002.npz: holds attempt 0"):
        merge_shards(shard_copies, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_merge_advice_for_a_shard_missing_an_episode_works_when_followed(whole, shard_copies, tmp_path, capsys):
    """The shard says complete but lost a file: the merge prints the command; run it; merge again: the unsharded data."""
    (shard_copies[1] / "episode_000001.npz").unlink()
    out = tmp_path / "out"
    with pytest.raises(ShardsIncompleteError, match=r"s1 \(shard 1/2\)"):
        merge_shards(shard_copies, out)
    code, _, err = cli(["collect", "--merge", *map(str, shard_copies), "--out", str(out)], capsys)
    assert_refused(code, err, "the shards hold 3 successes, the dataset needs 4", "(shard 1/2)")
    assert not out.exists()
    for argv in _command_in(err):
        assert cli(argv, capsys)[0] == 0
    code, _, err = cli(["collect", "--merge", *map(str, shard_copies), "--out", str(out)], capsys)
    assert code == 0, err
    assert files(out) == files(whole)
    assert DemoDataset(out).attempts.tolist() == [0, 1, 2, 3]


def test_merge_advice_to_run_a_shard_further_works_when_followed(shards, tmp_path, capsys):
    """labkit 0.5 said "run that shard again with --n 6", then refused the merge: "n: 4 vs 6".

    Shard 0 here holds attempts 0 and 6 and failed 2 and 4, so the dataset's 4th success is attempt 6
    and shard 1 (attempts 1, 3) has not decided attempt 5: it must run further than its own n.
    """
    s0 = tmp_path / "s0"
    collect(s0, 2 * N, seed=0, shard=(0, 2), image_size=SIZE)  # attempts 0, 2, 4, 6
    for k in (2, 4):
        (s0 / f"episode_{k:06d}.npz").unlink()
    demofolder.write_failed(s0, {2: "f_eval = 0", 4: "f_eval = 0"}, 0)
    edit_meta(s0, n=N)
    s1 = copy(shards[1], tmp_path / "s1")
    out = tmp_path / "out"
    code, _, err = cli(["collect", "--merge", str(s0), str(s1), "--out", str(out)], capsys)
    assert_refused(code, err, "shard 1/2", "has not rolled out attempt 5", "run that shard again with --n 6")
    (argv,) = _command_in(err)
    assert cli(argv, capsys)[0] == 0
    code, _, err = cli(["collect", "--merge", str(s0), str(s1), "--out", str(out)], capsys)
    assert code == 0, err
    merged = DemoDataset(out)
    assert merged.meta["n"] == N and merged.attempts.tolist() == [0, 1, 3, 5]
    assert sorted(json.loads((out / "failed.json").read_text())["failed"][i]["attempt"] for i in range(2)) == [2, 4]


def test_merge_refuses_bad_folders_and_lists(shards, tmp_path, capsys):
    with pytest.raises(TypeError, match="a list of the N shard folders"):
        merge_shards(str(shards[0]), tmp_path / "out")
    with pytest.raises(ValueError, match="no shard folders given"):
        merge_shards([], tmp_path / "out")
    (tmp_path / "file").write_text("x")
    with pytest.raises(FileNotFoundError, match="is a file, not a demonstration folder"):
        merge_shards([tmp_path / "file", shards[1]], tmp_path / "out")
    with pytest.raises(FileExistsError, match="is a file, not a folder"):
        merge_shards(shards, tmp_path / "file")
    with pytest.raises(FileExistsError, match="inside the shard folder"):
        merge_shards(shards, shards[0] / "merged")
    assert not (shards[0] / "merged").exists()
    code, _, err = cli(["collect", "--merge", str(shards[0]), str(shards[1]), "--out", str(tmp_path / "file")], capsys)
    assert_refused(code, err, "file")


def test_a_merge_cut_short_is_refused_until_its_folder_is_cleared(shards, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    shutil.copy(shards[0] / "episode_000000.npz", out)  # a merge killed after its first copy
    with pytest.raises(FileNotFoundError, match="meta.json not found"):
        DemoDataset(out)
    with pytest.raises(FileExistsError, match="delete it and merge again"):
        merge_shards(shards, out)
    shutil.rmtree(out)
    assert len(DemoDataset(merge_shards(shards, out)).attempts) == N


# --------------------------------------------------------------------------- the command line


@pytest.mark.parametrize("args, says", [
    (["--n", "0"], "--n"),
    (["--n", "-1"], "--n"),
    (["--n", "1e400"], "--n"),
    (["--n", "nan"], "--n"),
    (["--n", "true"], "--n"),
    (["--n", "4.0"], "--n"),
    (["--n", "9" * 30], "--n"),
    (["--n", "20000000"], "at most 10000000"),
    (["--workers", "0"], "--workers"),
    (["--workers", "1000000"], "per CPU core"),
    (["--seed", "-1"], "--seed"),
    (["--seed", str(2**64)], "--seed"),
    (["--shard", "0/0"], "--shard"),
    (["--image-size", "0x0"], "--image-size"),
    (["--distractors", "9"], "distractors"),
])
def test_the_collect_command_refuses_bad_numbers_with_status_2(tmp_path, args, says, capsys):
    code, _, err = cli(["collect", "--out", str(tmp_path / "d"), "--image-size", SIZE_TEXT, *args], capsys)
    assert_refused(code, err, says)
    assert not (tmp_path / "d").exists()


@pytest.mark.skipif(not Path("/sys/kernel").is_dir(), reason="writes under /sys, which nobody may (Linux)")
def test_the_collect_command_refuses_an_unwritable_or_file_out(tmp_path, capsys):
    code, _, err = cli(["collect", "--n", "1", "--out", "/sys/labkit-demos", "--image-size", SIZE_TEXT], capsys)
    assert_refused(code, err, "/sys/labkit-demos")
    (tmp_path / "file").write_text("x")
    code, _, err = cli(["collect", "--n", "1", "--out", str(tmp_path / "file"), "--image-size", SIZE_TEXT], capsys)
    assert_refused(code, err, "file")


# --------------------------------------------------------------------------- interruption: the parent killed




def start_collection(out: Path, log: Path) -> subprocess.Popen:
    """``python -m labkit collect --workers 2`` far from done, in a session of its own, once it has kept an episode.

    Its output goes to the file ``log`` (a pipe would stay open as long as any worker lives).
    """
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    with open(log, "w") as stream:
        proc = subprocess.Popen([sys.executable, "-m", "labkit", "collect", "--n", "500", "--workers", "2",
                                 "--image-size", SIZE_TEXT, "--out", str(out)], cwd=REPO, env=env,
                                stdout=stream, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + FIRST_EPISODE_WITHIN_S
    while time.monotonic() < deadline and proc.poll() is None and not list(out.glob("episode_*.npz")):
        time.sleep(0.05)
    assert proc.poll() is None, log.read_text()[-3000:]
    assert len(session_processes(proc.pid)) >= 3, "expected the parent and two workers"
    return proc


def assert_all_gone_and_quiet(proc: subprocess.Popen, out: Path) -> None:
    """No process of the collection's session within a few seconds, and no episode written after that."""
    deadline = time.monotonic() + WORKERS_GONE_WITHIN_S
    while session_processes(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert session_processes(proc.pid) == [], "workers (or the resource tracker) outlived the killed parent"
    count = len(list(out.glob("episode_*.npz")))
    time.sleep(1.0)
    assert len(list(out.glob("episode_*.npz"))) == count, "episodes are still being written"
    assert not list(out.glob(".episode_*.tmp")), "a worker left a half-written episode"
    read_folder(out)  # every episode on disk is whole and holds its attempt


def _end(proc: subprocess.Popen) -> None:
    """Whatever the test saw: nothing of the collection left running after it."""
    if proc.poll() is None or session_processes(proc.pid):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="counts the collection's processes in /proc (Linux)")
def test_sigkill_to_the_collect_command_leaves_no_worker_running(tmp_path):
    out = tmp_path / "d"
    proc = start_collection(out, tmp_path / "log")
    try:
        os.kill(proc.pid, signal.SIGKILL)  # the parent alone: it can stop nothing
        assert proc.wait(timeout=60) == -signal.SIGKILL
        assert_all_gone_and_quiet(proc, out)
    finally:
        _end(proc)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="counts the collection's processes in /proc (Linux)")
def test_sigterm_to_the_collect_command_stops_it_cleanly_with_a_message(tmp_path):
    out = tmp_path / "d"
    proc = start_collection(out, tmp_path / "log")
    try:
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait(timeout=60)
        err = (tmp_path / "log").read_text()
        assert proc.returncode == demos.SIGTERM_EXIT_STATUS, err[-3000:]
        assert "Traceback" not in err, err[-3000:]
        assert "collect: stopped by SIGTERM" in err and "run the same command again to resume" in err, err[-3000:]
        assert_all_gone_and_quiet(proc, out)
        assert not list(out.glob(".*.tmp"))  # the parent's own writes finished or were removed
        assert read_meta(out)["complete"] is False
    finally:
        _end(proc)


def test_collect_demos_still_returns_a_dataset(tmp_path):
    """The one function that both collects and loads: collect_demos is labkit.dataset's (torch)."""
    import labkit

    ds = labkit.collect_demos(tmp_path / "d", 1, image_size=SIZE)
    assert labkit.collect_demos is collect_demos and isinstance(ds, labkit.DemoDataset) and ds.summary.complete


def test_a_worker_notices_its_parent_gone_with_or_without_a_sentinel():
    """The two ways exit_with_parent waits (POSIX pipe or Windows handle; else the parent's pid) both return."""
    from labkit import episodes

    read, write = os.pipe()
    os.close(write)  # the parent's end closed: what a dead parent leaves
    try:
        episodes._wait_for_parent(read, os.getppid())
    finally:
        os.close(read)
    episodes._wait_for_parent(None, parent_pid=-1)  # no sentinel: this process's parent is not pid -1
