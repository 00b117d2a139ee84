"""What an episode asks (labkit.tasks): wordings, look-alike distractors, distractor ranges, splits."""

import json

import numpy as np
import pytest

from labkit import catalog, tasks
from labkit.catalog import InstructionError, parse_instruction
from labkit.env import PutInEnv


@pytest.fixture(scope="module")
def env():
    e = PutInEnv(image_size=(32, 64))
    yield e
    e.close()


# ----------------------------------------------------------------------------- wordings


@pytest.mark.parametrize("text", [
    "put the cyan star into the pink pan", "put the cyan star in the pink pan", "place the cyan star onto the pink pan",
    "move the cyan star to the pink pan", "drop the cyan star into the pink pan",
    "pick up the cyan star and put it into the pink pan", "pick up the cyan star and drop it in the pink pan",
    "Please move the Cyan Star to the pink pan.", "  put  the cyan star into the pink pan please ",
])
def test_every_documented_wording_parses_to_the_canonical_instruction(text):
    assert parse_instruction(text) == catalog.Instruction(("cyan", "star"), ("pink", "pan"))
    assert parse_instruction(text).text == "put the cyan star into the pink pan"


def test_the_wording_sets_cover_every_form_and_hold_some_out():
    seen, held = set(tasks.SEEN_WORDINGS), set(tasks.HELD_OUT_WORDINGS)
    assert len(seen) == 24 and len(held) == 8 and not seen & held
    assert tasks.TEMPLATE_WORDING in seen and tasks.WORDINGS["template"] == (tasks.TEMPLATE_WORDING,)
    for word in (*catalog.VERBS, *catalog.PREPOSITIONS):  # only combinations are new, never a word
        assert any(f" {word} " in f" {w} " for w in held) and any(f" {word} " in f" {w} " for w in seen)
    instruction = catalog.Instruction(("red", "L-shaped block"), ("white", "pan"))
    for wording in seen | held:
        assert parse_instruction(tasks.say(instruction, wording)) == instruction


@pytest.mark.parametrize("text, says", [
    ("shove the red star into the pink pan", "Did you mean 'move'?"),
    ("put the red star and the blue block into the pink pan", "more than one object"),
    ("pick up the red star and put it into the pink pan and the white pan", "more than one container"),
    ("put the red sta into the pink pan", "Did you mean 'star'?"),
    ("put the red star into the blue block", "unknown container color 'blue'"),
    ("put the red star", "does not follow the template"),
    ("put the red star beside the pink pan", "<preposition> one of into, in, onto, to"),
])
def test_a_sentence_that_is_no_task_still_gets_a_clear_error(text, says):
    with pytest.raises(InstructionError, match=None) as error:
        parse_instruction(text)
    assert says in str(error.value)


def test_the_env_says_the_sentence_as_given_and_follows_its_meaning(env):
    _, info = env.reset(seed=3, options={"instruction": "Pick up the red star and drop it in the pink pan."})
    assert info["instruction"] == "Pick up the red star and drop it in the pink pan."
    assert env.instruction == catalog.Instruction(("red", "star"), ("pink", "pan"))
    assert env.sentence == info["instruction"]


def test_a_wording_changes_the_words_not_the_scene():
    scenes = {}
    for wording in tasks.WORDINGS:
        e = PutInEnv(image_size=(32, 64), wording=wording)
        obs, info = e.reset(seed=11)
        scenes[wording] = (e.items, obs["seg_top"].tobytes(), info["instruction"])
        if wording != "template":
            assert parse_instruction(info["instruction"]) == e.instruction
        e.close()
    assert len({(items, seg) for items, seg, _ in scenes.values()}) == 1
    held = PutInEnv(image_size=(32, 64), wording="held-out")
    said = {held.reset(seed=s)[1]["instruction"] for s in range(30)}
    held.close()
    templates = set(tasks.HELD_OUT_WORDINGS)
    assert len({_wording_of(t) for t in said}) > 4 and all(_wording_of(t) in templates for t in said)


