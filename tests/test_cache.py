"""The content cache: same settings → same folder and no new work; other settings → another folder."""

import json

import pytest

from labkit.course import cache
from labkit.training import Recipe

TINY = Recipe("tiny", epochs=2, image_size=(16, 32), eval_every=0, batch_size=4)


@pytest.fixture()
def tmp_cache(tmp_path, monkeypatch):
    monkeypatch.setattr(cache, "data_dir", lambda: tmp_path / "data")
    monkeypatch.chdir(tmp_path)
    return tmp_path / "data" / "cache"


def test_data_dir_is_the_repositorys():
    assert (cache.data_dir() / "README.md").exists()


def test_hash_depends_on_settings_only():
    a = cache.settings_hash({"n": 3, "seed": 0})
    assert a == cache.settings_hash({"seed": 0, "n": 3})  # key order does not matter
    assert a != cache.settings_hash({"n": 3, "seed": 1})
    assert len(a) == cache.HASH_CHARS


def test_demos_hit_and_miss(tmp_cache, capsys):
    first = cache.cached_demos(2, seed=0, image_size=(32, 64), workers=1)
    assert first.summary.new_attempts >= 2
    again = cache.cached_demos(2, seed=0, image_size=(32, 64), workers=1)
    assert again.summary.new_attempts == 0 and again.path == first.path
    other = cache.cached_demos(2, seed=1, image_size=(32, 64), workers=1)
    assert other.path != first.path
    assert sorted(p.name.split("-")[0] for p in tmp_cache.iterdir()) == ["demos", "demos"]
    assert str(tmp_cache.parent.parent) not in capsys.readouterr().out  # only relative paths are printed


def test_train_hit_loads_the_same_policy(tmp_cache):
    import torch

    demos = cache.cached_demos(2, seed=0, image_size=(32, 64), workers=1)
    first = cache.cached_train("no_stacking", demos, recipe=TINY)
    history = json.loads((first.out / "history.json").read_text())["history"]
    assert [h["epoch"] for h in history] == [1, 2]
    again = cache.cached_train("no_stacking", demos, recipe=TINY)
    assert again.out == first.out and again.history == first.history
    for a, b in zip(first.policy.state_dict().values(), again.policy.state_dict().values()):
        assert torch.equal(a, b)
    other = cache.cached_train("no_stacking", demos, recipe=TINY, seed=1)
    assert other.out != first.out
