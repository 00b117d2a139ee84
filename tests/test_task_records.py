"""Records written before one :class:`labkit.tasks.Task` went through collect, train and evaluate still load and resume.

Each record below is written in the layout labkit writes today (and wrote before the Task): a
dataset's ``meta.json`` with the count alone (labkit 0.4's task) or with the sampler, wording and
split beside it, ``evaluate``'s result JSON, a training run's ``history.json`` and ``last.pt``
(whose extras pickled a command line's range as a tuple), a generalization row's task and its
kept failures. Where today's code writes the record, the test also shows it writes it byte for byte.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

import labkit
from labkit import training
from labkit.checkpoints import CheckpointError
from labkit.course.cache import data_dir
from labkit.dataset import DemoDataset
from labkit.demofolder import collect_command
from labkit.demos import SettingsMismatchError, collect
from labkit.evaluation import as_json, evaluate
from labkit.tasks import Task
from interruptions import crash_after_first_save  # tests/interruptions.py

SIZE = (16, 32)
SEED = 3
ORACLE = {"approach_height_m": 0.1, "press_depth_m": 0.04, "xy_noise_m": 0.003, "yaw_noise_rad": 0.05,
          "z_noise_m": 0.003}
BEYOND = Task((0, 4), "mixed", "template", "items-train")  # the wording left at its default
#: A meta.json's task, as stored, and the Task it asks: labkit 0.4's (the count alone), and one beyond it.
STORED_TASKS = {
    "labkit-0.4": ({"n_distractors": 1}, Task()),
    "beyond": ({"n_distractors": [0, 4], "distractor_sampler": "mixed", "split": "items-train"}, BEYOND),
}


def meta_text(stored: dict, n: int = 1) -> str:
    """A complete folder's meta.json as labkit writes it (indent 2, sorted keys) for a stored task."""
    settings = {"action_budget": 8, "episode_seed": "numpy.random.SeedSequence([seed, attempt]).generate_state(1)[0]",
                "format_version": 1, "image_size": list(SIZE), "move_step_budget": 480, "oracle": ORACLE,
                "renderer": "tiny_renderer", "seed": SEED, **stored}
    meta = {"complete": True, "labkit_version": labkit.__version__, "n": n, "settings": settings}
    return json.dumps(meta, indent=2, sort_keys=True) + "\n"


@pytest.fixture(scope="module")
def folders(tmp_path_factory) -> dict:
    """One demonstration of each stored task, its meta.json written over with the literal old form."""
    out = {}
    for name, (stored, task) in STORED_TASKS.items():
        folder = tmp_path_factory.mktemp(name)
        collect(folder, 1, seed=SEED, task=task, image_size=SIZE)
        written = (folder / "meta.json").read_text()
        (folder / "meta.json").write_text(meta_text(stored))
        out[name] = folder, written
    return out


@pytest.mark.parametrize("name", STORED_TASKS)
def test_a_meta_json_is_written_as_before_and_an_old_one_loads_and_resumes(name, folders):
    stored, task = STORED_TASKS[name]
    folder, written = folders[name]
    assert written == meta_text(stored)  # byte for byte what labkit wrote before the Task
    ds = DemoDataset(folder)
    assert Task.from_json(ds.meta) == task == training.data_task(ds)
    assert training.data_task(ds, 2) == replace(task, n_distractors=2)
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    assert collect(folder, 1, seed=SEED, task=task, image_size=SIZE).new_attempts == 0  # resumed: nothing to do
    settings = {"n_distractors": task.n_distractors, **{k: v for k, v in stored.items() if k != "n_distractors"}}
    assert collect(folder, 1, seed=SEED, image_size=SIZE, **settings).new_attempts == 0  # the keyword form too
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    with pytest.raises(SettingsMismatchError, match="wording: folder has"):
        collect(folder, 1, seed=SEED, task=replace(task, wording="held-out"), image_size=SIZE)


