"""Attacks on labkit.tasks.Task: wordings that format or parse wrongly, settings of every wrong type and range,
and the JSON every older labkit stored a task in."""

import dataclasses
import json
import pickle
from pathlib import Path

import numpy as np
import pytest

from labkit import catalog, tasks
from labkit.tasks import Task, TaskError

RESULTS = Path(__file__).resolve().parents[1] / "data" / "results"
VALID_WORDINGS = "wording must be one of template, seen, held-out, or a sentence with {pick} and {place}"

# ----------------------------------------------------------------------------- wordings


@pytest.mark.parametrize("wording, says", [
    # format-spec and field tricks that pass a substring check and crash (or leak) when said
    ("put the {pick} into the {place[9]:.0}", "{place[9]} is no field"),
    ("put the {pick.__class__.__name__:.0} into the {place}", "{pick.__class__.__name__} is no field"),
    ("put the {pick} into the {place.__doc__}", "is no field"),
    ("put the {pick:>40} into the {place}", "no conversion ('!r') or format spec"),
    ("put the {pick:{place}} into the {place}", "no conversion ('!r') or format spec"),
    ("put the {pick!r} into the {place}", "no conversion ('!r') or format spec"),
    ("put the {pick!s} into the {place}", "no conversion ('!r') or format spec"),
    ("put the {pick:} into the {place}", "no empty format spec"),
    ("put the {0} into the {1}", "{0} is no field"),
    ("put the {} into the {}", "{} is no field"),
    ("put the { pick} into the {place}", "{ pick} is no field"),
    ("put the {bowl} into the {place}", "{bowl} is no field"),
    # braces
    ("put the {{pick}} into the {place}", "literal braces"),
    ("put the {pick} into the {place} {{", "literal braces"),
    ("put the {pick} into the {place", "braces do not pair up"),
    ("put the {pick} into the place}", "braces do not pair up"),
    # each field once
    ("put the {pick} into the bowl", "{place} 0 times"),
    ("put the red star into the {place}", "{pick} 0 times"),
    ("put the {pick} into the {pick}", "{pick} 2 times"),
    ("put the {pick} into the {place} or the {place}", "{place} 2 times"),
    # not one line of text
    ("", "it is empty"),
    ("   ", "it is empty"),
    ("put the {pick}\ninto the {place}", "it holds '\\n'"),
    ("put the {pick}\tinto the {place}", "it holds '\\t'"),
    ("put the {pick} into the {place}\x00", "it holds '\\x00'"),
    ("put the {pick} into the\u00a0{place}", "it holds '\\xa0'"),
    ("put the {pick} into the {place}" + " please" * 40, "characters; a wording is one sentence of at most 200"),
    # well formed, but what the parser reads is no task, or another one
    ("shove the {pick} to the {place}", "Did you mean 'move'?"),
    ("рut the {pick} into the {place}", "does not follow the template"),  # a Cyrillic р
    ("put the {pick} into the {place} ✓", "unknown container"),
    ("into the {place} put the {pick}", "does not follow the template"),
    ("put the red {pick} into the {place}", "unknown object"),
])
def test_a_wording_that_is_no_sentence_of_pick_and_place_is_refused_saying_what_is_valid(wording, says):
    with pytest.raises(TaskError) as error:
        Task(wording=wording)
    assert VALID_WORDINGS in str(error.value) and says in str(error.value)
    with pytest.raises(ValueError):  # TaskError is a ValueError: callers that catch those keep working
        tasks.check_wording(wording)


@pytest.mark.parametrize("wording", [3, None, b"put the {pick} into the {place}", ["template"], ("seen",), {"w": 1}])
def test_a_wording_that_is_no_string_is_refused_with_its_type(wording):
    with pytest.raises(TaskError, match=r"wording must be one of .* \(of type \w+, not str\)"):
        Task(wording=wording)


def test_a_huge_wording_is_refused_at_once_and_quoted_short():
    with pytest.raises(TaskError) as error:
        Task(wording="put the {pick} into the {place}" + "x" * 10_000_000)
    assert "10000031 characters" in str(error.value) and len(str(error.value)) < 1000


