"""The course's closing table (notebook 09): each lesson's number read from the student's cache, or "not run yet"."""

import json
import shutil

import pytest

from labkit import catalog
from labkit.course import cache, summary

#: The shipped results files notebooks 07 and 08 read.
SHIPPED_RESULTS = cache.data_dir() / "results"
#: A tiny collection standing in for notebook 04's (the summary is asked for these settings).
TINY_DEMOS, TINY_SIZE = 2, (32, 64)


@pytest.fixture()
def tmp_cache(tmp_path, monkeypatch):
    """An empty notebooks' cache (``$LABKIT_NOTEBOOK_CACHE``) and an empty ``data/`` without results."""
    monkeypatch.setattr(cache, "data_dir", lambda: tmp_path / "data")
    monkeypatch.setenv(cache.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.chdir(tmp_path)
    return tmp_path


def write_run(folder, success_rate, epochs=7, finished=True):
    """A cached run's history.json as labkit.training.train writes it (the fields the summary reads)."""
    folder.mkdir(parents=True)
    history = [{"epoch": epoch, "loss": 0.1, **({"success_rate": success_rate} if epoch == epochs else {})}
               for epoch in range(1, epochs + (1 if finished else 0))]
    settings = {"epochs": epochs, "eval_episodes": cache.NOTEBOOK_EVAL_EPISODES,
                "config": {"language_dim": 384, "keypoints": 4}}
    (folder / "history.json").write_text(json.dumps({"settings": settings, "history": history}))


def test_an_empty_cache_gives_not_run_yet_and_trains_nothing(tmp_cache):
    lessons = summary.course_summary()
    assert [notebook for notebook, _, _ in lessons] == ["01", "02", "03", "04", "05", "06", "07", "08", "09"]
    assert all(result == summary.NOT_RUN for notebook, _, result in lessons if notebook != "01")
    assert lessons[0][2].startswith(f"{len(catalog.ITEMS)} catalog items")
    assert not (tmp_cache / "cache").exists()  # nothing collected, nothing trained


def test_what_the_cache_and_the_results_hold_is_read(tmp_cache):
    demos = cache.cached_demos(TINY_DEMOS, image_size=TINY_SIZE, workers=1)
    write_run(cache.train_folder("ours", demos), 0.95)
    write_run(cache.train_folder("no_embedding", demos), 0.0)
    write_run(cache.train_folder("no_stacking", demos), 0.55, finished=False)  # interrupted: not a result
    shutil.copytree(SHIPPED_RESULTS, tmp_cache / "data" / "results")
    lessons = {notebook: result for notebook, _, result in summary.course_summary(TINY_DEMOS, TINY_SIZE)}
    attempts = TINY_DEMOS + demos.summary.failed
    assert lessons["02"] == f"succeeded in {TINY_DEMOS} of {attempts} attempts of notebook 04's collection"
    assert lessons["03"].startswith(f"{TINY_DEMOS} demonstrations, {len(demos)} transitions")
    assert lessons["04"] == "ours 19/20 fresh episodes, no_embedding 0/20"
    assert lessons["05"] == summary.NOT_RUN
    assert lessons["06"] == "384 numbers per instruction, 4 keypoints per view"
    table2 = json.loads((SHIPPED_RESULTS / "table2.json").read_text())["rows"]
    assert lessons["07"].startswith(f"ours {table2['ours']['test_successes']}/{table2['ours']['test_episodes']} ")
    rows = json.loads((SHIPPED_RESULTS / "generalization.json").read_text())["rows"].values()
    lowest = min(rows, key=lambda row: row["successes"] / row["episodes"])
    assert lessons["08"].endswith(f": {lowest['successes']}/{lowest['episodes']}")
    assert [notebook for notebook, result in lessons.items() if result == summary.NOT_RUN] == ["05", "09"]


def test_other_settings_are_not_this_students(tmp_cache):
    cache.cached_demos(TINY_DEMOS, image_size=TINY_SIZE, workers=1)
    lessons = {notebook: result for notebook, _, result in summary.course_summary()}  # the notebooks' own settings
    assert lessons["02"] == lessons["03"] == summary.NOT_RUN


def test_notebook_09s_comparison_is_read_from_its_state(tmp_cache):
    from labkit import dagger

    folder = cache.dagger_folder()
    folder.mkdir(parents=True)
    scale = dagger.NOTEBOOK_SCALE
    budget = max(scale.budgets)
    entry = {"successes": 3, "episodes": 20}
    state = {"bc": {str(budget // 4): entry}, "dagger": {str(budget): {"rounds": [{"successes": 1, "episodes": 20}]}}}
    (folder / dagger.STATE_FILE).write_text(json.dumps(state))
    assert dict((n, r) for n, _, r in summary.course_summary())["09"] == summary.NOT_RUN  # a round still to train
    state["dagger"][str(budget)]["rounds"] = [{"successes": k, "episodes": 20} for k in range(1, scale.rounds + 1)]
    (folder / dagger.STATE_FILE).write_text(json.dumps(state))
    assert dict((n, r) for n, _, r in summary.course_summary())["09"] == (
        f"at {budget} labels: BC 3/20 held-out episodes, DAgger's last round {scale.rounds}/20")
