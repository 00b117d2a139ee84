"""Files labkit reads back, under attack: checkpoints, results tables, saved rollouts, explanations.

Each reader is given what a careless user or an attacker could put at its path — nothing, a
folder, empty or random bytes, a truncated copy, a pickle payload, the wrong JSON, a checkpoint
whose config would build a network of a billion units — and must answer with labkit's error for
that kind of file (a ``ValueError`` subclass, or ``FileNotFoundError``) whose message names the
file, never a raw ``KeyError``/``TypeError``/``AttributeError``, never a half-built object, never
the payload's code run.
"""

from __future__ import annotations

import json
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from labkit import experiment, failures, generalization
from labkit.checkpoints import CheckpointError, load_policy, save_policy
from labkit.policy import CONFIGS, Policy, PolicyConfig, get_config
from labkit.rollouts import DemoFormatError, Rollout

#: Errors a reader may answer bad input with: labkit's own (ValueError subclasses) or a missing file.
CLEAR = (ValueError, FileNotFoundError)


def refused(read, path: Path, *args):
    """``read(path)`` raises a clear error naming the file."""
    with pytest.raises(CLEAR) as error:
        read(path, *args)
    assert path.name in str(error.value), str(error.value)
    return error.value


class Payload:
    """A pickle that would write a file if unpickled."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "pwned"))


def _garbage(folder: Path) -> dict[str, Path]:
    """The same bad files for every reader."""
    made = {"missing": folder / "missing.file", "folder": folder / "a_folder", "empty": folder / "empty.file",
            "random": folder / "random.file", "text": folder / "text.file"}
    made["folder"].mkdir()
    made["empty"].write_bytes(b"")
    made["random"].write_bytes(np.random.default_rng(0).bytes(4096))
    made["text"].write_text("hello\n")
    return made


GARBAGE = ("missing", "folder", "empty", "random", "text")


# ------------------------------------------------------------------------------------- checkpoints


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    config = get_config("no_embedding", image_size=(16, 32), observation_size=(32, 64), hidden=8)
    return save_policy(Policy(config), tmp_path_factory.mktemp("ckpt") / "tiny.pt")


def _payload(checkpoint: Path) -> dict:
    return torch.load(checkpoint, map_location="cpu", weights_only=True)


@pytest.mark.parametrize("kind", GARBAGE)
def test_load_policy_refuses_what_is_not_a_checkpoint(tmp_path, kind):
    refused(load_policy, _garbage(tmp_path)[kind])


def test_load_policy_refuses_a_truncated_checkpoint(tmp_path, checkpoint):
    cut = tmp_path / "cut.pt"
    cut.write_bytes(checkpoint.read_bytes()[: checkpoint.stat().st_size // 2])
    refused(load_policy, cut)


def test_load_policy_never_runs_a_pickle_payload(tmp_path):
    marker = tmp_path / "marker.txt"
    bad = tmp_path / "payload.pt"
    with bad.open("wb") as file:
        pickle.dump({"format": 1, "config": Payload(marker)}, file)
    refused(load_policy, bad)
    assert not marker.exists()
    bad2 = tmp_path / "payload2.pt"
    torch.save({"format": 1, "config": Payload(marker), "state_dict": {}}, bad2)
    refused(load_policy, bad2)
    assert not marker.exists()


@pytest.mark.parametrize("change", [
    {"config": None}, {"config": "ours"}, {"config": []}, {"state_dict": None}, {"state_dict": []},
    {"state_dict": {"a": 1}}, {"format": "1"}, {"format": 2}, {"format": True},
])
def test_load_policy_refuses_a_checkpoint_with_a_wrong_part(tmp_path, checkpoint, change):
    payload = {**_payload(checkpoint), **change}
    bad = tmp_path / "changed.pt"
    torch.save(payload, bad)
    refused(load_policy, bad)


@pytest.mark.parametrize("part", ["config", "state_dict", "format"])
def test_load_policy_refuses_a_checkpoint_without_a_part(tmp_path, checkpoint, part):
    payload = _payload(checkpoint)
    del payload[part]
    bad = tmp_path / "without.pt"
    torch.save(payload, bad)
    refused(load_policy, bad)


@pytest.mark.parametrize("field, value", [
    ("hidden", 10**9), ("hidden", 0), ("hidden", -1), ("hidden", 2.5), ("hidden", True), ("hidden", "256"),
    ("frames", 0), ("frames", 10**6), ("embedding_dim", -1), ("embedding_dim", 10**7), ("language_dim", 0),
    ("image_size", [0, 0]), ("image_size", [10**6, 10**6]), ("image_size", [32]), ("image_size", "32x64"),
    ("observation_size", [-1, 64]), ("keypoints", -1), ("keypoints", 10**6), ("keypoint_scoring", "magic"),
    ("keypoint_xy", "yes"), ("loss_weights", [1.0, 1.0]), ("loss_weights", [float("nan"), 1.0, 1.0]),
    ("loss_weights", [-1.0, 1.0, 1.0]), ("name", 7), ("language_model", 7), ("unknown_field", 1),
])
def test_load_policy_refuses_a_config_that_cannot_be_built(tmp_path, checkpoint, field, value):
    payload = _payload(checkpoint)
    payload["config"] = {**payload["config"], field: value}
    bad = tmp_path / "config.pt"
    torch.save(payload, bad)
    error = refused(load_policy, bad)
    assert field in str(error)


def test_load_policy_refuses_weights_of_another_shape(tmp_path, checkpoint):
    payload = _payload(checkpoint)
    name = next(iter(payload["state_dict"]))
    payload["state_dict"][name] = torch.zeros(3, 3, 3)
    bad = tmp_path / "shape.pt"
    torch.save(payload, bad)
    refused(load_policy, bad)


def test_load_policy_refuses_an_unknown_config_name(checkpoint):
    with pytest.raises(ValueError, match="no_such_config"):
        load_policy(checkpoint, "no_such_config")


@pytest.mark.parametrize("field, value", [("hidden", 0), ("frames", -2), ("image_size", (0, 64)),
                                          ("keypoint_scoring", "magic"), ("loss_weights", (1.0,))])
def test_a_config_is_checked_where_it_is_made(field, value):
    with pytest.raises(ValueError, match=field):
        get_config("ours", **{field: value})


def test_every_shipped_config_is_valid():
    for config in CONFIGS.values():
        assert isinstance(config, PolicyConfig)


# ------------------------------------------------------------------------------------ result tables


READERS = {"table2": experiment.load_table, "generalization": generalization.load_results}


@pytest.mark.parametrize("reader", READERS)
@pytest.mark.parametrize("kind", GARBAGE)
def test_results_readers_refuse_what_is_not_a_results_file(tmp_path, reader, kind):
    refused(READERS[reader], _garbage(tmp_path)[kind])


@pytest.mark.parametrize("reader", READERS)
@pytest.mark.parametrize("content", ["[]", "null", "3", '"rows"', '{"format": 1}', '{"format": 1, "rows": []}',
                                     '{"format": 1, "kind": "generalization", "rows": 3}', "{" * 100_000],
                         ids=["list", "null", "number", "string", "no rows", "rows a list", "rows a number", "deep"])
def test_results_readers_refuse_the_wrong_json(tmp_path, reader, content):
    bad = tmp_path / "results.json"
    bad.write_text(content)
    refused(READERS[reader], bad)


def test_a_kept_failure_named_outside_the_results_folder_is_refused(tmp_path):
    (tmp_path / "failures").mkdir()
    secret = tmp_path / "secret.npz"
    np.savez(secret, x=np.zeros(1))
    for name in ("../secret.npz", str(secret), "", 7):
        table = {"rows": {"row": {"failures": [name]}}}
        with pytest.raises(CLEAR):
            failures.load_failures(table, tmp_path, "row")


# --------------------------------------------------------------------------------- saved rollouts


@pytest.mark.parametrize("kind", GARBAGE)
def test_rollout_load_refuses_what_is_not_a_rollout(tmp_path, kind):
    refused(Rollout.load, _garbage(tmp_path)[kind])


def test_rollout_load_refuses_pickled_arrays_and_missing_arrays(tmp_path):
    marker = tmp_path / "marker.txt"
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, header=np.array([Payload(marker)], dtype=object))
    with pytest.raises(DemoFormatError, match="pickled.npz"):
        Rollout.load(pickled)
    assert not marker.exists()
    empty = tmp_path / "empty.npz"
    np.savez(empty, nothing=np.zeros(1))
    with pytest.raises(DemoFormatError, match="empty.npz"):
        Rollout.load(empty)
    not_npy = tmp_path / "zip.npz"
    with zipfile.ZipFile(not_npy, "w") as archive:
        archive.writestr("rgb_top.npy", b"not an array")
    with pytest.raises(DemoFormatError, match="zip.npz"):
        Rollout.load(not_npy)


# ----------------------------------------------------------------------------------- explanations


@pytest.mark.parametrize("content", ["", "[", "{}", "[1]", '[{"keypoints": 1}]', '[{"keypoints": {}, "weights": {}}]',
                                     "null"])
def test_load_explanation_refuses_the_wrong_json(tmp_path, content):
    bad = tmp_path / "x.explain.json"
    bad.write_text(content)
    refused(failures.load_explanation, bad)


def test_load_explanation_reads_what_save_explanation_wrote(tmp_path):
    explained = [{"keypoints": {"top": np.zeros((4, 2))}, "weights": {"top": np.ones((4, 3))}, "image_size": (16, 32)}]
    path = failures.save_explanation(explained, tmp_path / "ok.explain.json")
    back = failures.load_explanation(path)
    assert back[0]["image_size"] == (16, 32)
    np.testing.assert_array_equal(back[0]["weights"]["top"], np.ones((4, 3)))
    assert json.loads(path.read_text())