def _wording_of(sentence: str) -> str:
    """The wording a sentence was said in."""
    return tasks.wording_of(sentence, parse_instruction(sentence))


def test_a_wording_of_ones_own_asks_every_episode_in_those_words():
    e = PutInEnv(image_size=(32, 64), wording="pick up the {pick} and move it onto the {place}")
    template = PutInEnv(image_size=(32, 64))
    for seed in range(5):
        _, info = e.reset(seed=seed)
        _, plain = template.reset(seed=seed)
        assert info["instruction"] == tasks.say(e.instruction, "pick up the {pick} and move it onto the {place}")
        assert e.items == template.items  # one sentence draws nothing: the template's scenes
    e.close()
    template.close()


def test_wording_of_inverts_say():
    instruction = catalog.Instruction(("red", "L-shaped block"), ("white", "pan"))
    for wording in (*tasks.SEEN_WORDINGS, *tasks.HELD_OUT_WORDINGS):
        assert tasks.wording_of(tasks.say(instruction, wording), instruction) == wording
    with pytest.raises(ValueError, match="does not name the red L-shaped block and then the white pan"):
        tasks.wording_of("put the white pan into the red L-shaped block", instruction)


# ----------------------------------------------------------------------------- distractors


def test_default_settings_keep_every_scene_of_labkit_0_4(env):
    # the draws of labkit 0.4's env, written out: object, container, then distractors from the rest
    for seed in range(20):
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        objects = [i for i in catalog.ITEMS if not catalog.is_container(i)]
        containers = [i for i in catalog.ITEMS if catalog.is_container(i)]
        pick, place = objects[rng.integers(25)], containers[rng.integers(25)]
        pool = [i for i in catalog.ITEMS if i not in (pick, place)]
        distractors = [pool[k] for k in sorted(rng.choice(len(pool), size=1, replace=False))]
        assert env.items == (pick, place, *distractors)


def test_lookalike_distractors_share_a_color_or_a_shape_with_what_is_named():
    e = PutInEnv(n_distractors=4, distractor_sampler="lookalike", image_size=(32, 64))
    for seed in range(25):
        e.reset(seed=seed)
        pick, place = e.instruction.pick, e.instruction.place
        assert len(e.items) == 6
        for item in e.items[2:]:
            assert item in tasks.lookalikes(pick, place)
            named = place if catalog.is_container(item) else pick
            assert item[0] == named[0] or item[1] == named[1]
    e.close()
    assert len(tasks.lookalikes(("red", "star"), ("pink", "pan"))) == 16


def test_a_distractor_range_and_the_mixed_sampler_vary_per_episode():
    e = PutInEnv(n_distractors=(0, 4), distractor_sampler="mixed", image_size=(32, 64))
    counts, alike = set(), []
    for seed in range(40):
        e.reset(seed=seed)
        counts.add(len(e.items) - 2)
        if len(e.items) > 2:
            similar = tasks.lookalikes(e.instruction.pick, e.instruction.place)
            alike.append(all(i in similar for i in e.items[2:]))
    e.close()
    assert counts == {0, 1, 2, 3, 4}
    assert 0 < sum(alike) < len(alike)  # some scenes all look-alikes, some not


@pytest.mark.parametrize("kwargs, says", [
    ({"n_distractors": 5}, "integer from 0 to 4, or a range"),
    ({"n_distractors": (3, 1)}, "or a range (low, high)"),
    ({"n_distractors": (0, 5)}, "integer from 0 to 4"),
    ({"n_distractors": "2"}, "integer from 0 to 4"),
    ({"distractor_sampler": "similar"}, "distractor_sampler must be one of random, lookalike, mixed"),
    ({"wording": "paraphrase"}, "wording must be one of template, seen, held-out, or a sentence with {pick}"),
    ({"wording": "move the {pick} to the {bowl}"}, "wording must be one of"),
    ({"wording": "shove the {pick} to the {place}"}, "Did you mean 'move'?"),
    ({"split": "test"}, "split must be one of all, pairs-train"),
])
def test_bad_task_settings_say_what_is_valid(kwargs, says):
    with pytest.raises(ValueError) as error:
        PutInEnv(**kwargs)
    assert says in str(error.value)


