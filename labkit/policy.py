"""Stage 6: the policy network π_θ(a | o, y) that joins stages 4–6, and its loss (§3.3, Figure 2, equations 1–3).

The network of "Imitation Learning for Visual Robotic Manipulation" (§3.3), read top-down: its
configurations (Table 2), the network, the loss. A module of notebook 06
(``06_language_conditioning``), with :mod:`labkit.training` and :mod:`labkit.evaluation`.
Notebook 04's exercises :func:`normalize_pos` and :func:`bc_loss` (equations 1–3) live here too.

Both camera views go through one ResNet-18 trained from scratch, its first convolution widened
to the stacked input channels n·(3+D): n frames (§3.3.2) of RGB aligned with D channels of
learned object embedding (§3.3.1). The two image features, the frozen language model's vector
of the instruction (§3.3.3) and the end-effector state are concatenated and an MLP predicts the
action: pos (3), rot (4) and release (1).

Positions are predicted in workspace units (each axis mapped to [-1, 1]) so that the three L2
terms of the loss have comparable sizes; ``act`` turns them back into metres.

labkit's ``ours`` and ``no_stacking`` configurations add language keypoints, not in the paper:
:mod:`labkit.keypoints` builds them as one optional module, ``Policy.keypoint_head`` (None in
the paper's network). Checkpoints are written and read by :mod:`labkit.checkpoints`.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torchvision.models import resnet18

import labkit
from labkit.atomic import atomic_write
from labkit.catalog import NUM_SEMANTIC_IDS
from labkit.embedding import DEFAULT_EMBEDDING_DIM, ObjectEmbedding
from labkit.argcheck import int_in_range
from labkit.env import DEFAULT_IMAGE_SIZE_PX, IMAGE_SIDE_RANGE_PX, WORKSPACE_M
from labkit.keypoints import DEFAULT_KEYPOINTS, KEYPOINT_SCORINGS, LanguageKeypoints, build_keypoint_head
from labkit.stacking import DEFAULT_FRAMES, stack_observations

#: The camera views; both go through the one trunk.
VIEWS = ("top", "front")
#: Features the ResNet-18 trunk gives per view (its last block's channels, average-pooled).
RESNET18_FEATURES = 512
#: Numbers of the end-effector state: the suction cup empty or holding, one-hot.
EE_STATE_SIZE = 2
#: Numbers the MLP predicts: pos (3), rot (4), release (1).
ACTION_SIZE = 8


# ------------------------------------------------------------------ configurations (Table 2)

@dataclass(frozen=True)
class PolicyConfig:
    """Everything that fixes a policy's architecture; stored in every checkpoint."""

    name: str
    embedding_dim: int  # 0: RGB only (the no-embedding baseline)
    frames: int  # 1: no frame stacking
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE_PX  # what the network sees (H, W); observations are resized
    observation_size: tuple[int, int] = DEFAULT_IMAGE_SIZE_PX  # what the env renders (the training data's size)
    language_model: str | None = None  # None: the packaged all-MiniLM-L6-v2
    language_dim: int = 384
    hidden: int = 256
    keypoints: int = 0  # labkit.keypoints: language queries per view (0: the paper's network, no keypoints)
    keypoint_xy: bool = False  # x, y from the keypoints alone (the MLP adds only z); False: keypoints + MLP
    keypoint_scoring: str = "linear"  # "linear": a query scores ids from v_y; "names": v_y against the items' names
    loss_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)  # pos, rot, release

    def __post_init__(self) -> None:
        """Refuse a config no network can be built from (a typo, or a crafted checkpoint), naming the field."""
        _check_config(self)

    @property
    def in_channels(self) -> int:
        """Channels of the ResNet's input: n frames of RGB plus D embedding channels."""
        return self.frames * (3 + self.embedding_dim)


#: What each size of a config may be (inclusive): generous, but bounded, so that a typo or a crafted
#: checkpoint is refused before a network of a billion units is allocated.
CONFIG_RANGES: dict[str, tuple[int, int]] = {"embedding_dim": (0, 256), "frames": (1, 32), "language_dim": (1, 4096),
                                            "hidden": (1, 4096), "keypoints": (0, 64)}
