"""Stage 2: the scripted oracle is good enough to learn from, stochastic, and seeded."""

import numpy as np
import pytest

from labkit import Oracle
from labkit.env import PutInEnv
from labkit.oracle import (ACTIONS_PER_EPISODE, APPROACH_HEIGHT_M, PRESS_DEPTH_M, REQUIRED_SUCCESS, TABLE_TOP_Z_M,
                           describe_action, follows_plan, run_episode, success_rate, waypoint, yaw_quat)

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


def _move(env, target, release=0):
    """One straight-down action to ``target`` (the oracle's waypoints, without noise)."""
    return env.step({"pos": np.asarray(target, np.float32), "rot": yaw_quat(0.0).astype(np.float32),
                     "release": release})


def test_the_plan_is_followed_by_the_oracle_and_left_by_a_missed_or_wrong_grip(env):
    env.reset(seed=3)
    for step in range(ACTIONS_PER_EPISODE):  # the script's own states
        assert follows_plan(env, step), step
        assert not follows_plan(env, (step + 2) % ACTIONS_PER_EPISODE)  # the other phase's cup state
        _move(env, *waypoint(env, step))
    assert not follows_plan(env, ACTIONS_PER_EPISODE)  # the script has ended
    with pytest.raises(ValueError, match="from 0"):
        follows_plan(env, -1)

    env.reset(seed=3)  # a press that stops short of the object: no grip
    _move(env, *waypoint(env, 0))
    _move(env, waypoint(env, 0)[0])
    assert env.holding is None and follows_plan(env, 1) and not follows_plan(env, 2)

    env.reset(seed=3)  # a press onto a distractor: the cup holds what the script never holds
    distractor = env.items[2]
    _move(env, env.grasp_point(distractor) + [0.0, 0.0, APPROACH_HEIGHT_M])
    _move(env, np.maximum(env.grasp_point(distractor) - [0.0, 0.0, PRESS_DEPTH_M], [-1.0, -1.0, TABLE_TOP_Z_M]))
    assert env.holding == distractor
    assert not any(follows_plan(env, step) for step in range(ACTIONS_PER_EPISODE))
