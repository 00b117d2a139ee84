"""Every figure a notebook shows, as a function a student can call again.

Each function returns the matplotlib ``Figure`` it draws (and draws nothing
else), so notebooks stay free of plotting code and a figure can be saved for a
report with ``fig.savefig(...)``. The figure is closed in pyplot before it is
returned: a notebook shows it once, as the cell's value, whatever the backend.

The rollout replay (``labkit.widgets``) and its GIF/MP4 need pixels, not figures: the frame
functions at the end (:func:`replay_frame`) return uint8 RGB arrays instead.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from labkit import catalog
from labkit.argcheck import positive_int
from labkit.env import CAMERAS, camera_matrices, render_item
from labkit.rollouts import ACTIONS_PER_EPISODE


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


def _yaw_deg(rot_xyzw: np.ndarray) -> np.ndarray:
    """Turn about the vertical of tip orientations that point down (the oracle's kind), degrees."""
    rot = np.asarray(rot_xyzw, dtype=float)
    return np.degrees(2.0 * np.arctan2(rot[..., 1], rot[..., 0]))


def action_distributions(actions: Mapping[str, np.ndarray], step_names: Sequence[str] | None = None) -> Figure:
    """Histograms of the oracle's actions, one color per step of the episode.

    ``actions`` holds ``pos`` (episodes × steps × 3, metres), ``rot`` (episodes × steps × 4,
    x y z w) and ``release`` (episodes × steps), as :meth:`labkit.DemoDataset.actions_by_step`
    returns them. Positions and the tip's yaw are histograms; release is the fraction per step.
    """
    pos, rot, release = (np.asarray(actions[k]) for k in ("pos", "rot", "release"))
    steps = pos.shape[1]
    names = list(step_names) if step_names else [f"action {t + 1}" for t in range(steps)]
    colors = plt.cm.viridis(np.linspace(0.0, 0.9, steps))
    fig, axes = plt.subplots(1, 5, figsize=(15, 3.0), constrained_layout=True)
    panels = [(pos[..., 0], "x (m)"), (pos[..., 1], "y (m)"), (pos[..., 2], "z (m)"), (_yaw_deg(rot), "yaw (deg)")]
    for ax, (values, label) in zip(axes, panels):
        bins = np.histogram_bin_edges(values, bins=24)
        for t in range(steps):
            ax.hist(values[:, t], bins=bins, color=colors[t], alpha=0.75, label=names[t])
        ax.set_xlabel(label)
    axes[0].set_ylabel("actions")
    axes[3].legend(fontsize=7, frameon=False)
    axes[4].bar(range(steps), release.mean(axis=0), color=colors)
    axes[4].set_xticks(range(steps), [str(t + 1) for t in range(steps)])
    axes[4].set_ylim(0.0, 1.05)
    axes[4].set_xlabel("action")
    axes[4].set_title("release = 1 (fraction)", fontsize=9)
    fig.suptitle(f"oracle actions over {pos.shape[0]} episodes")
    return _finish(fig)


def instruction_coverage(instructions: Sequence[str]) -> Figure:
    """How often each object and each container of Table 1 is named: two color × shape heatmaps."""
    picks = np.zeros((len(catalog.OBJECT_COLORS), len(catalog.OBJECT_SHAPES)), int)
    places = np.zeros((len(catalog.CONTAINER_COLORS), len(catalog.CONTAINER_SHAPES)), int)
    for text in instructions:
        parsed = catalog.parse_instruction(text)
        picks[catalog.OBJECT_COLORS.index(parsed.pick[0]), catalog.OBJECT_SHAPES.index(parsed.pick[1])] += 1
        places[catalog.CONTAINER_COLORS.index(parsed.place[0]), catalog.CONTAINER_SHAPES.index(parsed.place[1])] += 1
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6), constrained_layout=True)
    tables = [(picks, catalog.OBJECT_COLORS, catalog.OBJECT_SHAPES, "object to move"),
              (places, catalog.CONTAINER_COLORS, catalog.CONTAINER_SHAPES, "container")]
    for ax, (counts, colors, shapes, role) in zip(axes, tables):
        image = ax.imshow(counts, cmap="Blues", vmin=0)
        ax.set_xticks(range(len(shapes)), shapes, rotation=30, fontsize=8)
        ax.set_yticks(range(len(colors)), colors, fontsize=8)
        for (r, c), value in np.ndenumerate(counts):
            ax.text(c, r, str(value), ha="center", va="center", fontsize=8,
                    color="white" if value > counts.max() / 2 else "black")
        ax.set_title(f"{role}: {int((counts > 0).sum())}/{counts.size} named")
        fig.colorbar(image, ax=ax, shrink=0.8)
    fig.suptitle(f"instruction coverage over {len(instructions)} episodes")
    return _finish(fig)


