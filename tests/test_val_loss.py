"""Validation loss (``train(val_data=...)``, ``train --val-data``) and evaluation on explicit seeds, at toy scale."""

import json
import math
import re

import numpy as np
import pytest
import torch

from labkit.argcheck import SettingError
from labkit.checkpoints import CheckpointError
from labkit.dataset import DemoDataset
from labkit.env import WORKSPACE_M
from labkit.evaluation import evaluate
from labkit.rollouts import DemoFormatError
from labkit.training import autocast_dtype, train, validation_loss
from interruptions import crash_after_first_save  # tests/interruptions.py
from test_training import TINY, demos  # noqa: F401 - the tiny recipe and its demonstrations fixture


@pytest.fixture(scope="module")
def val_demos(tmp_path_factory):
    """Held-out demonstrations: another collection seed, so no episode seed of ``demos``'s."""
    from labkit.dataset import collect_demos

    folder = tmp_path_factory.mktemp("val_demos")
    collect_demos(folder, 2, seed=5_000_000, workers=1, image_size=(32, 64))
    return folder


def test_val_loss_is_recorded_every_epoch_and_leaves_training_alone(demos, val_demos, tmp_path):
    plain = train("paper", demos, recipe=TINY, seed=0)
    watched = train("paper", demos, recipe=TINY, seed=0, val_data=val_demos, out=tmp_path / "run")
    losses = [h["val_loss"] for h in watched.history]
    assert len(losses) == TINY.epochs and all(math.isfinite(v) and v > 0 for v in losses)
    assert all({"val_pos", "val_rot", "val_release"} <= set(h) for h in watched.history)
    stored = json.loads((tmp_path / "run" / "history.json").read_text())["history"]
    assert [h["val_loss"] for h in stored] == losses
    # no gradient and eval mode: the weights (BatchNorm's running statistics included) are a plain run's
    for (name, a), b in zip(plain.policy.state_dict().items(), watched.policy.state_dict().values()):
        assert torch.equal(a, b), name
    assert [h["loss"] for h in plain.history] == [h["loss"] for h in watched.history]
    # the last epoch's val_loss is the loss of the final weights on the held-out transitions, in eval mode
    val = DemoDataset(val_demos, frames=watched.policy.config.frames)
    cpu = torch.device("cpu")
    again = validation_loss(watched.policy, val, TINY.batch_size, cpu, autocast_dtype(TINY, cpu))
    assert again["val_loss"] == pytest.approx(losses[-1], abs=1e-5)
    assert again["val_loss"] == pytest.approx(again["val_pos"] + again["val_rot"] + again["val_release"], abs=1e-5)
    watched.policy.train()  # validation_loss puts the policy in eval mode itself: the same number
    batch_norm = validation_loss(watched.policy, val, TINY.batch_size, cpu, autocast_dtype(TINY, cpu))
    assert not watched.policy.training and batch_norm["val_loss"] == pytest.approx(losses[-1], abs=1e-5)


def test_a_run_with_val_data_resumes_with_it(demos, val_demos, tmp_path, monkeypatch):
    whole = train("paper", demos, recipe=TINY, out=tmp_path / "whole", val_data=val_demos)
    with crash_after_first_save(monkeypatch):
        train("paper", demos, recipe=TINY, out=tmp_path / "cut", val_data=val_demos)
    resumed = train("paper", demos, recipe=TINY, out=tmp_path / "cut", val_data=val_demos)
    assert [h["epoch"] for h in resumed.history] == [1, 2, 3]
    assert [h["val_loss"] for h in resumed.history] == pytest.approx([h["val_loss"] for h in whole.history], abs=1e-6)
    # without its val data, or with other val data, it is a run of other settings: refused, naming the setting
    with pytest.raises(CheckpointError, match=r"\(val_data differ\)"):
        train("paper", demos, recipe=TINY, out=tmp_path / "cut")
    with pytest.raises(CheckpointError, match=r"\(val_data differ\)"):
        train("paper", demos, recipe=TINY, out=tmp_path / "whole", val_data=_collect(tmp_path / "other", (32, 64), 6_000_000))
    # and a run started without val data, resumed with it
    train("paper", demos, recipe=TINY, epochs=1, out=tmp_path / "plain")
    with pytest.raises(CheckpointError, match=r"\(val_data differ\)"):
        train("paper", demos, recipe=TINY, epochs=1, out=tmp_path / "plain", val_data=val_demos)


def _collect(folder, image_size, seed=7):
    from labkit.dataset import collect_demos

    collect_demos(folder, 1, seed=seed, workers=1, image_size=image_size)
    return folder


