"""Stage 2: the scripted oracle is good enough to learn from, stochastic, and seeded."""

import numpy as np
import pytest

from labkit import Oracle
from labkit.env import PutInEnv
from labkit.oracle import ACTIONS_PER_EPISODE, REQUIRED_SUCCESS, describe_action, run_episode, success_rate

#: Rendering does not change the physics, so small images make these checks fast.
SMALL_IMAGES = (32, 64)
EPISODES = 100


@pytest.mark.parametrize("n_distractors, floor", sorted(REQUIRED_SUCCESS.items()))
def test_oracle_success_rate(n_distractors, floor):
    rate = success_rate(EPISODES, n_distractors=n_distractors, seed=0, image_size=SMALL_IMAGES)
    assert rate >= floor, f"oracle success {rate:.0%} with {n_distractors} distractor(s), need {floor:.0%}"


@pytest.fixture
def env():
    e = PutInEnv(image_size=SMALL_IMAGES)
    yield e
    e.close()


def test_episode_is_four_actions_five_observations_of_the_policy_action_type(env):
    observations, actions, infos = run_episode(env, seed=3)
    assert len(actions) == ACTIONS_PER_EPISODE and len(observations) == ACTIONS_PER_EPISODE + 1
    for action in actions:
        assert env.action_space.contains(action)
    assert [int(a["release"]) for a in actions] == [0, 0, 0, 1]
    assert [o["ee_state"].tolist() for o in observations] == [[1, 0], [1, 0], [0, 1], [0, 1], [1, 0]]
    assert infos[-1]["success"] == env.is_success()  # f_eval is the env's own success test
    assert describe_action(actions[3]).endswith("release 1")


def test_same_seed_same_actions_other_seed_other_noise(env):
    _, a, _ = run_episode(env, seed=5)
    _, b, _ = run_episode(env, seed=5)
    env.reset(seed=5)
    noisy = Oracle(env, seed=6).act()
    assert all(np.array_equal(x["pos"], y["pos"]) and np.array_equal(x["rot"], y["rot"]) for x, y in zip(a, b))
    assert not np.array_equal(noisy["pos"], a[0]["pos"])


def test_oracle_refuses_other_envs():
    import gymnasium

    other = gymnasium.make("CartPole-v1")
    with pytest.raises(TypeError, match="PutInEnv"):
        Oracle(other)
    other.close()
