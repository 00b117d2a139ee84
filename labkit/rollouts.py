"""One episode: the loop that rolls it out, its record, and its one file format on disk.

The layer under the oracle (:mod:`labkit.oracle`), the demonstrations (:mod:`labkit.episodes`,
:mod:`labkit.demos`) and a policy's evaluation (:mod:`labkit.evaluation`): each of them rolls
episodes out with :func:`rollout` and writes them in the same ``.npz`` layout. It imports only the
simulator (:mod:`labkit.env`), :mod:`labkit.atomic` and :mod:`labkit.argcheck`, never torch and never the modules above
it, so that a collection worker stays light and no import goes round in a circle.

The format, described for people in ``data/README.md``: a zip of ``.npy`` arrays named as in
:data:`EPISODE_ARRAYS`, with fixed timestamps, so the same episode gives the same bytes
(:func:`write_npz_atomic`). A demonstration is an oracle episode of exactly
:data:`ACTIONS_PER_EPISODE` actions, with its ``attempt`` index (:func:`episode_arrays`). A saved
:class:`Rollout` holds the same arrays for any number of actions, and instead of ``attempt`` how it
ended: :data:`ROLLOUT_ARRAYS`. A rollout recorded with an expert (DAgger's learner episodes,
:mod:`labkit.dagger`) also holds the expert's labels: :data:`LABEL_ARRAYS`. :meth:`Rollout.load`
reads them all, and the files that labkit 0.6.0 and earlier wrote with ``Rollout.save``
(:data:`LEGACY_HEADER`) and labkit 0.7's ``LearnerEpisode.save`` (:data:`LEARNER_EPISODE_ARRAYS`).
"""

from __future__ import annotations

import io
import json
import zipfile
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from labkit.argcheck import SettingError, number_in_interval, shown
from labkit.atomic import atomic_write
from labkit.env import PutInEnv

#: Actions of a demonstration: the oracle's four moves (above the object, onto it, above the
#: container, into it; paper §4). Notebooks read it as ``oracle.ACTIONS_PER_EPISODE``.
ACTIONS_PER_EPISODE = 4
#: Observations of a demonstration: the initial one and one after each action.
OBSERVATIONS_PER_EPISODE = ACTIONS_PER_EPISODE + 1
#: Version of the demonstration folders' format (data/README.md); bump it when a file's layout changes.
FORMAT_VERSION = 1
#: Fixed zip timestamp: the same episode gives the same file, byte for byte.
ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
#: zlib level for episode files: 1 is several times faster than 6 and barely larger for renders.
ZIP_COMPRESS_LEVEL = 1

#: Arrays of one demonstration file: name -> (dtype, shape; "H", "W" from the image size). A saved
#: rollout has the same arrays but ``attempt``, with any number T of actions (T + 1 observations).
EPISODE_ARRAYS: dict[str, tuple[str, tuple[Any, ...]]] = {
    "rgb_top": ("uint8", (OBSERVATIONS_PER_EPISODE, "H", "W", 3)),
    "rgb_front": ("uint8", (OBSERVATIONS_PER_EPISODE, "H", "W", 3)),
    "seg_top": ("uint8", (OBSERVATIONS_PER_EPISODE, "H", "W")),
    "seg_front": ("uint8", (OBSERVATIONS_PER_EPISODE, "H", "W")),
    "ee_state": ("float32", (OBSERVATIONS_PER_EPISODE, 2)),
    "action_pos": ("float32", (ACTIONS_PER_EPISODE, 3)),
    "action_rot": ("float32", (ACTIONS_PER_EPISODE, 4)),
    "action_release": ("uint8", (ACTIONS_PER_EPISODE,)),
    "pos_error_m": ("float32", (ACTIONS_PER_EPISODE,)),
    "physics_steps": ("int32", (ACTIONS_PER_EPISODE,)),
    "instruction": ("str", ()),
    "attempt": ("int64", ()),
    "seed": ("int64", ()),
}
#: What a saved rollout holds in place of ``attempt``: how the episode ended, and every step's info.
ROLLOUT_ARRAYS: dict[str, tuple[str, tuple[Any, ...]]] = {
    "success": ("bool", ()),
    "failure": ("str", ()),  # why it failed; "" when it did not
    "infos": ("str", ()),  # JSON: the env's info dicts, one per observation
}
#: What a rollout recorded with an expert holds besides: the expert's label and move in each of its first
#: L states (L <= T: a caller may count only the first labels), who acted at each of the T actions, and
#: beta, the chance per action that the expert acted.
LABEL_ARRAYS: dict[str, tuple[str, tuple[Any, ...]]] = {
    "label_pos": ("float32", ("L", 3)),
    "label_rot": ("float32", ("L", 4)),
    "label_release": ("uint8", ("L",)),
    "expert_move": ("int64", ("L",)),
    "expert_acted": ("bool", ("T",)),
    "beta": ("float64", ()),
}
#: What labkit 0.7's ``LearnerEpisode.save`` wrote besides (still read: ``labelled`` cuts the labels, the rest is ignored).
LEARNER_EPISODE_ARRAYS = ("labelled", "round", "action_budget", "seconds")
#: A move a file does not record (labkit 0.7 learner episodes written before the moves were kept).
MOVE_NOT_RECORDED = -1
OBS_KEYS = ("rgb_top", "rgb_front", "seg_top", "seg_front", "ee_state")
ACTION_KEYS = ("action_pos", "action_rot", "action_release")
#: The one array of the files ``Rollout.save`` wrote up to labkit 0.6.0 (observations ``obs_<key>``,
#: ``action_release`` int64, the rest as JSON in ``header``): still read, never written.
LEGACY_HEADER = "header"


