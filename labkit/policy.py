"""Stage 6: the policy network π_θ(a | o, y) that joins stages 4–6, and its loss (§3.3, Figure 2, equations 1–3).

A module of notebook 06 (``06_language_conditioning``), with :mod:`labkit.training` and
:mod:`labkit.evaluation`. Notebook 04's exercises :func:`normalize_pos` and :func:`bc_loss`
(equations 1–3) live here too.

Both camera views go through one ResNet-18 trained from scratch, its first
convolution widened to the stacked input channels n·(3+D). The two image
features, the frozen language vector of the instruction and the end-effector
state are concatenated and an MLP predicts the action: pos (3), rot (4) and
release (1).

Positions are predicted in workspace units (each axis mapped to [-1, 1]) so
that the three L2 terms of the loss have comparable sizes; ``act`` turns them
back into metres.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torchvision.models import resnet18

from labkit.catalog import NUM_SEMANTIC_IDS, ROBOT_ID
from labkit.embedding import DEFAULT_EMBEDDING_DIM, ObjectEmbedding, aligned_input
from labkit.env import WORKSPACE_M
from labkit.stacking import DEFAULT_FRAMES, early_fusion

CHECKPOINT_FORMAT = 1
VIEWS = ("top", "front")
#: Features the ResNet-18 trunk gives per view (its last block's channels, average-pooled).
RESNET18_FEATURES = 512
#: Numbers of the end-effector state: the suction cup empty or holding, one-hot.
EE_STATE_SIZE = 2
#: Numbers of a keypoint: (u, v) in the image, each in [-1, 1].
KEYPOINT_COORDS = 2
#: Numbers the MLP predicts: pos (3), rot (4), release (1).
ACTION_SIZE = 8


@dataclass(frozen=True)
class PolicyConfig:
    """Everything that fixes a policy's architecture; stored in every checkpoint."""

    name: str
    embedding_dim: int  # 0: RGB only (the no-embedding baseline)
    frames: int  # 1: no frame stacking
    image_size: tuple[int, int] = (128, 256)  # what the network sees (H, W); observations are resized
    observation_size: tuple[int, int] = (128, 256)  # what the env renders (the training data's size)
    language_model: str | None = None  # None: the packaged all-MiniLM-L6-v2
    language_dim: int = 384
    hidden: int = 256
    keypoints: int = 0  # language queries over the aligned embedding (0: the paper's network, no keypoints)
    keypoint_xy: bool = False  # x, y from the keypoints alone (the MLP adds only z); False: keypoints + MLP
    keypoint_scoring: str = "linear"  # "linear": a query scores ids from v_y; "names": v_y against the items' names
    loss_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)  # pos, rot, release

    @property
    def in_channels(self) -> int:
        """Channels of the ResNet's input: n frames of RGB plus D embedding channels."""
        return self.frames * (3 + self.embedding_dim)


#: The first semantic id of a catalog item (0 is the background, 1 the robot).
FIRST_ITEM_ID = ROBOT_ID + 1
#: Language keypoints per view in labkit's configurations (see :class:`LanguageKeypoints`).
DEFAULT_KEYPOINTS = 4
#: Initial sharpness τ of :class:`NameItemScores`: cosines of look-alike names differ by a few hundredths.
NAME_SCORE_SCALE = 30.0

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
KEYPOINT_CONFIGS = ("ours", "no_stacking")


def get_config(name: str, **overrides: Any) -> PolicyConfig:
    """A Table 2 configuration by name, with fields replaced (e.g. ``image_size=(64, 128)``)."""
    if name not in CONFIGS:
        raise ValueError(f"unknown policy config {name!r}; valid: {', '.join(CONFIGS)}")
    fields = {f.name for f in dataclasses.fields(PolicyConfig)}
    unknown = set(overrides) - fields
    if unknown:
        raise ValueError(f"unknown config field(s) {sorted(unknown)}; valid: {', '.join(sorted(fields))}")
    for key in ("image_size", "observation_size"):
        if key in overrides:
            overrides[key] = tuple(overrides[key])
    return dataclasses.replace(CONFIGS[name], **overrides)