#: Pixels a side of ``image_size`` (what the network sees) may have; ``observation_size`` follows the env's range.
NETWORK_SIDE_RANGE_PX = (8, IMAGE_SIDE_RANGE_PX[1])


def _check_config(config: "PolicyConfig") -> None:
    def refuse(field: str, valid: str) -> None:
        raise ValueError(f"policy config {field} is {getattr(config, field)!r}; valid: {valid}")

    if not isinstance(config.name, str) or not config.name:
        refuse("name", "a non-empty string")
    for field, (low, high) in CONFIG_RANGES.items():
        try:
            int_in_range(getattr(config, field), field, low, high)
        except ValueError:
            refuse(field, f"an integer from {low} to {high}")
    for field, (low, high) in (("image_size", NETWORK_SIDE_RANGE_PX), ("observation_size", IMAGE_SIDE_RANGE_PX)):
        size = getattr(config, field)
        if (not isinstance(size, (tuple, list)) or len(size) != 2
                or not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) and low <= v <= high
                           for v in size)):
            refuse(field, f"(height, width), two integers from {low} to {high} pixels")
        object.__setattr__(config, field, (int(size[0]), int(size[1])))  # numpy ints, lists: plain ints in a tuple
    if config.language_model is not None and (not isinstance(config.language_model, str) or not config.language_model):
        refuse("language_model", "None (the packaged all-MiniLM-L6-v2) or a model's name")
    if not isinstance(config.keypoint_xy, bool):
        refuse("keypoint_xy", "True or False")
    if config.keypoint_scoring not in KEYPOINT_SCORINGS:
        refuse("keypoint_scoring", ", ".join(KEYPOINT_SCORINGS))
    weights = config.loss_weights
    if (not isinstance(weights, (tuple, list)) or len(weights) != 3
            or not all(isinstance(w, numbers.Real) and not isinstance(w, bool) and math.isfinite(w) and w >= 0
                       for w in weights)):
        refuse("loss_weights", "three finite, non-negative numbers (pos, rot, release)")
    object.__setattr__(config, "loss_weights", tuple(float(w) for w in weights))


#: The configurations of Table 2. The paper's network (its three rows) and labkit's, which adds the
#: language keypoints: they find the named items in the masks and give the action's x, y.
CONFIGS: dict[str, PolicyConfig] = {
    "ours": PolicyConfig("ours", embedding_dim=DEFAULT_EMBEDDING_DIM, frames=DEFAULT_FRAMES,
                         keypoints=DEFAULT_KEYPOINTS, keypoint_xy=True, keypoint_scoring="names"),
    "no_embedding": PolicyConfig("no_embedding", embedding_dim=0, frames=DEFAULT_FRAMES),
    "no_stacking": PolicyConfig("no_stacking", embedding_dim=DEFAULT_EMBEDDING_DIM, frames=1,
                                keypoints=DEFAULT_KEYPOINTS, keypoint_xy=True, keypoint_scoring="names"),
    "paper": PolicyConfig("paper", embedding_dim=DEFAULT_EMBEDDING_DIM, frames=DEFAULT_FRAMES),
    "paper_no_stacking": PolicyConfig("paper_no_stacking", embedding_dim=DEFAULT_EMBEDDING_DIM, frames=1),
}
#: Which configurations are the paper's network (no keypoints) and which are labkit's.
PAPER_CONFIGS = ("paper", "no_embedding", "paper_no_stacking")
#: Version of the checkpoint file :meth:`Policy.save` writes (:mod:`labkit.checkpoints` reads it).
CHECKPOINT_FORMAT = 1


def get_config(name: str, **overrides: Any) -> PolicyConfig:
    """A Table 2 configuration by name, with fields replaced (e.g. ``image_size=(64, 128)``)."""
    if name not in CONFIGS:
        raise ValueError(f"unknown policy config {name!r}; valid: {', '.join(CONFIGS)}")
    fields = {f.name for f in dataclasses.fields(PolicyConfig)}
    unknown = set(overrides) - fields
    if unknown:
        raise ValueError(f"unknown config field(s) {sorted(unknown)}; valid: {', '.join(sorted(fields))}")
    for key in ("image_size", "observation_size", "loss_weights"):
        if isinstance(overrides.get(key), list):
            overrides[key] = tuple(overrides[key])
    return dataclasses.replace(CONFIGS[name], **overrides)