def test_the_resume_hint_of_an_old_meta_json_is_as_before(folders):
    folder, _ = folders["beyond"]
    settings = json.loads(meta_text(STORED_TASKS["beyond"][0]))["settings"]
    assert collect_command(folder, settings, 5) == (
        f"python -m labkit collect --out {folder} --n 5 --seed 3 --distractors 0-4 --image-size 16x32 "
        "--distractor-sampler mixed --split items-train")
    budgets = dict(settings, action_budget=6)
    assert collect_command(folder, budgets, 5, (1, 2)) == (
        f"labkit.demos.collect({str(folder)!r}, 5, seed=3, n_distractors=(0, 4), image_size=(16, 32), action_budget=6, "
        "distractor_sampler='mixed', split='items-train', shard=(1, 2))")


def test_collecting_with_a_task_or_its_settings_writes_the_same_bytes(tmp_path):
    collect(tmp_path / "task", 1, seed=SEED, task=Task(2, "lookalike", split="pairs-train"), image_size=SIZE)
    collect(tmp_path / "kwargs", 1, SEED, 1, 2, distractor_sampler="lookalike", split="pairs-train", image_size=SIZE)
    files = [{p.name: p.read_bytes() for p in (tmp_path / name).iterdir()} for name in ("task", "kwargs")]
    assert files[0] == files[1] and len(files[0]) >= 2  # meta.json and the episode
    with pytest.raises(TypeError, match="not both"):
        collect(tmp_path / "both", 1, task=Task(), n_distractors=2, image_size=SIZE)


class Still:
    """A policy that reaches for one spot every time (evaluate needs only act and the observation size)."""

    class config:  # noqa: N801 (the attribute a Policy has)
        observation_size = SIZE

    def act(self, history, instruction):
        return {"pos": np.array([0.5, 0.0, 0.1]), "rot": np.array([0.0, 0.0, 0.0, 1.0]), "release": 0}


def test_evaluate_writes_its_result_json_as_before_and_it_reads_back_as_its_task():
    task = Task(2, "mixed", "seen", "items-train")
    result = as_json(evaluate(Still(), 2, 5, task, keep_rollouts=False))
    assert json.dumps(result, indent=1) == json.dumps({  # what `evaluate --json` wrote before the Task
        "success_rate": 0.0, "successes": 0, "episodes": 2, "seed": 5, "seeds": [5, 6], "n_distractors": 2,
        "distractor_sampler": "mixed", "wording": "seen", "split": "items-train"}, indent=1)
    assert Task.from_json(result) == task
    # notebooks 07 and 08 sweep a setting by keyword; the rest stays the default
    assert as_json(evaluate(Still(), 2, 5, n_distractors=2, distractor_sampler="mixed", wording="seen",
                            split="items-train", keep_rollouts=False)) == result
    with pytest.raises(TypeError, match="task must be a labkit.tasks.Task"):
        evaluate(Still(), 1, 5, 3)  # the fourth argument is no count any more


#: A run's recorded settings beside its config, recipe and data: the count alone for labkit 0.4's
#: task, the whole validation task beside it for another (as labkit wrote them before the Task).
RUN_SETTINGS = {
    "labkit-0.4": (None, {"epochs": 2, "eval_every": 0, "eval_episodes": 40, "seed": 0, "n_distractors": 1,
                          "precision": "fp32"}),
    "beyond": ((1, 3), {"epochs": 2, "eval_every": 0, "eval_episodes": 40, "seed": 0, "n_distractors": [1, 3],
                        "validation_task": {"n_distractors": [1, 3], "distractor_sampler": "mixed",
                                            "wording": "template", "split": "items-train"}, "precision": "fp32"}),
}
TINY = training.Recipe("tiny", epochs=2, image_size=SIZE, eval_every=0, batch_size=4)