def show_embedding_channels(obs: Mapping[str, np.ndarray], embedded: np.ndarray, view: str = "top",
                            max_channels: int = 8) -> Figure:
    """One view's RGB and mask next to the first channels of its embedded mask M' (D×H×W).

    ``embedded`` is what :class:`labkit.ObjectEmbedding` gives for that view's mask (one image,
    no batch axis). Every pixel of an item has the same value in a channel: the channels paint
    each item with its learned vector, aligned pixel for pixel with the RGB image.
    """
    channels = np.asarray(embedded)[:max_channels]
    cols = 2 + len(channels)
    fig, axes = plt.subplots(1, cols, figsize=(2.3 * cols, 1.9), constrained_layout=True)
    axes[0].imshow(obs[f"rgb_{view}"])
    axes[0].set_title(f"rgb_{view}", fontsize=9)
    axes[1].imshow(colorize_mask(obs[f"seg_{view}"]), interpolation="nearest")
    axes[1].set_title(f"seg_{view}", fontsize=9)
    for d, (ax, channel) in enumerate(zip(axes[2:], channels)):
        ax.imshow(channel, cmap="coolwarm", interpolation="nearest")
        ax.set_title(f"M' channel {d}", fontsize=9)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    return _finish(fig)


def learning_curves(histories: Mapping[str, Sequence[Mapping[str, float]]], key: str = "loss") -> Figure:
    """Training loss per epoch of several runs (``{label: TrainResult.history}``), log scale."""
    fig, ax = plt.subplots(figsize=(6.5, 3.4), constrained_layout=True)
    for label, history in histories.items():
        epochs = [h["epoch"] for h in history]
        ax.plot(epochs, [h[key] for h in history], marker="o", markersize=3, label=label)
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel(f"training {key} (eq. 1-3)" if key == "loss" else f"training {key}")
    ax.legend(frameon=False)
    ax.grid(alpha=0.3)
    return _finish(fig)


def similarity_matrix(texts: Sequence[str], vectors: np.ndarray, title: str | None = None) -> Figure:
    """Cosine similarity between instruction vectors (one row per text), as an annotated heatmap."""
    v = np.asarray(vectors, dtype=float)
    unit = v / np.linalg.norm(v, axis=1, keepdims=True)
    sim = unit @ unit.T
    n = len(texts)
    fig, ax = plt.subplots(figsize=(3.0 + 0.9 * n, 1.2 + 0.6 * n), constrained_layout=True)
    image = ax.imshow(sim, cmap="viridis", vmin=min(0.0, float(sim.min())), vmax=1.0)
    ax.set_xticks(range(n), [str(i) for i in range(n)])
    ax.set_yticks(range(n), [f"{i}: {t}" for i, t in enumerate(texts)], fontsize=8)
    for (r, c), value in np.ndenumerate(sim):
        ax.text(c, r, f"{value:.2f}", ha="center", va="center", fontsize=7,
                color="black" if value > 0.6 else "white")
    fig.colorbar(image, ax=ax, shrink=0.8, label="cosine similarity")
    if title:
        ax.set_title(title)
    return _finish(fig)


# --------------------------------------------------------------------------- rollouts: frames and strips

#: Width of the white gap between the two views of a replay frame, in source pixels.
VIEW_GAP_PX = 4
#: How strongly the mask colors cover an item in the mask overlay (0 none, 1 opaque).
MASK_OVERLAY_ALPHA = 0.6
#: How bright the background stays under the mask overlay (1 unchanged), so the items stand out.
MASK_BACKGROUND_DIM = 0.45
#: Height of the caption band of a replay frame, and the size of its letters, at scale 1, pixels.
CAPTION_BAND_PX = 16
CAPTION_FONT_PX = 11


def mask_edges(mask: np.ndarray) -> np.ndarray:
    """True on every pixel whose semantic id differs from a neighbour's (H×W bool): the outlines."""
    m = np.asarray(mask)
    edges = np.zeros(m.shape, bool)
    edges[:-1] |= m[:-1] != m[1:]
    edges[1:] |= m[1:] != m[:-1]
    edges[:, :-1] |= m[:, :-1] != m[:, 1:]
    edges[:, 1:] |= m[:, 1:] != m[:, :-1]
    return edges