def config_from_dict(stored: dict[str, Any]) -> PolicyConfig:
    """A config stored as JSON (checkpoints, results) back to a :class:`PolicyConfig`.

    Lists become tuples again; fields the stored config predates take their defaults. Anything
    else (an unknown field, a value of the wrong kind) raises ``ValueError`` naming the field.
    """
    if not isinstance(stored, dict):
        raise ValueError(f"a policy config is a dict of its fields, not {type(stored).__name__}")
    known = {field.name for field in dataclasses.fields(PolicyConfig)}
    unknown = sorted(map(str, set(stored) - known))
    if unknown:
        raise ValueError(f"policy config has unknown field(s) {', '.join(unknown)}; valid: {', '.join(sorted(known))}")
    tuples = {"image_size", "observation_size", "loss_weights"}
    values = {k: tuple(v) if k in tuples and isinstance(v, (list, tuple)) else v for k, v in stored.items()}
    try:
        return PolicyConfig(**values)
    except TypeError as error:  # a required field missing
        raise ValueError(f"policy config is incomplete: {error}") from None


# ------------------------------------------------------------------ the network (§3.3, Figure 2)

def shrink(images: torch.Tensor, size: tuple[int, int], masks: bool) -> torch.Tensor:
    """Resize (N, C, H, W) by an integer factor: area average for RGB, centre sample for masks."""
    h, w = images.shape[-2:]
    if (h, w) == tuple(size):
        return images
    if h % size[0] or w % size[1] or h // size[0] != w // size[1]:
        raise ValueError(f"observations of {h}x{w} cannot be shrunk evenly to the policy's {size[0]}x{size[1]}")
    k = h // size[0]
    return images[..., k // 2::k, k // 2::k] if masks else F.avg_pool2d(images, k)


def _taps_used(size: int, kernel: int, stride: int, padding: int) -> tuple[int, int, int, int]:
    """Of a kernel's taps along one axis, the first and last that meet the input for some output,
    and the zero padding the trimmed kernel needs before and after to give the same outputs."""
    outputs = (size + 2 * padding - kernel) // stride + 1
    used = [t for t in range(kernel) if any(0 <= i * stride - padding + t < size for i in range(outputs))]
    first, last = used[0], used[-1]
    before = padding - first
    after = max(0, (outputs - 1) * stride + (last - first + 1) - size - before)
    return first, last, before, after


class _KernelPart(torch.autograd.Function):
    """``weight[:, :, rows, cols]`` whose gradient is laid out as the weight is (channels-last).

    Why: autograd's own slice gives a channels-first gradient, which is then copied into the
    channels-last weight's layout once per trimmed kernel and step.
    """

    @staticmethod
    def forward(ctx, weight: torch.Tensor, rows: slice, cols: slice) -> torch.Tensor:
        ctx.save_for_backward(weight)
        ctx.part = rows, cols
        return weight[:, :, rows, cols]

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None, None]:
        (weight,) = ctx.saved_tensors
        whole = torch.zeros_like(weight)  # the weight's own layout; the skipped taps' gradient is zero
        whole[:, :, ctx.part[0], ctx.part[1]] = grad
        return whole, None, None


def _one_row(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, stride: int, before: int,
             after: int) -> torch.Tensor:
    """A convolution of one-row maps (B, C, 1, W) by a one-row kernel (O, C, 1, k), as one matrix product.

    Why: on such small maps a CPU's convolution is slow backward: for one of ResNet-18's last-stage
    convolutions at the notebook's 32×64 input, forward and backward took 10.5 ms as a convolution
    and 4.4 ms as this product (2-core AVX2 CPU).
    """
    b, c = x.shape[:2]
    o, k = weight.shape[0], weight.shape[-1]
    rows = F.pad(x, (before, after)).permute(0, 2, 3, 1)  # (B, 1, W', C)
    windows = rows.unfold(2, k, stride).transpose(-1, -2)  # (B, 1, L, k, C): each output's inputs
    out = windows.reshape(-1, k * c) @ weight.permute(0, 2, 3, 1).reshape(o, k * c).T  # (B·L, O)
    if bias is not None:
        out = out + bias
    return out.reshape(b, 1, -1, o).permute(0, 3, 1, 2)  # (B, O, 1, L), channels last