@pytest.mark.parametrize("name", RUN_SETTINGS)
def test_a_run_of_the_old_layout_resumes_from_its_last_pt(name, folders, tmp_path, monkeypatch):
    override, recorded = RUN_SETTINGS[name]
    monkeypatch.setenv(training.PRECISION_ENV, "fp32")
    data, run = folders[name][0], tmp_path / "run"

    with crash_after_first_save(monkeypatch):
        training.train("no_stacking", data, recipe=TINY, out=run, n_distractors=override)

    history = json.loads((run / "history.json").read_text())
    kept = {k: v for k, v in history["settings"].items() if k not in ("config", "recipe", "data")}
    assert json.dumps(kept) == json.dumps(recorded)  # history.json's settings, keys in their order, as before
    task = Task.from_json(history)
    assert task == training.data_task(DemoDataset(data), override)
    # last.pt as labkit wrote it before the Task: a command line's range pickled as a tuple
    payload = torch.load(run / "last.pt", map_location="cpu", weights_only=True)
    old = payload["extra"]["settings"]
    if override is not None:
        old["n_distractors"] = tuple(override)
        old["validation_task"] = {**old["validation_task"], "n_distractors": tuple(override)}
    torch.save(payload, run / "last.pt")
    assert Task.from_json(payload["extra"]) == task

    resumed = training.train("no_stacking", data, recipe=TINY, out=run, n_distractors=override)
    assert [h["epoch"] for h in resumed.history] == [1, 2]
    assert Task.from_json(torch.load(run / "last.pt", weights_only=True)["extra"]) == task
    with pytest.raises(CheckpointError, match="n_distractors"):
        training.train("no_stacking", data, recipe=TINY, out=run, n_distractors=0)


def test_a_generalization_row_gives_its_task_as_json_and_as_one_task():
    from labkit.generalization import ROWS, TRAINING_TASK, TRAININGS, training_task

    lookalikes = next(row for row in ROWS if row.name == "lookalikes")
    assert lookalikes.task == {"n_distractors": 3, "distractor_sampler": "lookalike", "wording": "template",
                               "split": "all"}  # the key stored in generalization.json, and notebook 08's **
    assert lookalikes.test_task == Task(**lookalikes.task) and lookalikes.test_task is lookalikes.test_task
    for name, spec in TRAININGS.items():
        assert training_task(name) == Task(**TRAINING_TASK, split=spec["split"])
        assert {k: v for k, v in training_task(name).to_json().items() if k in TRAINING_TASK} == {
            "n_distractors": [0, 4], "distractor_sampler": "mixed", "wording": "seen"}  # a training record's task


def test_a_kept_failure_replays_with_its_rows_task_either_way():
    from labkit import failures
    from labkit.generalization import get_row, load_results

    results = data_dir() / "results"
    table = load_results(results / "generalization.json")
    lookalikes, held_out = get_row("lookalikes"), get_row("held_out_wordings")
    rollout = failures.load_failures(table, results, lookalikes.name)[0]
    assert failures.first_wrong_move(rollout, lookalikes.test_task) == failures.first_wrong_move(rollout, **lookalikes.task)
    other = failures.load_failures(table, results, held_out.name)[0]
    with pytest.raises(ValueError, match="not this rollout's scene"):
        failures.first_wrong_move(other)  # the template, not the held-out wording it was said in


@pytest.mark.parametrize("argv", [
    ["collect", "--n", "1", "--image-size", "16x32", "--distractors", "0-2", "--lookalikes", "--split", "pairs-train"],
    ["rollout", "--image-size", "16x32", "--distractors", "3", "--wording", "held-out"],
    ["evaluate", "--checkpoint", str(data_dir() / "checkpoints" / "ours.pt"), "--episodes", "1", "--device", "cpu",
     "--distractors", "2", "--distractor-sampler", "mixed"],
])
def test_a_commands_task_is_checked_once_where_it_is_made(argv, tmp_path, monkeypatch, capsys):
    """The env, the collection's settings and its workers take the command's Task as it is."""
    from labkit.__main__ import main

    made = []
    check = Task.__post_init__

    def counted(task):
        made.append(task)
        check(task)

    monkeypatch.setattr(Task, "__post_init__", counted)
    out = ["--out", str(tmp_path / "demos")] if argv[0] == "collect" else []
    assert main(argv + out) == 0
    assert len(made) == 1, made
