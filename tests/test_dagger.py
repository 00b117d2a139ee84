"""DAgger (labkit.dagger): the state-reading expert, the larger action budget, learner
rollouts and their aggregation, the resumable comparison and the ``dagger`` command, at toy scale."""

from __future__ import annotations

import dataclasses
import inspect
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import labkit.dagger as dagger
from labkit.argcheck import SettingError
from labkit.course.checks.dagger import guarded_loop
from labkit.dagger import (DAGGER_ACTION_BUDGET, PUT_DOWN, DaggerSettingsError, Settings, expert_action, expert_step,
                           first_grasp_missed, learner_rollout, recovery)
from labkit.dataset import DemoDataset
from labkit.env import DEFAULT_ACTION_BUDGET, DOWN_QUAT_XYZW, PutInEnv
from labkit.oracle import ACTIONS_PER_EPISODE, Oracle, run_episode, waypoint
from labkit.rollouts import Rollout, rollout
from labkit.training import Recipe
import dagger_loops as loops  # tests/dagger_loops.py
from dagger_loops import without_times  # tests/dagger_loops.py
from interruptions import Crash, crash_after_first_save  # tests/interruptions.py
from test_training import demos  # noqa: F401 - three demonstrations at 32x64

TINY = Recipe("tiny", epochs=2, image_size=(16, 32), eval_every=0, batch_size=4, observation_size=(32, 64))
#: Budget 12: BC on 3 demonstrations; DAgger on 2 (8 labels) and 2 rounds of 2 labels each.
TINY_SCALE = Settings("tiny", budgets=(12,), rounds=2, eval_episodes=2, train_samples=48, recipe=TINY)
#: Keys of the results that are times or the machine, not outcomes.


@pytest.fixture(scope="module")
def env():
    env = PutInEnv(image_size=(16, 32))
    yield env
    env.close()


class Hover:
    """A learner that always goes to one point above the table: it never grips anything."""

    def act(self, history, instruction):
        return {"pos": np.array([0.5, 0.0, 0.2], np.float32), "rot": DOWN_QUAT_XYZW.astype(np.float32), "release": 0}


# --------------------------------------------------------------------------- the expert


@pytest.mark.parametrize("seed", range(5))
def test_expert_labels_equal_the_oracles_plan_along_an_oracle_episode(env, seed):
    oracle = Oracle(env, seed=seed)
    obs, info = env.reset(seed=seed)
    for step in range(ACTIONS_PER_EPISODE):
        target, release = waypoint(env, step)
        label = expert_action(env)
        assert expert_step(env) == step
        np.testing.assert_allclose(label["pos"], target, atol=1e-6)
        assert label["release"] == release and np.array_equal(label["rot"], DOWN_QUAT_XYZW.astype(np.float32))
        assert label["pos"].dtype == np.float32 and label["rot"].dtype == np.float32
        obs, _, _, _, info = env.step(oracle.act(obs, info))
    assert info["success"]


def missed_grasp(env, seed: int) -> None:
    """Above the object, then the press with the cup off (notebook 02's clumsy learner): the cup stays empty."""
    env.reset(seed=seed)
    for step, release in ((0, 0), (1, 1)):
        target, _ = waypoint(env, step)
        env.step({"pos": target, "rot": DOWN_QUAT_XYZW, "release": release})


@pytest.mark.parametrize("seed", [0, 3])
def test_the_expert_recovers_from_a_missed_grasp_and_the_larger_budget_lets_it(env, seed):
    missed_grasp(env, seed)
    assert env.holding is None and expert_step(env) == 1  # down onto it, again
    done, info = False, None
    while not done:
        _, _, terminated, truncated, info = env.step(expert_action(env))
        done = terminated or truncated
    assert info["success"] and ACTIONS_PER_EPISODE < info["actions"] <= DAGGER_ACTION_BUDGET
    # the oracle's four actions leave no room for it: the same first two moves, then the expert, stopped at four
    def act(history, instruction):
        t = len(history) - 1
        if t < 2:
            return {"pos": waypoint(env, t)[0], "rot": DOWN_QUAT_XYZW, "release": int(t == 1)}
        return expert_action(env)

    assert not rollout(env, act, seed, max_actions=ACTIONS_PER_EPISODE).success


