"""Stage 4: aligned object embeddings from segmentation masks (§3.3.1).

A mask holds one semantic id per pixel. ``nn.Embedding`` maps every id to a
learned vector of D numbers, turning an H×W mask into a D×H×W image that is
aligned pixel for pixel with the RGB image. Concatenating the two gives the
network F = [I; M'] ∈ R^{(3+D)×H×W}: the colors it sees, and *what* each pixel
belongs to, so that recognising the named object costs it nothing.
"""

from __future__ import annotations

import torch
from torch import nn

from labkit.argcheck import positive_int
from labkit.catalog import NUM_SEMANTIC_IDS

#: Embedding size D of the seed's configuration.
DEFAULT_EMBEDDING_DIM = 8


class ObjectEmbedding(nn.Module):
    """Masks (B, H, W) of integer ids → embedded masks (B, dim, H, W)."""

    def __init__(self, num_ids: int = NUM_SEMANTIC_IDS, dim: int = DEFAULT_EMBEDDING_DIM) -> None:
        super().__init__()
        positive_int(num_ids, "num_ids"), positive_int(dim, "dim")
        self.num_ids, self.dim = num_ids, dim
        self.table = nn.Embedding(num_ids, dim)

    def forward(self, masks: torch.Tensor) -> torch.Tensor:
        return self.vectors(masks).movedim(-1, -3)  # (..., H, W, D) -> (..., D, H, W)

    def vectors(self, masks: torch.Tensor) -> torch.Tensor:
        """Masks (..., H, W) of integer ids → each pixel's vector, (..., H, W, D): the channels last.

        The lookup is ``index_select`` on the table, not ``nn.Embedding``'s own call: the same
        numbers, but its gradient is a scatter-add where nn.Embedding's sorts all ids first: 7 ms
        against 19 ms of a notebook training step on a 2-core AVX2 CPU (torch's profiler).
        """
        if masks.dtype.is_floating_point:
            raise TypeError(f"masks hold integer ids, got dtype {masks.dtype}")
        ids = masks.long()
        if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= self.num_ids):
            raise ValueError(f"mask ids must be in 0..{self.num_ids - 1}, got {int(ids.min())}..{int(ids.max())}")
        return self.table.weight.index_select(0, ids.reshape(-1)).view(*ids.shape, self.dim)


def aligned_input(rgb: torch.Tensor, masks: torch.Tensor | None, embedding: ObjectEmbedding | None) -> torch.Tensor:
    """F = [I; M']: uint8 RGB (..., H, W, 3) scaled to [0, 1], with embedded masks as extra channels.

    Without an embedding (the baseline) the result is the RGB image alone, (..., 3, H, W).
    """
    image = rgb.movedim(-1, -3).float() / 255.0
    if embedding is None:
        return image
    return torch.cat([image, embedding(masks)], dim=-3)
