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
    assert failures.wrong_move_cause(move) in failures.CAUSES and move["for"] in move["items"]
    assert move["went_xy_m"] == pytest.approx(np.asarray(spoiled.actions[0]["pos"][:2], float).tolist())


def test_a_rollout_of_another_scene_is_refused():
    other = _oracle_rollout(3)
    other.instruction = "put the red block into the green bowl"
    other.seed = 4
    with pytest.raises(ValueError, match="not this rollout's scene"):
        failures.first_wrong_move(other)


#: A constructed scene on the table (centres in metres, footprint radii as the assets give them).
BOX, BLOCK, STAR, OTHER_STAR = (0.0, 0.0), (0.2, 0.0), (0.0, 0.2), (0.2, 0.2)
SCENE = {"green box": (BOX, 0.096), "red block": (BLOCK, 0.029), "red star": (STAR, 0.03),
         "blue star": (OTHER_STAR, 0.03)}
REACH_M, TOLERANCE_M = failures.FOOTPRINT_REACH_M, failures.WRONG_MOVE_TOLERANCE_M


def _cause(went, aim="green box", target=None, lookalikes=()):
    target = SCENE[aim][0] if target is None else target
    return failures.move_cause(went, target, aim, SCENE, lookalikes)


def test_the_issue_s_move_44_mm_off_the_right_box_is_imprecise_not_lost():
    assert _cause((0.044, 0.0)) == failures.CAUSE_IMPRECISE  # over the box (96 mm to its rim)
    assert _cause((0.096 + REACH_M - 0.001, 0.0)) == failures.CAUSE_IMPRECISE  # just within reach of its rim
    assert _cause((-(0.096 + REACH_M + 0.001), 0.0)) == failures.CAUSE_LOST  # just beyond it, nothing else near


def test_each_cause_at_its_threshold():
    assert _cause((TOLERANCE_M, 0.0)) == failures.CAUSE_NONE  # on the tolerance: not wrong
    assert _cause((TOLERANCE_M + 0.001, 0.0)) == failures.CAUSE_IMPRECISE
    # the red star's look-alike, the blue star, 200 mm away: split in the middle half between them
    quarter = failures.SPLIT_FRACTION * 0.2
    stars = {"aim": "red star", "lookalikes": ["blue star"]}
    assert _cause((0.1, 0.2 + quarter - 0.001), **stars) == _cause((0.1 + quarter - 0.001, 0.2), **stars) == \
        failures.CAUSE_SPLIT
    assert _cause((0.1 + quarter + 0.001, 0.2), **stars) == failures.CAUSE_LOOKALIKE  # 19 mm outside the blue star
    assert _cause((0.1, 0.2 + quarter + 0.001), **stars) == failures.CAUSE_LOST  # 82 mm outside both stars
    assert _cause((0.1, 0.2 - quarter - 0.001), aim="red star") == failures.CAUSE_LOST  # no look-alike: no split
    # a different item: within reach of its footprint, a look-alike or another item; beyond it, no item
    assert _cause((0.2 - 0.03 - REACH_M + 0.001, 0.2), **stars) == failures.CAUSE_LOOKALIKE
    assert _cause((0.2, 0.2), **stars) == failures.CAUSE_LOOKALIKE  # right on the blue star
    assert _cause((0.2 + 0.03 + REACH_M - 0.001, 0.2), aim="red star") == failures.CAUSE_OTHER  # not told it looks alike
    assert _cause((0.2, 0.0), **stars) == failures.CAUSE_OTHER  # on the red block: another item
    assert _cause((0.2, 0.029 + REACH_M + 0.001), **stars) == failures.CAUSE_LOST
    # the right item, beyond the tolerance of the oracle's target (here its grasp point, not its centre)
    assert _cause((0.0, 0.2), aim="red star", target=(0.0, 0.2 - TOLERANCE_M - 0.001)) == failures.CAUSE_IMPRECISE


def test_the_nearest_item_is_the_nearest_footprint_not_the_nearest_centre():
    went = (0.11, 0.0)  # 90 mm from the block's centre (61 mm outside it), 110 mm from the box's (14 mm outside)
    assert _cause(went) == failures.CAUSE_IMPRECISE
    assert _cause(went, aim="red block") == failures.CAUSE_OTHER  # went for the box