def test_a_wording_is_said_for_every_pair_of_its_split(monkeypatch):
    # a parser that refuses the split's last pair only: the old check, which tried one pair, let this through
    last = catalog.Instruction(*tasks.SPLITS["pairs-test"][-1])
    real = catalog.parse_instruction
    said = []

    def parse(text):
        said.append(text)
        if real(text) == last:
            raise catalog.InstructionError(f"{text!r} is refused here")
        return real(text)

    monkeypatch.setattr(catalog, "parse_instruction", parse)
    wording = "move the {pick} onto the {place} please"  # said nowhere else in these tests: not remembered yet
    with pytest.raises(TaskError, match="is refused here"):
        Task(wording=wording, split="pairs-test")
    assert len(said) == len(tasks.SPLITS["pairs-test"]) == 125
    assert Task(wording=wording, split="pairs-train").split == "pairs-train"  # the last pair is not in this split


def test_every_library_wording_and_a_students_own_pass_for_every_split():
    own = ("Please drop the {pick} onto the {place}.", "pick up the {pick} and move it to the {place} please",
           "put the {pick} to the {place}", "PUT THE {pick} INTO THE {place}")  # notebook 08's homework, and capitals
    for split in tasks.SPLITS:
        for name in tasks.WORDINGS:
            assert Task(wording=name, split=split).wording == name
        for wording in (*tasks.SEEN_WORDINGS, *tasks.HELD_OUT_WORDINGS, *own):
            tasks.check_wording(wording, split)
            assert Task(wording=wording, split=split).wording == wording


# ----------------------------------------------------------------------------- the other settings


@pytest.mark.parametrize("n", [True, False, np.bool_(True), 2.0, np.float64(1.0), "2", "0-4", None, -1, 5, 10**100,
                               (1,), (1, 2, 3), (3, 1), (-1, 2), (0, 5), (True, 2), (0, 2.0), ("0", "4"), {0, 4},
                               np.array([0, 4]), range(0, 4), {"low": 0, "high": 4}])
def test_a_distractor_count_of_the_wrong_type_or_range_is_refused(n):
    with pytest.raises(TaskError, match=r"n_distractors must be an integer from 0 to 4, or a range \(low, high\)"):
        Task(n_distractors=n)


@pytest.mark.parametrize("n, becomes", [(np.int64(3), 3), (np.uint8(0), 0), ([0, 4], (0, 4)), ((np.int32(1), 2), (1, 2)),
                                        ([2, 2], (2, 2)), (4, 4)])
def test_numpy_ints_and_lists_are_normalised_so_equal_settings_are_equal_tasks(n, becomes):
    task = Task(n_distractors=n)
    assert task.n_distractors == becomes and type(task.n_distractors) is type(becomes)
    if isinstance(becomes, tuple):
        assert all(type(v) is int for v in task.n_distractors)
    assert task == Task(n_distractors=becomes) and hash(task) == hash(Task(n_distractors=becomes))


@pytest.mark.parametrize("field, valid", [("distractor_sampler", "random, lookalike, mixed"),
                                          ("split", "all, pairs-train, pairs-test, items-train, items-test")])
@pytest.mark.parametrize("value", ["similar", "Random", "ALL", " all", "", None, 1, ["all"], ("random",), b"all"])
def test_a_sampler_or_split_name_that_is_not_one_is_refused_with_the_valid_names(field, valid, value):
    with pytest.raises(TaskError, match=rf"^{field} must be one of {valid}; got "):
        Task(**{field: value})


def test_a_task_is_frozen_and_a_changed_one_is_checked_again():
    task = Task(3, "lookalike")
    with pytest.raises(dataclasses.FrozenInstanceError):
        task.n_distractors = 5
    assert dataclasses.replace(task, wording="seen") == Task(3, "lookalike", "seen")
    with pytest.raises(TaskError, match="integer from 0 to 4"):
        dataclasses.replace(task, n_distractors=9)
    assert pickle.loads(pickle.dumps(task)) == task  # it travels to collection's worker processes


