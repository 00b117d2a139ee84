"""Stage 1: the simulator behaves as the SPEC says, and refuses bad input clearly."""

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import labkit
from labkit import catalog
from labkit.env import DOWN_QUAT_XYZW, SETTLE_STEPS, WORKSPACE_M, ActionError, PutInEnv
from labkit.oracle import waypoint


@pytest.fixture
def env():
    e = PutInEnv()
    yield e
    e.close()


def move(env, pos, release=0):
    return env.step({"pos": np.asarray(pos, dtype=float), "rot": DOWN_QUAT_XYZW, "release": release})


def pick_and_place(env):
    """The oracle's four moves without noise; returns the four step results."""
    return [move(env, *waypoint(env, step)) for step in range(4)]


def assert_same_obs(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k


@pytest.mark.filterwarnings("ignore:.*symmetric and normalized space")
def test_check_env_passes(env):
    check_env(env, skip_render_check=False)


def test_gymnasium_make_after_import():
    env = gymnasium.make("labkit/PutIn-v0", n_distractors=2)
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    assert len(env.unwrapped.items) == 4
    assert info["instruction"] == env.unwrapped.instruction.text
    env.close()


def test_observation_layout(env):
    obs, info = env.reset(seed=0)
    assert obs["rgb_top"].shape == (128, 256, 3) and obs["rgb_top"].dtype == np.uint8
    assert obs["seg_front"].shape == (128, 256) and obs["seg_front"].dtype == np.uint8
    assert obs["ee_state"].tolist() == [1.0, 0.0]
    ids = {catalog.semantic_id(i) for i in env.items}
    for view in ("top", "front"):
        seen = set(np.unique(obs[f"seg_{view}"]).tolist())
        assert ids <= seen, f"every item is visible in the {view} view"
        assert seen <= ids | {catalog.BACKGROUND_ID, catalog.ROBOT_ID}
    assert catalog.ROBOT_ID in set(np.unique(obs["seg_front"]).tolist())


def test_image_size_is_settable():
    env = PutInEnv(image_size=(64, 128))
    obs, _ = env.reset(seed=0)
    assert obs["rgb_front"].shape == (64, 128, 3) and obs["seg_top"].shape == (64, 128)
    env.close()


def test_same_seed_same_episode_bit_for_bit_with_suction_active():
    a, b = PutInEnv(), PutInEnv()
    b.reset(seed=99)  # a different episode first must not leak into the next one
    move(b, [0.5, 0.0, 0.2])
    obs_a, info_a = a.reset(seed=7)
    obs_b, info_b = b.reset(seed=7)
    assert_same_obs(obs_a, obs_b)
    assert info_a == info_b
    for (oa, ra, ta, tra, ia), (ob, rb, tb, trb, ib) in zip(pick_and_place(a), pick_and_place(b)):
        assert_same_obs(oa, ob)
        assert (ra, ta, tra, ia) == (rb, tb, trb, ib)
    a.close()
    b.close()


EPISODE_DIGEST = """
import hashlib, sys
sys.path.insert(0, ".")
from test_env import pick_and_place
from labkit.env import PutInEnv
env = PutInEnv()
obs, _ = env.reset(seed=11)
digest = hashlib.sha256()
for o in [obs] + [r[0] for r in pick_and_place(env)]:
    for key in sorted(o):
        digest.update(o[key].tobytes())
print(digest.hexdigest())
"""


def test_same_seed_same_episode_in_another_process():
    """Nothing depends on the process (hash seeds, ids, the clock): a fresh interpreter agrees."""
    import os
    import subprocess
    import sys

    here = os.path.dirname(os.path.abspath(__file__))
    runs = [subprocess.run([sys.executable, "-c", EPISODE_DIGEST], capture_output=True, text=True, check=True,
                           cwd=here) for _ in range(2)]
    assert runs[0].stdout == runs[1].stdout and len(runs[0].stdout.strip()) == 64


def test_different_seeds_differ(env):
    obs_a, info_a = env.reset(seed=1)
    obs_b, info_b = env.reset(seed=2)
    assert not np.array_equal(obs_a["rgb_top"], obs_b["rgb_top"])


def test_scripted_pick_and_place_succeeds(env):
    env.reset(seed=0)
    results = pick_and_place(env)
    assert results[1][4]["holding"] == " ".join(env.instruction.pick)
    assert results[1][0]["ee_state"].tolist() == [0.0, 1.0]
    obs, reward, terminated, truncated, info = results[-1]
    assert info["success"] and reward == 1.0 and terminated and not truncated
    assert obs["ee_state"].tolist() == [1.0, 0.0] and info["holding"] is None


@pytest.mark.parametrize("shape", catalog.OBJECT_SHAPES + catalog.CONTAINER_SHAPES)
def test_press_down_grips_every_shape_and_nothing_sinks(shape):
    """The tip pressed onto each shape grips it; the shape neither sinks nor passes through the table."""
    color = catalog.OBJECT_COLORS[0] if shape in catalog.OBJECT_SHAPES else catalog.CONTAINER_COLORS[0]
    other = ("pink", "bowl") if shape in catalog.OBJECT_SHAPES else ("red", "block")
    env = PutInEnv(n_distractors=0)
    text = (catalog.format_instruction((color, shape), other) if shape in catalog.OBJECT_SHAPES
            else catalog.format_instruction(other, (color, shape)))
    env.reset(seed=3, options={"instruction": text})
    item = (color, shape)
    grasp = env.grasp_point(item)
    move(env, grasp + [0, 0, 0.1])
    press = grasp * [1, 1, 0] + [0, 0, max(grasp[2] - 0.03, 0.0)]
    *_, info = move(env, press)  # aim 3 cm into the item: contact stops the move
    assert info["holding"] == f"{color} {shape}"
    pos, _ = env.item_pose(item)
    assert pos[2] > -0.003, "the item was not pushed into the table"
    *_, info = move(env, grasp + [0, 0, 0.15])
    lifted, _ = env.item_pose(item)
    assert lifted[2] > 0.1 and info["holding"] == f"{color} {shape}"
    env.close()


@pytest.mark.parametrize("container", ["bowl", "box", "pan", "frame", "pallet"])
def test_containers_hold_what_is_dropped_in(container):
    env = PutInEnv(n_distractors=0)
    env.reset(seed=5, options={"instruction": f"put the red round into the green {container}"})
    *_, info = pick_and_place(env)[-1]
    assert info["success"], container
    env.close()


def test_release_beside_the_container_is_not_success(env):
    env.reset(seed=0, options={"instruction": "put the blue block into the yellow box", "distractors": []})
    grasp = env.grasp_point(("blue", "block"))
    move(env, grasp + [0, 0, 0.1])
    move(env, grasp - [0, 0, 0.01])
    beside = grasp + [0, 0, 0.05]
    obs, reward, terminated, truncated, info = move(env, beside, release=1)
    assert not info["success"] and reward == 0.0 and not terminated
    assert info["holding"] is None


def test_blocked_move_ends_on_the_step_budget(env):
    env.reset(seed=0, options={"instruction": "put the red block into the green pallet", "distractors": []})
    top = env.grasp_point(("green", "pallet"))
    move(env, top + [0, 0, 0.05], release=1)
    *_, info = move(env, top - [0, 0, 0.02], release=1)  # the cup is off: it pushes on the deck
    assert info["physics_steps"] == env.move_step_budget + SETTLE_STEPS and not info["reached"]
    assert info["pos_error_m"] > 0.01


def test_action_budget_truncates(env):
    env = PutInEnv(action_budget=2)
    env.reset(seed=0)
    assert move(env, [0.5, 0, 0.3])[3] is False
    _, _, terminated, truncated, _ = move(env, [0.5, 0.1, 0.3])
    assert truncated and not terminated
    env.close()


def test_item_leaving_the_table_ends_the_episode(env):
    import pybullet as p

    env.reset(seed=0)
    body = env._items[env.items[-1]]
    p.resetBasePositionAndOrientation(body, [1.2, 0, -0.3], [0, 0, 0, 1], physicsClientId=env._client)
    *_, terminated, truncated, info = move(env, [0.5, 0.0, 0.3])
    assert terminated and not info["success"] and "left the table" in info["failure"]


# ------------------------------------------------------------------ bad input


GOOD = {"pos": np.array([0.5, 0.0, 0.2]), "rot": DOWN_QUAT_XYZW, "release": 0}


@pytest.mark.parametrize(
    "change, message",
    [
        ({"pos": [np.nan, 0.0, 0.2]}, "finite"),
        ({"pos": [0.5, np.inf, 0.2]}, "finite"),
        ({"rot": [np.nan, 0, 0, 1]}, "finite"),
        ({"pos": [0.9, 0.0, 0.2]}, "outside the workspace"),
        ({"pos": [0.5, 0.0, -0.1]}, r"z in \[0, 0.4\]"),
        ({"pos": [0.5, 0.0]}, "3 numbers"),
        ({"pos": "middle"}, "3 numbers"),
        ({"rot": [0, 0, 0, 0]}, "zero quaternion"),
        ({"rot": [0, 0, 1]}, "4 numbers"),
        ({"release": 2}, "release must be 0"),
        ({"release": [0, 1]}, "release must be 0"),
    ],
)
def test_bad_actions_are_refused_and_the_env_stays_usable(env, change, message):
    env.reset(seed=0)
    with pytest.raises(ActionError, match=message):
        env.step({**GOOD, **change})
    obs, *_ = env.step(GOOD)
    assert env.observation_space.contains(obs)


def test_action_with_missing_keys(env):
    env.reset(seed=0)
    with pytest.raises(ActionError, match="keys 'pos', 'rot', 'release'"):
        env.step({"pos": [0.5, 0, 0.2]})
    with pytest.raises(ActionError, match="keys"):
        env.step([0.5, 0, 0.2])


def test_non_unit_quaternion_is_normalized(env):
    env.reset(seed=0)
    *_, info_unit = env.step(GOOD)
    env.reset(seed=0)
    *_, info_scaled = env.step({**GOOD, "rot": 3.0 * DOWN_QUAT_XYZW})
    assert info_unit == info_scaled


def test_every_sample_of_the_action_space_is_valid(env):
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(3):
        obs, *_ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)