class TrimmedConv2d(nn.Conv2d):
    """A convolution that skips the kernel rows and columns which, at this input's size, meet only zero padding.

    Why: at the notebook and fast recipes' 32×64 input, ResNet-18's last stage works on 1×2 feature
    maps, where two of a 3×3 kernel's three rows only ever multiply padding zeros. Those products
    add exactly nothing, yet they were about a third of a training step's time on an AVX2 CPU
    (``python -m labkit bench train``). The trimmed kernel gives the same outputs (up to the order
    of float additions) and the same gradients (the skipped taps' are zero); weights, checkpoints
    and larger inputs are untouched.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.padding_mode != "zeros" or self.dilation != (1, 1) or isinstance(self.padding, str):
            return super().forward(x)
        h = _taps_used(x.shape[-2], self.kernel_size[0], self.stride[0], self.padding[0])
        w = _taps_used(x.shape[-1], self.kernel_size[1], self.stride[1], self.padding[1])
        if (h[0], h[1], w[0], w[1]) == (0, self.kernel_size[0] - 1, 0, self.kernel_size[1] - 1):
            return super().forward(x)
        weight = _KernelPart.apply(self.weight, slice(h[0], h[1] + 1), slice(w[0], w[1] + 1))
        # the matrix product in training only, where its backward is the gain: acting keeps the
        # convolution's rounding, which the stored results were made with (tests/test_shipped_replay.py)
        one_row = x.shape[-2] == 1 and weight.shape[-2] == 1 and h[2] == h[3] == 0 and self.groups == 1
        if one_row and torch.is_grad_enabled():
            return _one_row(x, weight, self.bias, self.stride[1], w[2], w[3])
        if h[2] == h[3] and w[2] == w[3]:
            return F.conv2d(x, weight, self.bias, self.stride, (h[2], w[2]), 1, self.groups)
        return F.conv2d(F.pad(x, (w[2], w[3], h[2], h[3])), weight, self.bias, self.stride, 0, 1, self.groups)


class Policy(nn.Module):
    """π_θ: stacked views + instruction vector + ee_state → (pos, rot, release) (§3.3, Figure 2).

    Registration order is part of the network: it fixes the initial weights under a seed, the
    optimizer's parameter groups and the state_dict every checkpoint holds
    (tests/test_checkpoint_identity.py holds each configuration to it).
    """

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self._language = None  # the frozen encoder is shared, never part of the checkpoint
        self.embedding = ObjectEmbedding(NUM_SEMANTIC_IDS, config.embedding_dim) if config.embedding_dim else None
        trunk = resnet18(weights=None)  # trained from scratch
        trunk.conv1 = nn.Conv2d(config.in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        trunk.fc = nn.Identity()
        for module in trunk.modules():  # same parameters, order and init: only forward changes
            if type(module) is nn.Conv2d:
                module.__class__ = TrimmedConv2d
        self.trunk = trunk
        # labkit's language keypoints (labkit.keypoints): None in the paper's network
        self.keypoint_head = build_keypoint_head(config, len(VIEWS), EE_STATE_SIZE, lambda: self.language)
        keypoint_features = self.keypoint_head.out_features if self.keypoint_head is not None else 0
        features = RESNET18_FEATURES * len(VIEWS) + config.language_dim + EE_STATE_SIZE + keypoint_features
        self.head = nn.Sequential(
            nn.Linear(features, config.hidden), nn.ReLU(),
            nn.Linear(config.hidden, config.hidden), nn.ReLU(),
            nn.Linear(config.hidden, ACTION_SIZE),
        )

    @property
    def keypoints(self) -> LanguageKeypoints | None:
        """The language keypoints (``keypoint_head.keypoints``), None for the paper's network."""
        return self.keypoint_head.keypoints if self.keypoint_head is not None else None

    @property
    def keypoint_pos(self) -> nn.Linear | None:
        """The linear map from keypoints to position (``keypoint_head.pos``), None for the paper's network."""
        return self.keypoint_head.pos if self.keypoint_head is not None else None

    @classmethod
    def from_config(cls, name: str | PolicyConfig, **overrides: Any) -> "Policy":
        """``Policy.from_config("ours")``: a fresh, untrained policy of a Table 2 configuration."""
        config = name if isinstance(name, PolicyConfig) else get_config(name, **overrides)
        return cls(config)

    # ------------------------------------------------------------------ network

    def view_input(self, rgb: torch.Tensor, seg: torch.Tensor | None) -> torch.Tensor:
        """(B, n, H, W, 3) uint8 RGB and (B, n, H, W) masks → (B, n·(3+D), h, w) network input."""
        return self._view(rgb, seg)[0]

    def _view(self, rgb: torch.Tensor, seg: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The network input and the masks at the network's size (B, n, h, w) (None without an embedding).

        The input is F = [I; M'] of each frame (:func:`~labkit.embedding.aligned_input`), the n
        frames fused into n·(3+D) channels (:func:`~labkit.stacking.early_fusion`), the same numbers
        bit for bit (tests/test_batches.py). It is built with the channels last, the order the
        convolutions read (``training.MEMORY_FORMAT``): built channels-first, it was copied into
        that order forward and back, 26 ms of a notebook training step on a 2-core AVX2 CPU.
        """
        b, n, height, width = rgb.shape[:4]
        if n != self.config.frames:
            raise ValueError(f"this policy stacks {self.config.frames} frame(s), got {n}")
        h, w = size = self.config.image_size
        pixels = rgb.reshape(b * n, height, width, 3).float().permute(0, 3, 1, 2)  # channels-last (b·n, 3, H, W)
        pixels = shrink(pixels, size, masks=False).permute(0, 2, 3, 1).reshape(b, n, h, w, 3) / 255.0  # I
        pixels = pixels.permute(0, 2, 3, 1, 4)  # (b, h, w, n, 3)
        if self.embedding is None:
            return pixels.reshape(b, h, w, n * 3).permute(0, 3, 1, 2), None
        masks = shrink(seg.reshape(b, n, height, width), size, masks=True)  # (b, n, h, w)
        embedded = self.embedding.vectors(masks.permute(0, 2, 3, 1))  # M': (b, h, w, n, D)
        image = torch.cat([pixels, embedded], dim=-1)  # [I; M'] of each frame: (b, h, w, n, 3+D)
        return image.reshape(b, h, w, -1).permute(0, 3, 1, 2), masks  # frames fused: (b, n·(3+D), h, w)

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Predict pos (workspace units), rot (raw quaternion) and release from a batch.

        ``batch``: ``rgb_<view>`` (B, n, H, W, 3) uint8, ``seg_<view>`` (B, n, H, W) ids (with an
        embedding), ``language`` (B, L), ``ee_state`` (B, 2). Returns ``pos`` (B, 3), ``rot`` (B, 4)
        and ``release`` (B,).
        """
        views = [self._view(batch[f"rgb_{v}"], batch.get(f"seg_{v}")) for v in VIEWS]  # (B, n·C, h, w), masks
        b = views[0][0].shape[0]
        features = self.trunk(torch.cat([image for image, _ in views], dim=0))  # (2B, 512): both views in one pass
        language = batch["language"].to(features)  # (B, L)
        parts = [features[:b], features[b:], language, batch["ee_state"].to(features)]  # (B, 512), (B, 512), (B, L), (B, 2)
        if self.keypoint_head is None:  # the paper's network: the MLP predicts the whole action
            out = self.head(torch.cat(parts, dim=1))  # (B, 8)
            pos = out[:, :3].float()  # (B, 3)
        else:  # labkit's: the keypoints join the MLP's input and give the position (labkit.keypoints)
            points, from_keypoints = self.keypoint_head([masks for _, masks in views], language, batch["ee_state"])
            out = self.head(torch.cat([*parts, points.to(features)], dim=1))  # keypoints: (B, 2·K·views)
            pos = self.keypoint_head.position(out[:, :3].float(), from_keypoints)  # (B, 3)
        return {"pos": pos, "rot": out[:, 3:7], "release": out[:, 7]}  # (B, 3), (B, 4), (B,)

    # ------------------------------------------------------------------ acting

    @property
    def language(self):
        """The frozen language encoder of this config (loaded on first use)."""
        if self._language is None:
            from labkit.language import shared_encoder  # read on first use, so a stand-in encoder (tests) is the one used

            self._language = shared_encoder(self.config.language_model)
            if self._language.dim != self.config.language_dim:
                raise ValueError(f"language model gives {self._language.dim}-d vectors, config expects "
                                 f"{self.config.language_dim}")
        return self._language

    def _history_batch(self, history: list[dict[str, np.ndarray]], instruction: str) -> dict[str, torch.Tensor]:
        """A batch of one from the latest observation of ``history`` (earlier ones feed the frame stack)."""
        _check_history(history, instruction)
        stacked = stack_observations(history, self.config.frames)
        batch = {k: torch.from_numpy(v).unsqueeze(0) for k, v in stacked.items() if k != "ee_state"}
        batch["ee_state"] = torch.from_numpy(history[-1]["ee_state"]).unsqueeze(0)
        batch["language"] = self.language.encode([instruction])
        device = next(self.parameters()).device  # the policy's: the CPU, or where evaluate(device=...) put it
        return {k: v.to(device) for k, v in batch.items()}

    @torch.no_grad()
    def explain(self, history: list[dict[str, np.ndarray]], instruction: str) -> dict[str, Any]:
        """Where the language keypoints are at the latest observation, and what their queries weigh.

        Returns ``{"keypoints": {view: (K, 2) array of (u, v) in [-1, 1]}, "weights": {view: (K, ids)
        array}, "image_size": (h, w)}``: the softmax weights over the items in view
        (:class:`LanguageKeypoints`) and the network's image size that (u, v) spans, for
        :func:`labkit.viz.keypoint_overlay`. A policy without keypoints has nothing to explain.
        """
        if self.keypoint_head is None:
            raise ValueError(f"the {self.config.name!r} policy has no language keypoints (the paper's network); "
                             "only the keypoint configurations can be explained")
        self.eval()
        batch = self._history_batch(history, instruction)
        masks = {view: self._view(batch[f"rgb_{view}"], batch[f"seg_{view}"])[1] for view in VIEWS}
        return {**self.keypoint_head.explain(masks, batch["language"]), "image_size": self.config.image_size}

    @torch.no_grad()
    def act(self, history: list[dict[str, np.ndarray]], instruction: str) -> dict[str, Any]:
        """The action for the latest observation of ``history`` (earlier ones feed the frame stack)."""
        self.eval()
        out = self(self._history_batch(history, instruction))
        pos = denormalize_pos(out["pos"][0]).cpu().numpy()
        rot = out["rot"][0].cpu().numpy()
        if not np.all(np.isfinite(rot)) or np.linalg.norm(rot) < 1e-6:
            rot = np.array([1.0, 0.0, 0.0, 0.0])
        return {
            "pos": np.clip(pos, WORKSPACE_M[:, 0], WORKSPACE_M[:, 1]).astype(np.float32),
            "rot": (rot / np.linalg.norm(rot)).astype(np.float32),
            "release": int(out["release"][0].item() > 0.5),
        }

    def save(self, path: str | Path, half: bool = False, extra: dict[str, Any] | None = None) -> Path:
        """Write this policy as a checkpoint (atomic): its weights, config and labkit's version, and ``extra``.

        ``half`` stores fp16 weights (half the size; they load back as fp32).
        :func:`labkit.load_policy` reads it back; :mod:`labkit.checkpoints` describes the format.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {k: (v.half() if half and v.is_floating_point() else v) for k, v in self.state_dict().items()}
        payload = {"format": CHECKPOINT_FORMAT, "labkit_version": labkit.__version__,
                   "config": dataclasses.asdict(self.config), "state_dict": state, "extra": extra or {}}
        with atomic_write(path) as file:
            torch.save(payload, file)
        return path


def _check_history(history: object, instruction: object) -> None:
    """What :meth:`Policy.act` is given must be the env's observations and a sentence: else say what is wanted."""
    wanted = ("a non-empty list of the env's observations (dicts with numpy arrays rgb_top, rgb_front (H, W, 3), "
              "seg_top, seg_front (H, W) and ee_state (2,))")
    if not isinstance(instruction, str):
        raise ValueError(f"the instruction is a sentence (str), got {type(instruction).__name__}")
    if not isinstance(history, (list, tuple)) or not history:
        raise ValueError(f"history must be {wanted}, got {type(history).__name__} of length "
                         f"{len(history) if isinstance(history, (list, tuple)) else '-'}")
    for t, obs in enumerate(history):
        shapes = {f"rgb_{v}": 3 for v in VIEWS} | {f"seg_{v}": 2 for v in VIEWS} | {"ee_state": 1}
        if not isinstance(obs, dict) or not all(isinstance(obs.get(k), np.ndarray) and obs[k].ndim == nd
                                                for k, nd in shapes.items()):
            raise ValueError(f"observation {t} of the history is not one the env gives; history must be {wanted}")
        if any(obs[f"rgb_{v}"].shape[2] != 3 or obs[f"rgb_{v}"].shape[:2] != obs[f"seg_{v}"].shape for v in VIEWS) \
                or obs["ee_state"].shape != (EE_STATE_SIZE,):
            raise ValueError(f"observation {t} of the history has arrays of the wrong shapes; history must be {wanted}")


# ------------------------------------------------------------------ the loss (§3.3.4, equations 1–3)

_LOW = torch.tensor(WORKSPACE_M[:, 0], dtype=torch.float32)
_SPAN = torch.tensor(WORKSPACE_M[:, 1] - WORKSPACE_M[:, 0], dtype=torch.float32)


def normalize_pos(pos_m: torch.Tensor) -> torch.Tensor:
    """Metres → workspace units in [-1, 1] per axis."""
    return 2.0 * (pos_m - _LOW.to(pos_m)) / _SPAN.to(pos_m) - 1.0


def denormalize_pos(units: torch.Tensor) -> torch.Tensor:
    """Workspace units → metres."""
    return (units + 1.0) / 2.0 * _SPAN.to(units) + _LOW.to(units)


def bc_loss(pred: dict[str, torch.Tensor], target: dict[str, torch.Tensor],
            weights: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Equations (1)–(3): mean squared error of pos (over x, y, z), rot (over a, b, c, d) and release.

    ``pred["pos"]`` and ``target["pos"]`` are in workspace units. Returns the
    weighted sum and the three terms (averaged over the batch).
    """
    terms = {
        "pos": ((target["pos"] - pred["pos"]) ** 2).mean(dim=-1).mean(),
        "rot": ((target["rot"] - pred["rot"]) ** 2).mean(dim=-1).mean(),
        "release": ((target["release"].reshape(-1) - pred["release"].reshape(-1)) ** 2).mean(),
    }
    w_pos, w_rot, w_release = weights
    return w_pos * terms["pos"] + w_rot * terms["rot"] + w_release * terms["release"], terms


def __getattr__(name: str) -> Any:
    """``labkit.policy.load_policy``, deprecated: it moved to :mod:`labkit.checkpoints` in 0.7 (goes in 0.9)."""
    if name == "load_policy":
        import importlib
        import warnings

        warnings.warn("labkit.policy.load_policy is deprecated and will be removed in labkit 0.9: use "
                      "labkit.checkpoints.load_policy (or labkit.load_policy)", DeprecationWarning, stacklevel=2)
        # by name, when the alias is asked for: labkit.checkpoints imports this module (no top-level import)
        return importlib.import_module("labkit.checkpoints").load_policy
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