# ----------------------------------------------------------------------------- splits


def test_the_splits_hold_out_fixed_combinations_and_nothing_else():
    pairs = tasks.SPLITS
    assert len(pairs["all"]) == 625 and len(pairs["pairs-test"]) == 125
    assert set(pairs["pairs-train"]) | set(pairs["pairs-test"]) == set(pairs["all"])
    assert not set(pairs["pairs-train"]) & set(pairs["pairs-test"])
    for item in tasks.OBJECTS:  # every object still seen with 20 containers
        assert sum(p[0] == item for p in pairs["pairs-train"]) == 20
    held = [i for i in catalog.ITEMS if tasks.held_out_item(i)]
    assert len(held) == 10 and ("orange", "star") in held and ("pink", "pan") in held
    for colors, shapes in ((catalog.OBJECT_COLORS, catalog.OBJECT_SHAPES), (catalog.CONTAINER_COLORS, catalog.CONTAINER_SHAPES)):
        assert {i[0] for i in held if i[0] in colors} == set(colors)  # every color and shape in one held-out item
        assert {i[1] for i in held if i[1] in shapes} == set(shapes)
    assert all(not tasks.held_out_item(o) and not tasks.held_out_item(c) for o, c in pairs["items-train"])
    assert all(tasks.held_out_item(o) or tasks.held_out_item(c) for o, c in pairs["items-test"])


def test_an_items_train_scene_never_shows_a_held_out_item_and_a_test_split_asks_only_held_out_pairs():
    e = PutInEnv(n_distractors=4, distractor_sampler="mixed", split="items-train", image_size=(32, 64))
    for seed in range(30):
        e.reset(seed=seed)
        assert not any(tasks.held_out_item(i) for i in e.items)
    e.close()
    e = PutInEnv(split="pairs-test", image_size=(32, 64))
    for seed in range(30):
        e.reset(seed=seed)
        assert tasks.held_out_pair(e.instruction.pick, e.instruction.place)
    e.close()


# ----------------------------------------------------------------------------- collect and evaluate


def test_collect_records_the_task_settings_and_resumes_only_with_them(tmp_path):
    from labkit.dataset import DemoDataset
    from labkit.demos import SettingsMismatchError, collect

    kwargs = dict(n_distractors=(0, 4), distractor_sampler="lookalike", wording="held-out", split="pairs-test",
                  image_size=(32, 64))
    collect(tmp_path / "d", 2, seed=4, **kwargs)
    settings = json.loads((tmp_path / "d" / "meta.json").read_text())["settings"]
    assert settings["n_distractors"] == [0, 4] and settings["wording"] == "held-out"
    ds = DemoDataset(tmp_path / "d")
    for sentence in ds.instructions:  # the words as said are what the policy will read
        assert _wording_of(sentence) in set(tasks.HELD_OUT_WORDINGS)
        i = parse_instruction(sentence)
        assert tasks.held_out_pair(i.pick, i.place)
    collect(tmp_path / "d", 2, seed=4, **kwargs)  # same settings: resumes, nothing new
    with pytest.raises(SettingsMismatchError, match="wording"):
        collect(tmp_path / "d", 2, seed=4, **{**kwargs, "wording": "seen"})
    plain = tmp_path / "plain"
    collect(plain, 1, seed=4, image_size=(32, 64))  # defaults are not recorded: old folders resume as before
    assert "wording" not in json.loads((plain / "meta.json").read_text())["settings"]


