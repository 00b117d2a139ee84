"""Every figure a notebook shows, as a function a student can call again.

Each function returns the matplotlib ``Figure`` it draws (and draws nothing
else), so notebooks stay free of plotting code and a figure can be saved for a
report with ``fig.savefig(...)``. The figure is closed in pyplot before it is
returned: a notebook shows it once, as the cell's value, whatever the backend.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from labkit import catalog


def _finish(fig: Figure) -> Figure:
    """Detach a finished figure from pyplot so that only the returned value displays it."""
    plt.close(fig)
    return fig


def _mask_colors() -> np.ndarray:
    """One RGB per semantic id: black background, grey robot, the item's own color."""
    colors = np.zeros((catalog.NUM_SEMANTIC_IDS, 3))
    colors[catalog.ROBOT_ID] = (0.45, 0.45, 0.45)
    for item in catalog.ITEMS:
        colors[catalog.semantic_id(item)] = catalog.RGBA[item[0]][:3]
    return colors


def colorize_mask(mask: np.ndarray) -> np.ndarray:
    """A semantic mask (H×W ids) as an RGB image in each item's own color."""
    return _mask_colors()[np.asarray(mask)]


def _legend(ax, masks: Sequence[np.ndarray]) -> None:
    ids = sorted(set(np.unique(np.concatenate([np.ravel(m) for m in masks])).tolist()) - {catalog.BACKGROUND_ID})
    colors = _mask_colors()
    handles = [Patch(color=colors[i], label=f"{i}: {catalog.item_name(i)}") for i in ids]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False)


def show_views(obs: Mapping[str, np.ndarray], title: str | None = None) -> Figure:
    """Both camera views (top row) and their segmentation masks (bottom row), pixel for pixel."""
    fig, axes = plt.subplots(2, 2, figsize=(10, 5.2), constrained_layout=True)
    for col, view in enumerate(("top", "front")):
        axes[0, col].imshow(obs[f"rgb_{view}"])
        axes[0, col].set_title(f"rgb_{view}")
        axes[1, col].imshow(colorize_mask(obs[f"seg_{view}"]), interpolation="nearest")
        axes[1, col].set_title(f"seg_{view} (semantic ids)")
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    _legend(axes[1, 1], [obs["seg_top"], obs["seg_front"]])
    if title:
        fig.suptitle(title)
    return _finish(fig)


def film_strip(frames: Sequence[Mapping[str, np.ndarray]], view: str = "front",
               captions: Sequence[str] | None = None, title: str | None = None) -> Figure:
    """Observations of one episode side by side, one row per view (``"both"`` for two rows)."""
    views = ("top", "front") if view == "both" else (view,)
    fig, axes = plt.subplots(len(views), len(frames), figsize=(2.6 * len(frames), 1.5 * len(views) + 0.6),
                             squeeze=False, constrained_layout=True)
    for row, v in enumerate(views):
        for col, obs in enumerate(frames):
            ax = axes[row, col]
            ax.imshow(obs[f"rgb_{v}"])
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(captions[col] if captions else f"t = {col}", fontsize=9)
            if col == 0:
                ax.set_ylabel(v)
    if title:
        fig.suptitle(title)
    return _finish(fig)


def show_catalog(size_px: int = 96) -> Figure:
    """Every shape of Table 1, rendered alone on the table: objects on top, containers below."""
    from labkit.env import render_item  # the simulator is only needed for this figure

    fig, axes = plt.subplots(2, 5, figsize=(11, 4.6), constrained_layout=True)
    roles = ((catalog.OBJECT_COLORS, catalog.OBJECT_SHAPES), (catalog.CONTAINER_COLORS, catalog.CONTAINER_SHAPES))
    for row, (colors, shapes) in enumerate(roles):
        for col, (color, shape) in enumerate(zip(colors, shapes)):
            ax = axes[row, col]
            ax.imshow(render_item((color, shape), size_px))
            ax.set_title(f"{color} {shape}", fontsize=10)
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0, 0].set_ylabel("objects")
    axes[1, 0].set_ylabel("containers")
    return _finish(fig)


def show_id_palette() -> Figure:
    """Every semantic id a mask can hold, in its mask color."""
    colors = _mask_colors()
    fig, ax = plt.subplots(figsize=(11, 1.2), constrained_layout=True)
    ax.imshow(colors[np.newaxis], aspect="auto", interpolation="nearest", cmap=ListedColormap(colors))
    ax.set_yticks([])
    ax.set_xticks(range(0, catalog.NUM_SEMANTIC_IDS, 2))
    ax.set_title(f"the {catalog.NUM_SEMANTIC_IDS} semantic ids (0 background, 1 robot, then every item)")
    return _finish(fig)