@pytest.mark.parametrize("bad, error, says", [
    ("missing", SettingError, "val_data must be an existing folder, got '{path}' (nothing is there)"),
    ("file", SettingError, "val_data must be an existing folder, got '{path}' (a file)"),
    ("empty", FileNotFoundError, "val_data: {path}/meta.json not found: {path} is not a demonstration folder"),
    ("other_size", SettingError, "val_data must be demonstrations at the training data's observation size 32x64, "
                                 "got 16x32 in {path}"),
    ("training", SettingError, "val_data must be held-out demonstrations (no episode seed of the training data's), "
                               "got 3 episode(s) that are also in the training data"),
])
def test_train_refuses_bad_val_data_before_any_epoch(demos, tmp_path, monkeypatch, bad, error, says):
    import labkit.training as training

    path = {"missing": tmp_path / "nowhere", "file": tmp_path / "a_file", "empty": tmp_path / "empty",
            "other_size": tmp_path / "small", "training": demos}[bad]
    if bad == "file":
        path.write_text("not a folder")
    if bad == "empty":
        path.mkdir()
    if bad == "other_size":
        _collect(path, (16, 32))
    monkeypatch.setattr(training, "_train_epoch", lambda *a, **k: pytest.fail("an epoch started"))
    with pytest.raises(error, match=re.escape(says.format(path=path))):
        train("paper", demos, recipe=TINY, out=tmp_path / "run", val_data=path)
    assert not (tmp_path / "run").exists()


def test_train_command_records_val_loss_and_refuses_a_missing_folder(demos, val_demos, tmp_path, capsys, monkeypatch):
    import labkit.training as training
    from labkit.__main__ import main

    monkeypatch.setitem(training.RECIPES, "cpu", TINY)
    run = tmp_path / "run"
    args = ["train", "--data", str(demos), "--config", "paper", "--recipe", "cpu", "--epochs", "1",
            "--eval-every", "0", "--out", str(run)]
    with pytest.raises(SystemExit) as refused:
        main([*args, "--val-data", str(tmp_path / "nowhere")])
    assert refused.value.code == 2
    assert "argument --val-data: must be an existing folder" in capsys.readouterr().err
    assert main([*args, "--val-data", str(tmp_path)]) == 2  # a folder, but no demonstrations
    assert "val_data:" in capsys.readouterr().err and not run.exists()
    assert main([*args, "--val-data", str(val_demos)]) == 0
    history = json.loads((run / "history.json").read_text())
    assert math.isfinite(history["history"][0]["val_loss"]) and "val_data" in history["settings"]


def test_evaluate_on_explicit_seeds_replays_the_demonstrations_scenes(demos):
    """``evaluate(seeds=...)`` rolls out exactly those seeds: a demo's seed gives the demo's first observation."""
    from labkit.training import train as train_policy

    ds = DemoDataset(demos)
    policy = train_policy("ours", demos, epochs=1, recipe=TINY).policy
    seeds = [int(s) for s in ds.seeds[:2]]
    out = evaluate(policy, seeds=seeds)
    assert out["seeds"] == seeds and out["episodes"] == 2 and out["seed"] == seeds[0]
    first, _ = ds.episode(0)
    assert np.array_equal(out["rollouts"][0].observations[0]["rgb_top"], first[0]["rgb_top"])
    assert out["rollouts"][0].instruction == ds.instructions[0]
    with pytest.raises(ValueError, match="not both"):
        evaluate(policy, seeds=seeds, exclude_seeds={seeds[0]})
    with pytest.raises(ValueError, match="not both"):
        evaluate(policy, seeds=seeds, seed=5)
    with pytest.raises(ValueError, match=re.escape("len(seeds) (episodes) must be a positive integer")):
        evaluate(policy, seeds=[])
    with pytest.raises(ValueError, match="each of seeds must be an integer from 0 to 2\\*\\*64 - 1, got -1"):
        evaluate(policy, seeds=[-1])


def test_training_forward_and_act_agree_on_the_demonstrations(demos):
    """What training fits is what acting computes: the same frames, in the same order, resized and normalised alike.

    For every move of a demonstration, the network's output on the training batch (DemoDataset.batch
    at the network's size, the instruction's vector by episode, as train feeds it) and ``act`` on the
    episode's observations so far give the same action (eval mode, fp32).
    """
    from labkit.policy import Policy, denormalize_pos
    from labkit.training import trained_config

    torch.manual_seed(0)
    ds = DemoDataset(demos, frames=4)
    policy = Policy(trained_config("paper", TINY, ds.image_size)).eval()  # the network sees 16x32 of the 32x64 data
    language = policy.language.encode(ds.instructions)
    for episode in range(ds.episodes):
        batch = ds.batch(np.arange(4 * episode, 4 * episode + 4), image_size=policy.config.image_size)
        batch["language"] = language[batch["episode"]]
        with torch.no_grad():
            out = policy(batch)
        observations, _ = ds.episode(episode)
        for step in range(4):
            action = policy.act(observations[:step + 1], ds.instructions[episode])
            trained = denormalize_pos(out["pos"][step]).numpy()
            assert np.allclose(action["pos"], np.clip(trained, WORKSPACE_M[:, 0], WORKSPACE_M[:, 1]), atol=1e-5), (episode, step)
            assert action["release"] == int(out["release"][step] > 0.5)