@pytest.mark.parametrize("seed", [0, 5])
@pytest.mark.parametrize("aside_m", [0.03, 0.08])
def test_the_expert_descends_from_a_hover_beside_the_point_and_succeeds(env, seed, aside_m):
    """A learner that stops beside the object (or the container) at the approach height is told to go down
    onto the right point, not to hover again; hovering farther aside than high, or far above, it is told to go above."""
    env.reset(seed=seed)
    target, _ = waypoint(env, 0)
    env.step({"pos": target + [aside_m, 0.0, 0.0], "rot": DOWN_QUAT_XYZW, "release": 0})
    assert env.holding is None and expert_step(env) == 1
    env.step(expert_action(env))
    assert env.holding == env.instruction.pick and expert_step(env) == 2
    target, _ = waypoint(env, 2)
    env.step({"pos": target + [0.0, aside_m, 0.0], "rot": DOWN_QUAT_XYZW, "release": 0})
    assert expert_step(env) == 3
    _, _, terminated, _, info = env.step(expert_action(env))
    assert terminated and info["success"]
    env.reset(seed=seed)
    target, _ = waypoint(env, 0)
    for off in ([0.2, 0.0, 0.0], [0.05, 0.0, 0.2]):  # farther aside than above it; aside and above the band
        env.step({"pos": target + off, "rot": DOWN_QUAT_XYZW, "release": 0})
        assert expert_step(env) == 0, off


def test_the_expert_puts_a_wrong_item_down(env):
    env.reset(seed=1)
    distractor = env.items[2]
    above = env.grasp_point(distractor) + [0.0, 0.0, 0.1]
    env.step({"pos": above, "rot": DOWN_QUAT_XYZW, "release": 0})
    env.step({"pos": env.grasp_point(distractor) - [0.0, 0.0, 0.04], "rot": DOWN_QUAT_XYZW, "release": 0})
    assert env.holding == distractor and expert_step(env) == PUT_DOWN
    action = expert_action(env)
    assert action["release"] == 1
    env.step(action)
    assert env.holding is None and expert_step(env) in (0, 1)


def notebook_02_expert():
    """``my_expert_action(env)``, the answer of notebook 02's homework (solutions/), as a function."""
    import nbformat

    import labkit.oracle as oracle

    nb = nbformat.read(Path(__file__).resolve().parents[1] / "solutions" / "02_the_oracle.ipynb", as_version=4)
    (source,) = [c.source for c in nb.cells if c.cell_type == "code" and "def my_expert_action" in c.source]
    scope = {"np": np, "oracle": oracle}
    exec(source, scope)  # the answer cell defines the function and nothing else
    return scope["my_expert_action"]


def test_the_expert_answers_as_notebook_02s_homework_does(env):
    """02's answer (the footprint-radius rule) is labkit's expert on the oracle's states and after a missed grasp;
    labkit's adds the hover beside the point and putting a wrong item down."""
    answer, states = notebook_02_expert(), 0
    for seed in range(3):
        oracle = Oracle(env, seed=seed)
        obs, info = env.reset(seed=seed)
        for _ in range(ACTIONS_PER_EPISODE):
            target, release = answer(env)
            ours, our_release = dagger.expert_waypoint(env)
            np.testing.assert_allclose(ours, target, atol=1e-9)
            assert our_release == release
            states += 1
            obs, _, _, _, info = env.step(oracle.act(obs, info))
    missed_grasp(env, 0)
    np.testing.assert_allclose(dagger.expert_waypoint(env)[0], answer(env)[0], atol=1e-9)
    assert states == 3 * ACTIONS_PER_EPISODE


def test_the_default_budget_and_the_demonstrations_are_unchanged(demos):  # noqa: F811
    assert inspect.signature(PutInEnv).parameters["action_budget"].default == DEFAULT_ACTION_BUDGET
    assert DEFAULT_ACTION_BUDGET == DAGGER_ACTION_BUDGET == 8
    assert ACTIONS_PER_EPISODE == 4
    env = PutInEnv(image_size=(16, 32))
    _, actions, infos = run_episode(env, seed=0)
    env.close()
    assert len(actions) == ACTIONS_PER_EPISODE and infos[-1]["success"]
    data = DemoDataset(demos)
    assert len(data) == ACTIONS_PER_EPISODE * data.episodes and data.meta["settings"]["action_budget"] == 8


# --------------------------------------------------------------------------- learner rollouts and aggregation


