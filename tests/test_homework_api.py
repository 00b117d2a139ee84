"""The homework API: every top-level name of ``labkit`` used as a homework uses it, at toy scale.

Why: README and SPEC promise homework ``import labkit`` and these names (SPEC's table); 0.7 moved
two names a homework imported without a warning (``labkit.policy.load_policy`` went to
``labkit.checkpoints``), so this file uses each name once, the way a student script would, and
checks the moved names still answer. ``policy.save(path)`` is tested where it is written.
"""

from __future__ import annotations

import warnings

import gymnasium
import pytest
import torch

import labkit
from labkit.training import Recipe

#: Small images and one tiny epoch: the whole file runs in well under a minute on two cores.
IMAGE = (32, 64)
TINY = Recipe("tiny", epochs=1, image_size=(16, 32), eval_every=0, batch_size=4)
SENTENCE = "put the red star into the green bowl"

#: The names this file uses: every one of ``labkit.__all__`` (a new top-level name needs a use here).
USED = {"ActionError", "Instruction", "InstructionError", "PutInEnv", "parse_instruction", "InstructionPanel",
        "RolloutReplay", "Oracle", "collect_demos", "DemoDataset", "ObjectEmbedding", "stack_frames",
        "LanguageEncoder", "Policy", "load_policy", "train", "evaluate"}


def test_every_top_level_name_is_used_here():
    assert set(labkit.__all__) == USED


def test_an_instruction_is_parsed_and_a_wrong_word_named():
    instruction = labkit.parse_instruction(SENTENCE)
    assert isinstance(instruction, labkit.Instruction)
    assert (instruction.pick, instruction.place) == (("red", "star"), ("green", "bowl"))
    with pytest.raises(labkit.InstructionError, match="gold"):
        labkit.parse_instruction("put the gold star into the green bowl")


def test_the_oracle_solves_an_episode_of_the_env():
    env = labkit.PutInEnv(image_size=IMAGE)
    obs, info = env.reset(seed=0, options={"instruction": SENTENCE})
    assert info["instruction"] == SENTENCE and env.observation_space.contains(obs)
    oracle = labkit.Oracle(env, seed=0)
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(oracle.act(obs, info))
        done = terminated or truncated
    assert info["success"] and reward == 1.0
    with pytest.raises(labkit.ActionError):
        env.step({"pos": [9.0, 9.0, 9.0], "rot": [0.0, 0.0, 0.0, 1.0], "release": 0})
    env.close()
    made = gymnasium.make("labkit/PutIn-v0", image_size=IMAGE)  # registered by `import labkit`
    made.close()


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> labkit.DemoDataset:
    return labkit.collect_demos(tmp_path_factory.mktemp("homework") / "demos", 2, seed=0, image_size=IMAGE)


def test_demonstrations_load_as_transitions(demos):
    assert isinstance(demos, labkit.DemoDataset) and len(demos) == 2 * 4  # four actions an episode
    stacked = labkit.DemoDataset(demos.path, frames=2)
    assert len(stacked) == len(demos)


def test_the_policy_parts():
    masks = torch.zeros(2, *IMAGE, dtype=torch.long)
    assert labkit.ObjectEmbedding(num_ids=8, dim=4)(masks).shape == (2, 4, *IMAGE)
    assert labkit.stack_frames(["a", "b"], 3) == ["a", "a", "b"]
    vectors = labkit.LanguageEncoder().encode([SENTENCE, "put the blue round into the pink pan"])
    assert vectors.ndim == 2 and vectors.shape[0] == 2
    assert isinstance(labkit.Policy.from_config("ours", image_size=TINY.image_size), torch.nn.Module)  # small: fast


def test_train_evaluate_and_load_a_policy(demos, tmp_path):
    result = labkit.train("no_stacking", demos, epochs=1, eval_every=0, recipe=TINY, out=tmp_path / "run")
    assert isinstance(result.policy, labkit.Policy) and len(result.history) == 1
    scored = labkit.evaluate(result.policy, episodes=1, seed=0)
    assert scored["episodes"] == 1 and scored["successes"] in (0, 1) and 0 <= scored["success_rate"] <= 1
    loaded = labkit.load_policy(tmp_path / "run" / "last.pt")
    assert loaded.config == result.policy.config
    replay = labkit.RolloutReplay(scored["rollouts"][0])
    assert replay.slider.max >= 1
    panel = labkit.InstructionPanel(loaded, instruction=SENTENCE)
    assert panel.text.value == SENTENCE


def test_load_policy_from_labkit_policy_warns_and_works():
    """Moved to labkit.checkpoints in 0.7; labkit.policy keeps it, warning, until 0.9."""
    import labkit.checkpoints

    with pytest.warns(DeprecationWarning, match="labkit.checkpoints.load_policy"):
        from labkit.policy import load_policy
    assert load_policy is labkit.checkpoints.load_policy is labkit.load_policy
    with pytest.raises(ImportError):
        from labkit.policy import no_such_name  # noqa: F401


def test_rollout_from_labkit_evaluation_works_without_a_warning():
    """``evaluation.rollout`` never went away (notebooks 04, 06, 08 and 09 call it): the name is kept, silent."""
    import labkit.rollouts

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        from labkit.evaluation import rollout
    assert rollout is labkit.rollouts.rollout