def config_from_dict(stored: dict[str, Any]) -> PolicyConfig:
    """A config stored as JSON (checkpoints, results) back to a :class:`PolicyConfig`.

    Lists become tuples again; fields the stored config predates take their defaults. An
    unknown field raises ``TypeError``.
    """
    tuples = {"image_size", "observation_size", "loss_weights"}
    return PolicyConfig(**{k: tuple(v) if k in tuples else v for k, v in stored.items()})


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


def shrink(images: torch.Tensor, size: tuple[int, int], masks: bool) -> torch.Tensor:
    """Resize (N, C, H, W) by an integer factor: area average for RGB, centre sample for masks."""
    h, w = images.shape[-2:]
    if (h, w) == tuple(size):
        return images
    if h % size[0] or w % size[1] or h // size[0] != w // size[1]:
        raise ValueError(f"observations of {h}x{w} cannot be shrunk evenly to the policy's {size[0]}x{size[1]}")
    k = h // size[0]
    return images[..., k // 2::k, k // 2::k] if masks else F.avg_pool2d(images, k)


def item_centroids(masks: torch.Tensor, num_ids: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each semantic id is in stacked masks: mean pixel position (u, v) ∈ [-1, 1]² and pixel count.

    ``masks`` (B, n, h, w) integer ids → centroids (B, num_ids, 2) pooled over the n frames
    (an id hidden by the arm in one frame is still found in the others) and counts (B, num_ids).
    An id that appears in no frame gets centroid (0, 0) and count 0.
    """
    b, n, h, w = masks.shape
    v, u = torch.meshgrid(torch.linspace(-1.0, 1.0, h, device=masks.device),
                          torch.linspace(-1.0, 1.0, w, device=masks.device), indexing="ij")
    ids = masks.long().reshape(b, n * h * w)
    counts = torch.zeros(b, num_ids, device=masks.device).scatter_add_(1, ids, torch.ones_like(ids, dtype=torch.float32))
    sums = [torch.zeros(b, num_ids, device=masks.device).scatter_add_(1, ids, grid.reshape(1, h * w).repeat(b, n))
            for grid in (u, v)]
    centroids = torch.stack(sums, dim=-1) / counts.clamp(min=1.0).unsqueeze(-1)
    return centroids, counts


class LinearItemScores(nn.Module):
    """s_k = W_k·v_y: each query learns from scratch which semantic ids an instruction names (labkit 0.3)."""

    def __init__(self, language_dim: int, num_ids: int, queries: int) -> None:
        super().__init__()
        self.queries, self.num_ids = queries, num_ids
        self.query = nn.Linear(language_dim, queries * num_ids)

    def forward(self, language: torch.Tensor) -> torch.Tensor:
        """(B, L) instruction vectors → (B, K, ids) scores."""
        return self.query(language).float().reshape(language.shape[0], self.queries, self.num_ids)


class NameItemScores(nn.Module):
    """s_k(id) = τ_k · cos(P_k v_y, e_id) + b_k[role(id)]: the instruction read against every item's name.

    e_id is the frozen language model's own vector of the item's name ("the cyan star"), so an
    untrained query already scores the items an instruction names highest; P_k starts as the
    identity and learns which differences matter (red star or blue star), τ_k (learned as a log)
    how sharply to choose, and b_k whether query k looks for objects or containers.
    """

    def __init__(self, item_vectors: torch.Tensor, queries: int) -> None:
        super().__init__()
        from labkit.catalog import ITEMS, is_container

        num_ids, dim = item_vectors.shape
        self.queries, self.num_ids = queries, num_ids
        self.register_buffer("item_vectors", F.normalize(item_vectors.float(), dim=-1))  # e_id, (ids, L)
        self.project = nn.Parameter(torch.eye(dim).repeat(queries, 1, 1))  # P_k, (K, L, L)
        self.log_scale = nn.Parameter(torch.full((queries,), math.log(NAME_SCORE_SCALE)))  # log τ_k
        self.role_bias = nn.Parameter(torch.zeros(queries, 2))  # b_k: (object, container)
        roles = [0] * FIRST_ITEM_ID + [int(is_container(item)) for item in ITEMS]
        self.register_buffer("role", torch.tensor(roles), persistent=False)

    def forward(self, language: torch.Tensor) -> torch.Tensor:
        """(B, L) instruction vectors → (B, K, ids) scores."""
        projected = torch.einsum("kij,bj->bki", self.project.float(), language.float())  # P_k v_y, (B, K, L)
        cos = F.normalize(projected, dim=-1) @ self.item_vectors.T  # (B, K, ids)
        return self.log_scale.exp()[None, :, None] * cos + self.role_bias[:, self.role][None]


def item_names(num_ids: int = NUM_SEMANTIC_IDS) -> list[str]:
    """What :class:`NameItemScores` reads for each semantic id: "the cyan star", "the pink pan", …"""
    from labkit.catalog import item_name

    return [f"the {item_name(i)}" for i in range(num_ids)]


class LanguageKeypoints(nn.Module):
    """Where the instruction's things are in a view: K keypoints, each an item the instruction picks out.

    Query k scores every semantic id from the instruction vector v_y (:class:`NameItemScores`,
    or :class:`LinearItemScores` in labkit 0.3's checkpoints); a softmax over the items present
    in the masks gives weights a_k, and keypoint k is Σ_id a_k(id)·c(id), the weighted centroid
    of those items (:func:`item_centroids`, pooled over the stacked frames, so an item the arm
    hides in the newest frame is still found). A query that picks "the cyan star" returns the
    star's centre. Not in the paper: labkit's addition (see the README), built on the paper's
    inputs (the masks the aligned embedding reads).
    """

    def __init__(self, scores: nn.Module) -> None:
        super().__init__()
        self.scores = scores
        self.queries, self.num_ids = scores.queries, scores.num_ids

    def weights(self, masks: torch.Tensor, language: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The softmax weights a_k over the items present (B, K, ids) and the centroids (B, ids, 2)."""
        centroids, counts = item_centroids(masks, self.num_ids)
        present = counts > 0
        present[:, :FIRST_ITEM_ID] = False  # background and robot are never what an instruction names
        weights = torch.softmax(self.scores(language).masked_fill(~present.unsqueeze(1), -1e4), dim=-1)
        return weights, centroids

    @staticmethod
    def pool(weights: torch.Tensor, centroids: torch.Tensor) -> torch.Tensor:
        """Keypoint k = Σ_id a_k(id)·c(id): (B, K, ids) weights and (B, ids, 2) centroids → (B, K, 2)."""
        return torch.einsum("bki,bic->bkc", weights, centroids)

    def forward(self, masks: torch.Tensor, language: torch.Tensor) -> torch.Tensor:
        """(B, n, h, w) masks and (B, L) instruction vectors → (B, 2·K): (u, v) per query."""
        return self.pool(*self.weights(masks, language)).flatten(1)


def keypoint_terms(keypoints: torch.Tensor, ee_state: torch.Tensor, offsets: bool = False) -> torch.Tensor:
    """Features a linear map turns into a position: keypoints and their squares, per cup state.

    The camera maps table points to pixels almost linearly, and the cup state says whether
    the target is the object (empty) or the container (holding); multiplying by it lets one
    linear layer use the right keypoint for each. ``offsets`` appends the cup state itself,
    so the map has a constant per state (the grasp point is not the object's centre).
    """
    q = torch.cat([keypoints, keypoints * keypoints], dim=1)
    terms = (q.unsqueeze(1) * ee_state.unsqueeze(2)).flatten(1)
    return torch.cat([terms, ee_state], dim=1) if offsets else terms


def keypoint_terms_size(keypoint_numbers: int, offsets: bool = False) -> int:
    """How many numbers :func:`keypoint_terms` gives for ``keypoint_numbers`` keypoint coordinates."""
    return 2 * keypoint_numbers * EE_STATE_SIZE + (EE_STATE_SIZE if offsets else 0)  # (q, q²) per cup state


class KeypointHead(nn.Module):
    """The language keypoints of every view and the linear map from them to a position.

    ``keypoints`` (:class:`LanguageKeypoints`) finds K keypoints per view; their (u, v) go to the
    policy's MLP (:attr:`out_features` of them) and, through :func:`keypoint_terms`, to ``pos``, a
    linear map to the action's position (with ``offsets``, the only source of its x, y).
    """

    def __init__(self, scores: nn.Module, views: int, offsets: bool) -> None:
        super().__init__()
        self.keypoints = LanguageKeypoints(scores)
        self.views, self.offsets = views, offsets
        self.pos = nn.Linear(keypoint_terms_size(self.out_features, offsets), 3)

    @property
    def out_features(self) -> int:
        """Numbers the keypoints add to the MLP's input: (u, v) of K keypoints in each view."""
        return KEYPOINT_COORDS * self.keypoints.queries * self.views

    def forward(self, view_masks: list[torch.Tensor], language: torch.Tensor,
                ee_state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Masks (B, n, h, w) of each view, (B, L) instruction vectors, (B, 2) ee_state →
        the keypoints (B, out_features) and the position they give (B, 3), in full precision."""
        points = torch.cat([self.keypoints(masks, language) for masks in view_masks], dim=1)  # (B, 2·K·views)
        with torch.autocast(points.device.type, enabled=False):  # positions want full precision
            terms = keypoint_terms(points.float(), ee_state.float(), offsets=self.offsets)
            return points, self.pos(terms)  # (B, 2·K·views), (B, 3)


class Policy(nn.Module):
    """π_θ: stacked views + instruction vector + ee_state → (pos, rot, release)."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self._language = None  # the frozen encoder is shared, never part of the checkpoint
        self.embedding = ObjectEmbedding(NUM_SEMANTIC_IDS, config.embedding_dim) if config.embedding_dim else None
        trunk = resnet18(weights=None)  # trained from scratch
        trunk.conv1 = nn.Conv2d(config.in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        trunk.fc = nn.Identity()
        self.trunk = trunk
        self.keypoint_head = None
        if config.keypoint_xy and not config.keypoints:
            raise ValueError("keypoint_xy reads x, y from the language keypoints: it needs keypoints > 0")
        if config.keypoints:
            if not config.embedding_dim:
                raise ValueError("keypoints look for the named things in the aligned embedding: "
                                 "they need embedding_dim > 0")
            if config.keypoint_scoring == "names":
                scores = NameItemScores(self.language.encode(item_names()), config.keypoints)
            elif config.keypoint_scoring == "linear":
                scores = LinearItemScores(config.language_dim, NUM_SEMANTIC_IDS, config.keypoints)
            else:
                raise ValueError(f"unknown keypoint_scoring {config.keypoint_scoring!r}; valid: names, linear")
            # with keypoint_xy, the keypoints' linear map is the only source of the position's x, y
            self.keypoint_head = KeypointHead(scores, len(VIEWS), offsets=config.keypoint_xy)
        features = (RESNET18_FEATURES * len(VIEWS) + config.language_dim + EE_STATE_SIZE
                    + (self.keypoint_head.out_features if self.keypoint_head is not None else 0))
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
        """The network input and the masks at the network's size (B, n, h, w) (None without an embedding)."""
        b, n, height, width = rgb.shape[:4]
        if n != self.config.frames:
            raise ValueError(f"this policy stacks {self.config.frames} frame(s), got {n}")
        size = self.config.image_size
        pixels = shrink(rgb.reshape(b * n, height, width, 3).movedim(-1, 1).float(), size, masks=False)
        masks = None
        if self.embedding is not None:
            masks = shrink(seg.reshape(b * n, 1, height, width), size, masks=True)[:, 0]
        image = aligned_input(pixels.movedim(1, -1), masks, self.embedding)  # F = [I; M'], (b·n, C, h, w)
        image = image.reshape(b, n, *image.shape[1:])
        return early_fusion(image), (masks.reshape(b, n, *size) if masks is not None else None)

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
        from_keypoints = None
        if self.keypoint_head is not None:
            points, from_keypoints = self.keypoint_head([masks for _, masks in views], language, batch["ee_state"])
            parts.append(points.to(features))  # (B, 2·K·views)
        out = self.head(torch.cat(parts, dim=1))  # (B, 8)
        pos = out[:, :3].float()  # (B, 3)
        if from_keypoints is not None:
            if self.config.keypoint_xy:  # where on the table: the keypoints alone; how high: both
                pos = torch.cat([torch.zeros_like(pos[:, :2]), pos[:, 2:]], dim=1)
            pos = pos + from_keypoints  # (B, 3)
        return {"pos": pos, "rot": out[:, 3:7], "release": out[:, 7]}  # (B, 3), (B, 4), (B,)

    # ------------------------------------------------------------------ acting

    @property
    def language(self):
        """The frozen language encoder of this config (loaded on first use)."""
        if self._language is None:
            from labkit.language import shared_encoder

            self._language = shared_encoder(self.config.language_model)
            if self._language.dim != self.config.language_dim:
                raise ValueError(f"language model gives {self._language.dim}-d vectors, config expects "
                                 f"{self.config.language_dim}")
        return self._language

    def _history_batch(self, history: list[dict[str, np.ndarray]], instruction: str) -> dict[str, torch.Tensor]:
        """A batch of one from the latest observation of ``history`` (earlier ones feed the frame stack)."""
        from labkit.stacking import stack_observations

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
        if self.keypoints is None:
            raise ValueError(f"the {self.config.name!r} policy has no language keypoints (the paper's network); "
                             "only the keypoint configurations can be explained")
        self.eval()
        batch = self._history_batch(history, instruction)
        out: dict[str, Any] = {"keypoints": {}, "weights": {}, "image_size": self.config.image_size}
        for view in VIEWS:
            _, masks = self._view(batch[f"rgb_{view}"], batch[f"seg_{view}"])
            weights, centroids = self.keypoints.weights(masks, batch["language"])
            out["weights"][view] = weights[0].cpu().numpy()
            out["keypoints"][view] = LanguageKeypoints.pool(weights, centroids)[0].cpu().numpy()
        return out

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

    # ------------------------------------------------------------------ checkpoints

    def save(self, path: str | Path, half: bool = False, extra: dict[str, Any] | None = None) -> Path:
        """Write a checkpoint (weights, config, labkit version) atomically; ``half`` stores fp16 weights."""
        import labkit
        from labkit.atomic import atomic_write

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {k: (v.half() if half and v.is_floating_point() else v) for k, v in self.state_dict().items()}
        payload = {"format": CHECKPOINT_FORMAT, "labkit_version": labkit.__version__,
                   "config": dataclasses.asdict(self.config), "state_dict": state, "extra": extra or {}}
        with atomic_write(path) as file:
            torch.save(payload, file)
        return path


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


def load_policy(path: str | Path, config: str | PolicyConfig | None = None) -> Policy:
    """A checkpoint back to a :class:`Policy`, with its config and image size.

    With ``config`` given, the checkpoint must have been trained with it.
    """
    import labkit

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # a truncated or foreign file
        raise CheckpointError(f"{path} is not a readable labkit checkpoint ({error.__class__.__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a labkit checkpoint of format {CHECKPOINT_FORMAT}")
    try:
        saved = config_from_dict(payload["config"])
    except TypeError as error:
        raise CheckpointError(f"{path} was written by labkit {payload.get('labkit_version')} with a config this "
                              f"version ({labkit.__version__}) does not know: {error}") from None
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