def test_a_learner_rollout_labels_every_visited_state(tmp_path):
    env = dagger.dagger_env(TINY_SCALE.task, (32, 64))
    r = learner_rollout(env, Hover(), seed=4_000_000)
    assert len(r.actions) == DAGGER_ACTION_BUDGET == len(r.labels) == r.labelled == len(r.moves) and not r.success
    assert len(r.observations) == len(r.actions) + 1 and not any(r.expert_acted) and r.beta == 0.0
    assert first_grasp_missed(r)
    # each label is the expert's answer in the state the learner was in
    env.reset(seed=r.seed)
    for action, label in zip(r.actions, r.labels):
        replayed = expert_action(env)
        np.testing.assert_array_equal(replayed["pos"], label["pos"])
        assert replayed["release"] == label["release"]
        env.step(action)
    env.reset(seed=r.seed)
    for action, move in zip(r.actions, r.moves):  # and each move is the expert's step there
        assert expert_step(env) == move
        env.step(action)
    back = Rollout.load(r.save(tmp_path / "e.npz"))  # one file format: a saved rollout with the expert's arrays
    assert back.labelled == r.labelled and back.moves == r.moves and back.expert_acted == r.expert_acted
    for a, b in zip(back.labels, r.labels):
        np.testing.assert_array_equal(a["pos"], b["pos"])
    np.testing.assert_array_equal(back.observations[-1]["rgb_top"], r.observations[-1]["rgb_top"])
    cut = r.first_labels(3)  # a round's quota may end inside an episode: its first labels count
    assert cut.labelled == 3 and len(cut.actions) == len(r.actions) and Rollout.load(cut.save(tmp_path / "c.npz")).labelled == 3
    # beta = 1: the expert acts at every step and succeeds within the oracle's four actions
    expert = learner_rollout(env, Hover(), seed=4_000_001, beta=1.0)
    assert all(expert.expert_acted) and expert.success and len(expert.actions) == ACTIONS_PER_EPISODE
    env.close()
    with pytest.raises(SettingError, match=r"beta .* must be a number in \[0, 1\]"):
        learner_rollout(env, Hover(), seed=0, beta=1.5)
    with pytest.raises(SettingError, match="give rollout an expert"):
        rollout(env, Hover().act, 0, beta=0.5)
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(ValueError, match="not a readable labkit rollout"):
        Rollout.load(tmp_path / "junk.npz")


def test_a_learner_episode_file_of_labkit_0_7_reads_as_a_labelled_rollout(tmp_path):
    """0.7's LearnerEpisode.save wrote a label for every state, ``labelled`` (how many count) and its bookkeeping."""
    env = dagger.dagger_env(TINY_SCALE.task, (32, 64))
    r = learner_rollout(env, Hover(), seed=4_000_000)
    env.close()
    with np.load(r.save(tmp_path / "e.npz")) as data:
        arrays = {k: data[k] for k in data.files}
    arrays.update(labelled=np.array(5, np.int64), round=np.array(1, np.int64),
                  action_budget=np.array(DAGGER_ACTION_BUDGET, np.int64), seconds=np.array(1.5))
    np.savez(tmp_path / "old.npz", **arrays)
    old = Rollout.load(tmp_path / "old.npz")
    assert old.labelled == 5 and old.moves == r.moves[:5] and len(old.expert_acted) == len(old.actions)


