"""The torch Dataset of a demonstration folder: :class:`DemoDataset`, every transition in memory,
and :func:`collect_demos`, which collects a folder (:func:`labkit.demos.collect`) and loads it.

Apart from :mod:`labkit.demos` (collection) because it needs torch, which a collection worker
must not load. It reads only what :func:`labkit.demofolder.read_folder` has checked: a typed
``meta.json``, episode files that are regular files named by attempt and hold that attempt,
and, for a folder marked complete, every episode it claims (else it says which is missing and
how to re-collect it).
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from labkit.demofolder import check_complete, check_identity, read_folder
from labkit.demos import CollectionSummary, collect
from labkit.rollouts import (
    ACTION_KEYS,
    ACTIONS_PER_EPISODE,
    EPISODE_ARRAYS,
    OBS_KEYS,
    OBSERVATIONS_PER_EPISODE,
    load_episode,
)
from labkit.tasks import Task

__all__ = ["DemoDataset", "collect_demos"]

#: Observations shrunk at a time by :meth:`DemoDataset.shrunk` (bounds its temporary memory).
SHRINK_CHUNK = 500


class DemoDataset(Dataset):
    """The transitions of a demonstration folder, all in memory, as torch tensors.

    ``len(ds)`` is the number of transitions (4 per episode). ``ds[i]`` is a dict:

    * ``rgb_top``, ``rgb_front``: uint8 ``(frames, H, W, 3)``; ``seg_top``, ``seg_front``: uint8
      ``(frames, H, W)`` semantic ids. The last entry is the observation the action was taken
      in; earlier entries are the frames before it, the episode's first frame repeated where
      there are none (paper §3.3.2).
    * ``ee_state``: float32 ``(2,)`` of that observation ([1, 0] empty, [0, 1] holding).
    * ``pos`` float32 ``(3,)`` metres, ``rot`` float32 ``(4,)`` quaternion (x, y, z, w),
      ``release`` float32 ``(1,)``: the oracle's action.
    * ``instruction`` (str), ``episode``, ``step``, ``attempt`` (int64 scalars).

    Every observation is stored **once** (``self.obs``, uint8); frame stacking is a table of
    frame ids (``self.frame_index``, one row per transition), so ``frames=4`` costs the index
    table, not four copies of the images.
    """

    summary: CollectionSummary | None = None

    def __init__(self, path: str | Path, frames: int = 1) -> None:
        if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
            raise ValueError(f"frames (observations stacked per item) must be a positive integer, got {frames!r}")
        self.path = Path(path)
        self.frames = int(frames)
        contents = read_folder(self.path, identities=False)  # each file's identity is checked as it loads
        check_complete(contents)  # a folder marked complete holds exactly the episodes it claims
        self.meta = contents.meta
        settings = self.meta["settings"]
        height, width = settings["image_size"]
        self.image_size = (int(height), int(width))
        files = list(contents.episodes.items())  # (attempt, file), in attempt order
        n_ep = len(files)
        self.obs: dict[str, np.ndarray] = {}
        self.actions: dict[str, np.ndarray] = {}
        for name in OBS_KEYS + ACTION_KEYS + ("pos_error_m", "physics_steps"):
            dtype, shape = EPISODE_ARRAYS[name]
            per = tuple({"H": height, "W": width}.get(d, d) for d in shape)
            target = self.obs if name in OBS_KEYS else self.actions
            target[name] = np.empty((n_ep * per[0], *per[1:]), dtype=dtype)
        self.instructions: list[str] = []
        self.attempts = np.empty(n_ep, np.int64)
        self.seeds = np.empty(n_ep, np.int64)
        for e, (attempt, file) in enumerate(files):
            arrays = load_episode(file, height, width)
            check_identity(file, attempt, int(settings["seed"]), arrays)
            for store in (self.obs, self.actions):
                for name, array in store.items():
                    rows = len(arrays[name])
                    array[e * rows:(e + 1) * rows] = arrays[name]
            self.instructions.append(str(arrays["instruction"]))
            self.attempts[e], self.seeds[e] = arrays["attempt"], arrays["seed"]
        self.episodes = n_ep
        self.frame_index = self._frame_index(n_ep, self.frames)
        self._shrunk: dict[tuple[int, int], dict[str, np.ndarray]] = {}

    @staticmethod
    def _frame_index(n_episodes: int, frames: int) -> np.ndarray:
        """Row i: the ids in ``self.obs`` of the frames stacked for transition i, oldest first."""
        step = np.arange(ACTIONS_PER_EPISODE)[:, None] + np.arange(-frames + 1, 1)[None, :]  # (4, frames)
        within = np.clip(step, 0, None)  # the first frame repeated before the episode starts
        base = np.arange(n_episodes)[:, None, None] * OBSERVATIONS_PER_EPISODE
        return (base + within[None]).reshape(-1, frames).astype(np.int64)

    def __len__(self) -> int:
        return self.episodes * ACTIONS_PER_EPISODE

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"transition {index} out of range for {len(self)} transitions")
        index = int(index) % len(self)
        episode, step = divmod(index, ACTIONS_PER_EPISODE)
        item: dict[str, Any] = {key: value[0] for key, value in self.batch(np.array([index])).items()}
        item["release"] = item["release"].reshape(1)
        item["instruction"] = self.instructions[episode]
        item["step"] = torch.tensor(step, dtype=torch.int64)
        item["attempt"] = torch.tensor(int(self.attempts[episode]), dtype=torch.int64)
        return item

    def batch(self, index: np.ndarray, image_size: tuple[int, int] | None = None) -> dict[str, torch.Tensor]:
        """Transitions ``index`` (an integer array) as one batch, gathered with one fancy index per array.

        What training consumes (``ds[i]`` is one row of it): ``rgb_*`` (B, frames, h, w, 3) and
        ``seg_*`` (B, frames, h, w), uint8 at the data's size or, with ``image_size``, shrunk once to it
        (:meth:`shrunk`: RGB float32 area averages, masks uint8); ``ee_state`` (B, 2) float32;
        ``pos`` (B, 3) metres, ``rot`` (B, 4), ``release`` (B,) float32; ``episode`` (B,) int64.
        """
        index = self._rows(index)
        frames = self.frame_index[index]  # (B, n) observation ids, the last one the action was taken in
        images = self.obs if image_size is None else self.shrunk(image_size)
        batch = {key: torch.from_numpy(images[key][frames]) for key in OBS_KEYS[:4]}
        batch["ee_state"] = torch.from_numpy(self.obs["ee_state"][frames[:, -1]])
        batch["pos"] = torch.from_numpy(self.actions["action_pos"][index])
        batch["rot"] = torch.from_numpy(self.actions["action_rot"][index])
        batch["release"] = torch.from_numpy(self.actions["action_release"][index].astype(np.float32))
        batch["episode"] = torch.from_numpy(self._episodes_of(index))
        return batch

    def _rows(self, index: np.ndarray) -> np.ndarray:
        """The transitions ``index`` names, as int64 rows of the arrays (a subclass may map them)."""
        return np.asarray(index, dtype=np.int64)

    def _episodes_of(self, rows: np.ndarray) -> np.ndarray:
        """The episode of each transition row: four rows per episode here."""
        return rows // ACTIONS_PER_EPISODE

    def shrunk(self, image_size: tuple[int, int]) -> dict[str, np.ndarray]:
        """Every observation shrunk to ``image_size`` as a policy shrinks it (computed once, then kept).

        RGB becomes float32 area averages and masks keep their centre pixels
        (:func:`labkit.policy.shrink`), so a batch of them is exactly what the network makes of the
        full-size images, without redoing it at every step.
        """
        size = tuple(int(s) for s in image_size)
        if size == self.image_size:
            return self.obs
        if size not in self._shrunk:
            from labkit.policy import shrink  # the networks' module only when a shrunk copy is asked for

            out = {}
            for key in OBS_KEYS[:4]:
                parts = []
                for first in range(0, len(self.obs[key]), SHRINK_CHUNK):  # bounded temporary memory
                    images = torch.from_numpy(self.obs[key][first:first + SHRINK_CHUNK])
                    if key.startswith("rgb"):
                        parts.append(shrink(images.movedim(-1, 1).float(), size, masks=False).movedim(1, -1))
                    else:
                        parts.append(shrink(images.unsqueeze(1), size, masks=True)[:, 0])
                out[key] = torch.cat(parts).contiguous().numpy()
            self._shrunk[size] = out
        return self._shrunk[size]

    def with_frames(self, frames: int) -> "DemoDataset":
        """The same data stacking ``frames`` observations (shares the arrays; nothing is read again)."""
        if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
            raise ValueError(f"frames (observations stacked per item) must be a positive integer, got {frames!r}")
        other = copy.copy(self)
        other.frames = int(frames)
        other.frame_index = self._frame_index(self.episodes, other.frames)
        return other

    @property
    def nbytes(self) -> int:
        """Bytes held for observations and actions (the index table excluded)."""
        return sum(a.nbytes for a in self.obs.values()) + sum(a.nbytes for a in self.actions.values())

    def episode(self, e: int) -> tuple[list[dict[str, np.ndarray]], list[dict[str, np.ndarray]]]:
        """Episode ``e`` as ``(observations, actions)`` (views, not copies), e.g. for a film strip."""
        if not 0 <= e < self.episodes:
            raise IndexError(f"episode {e} out of range for {self.episodes} episodes")
        o, a = e * OBSERVATIONS_PER_EPISODE, e * ACTIONS_PER_EPISODE
        observations = [{k: v[o + t] for k, v in self.obs.items()} for t in range(OBSERVATIONS_PER_EPISODE)]
        actions = [{"pos": self.actions["action_pos"][a + t], "rot": self.actions["action_rot"][a + t],
                    "release": self.actions["action_release"][a + t]} for t in range(ACTIONS_PER_EPISODE)]
        return observations, actions

    def actions_by_step(self) -> dict[str, np.ndarray]:
        """The oracle's actions as (episodes, 4, …) arrays: ``pos``, ``rot``, ``release``."""
        shape = (self.episodes, ACTIONS_PER_EPISODE)
        return {"pos": self.actions["action_pos"].reshape(*shape, 3),
                "rot": self.actions["action_rot"].reshape(*shape, 4),
                "release": self.actions["action_release"].reshape(shape)}

    def __repr__(self) -> str:
        h, w = self.image_size
        return (f"DemoDataset({str(self.path)!r}, frames={self.frames}): {self.episodes} episodes, "
                f"{len(self)} transitions, {h}x{w} images, {self.nbytes / 2**20:.1f} MiB")


def collect_demos(path: str | Path, n: int, seed: int = 0, workers: int = 1,
                  n_distractors: int | tuple[int, int] | None = None, *, task: Task | None = None,
                  max_attempts: int | None = None, **env_kwargs: Any) -> DemoDataset:
    """Algorithm 1 into ``path`` (see :func:`labkit.demos.collect`), then the folder loaded as a :class:`DemoDataset`.

    The episodes ask what ``task`` says (a :class:`labkit.tasks.Task`), or a task of ``n_distractors``
    and the ``distractor_sampler``, ``wording``, ``split`` in ``env_kwargs``. The dataset's
    ``summary`` is the :class:`labkit.demos.CollectionSummary` of the run.
    """
    summary = collect(path, n, seed=seed, workers=workers, n_distractors=n_distractors, task=task,
                      max_attempts=max_attempts, **env_kwargs)
    dataset = DemoDataset(path)
    dataset.summary = summary
    return dataset