class DemoFormatError(ValueError):
    """An episode file or ``meta.json`` that cannot be read as labkit demonstrations."""


def write_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """An ``.npz`` that ``numpy.load`` reads, with fixed timestamps, written atomically."""
    with atomic_write(path) as raw, zipfile.ZipFile(raw, "w", allowZip64=True) as archive:
        for key in sorted(arrays):
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asarray(arrays[key], order="C"), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=ZIP_EPOCH)
            info.external_attr = 0o644 << 16
            archive.writestr(info, buffer.getvalue(), compress_type=zipfile.ZIP_DEFLATED,
                             compresslevel=ZIP_COMPRESS_LEVEL)


def step_arrays(observations: list[dict], actions: list[dict], infos: list[dict]) -> dict[str, np.ndarray]:
    """The per-step arrays of an episode file: observations, actions, and what each action did."""
    arrays = {key: np.stack([obs[key] for obs in observations]) for key in OBS_KEYS}
    arrays["action_pos"] = _stack([a["pos"] for a in actions], np.float32, 3)
    arrays["action_rot"] = _stack([a["rot"] for a in actions], np.float32, 4)
    arrays["action_release"] = np.array([int(a["release"]) for a in actions], np.uint8)
    arrays["pos_error_m"] = np.array([i["pos_error_m"] for i in infos[1:]], np.float32)
    arrays["physics_steps"] = np.array([i["physics_steps"] for i in infos[1:]], np.int32)
    return arrays


def _stack(vectors: list, dtype: type, size: int) -> np.ndarray:
    """(len(vectors), size) of ``dtype``; (0, size) when there are none."""
    if not vectors:
        return np.empty((0, size), dtype)
    return np.stack([np.asarray(v, dtype) for v in vectors])


def episode_arrays(observations: list[dict], actions: list[dict], infos: list[dict],
                   attempt: int, seed: int) -> dict[str, np.ndarray]:
    """The arrays of one demonstration file (:data:`EPISODE_ARRAYS`) from an oracle episode."""
    arrays = step_arrays(observations, actions, infos)
    arrays["instruction"] = np.array(infos[0]["instruction"])
    arrays["attempt"] = np.array(attempt, np.int64)
    arrays["seed"] = np.array(seed, np.int64)
    return arrays


def load_episode(path: Path, height: int, width: int) -> dict[str, np.ndarray]:
    """One demonstration file, checked against :data:`EPISODE_ARRAYS`; errors name the file."""
    advice = "delete it and run collect_demos on the folder again to re-collect that attempt"
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name.removesuffix(".npy"): archive[name] for name in archive.files}
    except Exception as error:  # BadZipFile, bad CRC, EOFError, not-a-zip ValueError, …
        raise DemoFormatError(f"{path}: corrupt or truncated episode file ({type(error).__name__}: {error}); "
                              f"{advice}") from None
    missing = set(EPISODE_ARRAYS) - set(arrays)
    if missing:
        raise DemoFormatError(f"{path}: episode file lacks array(s) {sorted(missing)}; {advice}")
    sizes = {"H": height, "W": width}
    for name, (dtype, shape) in EPISODE_ARRAYS.items():
        want = tuple(sizes.get(d, d) for d in shape)
        got = arrays[name]
        ok_dtype = got.dtype.kind == "U" if dtype == "str" else got.dtype == np.dtype(dtype)
        if not ok_dtype or got.shape != want:
            raise DemoFormatError(f"{path}: array {name!r} is {got.dtype}{list(got.shape)}, expected "
                                  f"{dtype}{list(want)} (image size {height}x{width} from meta.json); {advice}")
    return arrays