def test_aggregation_grows_the_data_by_the_labelled_states(demos):  # noqa: F811
    data = DemoDataset(demos)
    env = dagger.dagger_env(TINY_SCALE.task, data.image_size)
    first, second = (learner_rollout(env, Hover(), seed=s) for s in (4_000_000, 4_000_001))
    env.close()
    second = second.first_labels(3)  # the episode that fills a round's quota counts its first labels only
    only = data.aggregate(2, frames=4)
    both = data.aggregate(2, [first, second], frames=4, repeat=2)
    assert only.labels == 2 * ACTIONS_PER_EPISODE and len(only) == only.labels
    assert both.labels == only.labels + first.labelled + 3 and len(both) == 2 * both.labels
    assert both.episodes == 4 and both.instructions[2:] == [first.instruction, second.instruction]
    assert both.tag["digest"] != only.tag["digest"] and both.meta["settings"]["dagger_data"]["labels"] == both.labels
    # the demonstrations' transitions are DemoDataset's, the learner's carry the expert's labels and their own frames
    plain = data.with_frames(4).batch(np.arange(8))
    mixed = both.batch(np.arange(8))
    for key in plain:
        assert torch.equal(plain[key], mixed[key]), key
    t = 5  # the learner's sixth state: frames 2..5 of its own episode
    row = only.labels + t
    batch = both.batch(np.array([row, row + both.labels]))  # a repeat is the same transition
    assert torch.equal(batch["rgb_top"][0], batch["rgb_top"][1])
    for k, frame in enumerate(range(t - 3, t + 1)):
        assert np.array_equal(batch["rgb_top"][0, k].numpy(), first.observations[frame]["rgb_top"])
    np.testing.assert_array_equal(batch["pos"][0].numpy(), first.labels[t]["pos"])
    assert int(batch["episode"][0]) == 2 and both[row]["instruction"] == first.instruction
    start = both.batch(np.array([only.labels]))  # the learner's first state repeats its first frame
    assert all(np.array_equal(start["rgb_top"][0, k].numpy(), first.observations[0]["rgb_top"]) for k in range(4))
    assert both.with_frames(1).batch(np.array([row]))["rgb_top"].shape[1] == 1
    assert len(data) == data.labels == ACTIONS_PER_EPISODE * data.episodes  # the folder's dataset is unchanged
    with pytest.raises(ValueError, match="episodes have different lengths"):
        both.actions_by_step()
    observations, actions = both.episode(2)
    assert len(observations) == len(actions) == first.labelled
    with pytest.raises(SettingError, match="at least one demonstration or learner episode"):
        data.aggregate(0)
    with pytest.raises(TypeError, match="without expert labels"):
        data.aggregate(1, [Rollout(first.instruction, 0, first.observations, first.actions, False)])


def test_first_grasp_missed_and_recovery():
    text = "put the red block into the green bowl"

    def made(holding_after_grasp, success, actions=4):
        infos = [{"holding": None}, {"holding": None}, {"holding": holding_after_grasp}] + [{}] * (actions - 2)
        return Rollout(text, 0, [{}] * (actions + 1), [{}] * actions, success, None, infos)

    held, missed, recovered = made("red block", True), made(None, False, 8), made(None, True, 6)
    wrong = made("blue star", False)
    assert [first_grasp_missed(r) for r in (held, missed, recovered, wrong)] == [False, True, True, True]
    out = recovery([held, missed, recovered, wrong])
    assert out["missed"] == 3 and out["recovered"] == 1 and out["rate"] == pytest.approx(1 / 3)
    assert out["recovered_seeds"] == [0]
    assert 0 <= out["interval"][0] < 1 / 3 < out["interval"][1]
    assert recovery([held])["rate"] is None


def test_moves_by_step_count_the_states_no_demonstration_shows(tmp_path):
    env = dagger.dagger_env(TINY_SCALE.task, (32, 64))
    hover = learner_rollout(env, Hover(), seed=4_000_000)
    expert = learner_rollout(env, Hover(), seed=4_000_001, beta=1.0)
    env.close()
    counts = dagger.moves_by_step([hover, expert])
    assert counts.shape == (DAGGER_ACTION_BUDGET, len(dagger.EXPERT_STEP_NAMES))
    assert counts.sum() == hover.labelled + expert.labelled
    assert [int(counts[t].sum()) for t in range(DAGGER_ACTION_BUDGET)] == [2, 2, 2, 2, 1, 1, 1, 1]
    assert all(counts[t, t] >= 1 for t in range(ACTIONS_PER_EPISODE))  # the expert's own episode is on the plan
    assert counts[1:, 0].sum() == DAGGER_ACTION_BUDGET - 1  # the hovering learner is told "above the object" again
    demos = dagger.oracle_moves_by_step(5)
    assert demos.sum() == 5 * ACTIONS_PER_EPISODE and dagger.off_plan_share(demos) == 0.0
    assert dagger.off_plan_share(counts) == pytest.approx((DAGGER_ACTION_BUDGET - 1) / counts.sum())
    # a file saved before the moves were kept reads as moves not recorded, and is not counted as any move
    path = hover.save(tmp_path / "old.npz")
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files if k != "expert_move"}
    np.savez(path, **arrays)
    old = Rollout.load(path)
    assert old.moves == [dagger.MOVE_NOT_RECORDED] * len(old.labels)
    with pytest.raises(ValueError, match="without its expert moves: roll it out again"):
        dagger.moves_by_step([old])
    with pytest.raises(ValueError, match="no states counted"):
        dagger.off_plan_share(np.zeros((2, 2)))


