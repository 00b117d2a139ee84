"""Behavioural cloning, resume, online evaluation and the train/evaluate commands, at toy scale."""

import json

import numpy as np
import pytest
import torch

from labkit.evaluation import evaluate, summary_line
from labkit.rollouts import Rollout
from labkit.checkpoints import CheckpointError, load_policy
from labkit.training import Recipe, train
from interruptions import crash_after_first_save  # tests/interruptions.py

TINY = Recipe("tiny", epochs=3, image_size=(16, 32), eval_every=0, batch_size=4)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from labkit.dataset import collect_demos

    folder = tmp_path_factory.mktemp("demos")
    collect_demos(folder, 3, seed=0, workers=1, image_size=(32, 64))
    return folder


def test_training_fits_the_demonstrations(demos):
    result = train("ours", demos, epochs=8, recipe=TINY, seed=0)
    losses = [h["loss"] for h in result.history]
    assert len(losses) == 8 and losses[-1] < 0.5 * losses[0]
    assert result.policy.config.observation_size == (32, 64)


def test_interrupted_run_resumes_to_the_same_weights(demos, tmp_path, monkeypatch):
    whole = train("no_stacking", demos, recipe=TINY, out=tmp_path / "whole")

    with crash_after_first_save(monkeypatch):
        train("no_stacking", demos, recipe=TINY, out=tmp_path / "cut")
    interrupted = torch.load(tmp_path / "cut" / "last.pt", weights_only=True)["extra"]
    assert interrupted["epoch"] == 1 and "optimizer" in interrupted  # what a resume needs
    resumed = train("no_stacking", demos, recipe=TINY, out=tmp_path / "cut")
    assert [h["epoch"] for h in resumed.history] == [1, 2, 3]
    finished = torch.load(tmp_path / "cut" / "last.pt", weights_only=True)["extra"]
    assert "optimizer" not in finished and "schedule" not in finished  # a finished run keeps no Adam state
    again = train("no_stacking", demos, recipe=TINY, out=tmp_path / "cut")  # nothing left: loads, trains nothing
    assert again.history == resumed.history
    for (name, a), b in zip(whole.policy.state_dict().items(), resumed.policy.state_dict().values()):
        assert torch.equal(a, b), name
    with pytest.raises(CheckpointError, match="other settings"):
        train("ours", demos, recipe=TINY, out=tmp_path / "cut")


def test_evaluate_and_rollout_round_trip(demos, tmp_path):
    result = train("ours", demos, epochs=1, recipe=TINY)
    out = evaluate(result.policy, episodes=2, seed=5)
    assert out["episodes"] == 2 and 0 <= out["success_rate"] <= 1 and out["seeds"] == [5, 6]
    assert summary_line(out).startswith("success_rate: ")
    rollout = out["rollouts"][0]
    assert len(rollout.observations) == len(rollout.actions) + 1
    back = Rollout.load(rollout.save(tmp_path / "r.npz"))
    assert back.instruction == rollout.instruction and back.success == rollout.success
    assert np.array_equal(back.observations[-1]["rgb_top"], rollout.observations[-1]["rgb_top"])
    skipped = evaluate(result.policy, episodes=2, seed=5, exclude_seeds={5}, keep_rollouts=False)
    assert skipped["seeds"] == [6, 7] and "rollouts" not in skipped
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(ValueError, match="not a readable labkit rollout"):
        Rollout.load(tmp_path / "junk.npz")


def test_train_and_evaluate_commands(demos, tmp_path, capsys, monkeypatch):
    import labkit.training as training
    from labkit.__main__ import main

    monkeypatch.setitem(training.RECIPES, "cpu", TINY)
    run = tmp_path / "run"
    assert main(["train", "--data", str(demos), "--config", "ours", "--out", str(run), "--epochs", "1",
                 "--eval-every", "1", "--eval-episodes", "1"]) == 0
    assert "epoch 1: validation success" in capsys.readouterr().out
    assert load_policy(run / "best.pt", config="ours").config.name == "ours"
    history = json.loads((run / "history.json").read_text())
    assert history["history"][0]["epoch"] == 1 and "success_rate" in history["history"][0]
    report = tmp_path / "eval.json"
    assert main(["evaluate", "--checkpoint", str(run / "last.pt"), "--episodes", "2", "--seed", "9",
                 "--json", str(report)]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    data = json.loads(report.read_text())
    assert last == f"success_rate: {data['success_rate']:.2f} ({data['successes']}/2)"
    assert data["episodes"] == 2 and data["seed"] == 9
    assert main(["evaluate", "--checkpoint", str(tmp_path / "missing.pt")]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_keypoints_learn_at_their_own_rate():
    """The queries and the keypoints' position map form Adam's second group, at keypoint_lr."""
    from labkit.policy import Policy, get_config
    from labkit.training import RECIPES, _parameter_groups

    recipe = RECIPES["fast"]
    ours = Policy(get_config("ours", image_size=(16, 32)))
    base, fast = _parameter_groups(ours, recipe)
    assert fast["lr"] == recipe.keypoint_lr and "lr" not in base
    fast_ids = {id(p) for p in fast["params"]}
    assert {id(ours.keypoint_pos.weight), id(ours.keypoints.scores.project), id(ours.keypoints.scores.log_scale)} <= fast_ids
    assert len(fast_ids) + len(base["params"]) == len(list(ours.parameters()))
    (only,) = _parameter_groups(Policy(get_config("no_embedding", image_size=(16, 32))), recipe)
    assert len(only["params"]) == len(list(Policy(get_config("no_embedding", image_size=(16, 32))).parameters()))


@pytest.mark.parametrize("kwargs, says", [
    ({"epochs": 0}, "epochs must be a positive integer (at least 1), got 0"),
    ({"epochs": 1.5}, "epochs must be a positive integer (at least 1), got 1.5"),
    ({"eval_every": -1}, "eval_every (0: no rollouts) must be a non-negative integer (at least 0), got -1"),
    ({"eval_episodes": 0}, "eval_episodes must be a positive integer (at least 1), got 0"),
    ({"seed": -1}, "seed must be an integer from 0 to 2**64 - 1, got -1"),
    ({"n_distractors": 9}, "validation rollouts: n_distractors must be an integer from 0 to 4"),
    ({"n_distractors": (3, 1)}, "validation rollouts: n_distractors must be an integer from 0 to 4"),
])
def test_train_refuses_bad_settings_before_any_epoch(demos, tmp_path, monkeypatch, kwargs, says):
    """A setting train cannot run with is refused before the first epoch (no longer after it), nothing written."""
    import re

    import labkit.training as training

    monkeypatch.setattr(training, "_train_epoch", lambda *a, **k: pytest.fail("an epoch started"))
    with pytest.raises(ValueError, match=re.escape(says)):
        train("no_stacking", demos, recipe=TINY, out=tmp_path / "run", **{"eval_every": 1, **kwargs})
    assert not (tmp_path / "run").exists()


def test_train_refuses_to_resume_a_broken_run(demos, tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "last.pt").write_bytes(b"cut short")
    with pytest.raises(CheckpointError, match="not a readable labkit checkpoint"):
        train("no_stacking", demos, recipe=TINY, out=tmp_path / "run")
    assert (tmp_path / "run" / "last.pt").read_bytes() == b"cut short"