def test_causes_name_their_thresholds_and_refuse_what_they_cannot_read():
    assert len(set(failures.CAUSES)) == 6 and len({c.split(" (")[0] for c in failures.CAUSES}) == 6
    for cause in (failures.CAUSE_LOST, failures.CAUSE_LOOKALIKE, failures.CAUSE_OTHER, failures.CAUSE_IMPRECISE):
        assert f"{1000 * REACH_M:.0f} mm" in cause
    assert failures.CAUSE_LOST.startswith("went to no item") and failures.CAUSE_SPLIT.startswith("split between")
    with pytest.raises(ValueError, match="not among the items"):
        _cause((0.0, 0.0), aim="pink pan", target=(0.0, 0.0))
    with pytest.raises(ValueError, match="not other items"):
        _cause((0.1, 0.0), lookalikes=["green box"])
    with pytest.raises(ValueError, match="finite"):
        _cause((np.nan, 0.0))
    with pytest.raises(ValueError, match="wrong_move_cause reads a move of first_wrong_move"):
        failures.wrong_move_cause({"step": 0, "for": "red star", "error_mm": 80.0, "nearest": "red star",
                                   "nearest_mm": 70.0, "midpoint_mm": {}})
    assert failures.scene_lookalikes(("red", "star"), [("red", "star"), ("blue", "star"), ("red", "block"),
                                                         ("cyan", "round")]) == [("blue", "star"), ("red", "block")]


def test_a_move_record_gives_its_cause():
    move = {"step": 3, "for": "green box", "error_mm": 44.0, "nearest": "green box", "nearest_mm": 44.0,
            "outside_mm": 0.0, "midpoint_mm": {}, "went_xy_m": [0.044, 0.0], "target_xy_m": [0.0, 0.0],
            "items": {name: {"centre_xy_m": list(centre), "radius_m": radius} for name, (centre, radius) in SCENE.items()}}
    assert failures.wrong_move_cause(move) == failures.CAUSE_IMPRECISE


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


def _oracle_target_errors(spoil=None, **kwargs):
    """target_errors of the oracle behind the policy interface; ``spoil(step, action)`` may change its moves."""
    class OraclePolicy:  # the oracle behind the policy interface target_errors uses
        config = get_config("ours", observation_size=(32, 64))

        def __init__(self):
            self.env = None

        def act(self, history, instruction):
            action = self.oracle.act(history[-1])
            return action if spoil is None else spoil(len(history) - 1, action)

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
        return target_errors(stand_in, **kwargs)
    finally:
        evaluation.PutInEnv = real


def _press_short(step, action):
    """The press stopped 80 mm short (no grip), every move in x and y where the oracle's goes."""
    return dict(action, pos=(action["pos"] + np.array([0.0, 0.0, 0.08])).astype(np.float32)) if step == 1 else action


def test_target_errors_of_the_oracle_are_its_noise():
    errors = _oracle_target_errors(episodes=2, seed=5)
    assert errors.shape == (2, 4) and np.nanmax(errors) < 20  # 3 mm noise per axis
    errors, off_plan = _oracle_target_errors(episodes=2, seed=5, return_off_plan=True)
    assert not np.isnan(errors).any() and not off_plan.any()


def test_target_errors_leave_out_the_moves_made_off_the_oracle_s_plan():
    """After a missed grip the oracle would not go above the container: those moves are not measured against it."""
    errors, off_plan = _oracle_target_errors(_press_short, episodes=2, seed=5, return_off_plan=True)
    assert not np.isnan(errors[:, :2]).any() and np.nanmax(errors) < 20
    assert np.isnan(errors[:, 2:]).all() and off_plan[:, 2:].all() and not off_plan[:, :2].any()
    with pytest.raises(ValueError, match="steps"):
        _oracle_target_errors(episodes=1, steps=0)


def test_a_rollout_that_left_the_plan_without_a_wrong_move_has_none():
    """A missed grip, then a move 80 mm off "above the container": not judged against it, nor called a wrong move."""
    env = PutInEnv(image_size=(32, 64))
    oracle = Oracle(env, seed=3)

    def act(history, instruction):
        step = len(history) - 1
        action = _press_short(step, oracle.act(history[-1]))
        return dict(action, pos=(action["pos"] + np.array([0.08, 0.0, 0.0])).astype(np.float32)) if step == 2 else action

    missed = rollout(env, act, 3, max_actions=4)
    env.close()
    assert missed.infos[2]["holding"] is None and not missed.success
    assert failures.first_wrong_move(missed) is None
    assert failures.wrong_move_cause(None) == failures.CAUSE_NONE


def test_expected_best_flatters_a_constant_policy():
    assert stats.expected_best(0.5, 1, 40) == pytest.approx(0.5, abs=0.01)
    assert stats.expected_best(0.5, 45, 40) > 0.6
    with pytest.raises(ValueError, match="0 <= p <= 1"):
        stats.expected_best(1.5, 3, 40)