def test_the_dagger_loop_rolls_out_the_latest_policy_and_aggregates_every_round():
    calls = []

    def roll_out(policy, r):
        calls.append(("roll_out", policy, r))
        return [f"e{r}a", f"e{r}b"]

    def retrain(episodes, r):
        calls.append(("retrain", tuple(episodes), r))
        return f"p{r}"

    assert dagger.dagger_loop("p0", 3, roll_out, retrain) == ["p0", "p1", "p2", "p3"]
    assert calls == [("roll_out", "p0", 1), ("retrain", ("e1a", "e1b"), 1),
                     ("roll_out", "p1", 2), ("retrain", ("e1a", "e1b", "e2a", "e2b"), 2),
                     ("roll_out", "p2", 3), ("retrain", ("e1a", "e1b", "e2a", "e2b", "e3a", "e3b"), 3)]
    assert dagger.dagger_loop("p0", 0, roll_out, retrain) == ["p0"]


# --------------------------------------------------------------------------- settings


@pytest.mark.parametrize("change, says", [
    ({"budgets": (10,)}, "each budget must be a multiple of 4"),
    ({"budgets": ()}, "budgets must be a non-empty sequence"),
    ({"budgets": (12, 12)}, "different label counts"),
    ({"budgets": (8,), "rounds": 5}, "leaves 4 label(s) for 5 DAgger round(s)"),
    ({"rounds": 0}, "rounds must be an integer from 1 to 99"),
    ({"demo_share": 1.0}, "labels) must be a number in (0, 1), got 1.0"),
    ({"beta": float("nan")}, "in round 1) must be a number in [0, 1], got nan"),
    ({"eval_episodes": 0}, "eval_episodes must be an integer from 1"),
    ({"train_samples": 0}, "train_samples"),
    ({"config": "nope"}, "nope"),
    ({"distractors": 9}, "n_distractors must be an integer from 0 to 4"),
])
def test_bad_scales_are_refused_saying_what_is_valid(change, says):
    with pytest.raises(ValueError) as error:
        dataclasses.replace(TINY_SCALE, **change)
    assert says in str(error.value)


def test_the_scales_plan_equal_labels():
    for scale in (dagger.CLI_SCALE, dagger.NOTEBOOK_SCALE, TINY_SCALE):
        for budget in scale.budgets:
            demos, quotas = scale.plan(budget)
            assert ACTIONS_PER_EPISODE * demos + sum(quotas) == budget and len(quotas) == scale.rounds
            assert min(quotas) >= 1 and max(quotas) - min(quotas) <= 1
    assert dagger.NOTEBOOK_SCALE.recipe == dagger.CLI_SCALE.recipe == "notebook"


# --------------------------------------------------------------------------- the comparison, resumed


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("dagger") / "run"
    results = folder.parent / "dagger.json"
    table = dagger.compare(folder, TINY_SCALE, results=results, device="cpu")
    return folder, results, table


def test_the_results_file(run):
    folder, path, table = run
    stored = dagger.load_results(path)
    assert stored == json.loads(json.dumps(table))
    assert stored["action_budget"] == DAGGER_ACTION_BUDGET and stored["test_seed"] == dagger.TEST_SEED
    assert stored["settings"]["budgets"] == [12] and stored["settings"]["rounds"] == 2
    (row,) = stored["budgets"]
    bc, dg = row["bc"], row["dagger"]
    assert row["labels"] == bc["labels"] == dg["labels"] == 12 and bc["demos"] == 3 and dg["demos"] == 2
    assert row["difference"] == pytest.approx(dg["success_rate"] - bc["success_rate"])
    for method in (bc, dg):
        assert method["episodes"] == TINY_SCALE.eval_episodes and 0 <= method["successes"] <= method["episodes"]
        low, high = method["interval"]
        assert 0 <= low <= method["success_rate"] <= high <= 1
        assert set(method["recovery"]) == {"missed", "recovered", "rate", "interval", "recovered_seeds"}
        seeds = method["recovery"]["recovered_seeds"]
        assert len(seeds) == method["recovery"]["recovered"] and all(dagger.TEST_SEED <= s for s in seeds)
    rounds = dg["rounds"]
    assert [r["round"] for r in rounds] == [0, 1, 2] and [r["labels"] for r in rounds] == [8, 10, 12]
    assert all({"success_rate", "interval", "recovery", "labels", "train_s", "rollout_s", "eval_s"} <= set(r)
               for r in rounds)
    assert all(r["test_seeds"] == bc["test_seeds"] for r in rounds)  # every policy on the same held-out seeds
    assert dg["learner_episodes"] == sum(r["learner_episodes"] for r in rounds) >= 2
    # each round trained on the demonstrations and every labelled state so far
    history = json.loads((folder / "dagger" / "budget_00012" / "round_02" / "train" / "history.json").read_text())
    assert history["settings"]["data"]["settings"]["dagger_data"]["labels"] == 12
    assert "| 12 | 3 |" in dagger.format_results(stored)


