"""labkit's language keypoints: where the instruction's object and container are, and the x, y they give.

Not in the paper. The network of "Imitation Learning for Visual Robotic Manipulation" (§3.3,
:mod:`labkit.policy`) reads the aligned masks only through its ResNet-18, whose global average
pooling cannot place an action precisely at labkit's few CPU minutes of training (its three
rows of Table 2 stay near 4 % held-out; see the README). labkit's ``ours`` and ``no_stacking``
configurations add, per view, K keypoints built on the paper's own inputs: each query scores the
semantic ids from the instruction vector v_y, a softmax over the items present in the masks
picks the named ones, and the keypoint is the centroid of what it picks, pooled over the stacked
frames (:class:`LanguageKeypoints`). Their (u, v) join the MLP's input, and a linear map from
them gives the action's position; with ``keypoint_xy`` its x, y come from the keypoints alone
(:class:`KeypointHead`).

:class:`labkit.policy.Policy` takes all of it through one seam, :func:`build_keypoint_head`,
which gives None for the paper's configurations.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from labkit.catalog import ITEMS, NUM_SEMANTIC_IDS, ROBOT_ID, is_container, item_name

if TYPE_CHECKING:
    from labkit.language import LanguageEncoder
    from labkit.policy import PolicyConfig

#: Language keypoints per view in labkit's configurations.
DEFAULT_KEYPOINTS = 4
#: Numbers of a keypoint: (u, v) in the image, each in [-1, 1].
KEYPOINT_COORDS = 2
#: The first semantic id of a catalog item (0 is the background, 1 the robot).
FIRST_ITEM_ID = ROBOT_ID + 1
#: Initial sharpness τ of :class:`NameItemScores`: cosines of look-alike names differ by a few hundredths.
NAME_SCORE_SCALE = 30.0
#: The scorers a configuration's ``keypoint_scoring`` names.
KEYPOINT_SCORINGS = ("names", "linear")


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


# ------------------------------------------------------------------ which items a query picks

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
    return [f"the {item_name(i)}" for i in range(num_ids)]


# ------------------------------------------------------------------ keypoints

class LanguageKeypoints(nn.Module):
    """Where the instruction's things are in a view: K keypoints, each an item the instruction picks out.

    Query k scores every semantic id from the instruction vector v_y (:class:`NameItemScores`,
    or :class:`LinearItemScores` in labkit 0.3's checkpoints); a softmax over the items present
    in the masks gives weights a_k, and keypoint k is Σ_id a_k(id)·c(id), the weighted centroid
    of those items (:func:`item_centroids`, pooled over the stacked frames, so an item the arm
    hides in the newest frame is still found). A query that picks "the cyan star" returns the
    star's centre.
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


def keypoint_terms_size(keypoint_numbers: int, ee_state_size: int, offsets: bool = False) -> int:
    """How many numbers :func:`keypoint_terms` gives for ``keypoint_numbers`` keypoint coordinates."""
    return 2 * keypoint_numbers * ee_state_size + (ee_state_size if offsets else 0)  # (q, q²) per cup state


class KeypointHead(nn.Module):
    """The language keypoints of every view and the linear map from them to a position.

    ``keypoints`` (:class:`LanguageKeypoints`) finds K keypoints per view; their (u, v) go to the
    policy's MLP (:attr:`out_features` of them) and, through :func:`keypoint_terms`, to ``pos``, a
    linear map to the action's position. With ``offsets`` (a config's ``keypoint_xy``) that map is
    the only source of the position's x, y (:meth:`position`).
    """

    def __init__(self, scores: nn.Module, views: int, offsets: bool, ee_state_size: int) -> None:
        super().__init__()
        self.keypoints = LanguageKeypoints(scores)
        self.views, self.offsets = views, offsets
        self.pos = nn.Linear(keypoint_terms_size(self.out_features, ee_state_size, offsets), 3)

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

    def position(self, pos: torch.Tensor, from_keypoints: torch.Tensor) -> torch.Tensor:
        """The action's position (B, 3): the MLP's ``pos`` plus the keypoints' ``from_keypoints``.

        With ``offsets`` (keypoint_xy), where on the table is the keypoints' alone; how high, both.
        """
        if self.offsets:
            pos = torch.cat([torch.zeros_like(pos[:, :2]), pos[:, 2:]], dim=1)
        return pos + from_keypoints  # (B, 3)

    def explain(self, view_masks: dict[str, torch.Tensor], language: torch.Tensor) -> dict[str, dict]:
        """Per view, the keypoints (K, 2) and their queries' softmax weights (K, ids) of the first batch row."""
        out: dict[str, dict] = {"keypoints": {}, "weights": {}}
        for view, masks in view_masks.items():
            weights, centroids = self.keypoints.weights(masks, language)
            out["weights"][view] = weights[0].cpu().numpy()
            out["keypoints"][view] = LanguageKeypoints.pool(weights, centroids)[0].cpu().numpy()
        return out


def build_keypoint_head(config: PolicyConfig, views: int, ee_state_size: int,
                        language: Callable[[], LanguageEncoder]) -> KeypointHead | None:
    """The keypoint head a config asks for, or None for the paper's network (``keypoints`` 0).

    ``views`` and ``ee_state_size`` are the network's; ``language`` gives the frozen encoder, asked
    for only by the ``names`` scorer (it encodes the items' names once).
    """
    if not config.keypoints:
        if config.keypoint_xy:
            raise ValueError("keypoint_xy reads x, y from the language keypoints: it needs keypoints > 0")
        return None
    if not config.embedding_dim:
        raise ValueError("keypoints look for the named things in the aligned embedding: "
                         "they need embedding_dim > 0")
    if config.keypoint_scoring == "names":
        scores = NameItemScores(language().encode(item_names()), config.keypoints)
    elif config.keypoint_scoring == "linear":
        scores = LinearItemScores(config.language_dim, NUM_SEMANTIC_IDS, config.keypoints)
    else:
        raise ValueError(f"unknown keypoint_scoring {config.keypoint_scoring!r}; valid: {', '.join(KEYPOINT_SCORINGS)}")
    # with keypoint_xy, the keypoints' linear map is the only source of the position's x, y
    return KeypointHead(scores, views, offsets=config.keypoint_xy, ee_state_size=ee_state_size)
