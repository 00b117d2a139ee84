"""The content cache: same settings → same folder and no new work; other settings → another folder."""

import json
from pathlib import Path

import pytest

from labkit.course import cache
from labkit.training import Recipe

TINY = Recipe("tiny", epochs=2, image_size=(16, 32), eval_every=0, batch_size=4)


@pytest.fixture()
def tmp_cache(tmp_path, monkeypatch):
    monkeypatch.setattr(cache, "data_dir", lambda: tmp_path / "data")
    monkeypatch.delenv(cache.CACHE_ENV, raising=False)  # a cache moved elsewhere for the whole run
    monkeypatch.chdir(tmp_path)
    return tmp_path / "data" / "cache"


def test_data_dir_is_the_repositorys():
    assert (cache.data_dir() / "README.md").exists()


def test_hash_depends_on_settings_only():
    a = cache.settings_hash({"n": 3, "seed": 0})
    assert a == cache.settings_hash({"seed": 0, "n": 3})  # key order does not matter
    assert a != cache.settings_hash({"n": 3, "seed": 1})
    assert len(a) == cache.HASH_CHARS


#: The folders the notebooks' defaults name (labkit 0.6.0), recorded before their settings came from a
#: labkit.tasks.Task: every existing cache (data/cache/ of each student) must keep its name.
NOTEBOOK_FOLDERS = ["demos-29787e17f040",
                    "train-740e2efad106", "train-687f4239744f", "train-852e52a29c0f",  # fp32: ours, no_embedding, no_stacking
                    "train-df68658db1d8", "train-08f5b86abe5d", "train-1c8d03a80e1c"]  # bf16
#: The settings of the notebooks' demonstrations, as their meta.json holds them.
NOTEBOOK_DEMO_SETTINGS = {
    "action_budget": 8, "episode_seed": "numpy.random.SeedSequence([seed, attempt]).generate_state(1)[0]",
    "format_version": 1, "image_size": [64, 128], "move_step_budget": 480, "n_distractors": 1,
    "oracle": {"approach_height_m": 0.1, "press_depth_m": 0.04, "xy_noise_m": 0.003, "yaw_noise_rad": 0.05,
               "z_noise_m": 0.003},
    "renderer": "tiny_renderer", "seed": 0}


def test_the_notebooks_cache_folders_keep_their_names(tmp_cache, monkeypatch):
    from types import SimpleNamespace

    import labkit
    import labkit.dataset
    import labkit.training

    monkeypatch.setattr(cache, "CACHE_VERSION", "0.6.0")  # the names were recorded with it
    named = []
    monkeypatch.setattr(labkit.dataset, "collect_demos", lambda path, *a, **k: named.append(Path(path).name))
    monkeypatch.setattr(labkit.training, "train", lambda *a, out, **k: named.append(Path(out).name))
    cache.cached_demos()
    demos = SimpleNamespace(meta={"settings": NOTEBOOK_DEMO_SETTINGS}, episodes=cache.NOTEBOOK_DEMOS)
    for precision in ("fp32", "bf16"):
        monkeypatch.setenv("LABKIT_PRECISION", precision)
        for config in ("ours", "no_embedding", "no_stacking"):
            cache.cached_train(config, demos, device="cpu")
    assert named == NOTEBOOK_FOLDERS


def test_a_release_that_changes_no_result_keeps_the_cache():
    """labkit 0.8's caches are 0.7's: the folder the notebooks print (04-06) and a student's data/cache/ hold."""
    assert cache.demos_folder().name == "demos-7287f376aca5"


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