def test_an_interrupted_comparison_continues_to_the_same_results(run, tmp_path, monkeypatch):
    whole_folder, _, whole = run
    cut = tmp_path / "cut"
    with crash_after_first_save(monkeypatch):  # killed in its first training run, after one epoch
        dagger.compare(cut, TINY_SCALE, device="cpu")
    real, calls = dagger.learner_rollout, []

    def crash_on_the_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise Crash
        return real(*args, **kwargs)

    monkeypatch.setattr(dagger, "learner_rollout", crash_on_the_second)
    with pytest.raises(Crash):  # killed again, in a later round's rollouts
        dagger.compare(cut, TINY_SCALE, device="cpu")
    monkeypatch.setattr(dagger, "learner_rollout", real)
    state = json.loads((cut / "state.json").read_text())
    assert state["bc"] and len(state["dagger"]["12"]["rounds"]) < 2
    resumed = dagger.compare(cut, TINY_SCALE, device="cpu")
    assert without_times(resumed) == without_times(whole)
    last = "dagger/budget_00012/round_02/train/last.pt"
    a, b = (torch.load(f / last, weights_only=True)["state_dict"] for f in (whole_folder, cut))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_comparison_one_policy_a_call_ends_with_the_same_results(run, tmp_path):
    """Notebook 09 trains one policy a cell: calls with trainings=1 stop after each new policy, then finish alike."""
    _, _, whole = run
    stepped = tmp_path / "stepped"
    trained = []
    for _ in range(3):  # BC on 3 demonstrations, round 0 (BC on 2), round 1; round 2 is left for the last call
        assert dagger.compare(stepped, TINY_SCALE, device="cpu", trainings=1) is None
        state = json.loads((stepped / "state.json").read_text())
        trained.append(len(state["bc"]) + len(state["dagger"].get("12", {}).get("rounds", [])))
    assert trained == [1, 2, 3]
    assert without_times(dagger.compare(stepped, TINY_SCALE, device="cpu")) == without_times(whole)
    assert without_times(dagger.compare(stepped, TINY_SCALE, device="cpu", trainings=0)) == without_times(whole)


def wrong_loops():
    """DAgger loops a student might write (tests/dagger_loops.py), each with what labkit's comparison says of it."""
    return [(loops.policy_zero_every_round, "rolls out the latest policy, round 1's"),
            (loops.latest_round_only, "trains on every learner episode of rounds 1 to 2"),
            (loops.rounds_from_zero, "rolled out round 0: valid are rounds 1 to 2"),
            (loops.no_round_zero, "return the policies of rounds 0 to 2")]


@pytest.mark.parametrize("loop, says", wrong_loops(), ids=lambda v: getattr(v, "__name__", "says"))
def test_a_wrong_loop_is_refused_and_leaves_the_folder_as_it_was(run, tmp_path, loop, says):
    import shutil

    folder, _, whole = run
    copy = tmp_path / "run"
    shutil.copytree(folder, copy)
    before = contents(copy)
    with pytest.raises(SettingError, match=says):
        dagger.compare(copy, TINY_SCALE, device="cpu", loop=guarded_loop(loop))
    assert contents(copy) == before
    # labkit's loop (or a right answer) on the same finished folder reads it all back, training nothing
    assert without_times(dagger.compare(copy, TINY_SCALE, device="cpu", loop=dagger.dagger_loop)) == without_times(whole)
    assert contents(copy) == before


