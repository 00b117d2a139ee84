"""Failure analysis: the first wrong move of a rollout, its cause, explanations, the figures that draw them."""

import numpy as np
import pytest

from labkit import failures, stats, viz
from labkit.env import PutInEnv
from labkit.evaluation import target_errors
from labkit.oracle import Oracle
from labkit.policy import Policy, get_config
from labkit.rollouts import Rollout, rollout


def _oracle_rollout(seed: int, spoil_step: int | None = None, offset_m: float = 0.0) -> Rollout:
    """An oracle episode at 32x64 whose move ``spoil_step`` is shifted by ``offset_m`` along x."""
    env = PutInEnv(image_size=(32, 64))
    oracle = Oracle(env, seed=seed)

    def act(history, instruction):
        action = oracle.act(history[-1])
        if spoil_step is not None and len(history) - 1 == spoil_step:
            action = dict(action, pos=(action["pos"] + np.array([offset_m, 0.0, 0.0])).astype(np.float32))
        return action

    result = rollout(env, act, seed, max_actions=4)
    env.close()
    return result


def test_an_oracle_episode_has_no_wrong_move():
    assert failures.first_wrong_move(_oracle_rollout(3)) is None
    assert failures.wrong_move_cause(None).startswith("no wrong move")


def test_the_first_wrong_move_is_found_and_measured():
    spoiled = _oracle_rollout(3, spoil_step=0, offset_m=0.08)
    move = failures.first_wrong_move(spoiled)
    assert move["step"] == 0 and move["error_mm"] == pytest.approx(80, abs=8)  # the oracle's noise is 3 mm
    assert move["for"] == spoiled.instruction.split(" into ")[0].removeprefix("put the ")
    assert isinstance(failures.wrong_move_cause(move), str)


def test_a_rollout_of_another_scene_is_refused():
    other = _oracle_rollout(3)
    other.instruction = "put the red block into the green bowl"
    other.seed = 4
    with pytest.raises(ValueError, match="not this rollout's scene"):
        failures.first_wrong_move(other)


def test_causes_read_the_move():
    base = {"step": 0, "for": "red star", "error_mm": 80.0, "nearest": "red star", "nearest_mm": 70.0,
            "midpoint_mm": {"blue star": 10.0}}
    assert failures.wrong_move_cause(base).startswith("split between look-alikes")
    assert failures.wrong_move_cause(dict(base, midpoint_mm={})) == "went to no item (lost)"  # 70 mm from all
    near = dict(base, nearest_mm=25.0, error_mm=30.0)
    assert failures.wrong_move_cause(dict(near, midpoint_mm={})).startswith("imprecise")
    assert failures.wrong_move_cause(dict(near, nearest="blue star", midpoint_mm={"blue star": 60.0})) == \
        "went for a look-alike"
    assert failures.wrong_move_cause(dict(near, nearest="pink pan", midpoint_mm={})) == "went for another item"
    assert failures.scene_lookalikes(("red", "star"), [("red", "star"), ("blue", "star"), ("red", "block"),
                                                         ("cyan", "round")]) == [("blue", "star"), ("red", "block")]


def test_explanations_and_their_figures():
    policy = Policy(get_config("ours", image_size=(16, 32), observation_size=(32, 64))).eval()
    env = PutInEnv(image_size=(32, 64))
    result = rollout(env, policy.act, 3, max_actions=2)
    env.close()
    explanations = failures.explain_rollout(policy, result)
    assert len(explanations) == 2
    k = policy.config.keypoints
    assert explanations[0]["keypoints"]["top"].shape == (k, 2)
    assert np.allclose(explanations[0]["weights"]["front"].sum(axis=1), 1.0, atol=1e-5)
    assert viz.keypoint_overlay(result.observations[0], explanations[0]).axes
    assert viz.explained_rollout(result, explanations).axes
    with pytest.raises(ValueError, match="one explanation per action"):
        viz.explained_rollout(result, explanations[:1])
    with pytest.raises(ValueError, match="no language keypoints"):
        Policy(get_config("paper", image_size=(16, 32), observation_size=(32, 64))).explain(result.observations[:1],
                                                                                             result.instruction)


def test_world_points_land_on_their_masks():
    """The camera projection puts an item's base near its mask in the top view."""
    from labkit.catalog import semantic_id

    env = PutInEnv(image_size=(64, 128))
    obs, _ = env.reset(seed=3)
    for item in env.items:
        (row, col), = viz.world_to_pixels(env.item_pose(item)[0][None], "top", (64, 128))
        rows, cols = np.nonzero(obs["seg_top"] == semantic_id(item))
        assert abs(row - rows.mean()) < 3 and abs(col - cols.mean()) < 3, item
    env.close()
    with pytest.raises(ValueError, match="view must be one of"):
        viz.world_to_pixels(np.zeros((1, 3)), "side", (64, 128))


def test_target_errors_of_the_oracle_are_its_noise():
    class OraclePolicy:  # the oracle behind the policy interface target_errors uses
        config = get_config("ours", observation_size=(32, 64))

        def __init__(self):
            self.env = None

        def act(self, history, instruction):
            return self.oracle.act(history[-1])

    import labkit.evaluation as evaluation

    real = evaluation.PutInEnv

    class Env(real):  # the oracle needs the env target_errors builds: attach it on reset
        def reset(self, *, seed=None, options=None):
            result = super().reset(seed=seed, options=options)
            stand_in.oracle = Oracle(self, seed=seed)
            return result

    stand_in = OraclePolicy()
    evaluation.PutInEnv = Env
    try:
        errors = target_errors(stand_in, episodes=2, seed=5)
    finally:
        evaluation.PutInEnv = real
    assert errors.shape == (2, 4) and np.nanmax(errors) < 20  # 3 mm noise per axis


def test_expected_best_flatters_a_constant_policy():
    assert stats.expected_best(0.5, 1, 40) == pytest.approx(0.5, abs=0.01)
    assert stats.expected_best(0.5, 45, 40) > 0.6
    with pytest.raises(ValueError, match="0 <= p <= 1"):
        stats.expected_best(1.5, 3, 40)