@dataclass
class Rollout:
    """One episode as a policy (or the oracle) lived it: what it saw, what it did, how it ended."""

    instruction: str
    seed: int
    observations: list[dict[str, np.ndarray]]
    actions: list[dict[str, Any]]
    success: bool
    failure: str | None = None
    infos: list[dict[str, Any]] = field(default_factory=list)
    #: Recorded with an expert (:func:`rollout`'s ``expert``), else None: ``labels[t]`` and ``moves[t]``, the
    #: expert's action and move in the state of ``observations[t]`` (for the first ``len(labels)`` states);
    #: ``expert_acted[t]``, whether the expert's action was executed at action t instead of the policy's;
    #: ``beta``, the chance per action that it was.
    labels: list[dict[str, Any]] | None = None
    moves: list[int] | None = None
    expert_acted: list[bool] | None = None
    beta: float | None = None

    @property
    def labelled(self) -> int:
        """How many of its states carry an expert label (0 without an expert)."""
        return 0 if self.labels is None else len(self.labels)

    def first_labels(self, count: int) -> "Rollout":
        """The same rollout counting only its first ``count`` labels (a round's quota may end inside an episode)."""
        if self.labels is None or not 0 <= count <= len(self.labels):
            raise ValueError(f"a rollout with {self.labelled} labels keeps 0 to {self.labelled} of them, not {shown(count)}")
        return dataclasses.replace(self, labels=self.labels[:count], moves=self.moves[:count])

    def save(self, path: str | Path) -> Path:
        """Write the rollout as one episode file (atomic): :data:`EPISODE_ARRAYS` and :data:`ROLLOUT_ARRAYS`."""
        path = Path(path)
        if not self.observations:
            raise ValueError("this rollout has no observations (frames) to save; it needs at least the first one")
        missing = [key for key in OBS_KEYS if key not in self.observations[0]]
        if missing:
            raise ValueError(f"a saved rollout's observations hold {list(OBS_KEYS)}; these lack {missing}")
        if len(self.actions) != len(self.observations) - 1 or len(self.infos) != len(self.observations):
            raise ValueError(f"a rollout saves one action between each two observations and one info per "
                             f"observation, as rollout() records them: got {len(self.observations)} observations, "
                             f"{len(self.actions)} actions, {len(self.infos)} infos")
        arrays = step_arrays(self.observations, self.actions, self.infos)
        arrays["instruction"] = np.array(self.instruction)
        arrays["seed"] = np.array(self.seed, np.int64)
        arrays["success"] = np.array(bool(self.success))
        arrays["failure"] = np.array(self.failure or "")
        arrays["infos"] = np.array(json.dumps(self.infos))
        if self.labels is not None:
            arrays.update(self._label_arrays())
        write_npz_atomic(path, arrays)
        return path

    def _label_arrays(self) -> dict[str, np.ndarray]:
        """:data:`LABEL_ARRAYS` of a rollout recorded with an expert, checked against its actions."""
        steps = len(self.actions)
        if len(self.moves or ()) != len(self.labels) or len(self.labels) > steps or len(self.expert_acted or ()) != steps \
                or self.beta is None:
            raise ValueError(f"a rollout recorded with an expert has one move per label, at most one label per action, "
                             f"one expert_acted flag per action and its beta: {steps} actions, {len(self.labels)} "
                             f"labels, {len(self.moves or ())} moves, {len(self.expert_acted or ())} flags, beta {self.beta}")
        return {"label_pos": _stack([a["pos"] for a in self.labels], np.float32, 3),
                "label_rot": _stack([a["rot"] for a in self.labels], np.float32, 4),
                "label_release": np.array([int(a["release"]) for a in self.labels], np.uint8),
                "expert_move": np.array(self.moves, np.int64).reshape(-1),
                "expert_acted": np.array(self.expert_acted, bool).reshape(-1),
                "beta": np.array(self.beta, np.float64)}

    @classmethod
    def load(cls, path: str | Path) -> "Rollout":
        """Read a rollout written by :meth:`save` (now or by labkit 0.6.0 and earlier), or a demonstration file."""
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {name: data[name] for name in data.files}
            return cls._from_legacy(arrays) if LEGACY_HEADER in arrays else cls._from_arrays(arrays)
        except FileNotFoundError:
            raise FileNotFoundError(f"no rollout at {path}") from None
        except (OSError, EOFError, ValueError, KeyError, IndexError, TypeError, AttributeError,
                zipfile.BadZipFile) as error:  # a folder, empty or cut-off bytes, pickled objects, missing arrays
            raise DemoFormatError(f"{path} is not a readable labkit rollout ({error.__class__.__name__})") from None

    @classmethod
    def _from_arrays(cls, arrays: dict[str, np.ndarray]) -> "Rollout":
        """A file of :func:`write_npz_atomic`'s layout; a demonstration (no ``success``) is a success."""
        steps = len(arrays["action_pos"])
        if any(len(arrays[key]) != steps + 1 for key in OBS_KEYS) or len(arrays["action_release"]) != steps:
            raise ValueError("the observations and actions of this file do not add up")
        observations = [{key: arrays[key][t] for key in OBS_KEYS} for t in range(steps + 1)]
        actions = [{"pos": p, "rot": r, "release": int(rel)} for p, r, rel in
                   zip(arrays["action_pos"], arrays["action_rot"], arrays["action_release"])]
        if "success" not in arrays:  # a demonstration: only the oracle's successes are kept
            return cls(str(arrays["instruction"]), int(arrays["seed"]), observations, actions, True)
        rollout = cls(str(arrays["instruction"]), int(arrays["seed"]), observations, actions, bool(arrays["success"]),
                      str(arrays["failure"]) or None, json.loads(str(arrays["infos"])))
        return rollout._with_labels(arrays) if "label_pos" in arrays else rollout

    def _with_labels(self, arrays: dict[str, np.ndarray]) -> "Rollout":
        """This rollout with the expert's labels of a file (:data:`LABEL_ARRAYS`, or labkit 0.7's learner episode)."""
        count = int(arrays["labelled"]) if "labelled" in arrays else len(arrays["label_pos"])
        labels = [{"pos": p, "rot": q, "release": int(rel)} for p, q, rel in
                  zip(arrays["label_pos"], arrays["label_rot"], arrays["label_release"])]
        moves = ([int(m) for m in arrays["expert_move"]] if "expert_move" in arrays
                 else [MOVE_NOT_RECORDED] * len(labels))  # a 0.7 file written before the moves were kept
        acted = [bool(x) for x in arrays["expert_acted"]]
        if len(moves) != len(labels) or not 0 <= count <= len(labels) <= len(self.actions) or len(acted) != len(self.actions):
            raise ValueError("the expert's labels of this file do not match its actions")
        return dataclasses.replace(self, labels=labels[:count], moves=moves[:count], expert_acted=acted,
                                   beta=float(arrays["beta"]))

    @classmethod
    def _from_legacy(cls, arrays: dict[str, np.ndarray]) -> "Rollout":
        """A file of the old ``Rollout.save`` (:data:`LEGACY_HEADER`)."""
        header = json.loads(str(arrays[LEGACY_HEADER]))
        keys = [k for k in arrays if k.startswith("obs_")]
        steps = len(arrays[keys[0]])
        observations = [{k[4:]: arrays[k][t] for k in keys} for t in range(steps)]
        actions = []
        if "action_pos" in arrays:
            actions = [{"pos": p, "rot": r, "release": int(rel)} for p, r, rel in
                       zip(arrays["action_pos"], arrays["action_rot"], arrays["action_release"])]
        return cls(header["instruction"], header["seed"], observations, actions, header["success"],
                   header["failure"], header["infos"])