def overlay_mask(rgb: np.ndarray, mask: np.ndarray, alpha: float = MASK_OVERLAY_ALPHA) -> np.ndarray:
    """An RGB view with its semantic mask over it (uint8 H×W×3): what the masks say is where.

    Items and robot are painted in their mask colors (``alpha`` of the way), the background is
    dimmed, and every segment is outlined in white.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha is a blend fraction from 0 to 1, got {alpha!r}")
    rgb = np.asarray(rgb, dtype=float)
    mask = np.asarray(mask)
    paint = colorize_mask(mask) * 255.0
    item = (mask != catalog.BACKGROUND_ID)[..., None]
    blended = np.where(item, (1 - alpha) * rgb + alpha * paint, MASK_BACKGROUND_DIM * rgb)
    blended[mask_edges(mask)] = 255.0
    return np.clip(np.rint(blended), 0, 255).astype(np.uint8)


def replay_frame(obs: Mapping[str, np.ndarray], mask_overlay: bool = False, scale: int = 1,
                 caption: str | None = None) -> np.ndarray:
    """One step of a rollout as pixels: top and front views side by side (uint8 RGB).

    ``mask_overlay`` paints each item in its mask color (:func:`overlay_mask`); ``scale`` enlarges
    every pixel to a ``scale``×``scale`` block (small renders stay crisp); ``caption`` is written in
    a white band above the views. The replay widget and :func:`labkit.widgets.save_animation` show
    these frames.
    """
    positive_int(scale, "scale (a whole enlargement factor)")
    views = []
    for view in ("top", "front"):
        rgb = np.asarray(obs[f"rgb_{view}"], dtype=np.uint8)
        views.append(overlay_mask(rgb, obs[f"seg_{view}"]) if mask_overlay else rgb)
    height = views[0].shape[0]
    gap = np.full((height, VIEW_GAP_PX, 3), 255, np.uint8)
    image = np.concatenate([views[0], gap, views[1]], axis=1)
    image = image.repeat(scale, axis=0).repeat(scale, axis=1)
    if caption is None:
        return image
    from PIL import Image, ImageDraw, ImageFont

    band = Image.new("RGB", (image.shape[1], CAPTION_BAND_PX * scale), "white")
    font = ImageFont.load_default(size=CAPTION_FONT_PX * scale)
    ImageDraw.Draw(band).text((2 * scale, 2 * scale), caption, fill="black", font=font)
    return np.concatenate([np.asarray(band), image], axis=0)


def rollout_outcome(rollout) -> str:
    """How a :class:`labkit.rollouts.Rollout` ended, in words: ``success`` or ``failure: why``."""
    if rollout.success:
        return "success"
    why = rollout.failure or f"not in the container after {len(rollout.actions)} action(s)"
    return f"failure: {why}"


def rollout_film_strip(rollout, view: str = "both") -> Figure:
    """A whole rollout as a film strip (:func:`film_strip`), titled with its instruction and outcome.

    The static picture of a replay: what a notebook shows where widgets cannot run.
    """
    if not rollout.observations:
        raise ValueError("this rollout has no observations (frames) to show")
    captions = ["start"] + [f"after action {t}" for t in range(1, len(rollout.observations))]
    title = f"{rollout.instruction!r} (seed {rollout.seed}): {rollout_outcome(rollout)}"
    return film_strip(rollout.observations, view=view, captions=captions, title=title)


# --------------------------------------------------------------------------- the full experiment (Table 2)

def success_curves(table: Mapping, paper: Mapping[str, float] | None = None) -> Figure:
    """Figure 3: validation success rate against epoch for every Table 2 row of a results table.

    ``table`` is what :func:`labkit.experiment.load_table` returns; ``paper`` (config → best
    success) draws the paper's figures as dashed lines of the same colour.
    """
    fig, ax = plt.subplots(figsize=(6.5, 3.6), constrained_layout=True)
    for i, (name, row) in enumerate(table["rows"].items()):
        history = row["success_history"]
        color = f"C{i}"
        ax.plot([h["epoch"] for h in history], [100 * h["success_rate"] for h in history], marker="o",
                color=color, label=f"{name} (test {100 * row['success_final']:.0f} %)")
        if paper and name in paper:
            ax.axhline(100 * paper[name], color=color, linestyle="--", linewidth=1, alpha=0.7)
    ax.set_xlabel("epoch")
    ax.set_ylabel(f"validation success (%), {next(iter(table['rows'].values()))['eval_episodes']} episodes")
    ax.set_ylim(-3, 103)
    ax.grid(alpha=0.3)
    ax.legend(frameon=False, fontsize=8, loc="lower right",
              title="dashed: the paper's best" if paper else None, title_fontsize=8)
    return _finish(fig)


# --------------------------------------------------------------------------- keypoints and failures

#: Colours of the K keypoints in overlays (one per query), and the marker sizes, points.
KEYPOINT_COLORS = ("#ff2d95", "#00e5ff", "#ffe600", "#7cff4f", "#ff8c00", "#b388ff")
KEYPOINT_MARKER_PT = 9
ACTION_MARKER_PT = 12


def world_to_pixels(points_m: np.ndarray, view: str, image_size: tuple[int, int]) -> np.ndarray:
    """World points (N, 3) in metres → (N, 2) pixel (row, col) in a ``view`` image of ``image_size``.

    The same camera matrices the simulator renders with (``labkit.env.CAMERAS``).
    """
    if view not in CAMERAS:
        raise ValueError(f"view must be one of {', '.join(CAMERAS)}, got {view!r}")
    h, w = image_size
    view_m, proj = (np.array(m).reshape(4, 4).T for m in camera_matrices(CAMERAS[view], image_size))
    points = np.atleast_2d(np.asarray(points_m, dtype=float))
    clip = (proj @ view_m @ np.c_[points, np.ones(len(points))].T).T
    ndc = clip[:, :3] / clip[:, 3:4]
    return np.stack([(1.0 - ndc[:, 1]) / 2.0 * h - 0.5, (ndc[:, 0] + 1.0) / 2.0 * w - 0.5], axis=1)


def keypoint_pixels(keypoints: np.ndarray, network_size: tuple[int, int], image_size: tuple[int, int]) -> np.ndarray:
    """Keypoints (K, 2) as (u, v) in [-1, 1] over the network's pixels → (K, 2) (row, col) in the image.

    The network sees every k-th pixel of the masks (centre sampled), so network pixel j is image
    pixel j·k + k//2.
    """
    (nh, nw), (h, w) = network_size, image_size
    k = h // nh
    u, v = np.asarray(keypoints, dtype=float).T
    return np.stack([(v + 1.0) / 2.0 * (nh - 1) * k + k // 2, (u + 1.0) / 2.0 * (nw - 1) * k + k // 2], axis=1)


def _draw_keypoints(ax, obs: Mapping[str, np.ndarray], explanation: Mapping, view: str) -> list[str]:
    """Mark each keypoint on ``ax``; returns one legend line per query: the items it weighs most."""
    h, w = np.asarray(obs[f"rgb_{view}"]).shape[:2]
    pixels = keypoint_pixels(explanation["keypoints"][view], explanation["image_size"], (h, w))
    lines = []
    for k, ((row, col), weights) in enumerate(zip(pixels, explanation["weights"][view])):
        color = KEYPOINT_COLORS[k % len(KEYPOINT_COLORS)]
        ax.plot(col, row, marker="o", markersize=KEYPOINT_MARKER_PT, markerfacecolor="none", markeredgewidth=2,
                color=color)
        ax.text(col, row, str(k + 1), color=color, fontsize=7, ha="center", va="center", fontweight="bold")
        top = np.argsort(weights)[::-1][:2]
        lines.append(f"{k + 1}: " + ", ".join(f"{catalog.item_name(int(i))} {weights[i]:.0%}" for i in top
                                               if weights[i] >= 0.01))
    return lines


def keypoint_overlay(obs: Mapping[str, np.ndarray], explanation: Mapping, title: str | None = None) -> Figure:
    """Both views with the policy's language keypoints drawn on them (:meth:`labkit.Policy.explain`).

    Each numbered circle is one query's keypoint: the weighted centre of the items it picks; the
    legend under each view names the items each query weighs most, with their weights.
    """
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4), constrained_layout=True)
    for ax, view in zip(axes, ("top", "front")):
        ax.imshow(obs[f"rgb_{view}"])
        ax.set_axis_off()
        lines = _draw_keypoints(ax, obs, explanation, view)
        ax.set_title(f"{view} view", fontsize=9)
        ax.text(0.0, -0.04, "\n".join(lines), transform=ax.transAxes, fontsize=7, va="top", family="monospace")
    if title:
        fig.suptitle(title, fontsize=10)
    return _finish(fig)


def explained_rollout(rollout, explanations: Sequence[Mapping], env_views: Sequence[str] = ("top", "front")) -> Figure:
    """A rollout step by step: both views at every action with the target, the move and the keypoints.

    Column t is the observation action t+1 was taken in. The named item the oracle would go for
    (the object while the cup is empty, the container while it holds something) is outlined in
    white; the red cross is where the policy sent the tip; the numbered circles are the keypoints
    (``explanations[t]`` from :meth:`labkit.Policy.explain` on the observations up to t).
    """
    if not rollout.actions:
        raise ValueError("this rollout took no action: there is nothing to explain")
    if len(explanations) != len(rollout.actions):
        raise ValueError(f"need one explanation per action ({len(rollout.actions)}), got {len(explanations)}")
    named = catalog.parse_instruction(rollout.instruction)
    steps = len(rollout.actions)
    fig = plt.figure(figsize=(2.6 * steps, 2.2 * len(env_views) + 0.9), constrained_layout=True)
    fig.suptitle(f"{rollout.instruction!r} (seed {rollout.seed}): {rollout_outcome(rollout)}", fontsize=9)
    axes = np.atleast_2d(fig.subplots(len(env_views), steps, squeeze=False))
    for t, action in enumerate(rollout.actions):
        obs = rollout.observations[t]
        target = named.pick if obs["ee_state"][0] > 0.5 else named.place
        for row, view in enumerate(env_views):
            ax = axes[row, t]
            rgb, mask = np.asarray(obs[f"rgb_{view}"]), np.asarray(obs[f"seg_{view}"])
            image = rgb.copy()
            image[mask_edges(mask == catalog.semantic_id(target)) & (mask == catalog.semantic_id(target))] = 255
            ax.imshow(image)
            ax.set_axis_off()
            r, c = world_to_pixels(np.asarray(action["pos"])[None], view, rgb.shape[:2])[0]
            ax.plot(c, r, marker="x", color="red", markersize=ACTION_MARKER_PT, markeredgewidth=2)
            _draw_keypoints(ax, obs, explanations[t], view)
            if row == 0:
                x, y, z = np.asarray(action["pos"], dtype=float)
                ax.set_title(f"action {t + 1}: ({x:.2f}, {y:.2f}, {z:.2f}) m, release {int(action['release'])}\n"
                             f"target: {' '.join(target)}", fontsize=7)
    return _finish(fig)


def scene_gallery(observations: Sequence[Mapping[str, np.ndarray]], titles: Sequence[str],
                  view: str = "top") -> Figure:
    """One view of several scenes side by side, each under its title (e.g. the instruction it asks)."""
    if len(observations) != len(titles) or not observations:
        raise ValueError(f"need one title per observation and at least one, got {len(observations)} and {len(titles)}")
    fig, axes = plt.subplots(1, len(observations), figsize=(3.4 * len(observations), 2.4), squeeze=False,
                             constrained_layout=True)
    for ax, obs, title in zip(axes[0], observations, titles):
        ax.imshow(obs[f"rgb_{view}"])
        ax.set_title(title, fontsize=8, wrap=True)
        ax.set_axis_off()
    return _finish(fig)


def generalization_chart(table: Mapping) -> Figure:
    """Success of every generalization row with its 95 % interval, the baseline's beside it, the target as a tick.

    ``table`` is what :func:`labkit.generalization.load_results` returns.
    """
    from labkit.generalization import generalization_rows  # imports torch: the other figures here do without it

    rows = generalization_rows(table)
    fig, ax = plt.subplots(figsize=(7.5, 0.45 * len(rows) + 1.0), constrained_layout=True)
    for y, row in enumerate(rows):
        for result, offset, style in ((row, -0.15, dict(color="C0", marker="o")),
                                      (row["baseline"], 0.15, dict(color="C7", marker="s", fillstyle="none"))):
            if result is None:
                continue
            rate = 100 * result["successes"] / result["episodes"]
            low, high = (100 * v for v in result["interval"])
            ax.errorbar(rate, y + offset, xerr=[[rate - low], [high - rate]], linestyle="none", capsize=3, **style)
        if row["target"] is not None:
            ax.plot([100 * row["target"]] * 2, [y - 0.35, y + 0.35], color="C3", linewidth=1.5)
    ax.set_yticks(range(len(rows)), [row["label"] for row in rows], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("success on 100 held-out episodes (%), 95 % Wilson interval")
    ax.set_xlim(min(60, min(100 * r["interval"][0] for r in rows) - 5), 101)
    ax.grid(axis="x", alpha=0.3)
    ax.legend(handles=[plt.Line2D([], [], color="C0", marker="o", linestyle="none", label="robust ours"),
                       plt.Line2D([], [], color="C7", marker="s", fillstyle="none", linestyle="none", label="baseline"),
                       plt.Line2D([], [], color="C3", label="target")],
              frameon=False, fontsize=8, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=3)
    return _finish(fig)


# --------------------------------------------------------------------------- DAgger (notebook 09)


def covariate_shift(demos: np.ndarray, learner: np.ndarray, move_names: Sequence[str],
                    titles: Sequence[str] = ("the demonstrations", "the learner's own episodes")) -> Figure:
    """Where the states are: for each action index (rows) the expert's move there (columns), as counts.

    ``demos`` and ``learner`` are :func:`labkit.dagger.moves_by_step` tables (actions × moves). The
    demonstrations fill the plan's diagonal only; every learner state off it is one no
    demonstration shows. Each panel is shaded by its own share of states per cell.
    """
    tables = [np.asarray(demos), np.asarray(learner)]
    if tables[0].shape != tables[1].shape or tables[0].shape[1] != len(move_names):
        raise ValueError(f"both tables must be actions x {len(move_names)} moves of the same shape, got "
                         f"{tables[0].shape} and {tables[1].shape}")
    steps = tables[0].shape[0]
    fig, axes = plt.subplots(1, 2, figsize=(9.5, 0.9 + 0.42 * steps), constrained_layout=True, sharey=True)
    for ax, counts, title in zip(axes, tables, titles):
        share = counts / max(1, counts.sum())
        ax.imshow(share, cmap="Blues", vmin=0, vmax=max(1e-9, float(share.max())), aspect="auto")
        for (t, m), n in np.ndenumerate(counts):
            if n:
                ax.text(m, t, str(int(n)), ha="center", va="center", fontsize=8,
                        color="white" if share[t, m] > 0.6 * share.max() else "black")
        for t in range(min(steps, ACTIONS_PER_EPISODE)):  # the plan: move t at action t, for the oracle's actions
            ax.add_patch(plt.Rectangle((t - 0.5, t - 0.5), 1, 1, fill=False, edgecolor="C1", linewidth=1.2))
        ax.set_xticks(range(len(move_names)), [n.replace(", ", ",\n").replace(" the ", "\nthe ") for n in move_names],
                      fontsize=7)
        ax.set_title(f"{title}: {int(counts.sum())} states", fontsize=9)
        ax.set_xlabel("the expert's move in the state")
    axes[0].set_yticks(range(steps), [f"action {t}" for t in range(steps)], fontsize=8)
    axes[0].set_ylabel("when (action index)")
    return _finish(fig)


def dagger_rounds(results: Mapping) -> Figure:
    """DAgger's held-out success after each round against BC's, by expert labels used, with 95 % intervals.

    ``results`` is what :func:`labkit.dagger.compare` returns: one line per budget for DAgger's
    rounds (round 0 is BC on fewer demonstrations), and BC at the budget's labels as a square.
    """
    fig, ax = plt.subplots(figsize=(6.5, 3.6), constrained_layout=True)
    for i, row in enumerate(results["budgets"]):
        color = f"C{i}"
        rounds = row["dagger"]["rounds"]
        labels = [r["labels"] for r in rounds]
        rates = np.array([100 * r["success_rate"] for r in rounds])
        low = rates - [100 * r["interval"][0] for r in rounds]
        high = [100 * r["interval"][1] for r in rounds] - rates
        ax.errorbar(labels, rates, yerr=[low, high], marker="o", color=color, capsize=3,
                    label=f"DAgger, rounds 0–{len(rounds) - 1} ({row['labels']} labels)")
        for r, x, y in zip(rounds, labels, rates):
            ax.annotate(f"r{r['round']}", (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7, color=color)
        bc = row["bc"]
        y = 100 * bc["success_rate"]
        ax.errorbar([bc["labels"]], [y], yerr=[[y - 100 * bc["interval"][0]], [100 * bc["interval"][1] - y]],
                    marker="s", markersize=7, color=color, mfc="white", capsize=3, linestyle="none",
                    label=f"BC, {bc['demos']} demonstrations ({bc['labels']} labels)")
    episodes = results["budgets"][0]["bc"]["episodes"]
    ax.set_xlabel("expert labels used")
    ax.set_ylabel(f"held-out success (%), {episodes} episodes")
    ax.set_ylim(-3, 103)
    ax.grid(alpha=0.3)
    ax.legend(frameon=False, fontsize=8)
    return _finish(fig)
