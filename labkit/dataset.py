"""The torch Dataset of a demonstration folder: :class:`DemoDataset`, every transition in memory,
and :func:`collect_demos`, which collects a folder (:func:`labkit.demos.collect`) and loads it.
:meth:`DemoDataset.aggregate` adds rollouts labelled by an expert (DAgger's data, :mod:`labkit.dagger`).

Apart from :mod:`labkit.demos` (collection) because it needs torch, which a collection worker
must not load. It reads only what :func:`labkit.demofolder.read_folder` has checked: a typed
``meta.json``, episode files that are regular files named by attempt and hold that attempt,
and, for a folder marked complete, every episode it claims (else it says which is missing and
how to re-collect it).
"""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from labkit.argcheck import SettingError, int_in_range, positive_int
from labkit.demofolder import check_complete, check_identity, read_folder
from labkit.demos import CollectionSummary, collect
from labkit.rollouts import (
    ACTION_KEYS,
    ACTIONS_PER_EPISODE,
    EPISODE_ARRAYS,
    OBS_KEYS,
    OBSERVATIONS_PER_EPISODE,
    Rollout,
    load_episode,
)
from labkit.tasks import Task

__all__ = ["DemoDataset", "collect_demos"]

#: Observations shrunk at a time by :meth:`DemoDataset.shrunk` (bounds its temporary memory).
SHRINK_CHUNK = 500
#: Where an aggregated dataset's tag sits in ``meta["settings"]`` (a training run resumes only on the
#: same data). The name is DAgger's, the only caller, and stays so that existing runs keep resuming.
TAG_SETTING = "dagger_data"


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
    table, not four copies of the images. Episodes may differ in length
    (:meth:`aggregate`): ``transition_episode`` and ``transition_step`` say where each
    transition comes from. ``repeat``: each transition is seen that many times per epoch
    (``len`` is ``labels * repeat``), so that a small dataset trains as long as a large one.
    """

    summary: CollectionSummary | None = None
    #: What identifies aggregated data (:meth:`aggregate`); None for a demonstration folder.
    tag: dict[str, Any] | None = None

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
        self._shrunk: dict[tuple[int, int], dict[str, np.ndarray]] = {}
        self._set_episodes([ACTIONS_PER_EPISODE] * n_ep, [OBSERVATIONS_PER_EPISODE] * n_ep, repeat=1)

    def _set_episodes(self, steps: Sequence[int], observations: Sequence[int], repeat: int) -> None:
        """The transition tables of episodes of ``steps`` transitions, each stored as ``observations`` frames."""
        bases = np.concatenate([[0], np.cumsum(observations)[:-1]]).astype(np.int64)
        self.episodes = len(steps)
        self.labels = int(sum(steps))
        self.repeat = repeat
        self._steps, self._observations = list(steps), list(observations)
        self.transition_episode = np.repeat(np.arange(len(steps)), steps).astype(np.int64)
        self.transition_step = np.concatenate([np.arange(n) for n in steps] or [[]]).astype(np.int64)
        self._obs_base = bases[self.transition_episode]
        self._episode_base = bases
        self.frame_index = self._index(self.frames)

    def _index(self, frames: int) -> np.ndarray:
        """Row i: the ids in ``self.obs`` of the frames stacked for transition i, oldest first (the
        episode's first frame repeated before it starts, paper §3.3.2)."""
        within = np.clip(self.transition_step[:, None] + np.arange(-frames + 1, 1)[None, :], 0, None)
        return (self._obs_base[:, None] + within).astype(np.int64)

    def __len__(self) -> int:
        return self.labels * self.repeat

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"transition {index} out of range for {len(self)} transitions")
        row = int(index) % self.labels
        item: dict[str, Any] = {key: value[0] for key, value in self.batch(np.array([row])).items()}
        item["release"] = item["release"].reshape(1)
        episode = int(self.transition_episode[row])
        item["instruction"] = self.instructions[episode]
        item["step"] = torch.tensor(int(self.transition_step[row]), dtype=torch.int64)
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
        """The transitions ``index`` names, as int64 rows of the arrays: an index past ``labels`` is a repeat."""
        return np.asarray(index, dtype=np.int64) % self.labels

    def _episodes_of(self, rows: np.ndarray) -> np.ndarray:
        """The episode of each transition row."""
        return self.transition_episode[rows]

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
        other.frame_index = self._index(other.frames)
        return other

    @property
    def nbytes(self) -> int:
        """Bytes held for observations and actions (the index table excluded)."""
        return sum(a.nbytes for a in self.obs.values()) + sum(a.nbytes for a in self.actions.values())

    def episode(self, e: int) -> tuple[list[dict[str, np.ndarray]], list[dict[str, np.ndarray]]]:
        """Episode ``e`` as ``(observations, actions)`` (views, not copies), e.g. for a film strip.

        A demonstration's five observations and four actions; an aggregated rollout's labelled states and their labels.
        """
        if not 0 <= e < self.episodes:
            raise IndexError(f"episode {e} out of range for {self.episodes} episodes")
        o = int(self._episode_base[e])
        rows = np.flatnonzero(self.transition_episode == e)
        observations = [{k: v[o + t] for k, v in self.obs.items()} for t in range(self._observations[e])]
        actions = [{"pos": self.actions["action_pos"][i], "rot": self.actions["action_rot"][i],
                    "release": self.actions["action_release"][i]} for i in rows]
        return observations, actions

    def actions_by_step(self) -> dict[str, np.ndarray]:
        """The oracle's actions as (episodes, 4, …) arrays: ``pos``, ``rot``, ``release``.

        Only for demonstrations: an aggregated dataset's episodes differ in length (read them with :meth:`episode`).
        """
        if any(n != ACTIONS_PER_EPISODE for n in self._steps):
            raise ValueError("an aggregated dataset's episodes have different lengths; read them with episode(e)")
        shape = (self.episodes, ACTIONS_PER_EPISODE)
        return {"pos": self.actions["action_pos"].reshape(*shape, 3),
                "rot": self.actions["action_rot"].reshape(*shape, 4),
                "release": self.actions["action_release"].reshape(shape)}

    def aggregate(self, n_demos: int, rollouts: Sequence[Rollout] = (), frames: int | None = None, repeat: int = 1,
                  tag: dict[str, Any] | None = None) -> "DemoDataset":
        """This dataset's first ``n_demos`` demonstrations and the labelled states of ``rollouts``, as one dataset.

        Each rollout (recorded with an expert, :func:`labkit.rollouts.rollout`) adds its labelled
        states, each with the expert's label, and its frames: frame stacking reads the earlier
        observations of the same episode, as for a demonstration. ``repeat``: passes over the
        transitions per epoch. ``tag``: what identifies the data, kept with the counts and a digest of
        the labels in ``meta["settings"]["dagger_data"]`` (:data:`TAG_SETTING`), so that a training
        run resumes only on the same data. The arrays are copied once; this dataset is unchanged.
        """
        n_demos = int_in_range(n_demos, "n_demos", 0, self.episodes)
        frames = positive_int(self.frames if frames is None else frames, "frames (observations stacked per item)")
        repeat = positive_int(repeat, "repeat (passes over the data per epoch)")
        rollouts = list(rollouts)
        for k, r in enumerate(rollouts):
            if not isinstance(r, Rollout) or r.labels is None:
                raise TypeError(f"rollout {k} is {'a Rollout without expert labels' if isinstance(r, Rollout) else 'a ' + type(r).__name__}: "
                                "aggregate rollouts recorded with an expert (rollout(..., expert=labkit.expert.label))")
            if r.labelled < 1:
                raise SettingError(f"rollout {k} (seed {r.seed}) has no labelled state to add")
            size = tuple(r.observations[0]["rgb_top"].shape[:2])
            if size != tuple(self.image_size):
                raise SettingError(f"rollout {k} was rendered at {size[0]}x{size[1]}, the demonstrations at "
                                   f"{self.image_size[0]}x{self.image_size[1]}: roll it out at the demonstrations' size")
        if n_demos == 0 and not rollouts:
            raise SettingError("an aggregated dataset needs at least one demonstration or learner episode")
        other = copy.copy(self)
        other.frames, other.summary, other._shrunk = frames, None, {}
        other.obs = {key: np.concatenate([self.obs[key][:n_demos * OBSERVATIONS_PER_EPISODE]]
                                         + [np.stack([o[key] for o in r.observations[:r.labelled]]) for r in rollouts])
                     for key in OBS_KEYS}
        labels = {"action_pos": ([a["pos"] for r in rollouts for a in r.labels], np.float32, (-1, 3)),
                  "action_rot": ([a["rot"] for r in rollouts for a in r.labels], np.float32, (-1, 4)),
                  "action_release": ([int(a["release"]) for r in rollouts for a in r.labels], np.uint8, (-1,))}
        other.actions = {key: np.concatenate([self.actions[key][:n_demos * ACTIONS_PER_EPISODE],
                                              np.array(values, dtype).reshape(shape)])
                         for key, (values, dtype, shape) in labels.items()}
        other.instructions = list(self.instructions[:n_demos]) + [r.instruction for r in rollouts]
        other.seeds = np.array([*self.seeds[:n_demos], *(r.seed for r in rollouts)], np.int64)
        other.attempts = np.array([*self.attempts[:n_demos], *([-1] * len(rollouts))], np.int64)
        counts = [r.labelled for r in rollouts]
        other._set_episodes([ACTIONS_PER_EPISODE] * n_demos + counts, [OBSERVATIONS_PER_EPISODE] * n_demos + counts,
                            repeat)
        other.n_demos, other.learner_episodes = n_demos, len(rollouts)
        digest = hashlib.sha256()
        for array in (other.seeds, other.actions["action_pos"], other.actions["action_rot"],
                      other.actions["action_release"], other.transition_episode):
            digest.update(np.ascontiguousarray(array).tobytes())
        other.tag = {**(tag or {}), "demos": n_demos, "learner_episodes": len(rollouts), "labels": other.labels,
                     "repeat": repeat, "digest": digest.hexdigest()[:16]}
        other.meta = json.loads(json.dumps({**self.meta, "settings": {**self.meta["settings"], TAG_SETTING: other.tag}}))
        return other

    def __repr__(self) -> str:
        h, w = self.image_size
        if self.tag is not None:
            return (f"DemoDataset(frames={self.frames}): {self.n_demos} demonstrations and {self.learner_episodes} "
                    f"learner episodes, {self.labels} expert labels (x{self.repeat} per epoch), {h}x{w} images")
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