def test_evaluate_records_what_its_episodes_asked():
    from labkit.evaluation import evaluate

    class Still:
        config = type("C", (), {"observation_size": (32, 64)})()

        def act(self, history, instruction):
            return {"pos": np.array([0.5, 0.0, 0.3], np.float32), "rot": np.array([1, 0, 0, 0], np.float32),
                    "release": 0}

    out = evaluate(Still(), episodes=1, seed=5, n_distractors=3, distractor_sampler="lookalike", wording="seen",
                   keep_rollouts=True)
    assert {k: out[k] for k in ("n_distractors", "distractor_sampler", "wording", "split")} == {
        "n_distractors": 3, "distractor_sampler": "lookalike", "wording": "seen", "split": "all"}
    assert _wording_of(out["rollouts"][0].instruction) in set(tasks.SEEN_WORDINGS)
    with pytest.raises(ValueError, match="episodes must be a positive integer"):
        evaluate(Still(), episodes=0)


# ----------------------------------------------------------------------------- the Task


def test_an_env_takes_a_task_or_its_settings_and_says_which_task_it_asks():
    task = tasks.Task((2, 4), "mixed", "seen", "items-train")
    by_task = PutInEnv(image_size=(32, 64), task=task)
    by_settings = PutInEnv(n_distractors=[2, 4], distractor_sampler="mixed", wording="seen", split="items-train",
                           image_size=(32, 64))
    plain = PutInEnv(image_size=(32, 64))
    assert by_task.task == by_settings.task == task and plain.task == tasks.Task()
    assert (by_task.n_distractors, by_task.distractor_sampler, by_task.wording, by_task.split) == (
        (2, 4), "mixed", "seen", "items-train")
    for seed in range(6):
        a, b = by_task.reset(seed=seed), by_settings.reset(seed=seed)
        assert by_task.items == by_settings.items and a[1]["instruction"] == b[1]["instruction"]
        assert a[0]["seg_top"].tobytes() == b[0]["seg_top"].tobytes()
    for e in (by_task, by_settings, plain):
        e.close()


def test_a_task_and_its_settings_together_or_a_task_of_another_type_are_refused():
    with pytest.raises(TypeError, match=r"give the task as task=Task\(...\) or as n_distractors, wording, not both"):
        PutInEnv(task=tasks.Task(), n_distractors=1, wording="seen")
    with pytest.raises(TypeError, match="task must be a labkit.tasks.Task, got dict"):
        PutInEnv(task={"n_distractors": 2})
    with pytest.raises(tasks.TaskError, match="integer from 0 to 4"):
        PutInEnv(n_distractors=7)


def test_a_task_normalises_what_a_json_file_or_numpy_gives_and_the_wording_check_answers():
    assert tasks.Task([0, np.int64(4)], "mixed", "seen", "all").n_distractors == (0, 4)
    assert tasks.Task(np.int64(2)).n_distractors == 2
    with pytest.raises(ValueError, match="integer from 0 to 4"):
        tasks.Task(5)
    tasks.check_wording("move the {pick} to the {place}")
    with pytest.raises(ValueError, match="wording must be one of"):
        tasks.check_wording("move the {pick} to the {place[0]}")


def test_a_task_describes_itself_in_one_line():
    assert tasks.Task().describe() == "1 distractor (random), wording template, split all"
    assert tasks.Task((0, 4), "mixed", "seen", "items-train").describe() == (
        "0-4 distractors (mixed), wording seen, split items-train")
    assert tasks.Task(3, wording="move the {pick} to the {place}").describe() == (
        "3 distractors (random), wording 'move the {pick} to the {place}', split all")


def test_one_lookalikes_in_labkit():
    from labkit import failures

    assert not hasattr(failures, "lookalikes")  # a scene's look-alikes are failures.scene_lookalikes
    assert failures.scene_lookalikes(("red", "star"), [("red", "star"), ("blue", "star"), ("pink", "pan")]) == [
        ("blue", "star")]