def test_the_policies_and_episodes_of_a_run_are_found(run):
    folder, _, table = run
    (row,) = table["budgets"]
    assert dagger.policy_folder(folder, TINY_SCALE, 12, "bc") == folder / "bc" / "demos_00003"
    assert dagger.policy_folder(folder, TINY_SCALE, 12, "dagger", 0) == folder / "bc" / "demos_00002"
    last = dagger.policy_folder(folder, TINY_SCALE, 12)
    assert last == folder / "dagger" / "budget_00012" / "round_02" / "train" and (last / "last.pt").exists()
    episodes = dagger.round_episodes(folder, 12, 1)
    assert len(episodes) == row["dagger"]["rounds"][1]["learner_episodes"]
    assert all(dagger.ROLLOUT_SEED + dagger.ROUND_SEED_STRIDE <= e.seed < dagger.ROLLOUT_SEED + 2 * dagger.ROUND_SEED_STRIDE
               for e in episodes)  # round 1's seeds
    with pytest.raises(SettingError, match="method must be 'bc' or 'dagger'"):
        dagger.policy_folder(folder, TINY_SCALE, 12, "dagr")
    with pytest.raises(ValueError, match="round must be an integer from 0 to 2"):
        dagger.policy_folder(folder, TINY_SCALE, 12, "dagger", 3)
    with pytest.raises(FileNotFoundError, match="no learner episodes"):
        dagger.round_episodes(folder, 12, 3)