def test_workspace_bounds_match_action_space(env):
    assert np.allclose(env.action_space["pos"].low, WORKSPACE_M[:, 0])
    assert np.allclose(env.action_space["pos"].high, WORKSPACE_M[:, 1])


@pytest.mark.parametrize(
    "options, error, message",
    [
        ({"instruction": "put the cyan star into the pink pann"}, labkit.InstructionError, "Did you mean 'pan'"),
        ({"instruction": "grab the star"}, labkit.InstructionError, "template"),
        ({"instruction": "put the cyan star into the pink pan", "distractors": ["cyan star"]}, ValueError, "named twice"),
        ({"distractors": ["yellow bowl", "yellow bowl"]}, ValueError, "named twice"),
        ({"distractors": ["golden bowl"]}, ValueError, "unknown item 'golden bowl'"),
        ({"distractors": ["red block"] * 0 + ["blue round", "red block", "white box", "green frame", "pink pan"]},
         ValueError, "at most 4 distractors"),
        ({"seed_me": 1}, ValueError, "unknown reset option"),
    ],
)
def test_bad_reset_options_are_refused_and_the_env_stays_usable(env, options, error, message):
    with pytest.raises(error, match=message):
        env.reset(seed=0, options=options)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)


def test_chosen_instruction_and_distractors(env):
    obs, info = env.reset(seed=4, options={"instruction": "put the cyan star into the pink pan",
                                           "distractors": ["yellow bowl"]})
    assert info["instruction"] == "put the cyan star into the pink pan"
    assert env.items == (("cyan", "star"), ("pink", "pan"), ("yellow", "bowl"))


@pytest.mark.parametrize("n", [-1, 5, 2.5, "2"])
def test_bad_distractor_counts(n):
    with pytest.raises(ValueError, match="n_distractors must be an integer from 0 to 4"):
        PutInEnv(n_distractors=n)


@pytest.mark.parametrize("n", [0, 4])
def test_distractor_range_ends(n):
    env = PutInEnv(n_distractors=n)
    for seed in range(5):
        env.reset(seed=seed)
        assert len(env.items) == 2 + n
    env.close()


def test_step_before_reset_and_close_twice():
    env = PutInEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(GOOD)
    env.close()
    env.close()


@pytest.mark.parametrize("kwargs", [{"action_budget": 0}, {"move_step_budget": -5}, {"move_step_budget": 2.5}])
def test_bad_budgets(kwargs):
    with pytest.raises(ValueError, match="positive integer"):
        PutInEnv(**kwargs)


def test_bad_image_size_and_render_mode():
    with pytest.raises(ValueError, match="image_size"):
        PutInEnv(image_size=(0, 256))
    with pytest.raises(ValueError, match="render_mode"):
        PutInEnv(render_mode="human")
