"""Policy checkpoints: the one file format labkit writes and reads, and the names older files used.

A checkpoint is a ``torch.save`` of ``{"format", "labkit_version", "config", "state_dict",
"extra"}``: the :class:`labkit.policy.PolicyConfig` as a dict rebuilds the network, the
state_dict fills it. Why a module of its own: the format, the renames that keep every older
labkit's checkpoints loading (``data/checkpoints/ours.pt``, the notebooks' cached policies) and
the errors a bad file gives belong together, apart from the network itself.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

import labkit
from labkit.policy import CHECKPOINT_FORMAT, Policy, PolicyConfig, config_from_dict, get_config

#: Parameters that moved (older checkpoints still load): old name → new name. labkit 0.3.0 kept a
#: keypoint query in ``keypoints.query``; labkit 0.4.0 kept the keypoints and their
#: linear map beside the trunk (``keypoints.…``, ``keypoint_pos.…``), now parts of ``keypoint_head``.
_RENAMED = {"keypoints.query.weight": "keypoint_head.keypoints.scores.query.weight",
            "keypoints.query.bias": "keypoint_head.keypoints.scores.query.bias"}
#: Prefixes that moved, for every parameter under them: old prefix → new prefix.
_RENAMED_PREFIXES = {"keypoints.": "keypoint_head.keypoints.", "keypoint_pos.": "keypoint_head.pos."}


def current_name(key: str) -> str:
    """A state-dict key of any labkit checkpoint → its name in this labkit's :class:`Policy`."""
    if key in _RENAMED:
        return _RENAMED[key]
    for old, new in _RENAMED_PREFIXES.items():
        if key.startswith(old):
            return new + key[len(old):]
    return key


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded as asked; the message says why."""


def save_policy(policy: Policy, path: str | Path, half: bool = False, extra: dict[str, Any] | None = None) -> Path:
    """Write a checkpoint (weights, config, labkit version) atomically; ``half`` stores fp16 weights: :meth:`Policy.save`."""
    return policy.save(path, half=half, extra=extra)


def load_policy(path: str | Path, config: str | PolicyConfig | None = None) -> Policy:
    """A checkpoint back to a :class:`Policy`, with its config and image size.

    With ``config`` given, the checkpoint must have been trained with it.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # a truncated or foreign file
        raise CheckpointError(f"{path} is not a readable labkit checkpoint ({error.__class__.__name__})") from None
    if (not isinstance(payload, dict) or type(payload.get("format")) is not int
            or payload["format"] != CHECKPOINT_FORMAT):
        raise CheckpointError(f"{path} is not a labkit checkpoint of format {CHECKPOINT_FORMAT}")
    for part, kind in (("config", dict), ("state_dict", dict)):
        if not isinstance(payload.get(part), kind):
            raise CheckpointError(f"{path} is not a labkit checkpoint: its {part!r} is missing or not a {kind.__name__}")
    if not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in payload["state_dict"].items()):
        raise CheckpointError(f"{path} is not a labkit checkpoint: its state_dict maps names to something else than tensors")
    try:
        saved = config_from_dict(payload["config"])
    except ValueError as error:
        raise CheckpointError(f"{path} was written by labkit {payload.get('labkit_version')} with a config this "
                              f"version ({labkit.__version__}) cannot build: {error}") from None
    if config is not None:
        wanted = config if isinstance(config, PolicyConfig) else get_config(config)
        if (isinstance(config, str) and saved.name != config) or (isinstance(config, PolicyConfig) and saved != wanted):
            raise CheckpointError(f"{path} holds a {saved.name!r} policy ({saved}), not the requested {wanted}")
    policy = Policy(saved)
    state = {current_name(k): v.float() if v.is_floating_point() else v for k, v in payload["state_dict"].items()}
    try:
        policy.load_state_dict(state)
    except RuntimeError as error:
        raise CheckpointError(f"{path} does not match this labkit's {saved.name!r} network: {error}") from None
    policy.eval()
    return policy
