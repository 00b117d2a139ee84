"""The library's front doors under attack: the env's reset, a policy's act, evaluate's settings.

A student calls these from homework with whatever they have at hand; each wrong thing must come
back as a ``ValueError`` that says what is valid, never gymnasium's or torch's own error from deep
inside (a ``KeyError`` on a missing observation key, gymnasium's ``Error`` on a negative seed).
"""

from __future__ import annotations

import numpy as np
import pytest

from labkit.checkpoints import load_policy
from labkit.env import PutInEnv
from labkit.evaluation import evaluate
from labkit.policy import CONFIGS, Policy, get_config

INSTRUCTION = "put the cyan star into the pink pan"


@pytest.fixture(scope="module")
def env():
    made = PutInEnv(image_size=(32, 64))
    yield made
    made.close()


@pytest.mark.parametrize("seed", [-1, 1.5, "7", True, 2**64, [1], np.float64(3.0)])
def test_reset_refuses_a_seed_that_is_not_a_seed(env, seed):
    with pytest.raises(ValueError, match="seed"):
        env.reset(seed=seed)


@pytest.mark.parametrize("seed", [0, np.int64(5), 2**64 - 1, None])
def test_reset_takes_any_seed_numpy_included(env, seed):
    env.reset(seed=seed)


@pytest.mark.parametrize("options", ["instruction", [("instruction", INSTRUCTION)], 3])
def test_reset_refuses_options_that_are_not_a_dict(env, options):
    with pytest.raises(ValueError, match="options"):
        env.reset(seed=0, options=options)


@pytest.fixture(scope="module")
def policy():
    return Policy(get_config("no_embedding", image_size=(16, 32), observation_size=(32, 64), hidden=8)).eval()


def test_act_takes_what_the_env_gives(env, policy):
    obs, info = env.reset(seed=0)
    action = policy.act([obs], info["instruction"])
    assert env.action_space.contains({**action, "pos": np.asarray(action["pos"], np.float32)})


@pytest.mark.parametrize("history", [[], None, "obs", [{}], [{"rgb_top": 1}], [[1, 2]]])
def test_act_refuses_a_history_that_is_not_observations(policy, history):
    with pytest.raises(ValueError, match="history"):
        policy.act(history, INSTRUCTION)


def test_act_refuses_arrays_of_the_wrong_shape_and_a_non_sentence(env, policy):
    obs, _ = env.reset(seed=0)
    for key, bad in (("rgb_top", obs["rgb_top"][..., 0]), ("seg_front", obs["seg_front"][:5]),
                     ("ee_state", np.zeros(3, np.float32)), ("rgb_front", obs["rgb_front"].tolist())):
        with pytest.raises(ValueError, match="history"):
            policy.act([{**obs, key: bad}], INSTRUCTION)
    with pytest.raises(ValueError, match="instruction"):
        policy.act([obs], None)


@pytest.mark.parametrize("setting", [{"episodes": 0}, {"episodes": True}, {"episodes": 2.0}, {"seed": -5},
                                     {"seed": "1"}, {"n_distractors": 9}, {"wording": "{pick.__class__}"}])
def test_evaluate_refuses_a_bad_setting_before_any_episode(policy, setting, monkeypatch):
    import labkit.evaluation as evaluation

    monkeypatch.setattr(evaluation, "rollout", lambda *a, **k: pytest.fail("an episode ran"))
    with pytest.raises(ValueError):
        evaluate(policy, **{"episodes": 1, **setting})


def test_every_config_builds_and_the_shipped_checkpoint_acts(env):
    assert set(CONFIGS) >= {"ours", "paper"}
    shipped = load_policy("data/checkpoints/ours.pt")
    obs, info = env.reset(seed=1)
    assert shipped.act([obs], info["instruction"])["release"] in (0, 1)