def contents(folder: Path) -> dict[str, bytes]:
    """Every file's bytes: a wrong loop may touch the folder's files (a run rewrites what it read), never change them."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def listing(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(folder.rglob("*"))}


def test_a_folder_of_other_settings_is_refused_untouched(run, tmp_path):
    folder, _, _ = run
    before = listing(folder)
    with pytest.raises(DaggerSettingsError, match=r"other settings \(beta differ\)"):
        dagger.compare(folder, dataclasses.replace(TINY_SCALE, beta=0.5), device="cpu")
    with pytest.raises(DaggerSettingsError, match="rounds"):
        dagger.compare(folder, dataclasses.replace(TINY_SCALE, rounds=1), device="cpu")
    assert listing(folder) == before
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not a DAgger folder"):
        dagger.compare(tmp_path / "other", TINY_SCALE, device="cpu")
    with pytest.raises(ValueError, match="workers must be an integer from 1"):
        dagger.compare(tmp_path / "new", TINY_SCALE, workers=0, device="cpu")
    assert not (tmp_path / "new").exists()


# --------------------------------------------------------------------------- the command


class WorkStarted(Exception):
    """The command got past its checks to its work."""


def refused(argv, says, capsys, folder: Path) -> None:
    from labkit.__main__ import main

    before = listing(folder)
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as stop:
        code = stop.code
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if not line.startswith("device: ")]
    assert code == 2, (code, err)
    assert len(lines) == 1 and "error" in lines[0] and says in lines[0], err
    assert "Traceback" not in err + out
    assert listing(folder) == before, "a refused command wrote something"


@pytest.fixture()
def no_work(monkeypatch):
    def work(*args, **kwargs):
        raise WorkStarted

    monkeypatch.setattr(dagger, "compare", work)


def base(tmp_path: Path) -> list[str]:
    return ["dagger", "--out", str(tmp_path / "out"), "--results", str(tmp_path / "r.json"), "--device", "cpu"]


def test_the_base_command_reaches_its_work(tmp_path, no_work):
    from labkit.__main__ import main

    with pytest.raises(WorkStarted):
        main(base(tmp_path))
    with pytest.raises(WorkStarted):
        main(base(tmp_path) + ["--scale", "notebook", "--budgets", "40,80", "--rounds", "2", "--beta", "0.5"])


@pytest.mark.parametrize("extra, says", [
    (["--budgets", "10"], "each budget must be a multiple of 4"),
    (["--budgets", "80,,160"], "budgets are comma-separated whole numbers"),
    (["--budgets", "eighty"], "budgets are comma-separated whole numbers"),
    (["--budgets", "8", "--rounds", "5"], "leaves 4 label(s) for 5 DAgger round(s)"),
    (["--rounds", "0"], "must be a positive integer"),
    (["--rounds", "500"], "rounds must be an integer from 1 to 99"),
    (["--demo-share", "1.5"], "demo_share"),
    (["--demo-share", "half"], "must be a number"),
    (["--beta", "-0.1"], "beta"),
    (["--eval-episodes", "0"], "must be a positive integer"),
    (["--train-samples", "1.5"], "must be a positive integer"),
    (["--distractors", "9"], "must be an integer from 0 to 4"),
    (["--seed", "-1"], "must be an integer from 0 to 2**64 - 1"),
    (["--workers", "1000000"], "workers must be an integer from 1"),
    (["--config", "nope"], "invalid choice"),
    (["--scale", "huge"], "invalid choice"),
])
def test_bad_settings_are_refused_before_any_work(extra, says, tmp_path, capsys, no_work):
    refused(base(tmp_path) + extra, says, capsys, tmp_path)


def test_bad_paths_are_refused(tmp_path, capsys, no_work):
    (tmp_path / "a_file").write_text("x")
    refused(["dagger", "--out", str(tmp_path / "a_file"), "--results", str(tmp_path / "r.json")],
            "must be a writable folder, or one that can be created", capsys, tmp_path)
    refused(base(tmp_path)[:3] + ["--results", str(tmp_path / "missing" / "r.json")],
            "must be a file path in an existing, writable folder", capsys, tmp_path)
    refused(["dagger", "--results", str(tmp_path / "r.json")], "--out", capsys, tmp_path)


def test_the_command_continues_a_finished_run_and_writes_its_results(run, tmp_path, capsys, monkeypatch):
    from labkit.__main__ import main

    folder, _, table = run
    monkeypatch.setitem(dagger.SCALES, "cli", TINY_SCALE)  # the command's default scale, at toy size
    out = tmp_path / "dagger.json"
    assert main(["dagger", "--out", str(folder), "--results", str(out), "--device", "cpu"]) == 0
    printed = capsys.readouterr().out
    assert "| labels | BC: demos |" in printed and f"results: {out}" in printed
    assert without_times(dagger.load_results(out)) == without_times(json.loads(json.dumps(table)))
    refused(["dagger", "--out", str(folder), "--results", str(out), "--device", "cpu", "--beta", "0.5"],
            "other settings (beta differ)", capsys, tmp_path)


def test_the_settings_old_name_warns_and_is_the_new_class():
    with pytest.warns(DeprecationWarning, match="use labkit.dagger.Settings"):
        assert dagger.Scale is Settings
    with pytest.raises(AttributeError, match="no attribute 'AggregatedDataset'"):
        dagger.AggregatedDataset  # noqa: B018 - gone: DemoDataset.aggregate


def _method(successes: int, interval: tuple[float, float], rounds: list[int] | None = None, demos: int = 20,
            labels: int = 80) -> dict:
    entry = {"success_rate": successes / 20, "successes": successes, "episodes": 20, "interval": list(interval),
             "recovery": {"rate": None, "recovered": 0, "missed": 0}, "demos": demos, "labels": labels}
    if rounds is not None:
        entry["rounds"] = [{"round": r, "successes": k, "episodes": 20} for r, k in enumerate(rounds)]
    return entry


@pytest.mark.parametrize("bc, dg, said", [
    ((18, (0.7, 0.97)), (2, (0.03, 0.3), [4, 2, 2]), ["BC beat DAgger by 80 points", "did worse than its round 0", "4/20 -> 2/20"]),
    ((2, (0.03, 0.3)), (18, (0.7, 0.97), [3, 9, 18]), ["DAgger beat BC by 80 points", "took DAgger from 3/20 at round 0", "to 18/20"]),
    ((2, (0.03, 0.3)), (4, (0.06, 0.4), [4, 1, 4]), ["DAgger is ahead by 10 points, but the intervals overlap",
                                                     "left DAgger where its round 0", "comes from its demonstrations"]),
    ((5, (0.1, 0.47)), (5, (0.1, 0.47), [5]), ["they tied", "no learner label was used"]),
])
def test_the_conclusion_says_what_the_rounds_did(bc, dg, said):
    """Every outcome gets its sentence, and a lead that round 0 already had is not credited to the learner's labels."""
    results = {"budgets": [{"labels": 80, "bc": _method(*bc, demos=20), "dagger": _method(*dg, demos=10)}]}
    text = dagger.conclusion(results)
    for part in said:
        assert part in text, text
