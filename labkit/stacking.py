"""Stage 5: frame stacking, the last n observations fed to the network at once (§3.3.2).

When the arm hides an object in one frame, an earlier frame still shows it.
Stacking {F_{t-n+1}, …, F_t} along the channel axis ("early fusion") lets the
first convolution combine them. At the start of an episode fewer than n frames
exist, and the first one is repeated.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

import numpy as np
import torch

from labkit.argcheck import positive_int

T = TypeVar("T")

#: Frames stacked by the seed's best configuration.
DEFAULT_FRAMES = 4


def frame_indices(t: int, n: int) -> list[int]:
    """Indices of the n frames stacked at step t: t-n+1 … t, clipped at 0 (the first frame repeats)."""
    positive_int(n, "n (frames to stack)")
    if t < 0:
        raise ValueError(f"t must be a step of the episode (>= 0), got {t}")
    return [max(0, t - n + 1 + k) for k in range(n)]


def stack_frames(history: Sequence[T], n: int) -> list[T]:
    """The last n entries of ``history``, oldest first; the first is repeated where fewer exist."""
    if not history:
        raise ValueError("history is empty: stacking needs at least one observation")
    return [history[i] for i in frame_indices(len(history) - 1, n)]


def early_fusion(frames: torch.Tensor) -> torch.Tensor:
    """(B, n, C, H, W) stacked frames → (B, n·C, H, W): one image with n·C channels."""
    if frames.dim() != 5:
        raise ValueError(f"expected (batch, frames, channels, height, width), got shape {tuple(frames.shape)}")
    b, n, c, h, w = frames.shape
    return frames.reshape(b, n * c, h, w)


def stack_observations(history: Sequence[dict[str, np.ndarray]], n: int) -> dict[str, np.ndarray]:
    """Stack the last n observations key by key: each array gains a leading frame axis."""
    frames = stack_frames(history, n)
    return {key: np.stack([f[key] for f in frames]) for key in frames[-1]}
