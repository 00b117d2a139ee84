"""Sharded collection: shards K of N merged are, file for file, the unsharded dataset."""

from __future__ import annotations

import shutil

import pytest

from labkit.__main__ import main
from labkit.course.checks import HURRIED_MOVE_STEPS
from labkit.dataset import DemoDataset
from labkit.demos import SettingsMismatchError, collect
from labkit.shards import merge_shards

N_DEMOS = 7
#: A hurried arm, so that some attempts fail and the merge must drop the same ones.
SETTINGS = {"image_size": (16, 32), "move_step_budget": HURRIED_MOVE_STEPS}


def files(folder) -> dict[str, bytes]:
    return {path.name: path.read_bytes() for path in sorted(folder.iterdir()) if path.name != "meta.json"}


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    folder = tmp_path_factory.mktemp("whole")
    collect(folder, N_DEMOS, seed=3, **SETTINGS)
    return folder


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("shards")
    for k in range(3):
        collect(root / str(k), N_DEMOS, seed=3, shard=(k, 3), **SETTINGS)
    return [root / str(k) for k in range(3)]


def test_three_shards_merged_are_the_unsharded_dataset_byte_for_byte(whole, shards, tmp_path):
    merged = merge_shards(shards, tmp_path / "merged")
    assert "failed.json" in files(whole), "the hurried arm should fail some attempts"
    assert files(merged) == files(whole)  # episode files and the failed attempts before the cut
    a, b = DemoDataset(merged), DemoDataset(whole)
    assert a.meta["settings"] == b.meta["settings"] and a.meta["n"] == b.meta["n"] == N_DEMOS
    assert a.attempts.tolist() == b.attempts.tolist()


def test_the_command_line_collects_a_shard_and_merges(tmp_path, capsys):
    for k in range(2):
        assert main(["collect", "--n", "3", "--shard", f"{k}/2", "--image-size", "16x32",
                     "--out", str(tmp_path / f"s{k}")]) == 0
    assert "shard 1/2: attempts 1, 3, ..." in capsys.readouterr().out
    assert main(["collect", "--merge", str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(tmp_path / "d")]) == 0
    assert len(DemoDataset(tmp_path / "d").attempts) == 3


@pytest.mark.parametrize("text", ["3/3", "-1/2", "1", "a/b", "1/0"])
def test_a_bad_shard_on_the_command_line_says_what_is_valid(text, capsys):
    with pytest.raises(SystemExit):
        main(["collect", f"--shard={text}"])
    assert "expected K/N with 0 <= K < N" in capsys.readouterr().err


@pytest.mark.parametrize("shard", [(2, 2), (0, 0), (-1, 3), (0.5, 2), "0/2", (True, 2)])
def test_collect_refuses_a_bad_shard(tmp_path, shard):
    with pytest.raises(ValueError, match="0 <= K < N"):
        collect(tmp_path, 2, shard=shard, image_size=(16, 32))


def test_a_shard_folder_resumes_only_as_the_same_shard(shards):
    with pytest.raises(SettingsMismatchError, match="holds shard 0/3, this run asks for shard 1/3"):
        collect(shards[0], N_DEMOS, seed=3, shard=(1, 3), **SETTINGS)


def test_merge_needs_every_shard_once(shards, tmp_path):
    with pytest.raises(ValueError, match="each shard 0..2 of 3 exactly once"):
        merge_shards(shards[:2], tmp_path / "out")
    with pytest.raises(ValueError, match="each shard 0..2 of 3 exactly once"):
        merge_shards([shards[0], shards[0], shards[1]], tmp_path / "out")


def test_merge_refuses_shards_of_other_settings_or_splits(shards, tmp_path):
    other = tmp_path / "other"
    collect(other, N_DEMOS, seed=4, shard=(2, 3), **SETTINGS)
    with pytest.raises(SettingsMismatchError, match="seed"):
        merge_shards([shards[0], shards[1], other], tmp_path / "out")
    halves = tmp_path / "half"
    collect(halves, N_DEMOS, seed=3, shard=(1, 2), **SETTINGS)
    with pytest.raises(ValueError, match="different splits"):
        merge_shards([shards[0], halves], tmp_path / "out")


def test_merge_names_an_unfinished_shard(tmp_path):
    folders = [tmp_path / str(k) for k in range(2)]
    collect(folders[0], 4, shard=(0, 2), image_size=(16, 32))
    collect(folders[1], 4, shard=(1, 2), image_size=(16, 32), max_attempts=1)  # a job killed early
    with pytest.raises(ValueError, match=r"3 successes, the dataset needs 4; not complete: .*1 \(shard 1/2\)"):
        merge_shards(folders, tmp_path / "out")
    collect(folders[1], 4, shard=(1, 2), image_size=(16, 32))  # resumed: now it merges
    assert len(DemoDataset(merge_shards(folders, tmp_path / "out")).attempts) == 4


def test_merge_says_which_shard_to_run_further(shards, tmp_path):
    """A shard whose attempts before the cut are not all decided (here: one of its files lost)."""
    copies = []
    for folder in shards:
        copy = tmp_path / folder.name
        shutil.copytree(folder, copy)
        copies.append(copy)
    lost = min(DemoDataset(copies[1]).attempts.tolist())
    (copies[1] / f"episode_{lost:06d}.npz").unlink()
    with pytest.raises(ValueError, match=rf"shard 1/3 .* has not rolled out attempt {lost}, .* run that shard again with --n"):
        merge_shards(copies, tmp_path / "out")


def test_merge_into_a_folder_with_files_is_refused(shards, tmp_path):
    (tmp_path / "keep.txt").write_text("a student's notes")
    with pytest.raises(FileExistsError, match="not empty"):
        merge_shards(shards, tmp_path)
    assert (tmp_path / "keep.txt").read_text() == "a student's notes"