def test_the_defaults_are_the_librarys_and_every_split_has_items_for_the_most_distractors():
    assert Task() == Task(tasks.DEFAULT_DISTRACTORS, **tasks.TASK_DEFAULTS) == Task(1, "random", "template", "all")
    assert tasks.most_distractors("all") == len(catalog.ITEMS) - 2
    assert tasks.most_distractors("items-train") == len(catalog.ITEMS) - 2 - 10  # no held-out item in its scenes
    assert min(tasks.most_distractors(s) for s in tasks.SPLITS) >= tasks.MAX_DISTRACTORS
    with pytest.raises(TaskError, match="split must be one of"):
        tasks.most_distractors("test")


# ----------------------------------------------------------------------------- JSON


@pytest.mark.parametrize("task", [Task(), Task((0, 4), "mixed", "seen", "items-train"), Task((2, 2)),
                                  Task(0, "lookalike", "held-out", "pairs-test"),
                                  Task(4, wording="pick up the {pick} and move it to the {place} please")])
def test_a_task_survives_json(task):
    data = json.loads(json.dumps(task.to_json()))
    assert data == task.to_json() and set(data) == set(tasks.TASK_KEYS)
    assert Task.from_json(data) == task


def test_json_is_plain_and_can_leave_labkit_0_4s_defaults_out():
    assert Task((0, 4), "mixed").to_json() == {"n_distractors": [0, 4], "distractor_sampler": "mixed",
                                               "wording": "template", "split": "all"}
    assert Task().to_json(omit_defaults=True) == {"n_distractors": 1}  # what labkit 0.4's records held
    assert Task((0, 4), "mixed").to_json(omit_defaults=True) == {"n_distractors": [0, 4], "distractor_sampler": "mixed"}
    assert type(Task(np.int64(2)).to_json()["n_distractors"]) is int


@pytest.mark.parametrize("data, says", [
    ({"n_distractors": 7}, "integer from 0 to 4"),
    ({"n_distractors": [0, 4], "split": "test"}, "split must be one of"),
    ({"wording": "put the {pick} into the {place[9]:.0}"}, "is no field"),
    ({"validation_task": "seen"}, "validation_task is a JSON object"),
    ([1, "random"], "a stored task is a JSON object"),
    ("template", "a stored task is a JSON object"),
    (None, "a stored task is a JSON object"),
])
def test_bad_stored_json_is_refused_as_a_bad_task_is(data, says):
    with pytest.raises(TaskError, match=None) as error:
        Task.from_json(data)
    assert says in str(error.value)


def test_every_older_stored_form_reads_back_as_the_task_its_episodes_asked():
    pairs = Task(1, split="pairs-test")
    training = Task((0, 4), "mixed", "seen", "pairs-train")
    forms = [
        # a dataset's meta.json (demos.collection_settings): defaults left out, n_distractors always there
        ({"settings": {"format_version": 1, "seed": 0, "n_distractors": 1, "image_size": [64, 128],
                       "action_budget": 8, "move_step_budget": 480, "renderer": "tiny_renderer"}}, Task()),
        ({"format_version": 1, "seed": 4, "n_distractors": [0, 4], "distractor_sampler": "lookalike",
          "wording": "held-out", "split": "pairs-test", "image_size": [32, 64]}, Task((0, 4), "lookalike", "held-out", "pairs-test")),
        # the course cache's settings: collection_settings with the demo count beside them
        ({"n": 20, "format_version": 1, "seed": 0, "n_distractors": 2, "image_size": [64, 128]}, Task(2)),
        # evaluate's result JSON (evaluation.task_settings), and one from before it recorded more than the count
        ({"success_rate": 0.5, "successes": 1, "episodes": 2, "seed": 77, "seeds": [77, 78], "n_distractors": 4,
          "distractor_sampler": "lookalike", "wording": "held-out", "split": "all"}, Task(4, "lookalike", "held-out")),
        ({"success_rate": 0.5, "successes": 1, "episodes": 2, "seed": 77, "seeds": [77, 78], "n_distractors": 3}, Task(3)),
        # a generalization row (its task, and its key's) and a training record (the split beside its task)
        ({"label": "unseen pairs", "training": "pairs", "task": pairs.to_json(), "successes": 1}, pairs),
        ({"task": {"n_distractors": 1, "distractor_sampler": "random", "wording": "template", "split": "pairs-test"},
          "seed": 3_000_000, "episodes": 100, "run": [], "baseline": None}, pairs),
        ({"demos": "demos_pairs_64x128", "n_demos": 1000, "demo_seed": 101, "split": "pairs-train",
          "task": {"n_distractors": [0, 4], "distractor_sampler": "mixed", "wording": "seen"}}, training),
        # a training run's settings: the validation count alone, or a validation_task beside it
        ({"config": {}, "recipe": {}, "epochs": 8, "seed": 0, "n_distractors": 2, "data": {}, "precision": "fp32"}, Task(2)),
        ({"config": {}, "n_distractors": [0, 4], "validation_task": {"n_distractors": [0, 4], "distractor_sampler": "mixed",
                                                                    "wording": "seen", "split": "items-train"}},
         Task((0, 4), "mixed", "seen", "items-train")),
        # history.json and a checkpoint's extras hold those settings under "settings"
        ({"settings": {"n_distractors": 1, "validation_task": training.to_json()}, "history": [], "best_success": 0.5},
         training),
        ({"epoch": 3, "success_rate": 0.9, "settings": {"n_distractors": 3, "seed": 0}}, Task(3)),
        # a Table 2 row: its settings hold no task (its test episodes are the defaults)
        ({"config": {}, "settings": {"recipe": "fast", "test_seed": 2_000_000, "seed": 0}, "test_episodes": 100}, Task()),
        ({}, Task()),
    ]
    for data, task in forms:
        assert Task.from_json(json.loads(json.dumps(data))) == task, data