def rollout(env: PutInEnv, act: Callable[[list[dict[str, np.ndarray]], str], dict[str, Any]], seed: int,
            options: dict[str, Any] | None = None, max_actions: int | None = None, *,
            expert: Callable[[PutInEnv], tuple[int, dict[str, Any]]] | None = None, beta: float = 0.0,
            beta_seed: Any = None) -> Rollout:
    """One episode of ``act(history, instruction) -> action`` until it ends.

    It ends on success or failure, on the env's action budget, or after
    ``max_actions`` actions when that is given (the oracle's script has four).

    With an ``expert`` (``expert(env) -> (move, action)``, e.g. :func:`labkit.expert.label`), every
    state is labelled before its action, and with probability ``beta`` (drawn per action from
    ``numpy.random.default_rng(beta_seed)``) the expert's action is executed instead of ``act``'s:
    DAgger's mixture of the expert and the learner. The rollout then records ``labels``,
    ``moves``, ``expert_acted`` and ``beta``.
    """
    beta = number_in_interval(beta, "beta (the chance per step that the expert acts)")
    if beta and expert is None:
        raise SettingError(f"beta {float(beta):g} asks an expert to act: give rollout an expert (labkit.expert.label)")
    rng = None if expert is None else np.random.default_rng(beta_seed)
    obs, info = env.reset(seed=seed, options=options)
    observations, actions, infos, labels, moves, acted = [obs], [], [info], [], [], []
    done = False
    while not done:
        if rng is None:
            action = act(observations, info["instruction"])
        else:
            move, label = expert(env)
            moves.append(int(move))
            labels.append(label)
            acted.append(bool(rng.random() < beta))
            action = label if acted[-1] else act(observations, info["instruction"])
        obs, _, terminated, truncated, info = env.step(action)
        observations.append(obs)
        actions.append(action)
        infos.append(info)
        done = terminated or truncated or (max_actions is not None and len(actions) >= max_actions)
    record = Rollout(infos[0]["instruction"], seed, observations, actions, bool(info["success"]), info["failure"], infos)
    if rng is None:
        return record
    return dataclasses.replace(record, labels=labels, moves=moves, expert_acted=acted, beta=float(beta))