def test_the_shipped_results_files_read_back_as_their_rows_and_trainings():
    from labkit.generalization import ROWS, TRAINING_TASK, TRAININGS

    table = json.loads((RESULTS / "generalization.json").read_text(encoding="utf-8"))
    rows = {row.name: row for row in ROWS}
    assert table["rows"]
    for name, done in table["rows"].items():
        assert Task.from_json(done) == Task(**rows[name].task) == Task.from_json(done["key"])
    for name, record in table["trainings"].items():
        assert Task.from_json(record) == Task(**TRAINING_TASK, split=TRAININGS[name]["split"])
    for row in json.loads((RESULTS / "table2.json").read_text(encoding="utf-8"))["rows"].values():
        assert Task.from_json(row) == Task()


# ----------------------------------------------------------------------------- the command line


@pytest.mark.parametrize("text, value", [("2", 2), ("0-4", (0, 4)), (" 3", 3), ("3-1", (3, 1)), ("9", 9)])
def test_the_distractors_option_reads_a_count_or_a_range_leaving_the_values_to_the_task(text, value):
    assert tasks.parse_distractors(text) == value


@pytest.mark.parametrize("text", ["", "-", "4-", "-1", "0-4-5", "two", "1.5", "0–4", "0..4", "0 - 4 - 1"])
def test_a_distractors_option_of_another_form_is_refused(text):
    with pytest.raises(TaskError, match="distractors is a count N or a range LOW-HIGH"):
        tasks.parse_distractors(text)


def test_bad_cli_values_are_the_commands_error_and_good_ones_make_the_task():
    import argparse

    parser = argparse.ArgumentParser()
    tasks.add_task_options(parser, ranges=True)
    assert Task.from_cli(parser.parse_args([])) == Task()
    args = parser.parse_args(["--distractors", "0-4", "--lookalikes", "--wording", "seen", "--split", "items-train"])
    assert Task.from_cli(args) == Task((0, 4), "lookalike", "seen", "items-train")
    args = parser.parse_args(["--distractors", "3-1", "--distractor-sampler", "mixed"])
    with pytest.raises(TaskError, match=r"or a range \(low, high\)"):  # parsed: the command says so (its exit code)
        Task.from_cli(args)
    with pytest.raises(TaskError, match="is no field"):
        Task.from_cli(parser.parse_args(["--wording", "put the {pick} into the {place[0]}"]))
    for argv in (["--distractors", "4-"], ["--split", "everything"], ["--distractor-sampler", "similar"]):
        with pytest.raises(SystemExit):
            parser.parse_args(argv)
