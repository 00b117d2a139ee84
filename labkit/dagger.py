"""Stage 9: DAgger, the learner's own states labelled by an expert that reads the simulator.

Why a stage of its own: behavioural cloning (stages 4–6) trains only on the oracle's states. A
learned policy errs a little, drifts into states no demonstration shows (a grip just missed, the
tip beside the object) and has no data there: covariate shift. DAgger (Ross, Gordon and Bagnell,
2011) rolls the *learner* out, asks the expert what it would do in every state the learner
visits, adds those labels to the data and retrains. Two things the earlier stages lack make that
possible here:

* an expert that labels **any** state (:func:`expert_action`): the oracle
  (:mod:`labkit.oracle`) counts actions; this one reads what the cup holds and where the tip is,
  as notebook 02's homework ``expert_action(env)`` does (this is its reference);
* episodes that leave room to try again (:data:`DAGGER_ACTION_BUDGET` actions, where the oracle's
  script has four): a policy that misses a grip can press again. The env, its success test and
  the oracle's demonstrations are unchanged (:data:`labkit.env.DEFAULT_ACTION_BUDGET` is the same
  eight; the demonstrations stop at the script's four actions).

The experiment (:func:`compare`) is fair by construction: at each budget of expert labels, BC
trains on that many labels of demonstrations (four per episode), DAgger on fewer demonstrations
plus its relabelled learner states, exactly as many labels in all; every training run starts
from scratch with the same recipe and sees the same number of samples (:data:`TRAIN_SAMPLES`);
every policy, BC's included, is judged on the same held-out seeds with the same eight-action
budget, so BC may retry too. Everything resumes from its output folder (demonstrations, learner
episodes, checkpoints, and ``state.json``, written atomically), and a folder made with other
settings is refused.

Seeds (disjoint from every other range labkit uses: demonstrations hash (seed, attempt),
validation 1,000,000+, Table 2's test 2,000,000+, generalization 3,000,000+): learner episodes
of round r use :data:`ROLLOUT_SEED` + r · :data:`ROUND_SEED_STRIDE` + k, the held-out test
:data:`TEST_SEED` + k; both skip any seed of the demonstrations.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from labkit import __version__
from labkit.argcheck import SettingError, int_in_range, is_int, positive_int, seed_int, shown
from labkit.atomic import UnreadableFileError, read_json, write_text
from labkit.catalog import parse_instruction
from labkit.checkpoints import load_policy
from labkit.dataset import DemoDataset, collect_demos
from labkit.demofolder import read_meta
from labkit.demos import max_workers
from labkit.devices import resolve_device
from labkit.env import DOWN_QUAT_XYZW, WORKSPACE_M, PutInEnv
from labkit.evaluation import evaluate
from labkit.folderlock import LOCK_FILE, folder_lock, is_bookkeeping, remove_stale_temporaries
from labkit.oracle import ACTIONS_PER_EPISODE, APPROACH_HEIGHT_M, STEP_NAMES, waypoint
from labkit.policy import get_config
from labkit.progress import note
from labkit.rollouts import (ACTION_KEYS, OBS_KEYS, OBSERVATIONS_PER_EPISODE, DemoFormatError, Rollout, step_arrays,
                             write_npz_atomic)
from labkit.stats import success_interval
from labkit.tasks import DEFAULT_DISTRACTORS, Task
from labkit.training import Recipe, TrainResult, get_recipe, precision_name, train, trained_config

__all__ = ["AggregatedDataset", "CLI_SCALE", "DAGGER_ACTION_BUDGET", "DaggerSettingsError", "LearnerEpisode", "MissedGrip",
           "NOTEBOOK_SCALE", "SCALES", "Scale", "check_run", "compare", "conclusion", "dagger_env", "dagger_loop", "default_results", "expert_action", "expert_step", "expert_waypoint",
           "first_grasp_missed", "format_results", "hovering_near", "learner_rollout", "load_results", "moves_by_step", "off_plan_share",
           "oracle_moves_by_step", "policy_folder", "recovery", "round_episodes"]

# --------------------------------------------------------------------------- constants

#: Actions a DAgger episode (a learner rollout, and every evaluation of :func:`compare`) may take: the
#: oracle's four and four more, room to press again after a missed grip. It is the env's own default
#: (:data:`labkit.env.DEFAULT_ACTION_BUDGET`), named here because the comparison depends on it.
DAGGER_ACTION_BUDGET = 8
#: Index of the plan's grasp ("down onto it") among the oracle's actions: the first grasp of an episode.
GRASP_ACTION = 1
#: :func:`expert_step`'s answer when the cup holds the wrong item: put it down where the tip is.
PUT_DOWN = len(STEP_NAMES)
#: What each of :func:`expert_step`'s answers does: the oracle's four, and putting a wrong item down.
EXPERT_STEP_NAMES = (*STEP_NAMES, "put the wrong item down")
#: Height (metres) above the table at which a wrongly gripped item is released (it drops that far).
PUT_DOWN_CLEARANCE_M = 0.02
#: Heights (metres) above a grasp or drop point between which the tip counts as hovering there,
#: ready to descend (:func:`expert_step`): half and one and a half times the oracle's approach height.
HOVER_BAND_M = (APPROACH_HEIGHT_M / 2, 1.5 * APPROACH_HEIGHT_M)
#: Base seed of the learner episodes; round r's episode k uses ROLLOUT_SEED + r * ROUND_SEED_STRIDE + k.
ROLLOUT_SEED = 4_000_000
#: Seeds per round: the most learner episodes (and so expert labels) one round may use.
ROUND_SEED_STRIDE = 10_000
#: Most DAgger rounds (their seeds stay below TEST_SEED).
MAX_ROUNDS = (1_000_000 // ROUND_SEED_STRIDE) - 1
#: Base seed of the held-out test episodes every policy of the comparison is judged on.
TEST_SEED = 5_000_000
#: Most test episodes (their seeds stay in their own million).
MAX_EVAL_EPISODES = 1_000_000
#: Largest label budget (a hundred thousand demonstrations' worth).
MAX_BUDGET_LABELS = 400_000
#: Samples each training run sees, whatever its data's size: the notebook recipe's own run (300
#: demonstrations, 4 labels each, 7 epochs). A smaller dataset is repeated within each epoch
#: (:class:`AggregatedDataset`'s ``repeat``), so that a small budget is not also an under-trained one,
#: and BC and DAgger at one budget train for the same epochs on the same number of samples.
TRAIN_SAMPLES = 300 * ACTIONS_PER_EPISODE * 7
#: Version of ``state.json`` and of the results file.
STATE_FORMAT = 1
RESULTS_FORMAT = 1
STATE_FILE = "state.json"
EPISODE_NAME = "episode_{:06d}.npz"
#: Arrays a learner episode file holds beside a saved rollout's (:data:`labkit.rollouts.ROLLOUT_ARRAYS`).
LEARNER_ARRAYS = ("label_pos", "label_rot", "label_release", "expert_acted", "labelled", "round", "beta",
                  "action_budget", "seconds")
#: The array of each state's expert move (:func:`expert_step`), kept beside the labels; a file without it
#: (one written before the moves were kept) reads as moves not recorded, :data:`MOVE_NOT_RECORDED`.
MOVES_ARRAY = "expert_move"
MOVE_NOT_RECORDED = -1


class DaggerSettingsError(ValueError):
    """A DAgger output folder made with other settings (or not made by :func:`compare` at all)."""


# --------------------------------------------------------------------------- the state-reading expert


def _over(tip: np.ndarray, point: np.ndarray, radius_m: float) -> bool:
    """Whether the tip is over ``point``: closer on the table (x, y) than ``radius_m``."""
    return bool(np.hypot(*(np.asarray(tip) - np.asarray(point))[:2]) < radius_m)


def hovering_near(tip: Sequence[float], point: Sequence[float]) -> bool:
    """Whether the tip hovers where the descent onto ``point`` can start: :data:`HOVER_BAND_M` above it,
    and no farther aside (on the table) than it is above, so that the straight move down is steeper than 45°."""
    tip, point = np.asarray(tip), np.asarray(point)
    above_m = float(tip[2] - point[2])
    aside_m = float(np.hypot(*(tip - point)[:2]))
    return HOVER_BAND_M[0] <= above_m <= HOVER_BAND_M[1] and aside_m <= above_m


def _ready_to_descend(tip: np.ndarray, point: np.ndarray, radius_m: float) -> bool:
    """Over ``point`` (:func:`_over`), or hovering near it (:func:`hovering_near`)."""
    return _over(tip, point, radius_m) or hovering_near(tip, point)


def expert_step(env: PutInEnv) -> int:
    """Which move the expert makes in the env's current state: an index of :data:`EXPERT_STEP_NAMES`.

    Read from the state, never from a count of actions. The cup empty: down onto the object once the
    tip is ready to descend onto it, else above it. The cup holding the object: into the container
    once the tip is ready to descend into it, else above it. The cup holding anything else: put it
    down (:data:`PUT_DOWN`). *Ready to descend* is over the point (closer, on the table, than the
    item's footprint radius), as on every state of the oracle's own episodes, or hovering near it
    (:func:`hovering_near`): a learner that stopped a few centimetres off at the approach height is
    told to go down onto the right point, the correction and the plan's next move in one action,
    instead of to hover again (a label that looks like the demonstrations' "down onto it" state but
    says the opposite). After a missed grip the cup is empty and the tip low: the grasp again if it
    is still over the object, else above it.
    """
    env = env.unwrapped  # type: ignore[assignment]
    if not isinstance(env, PutInEnv):
        raise TypeError(f"the expert reads a labkit PutInEnv, got {type(env).__name__}")
    pick, place = env.instruction.pick, env.instruction.place
    held = env.holding
    tip, _ = env.tip_pose()
    if held is not None and held != pick:
        return PUT_DOWN
    if held == pick:
        return 3 if _ready_to_descend(tip, env.drop_point(place, pick), env.shape_info(place).radius_m) else 2
    return 1 if _ready_to_descend(tip, env.grasp_point(pick), env.shape_info(pick).radius_m) else 0


def expert_waypoint(env: PutInEnv) -> tuple[np.ndarray, int]:
    """The expert's noiseless tip target (metres, world frame) and release flag in the current state.

    One of :func:`labkit.oracle.waypoint`'s answers, or, with a wrong item on the cup, the tip
    lowered where it is until that item's base is :data:`PUT_DOWN_CLEARANCE_M` above the table, released.
    """
    env = env.unwrapped  # type: ignore[assignment]
    step = expert_step(env)
    if step == PUT_DOWN:
        tip, _ = env.tip_pose()
        return np.array([tip[0], tip[1], env.shape_info(env.holding).height_m + PUT_DOWN_CLEARANCE_M]), 1
    return waypoint(env, step)


def expert_action(env: PutInEnv) -> dict[str, Any]:
    """The expert's action in the env's current state, as the env takes it and training's labels are stored.

    ``{"pos": float32 (3,) metres inside the workspace, "rot": float32 (4,) the tip straight down
    (:data:`labkit.env.DOWN_QUAT_XYZW`), "release": 0 or 1}``: the oracle's action without its noise.
    """
    target, release = expert_waypoint(env)
    return {"pos": np.clip(target, WORKSPACE_M[:, 0], WORKSPACE_M[:, 1]).astype(np.float32),
            "rot": DOWN_QUAT_XYZW.astype(np.float32), "release": int(release)}


# --------------------------------------------------------------------------- recovery


def first_grasp_missed(rollout: Rollout) -> bool:
    """Whether the cup did not hold the named object after the plan's grasp (action :data:`GRASP_ACTION`).

    An episode that ended before that action counts as missed: it never held the object.
    """
    pick = " ".join(parse_instruction(rollout.instruction).pick)
    after = GRASP_ACTION + 1  # infos[0] is the reset's
    return len(rollout.infos) <= after or rollout.infos[after].get("holding") != pick


def recovery(rollouts: Sequence[Rollout]) -> dict[str, Any]:
    """Of the rollouts whose first grasp missed (:func:`first_grasp_missed`), how many still succeeded.

    ``{"missed", "recovered", "rate" (None when none missed), "interval" (Wilson 95 %, or None),
    "recovered_seeds"}``: the seeds of the recoveries, to roll one out again and watch it.
    """
    missed = [r for r in rollouts if first_grasp_missed(r)]
    recovered = [int(r.seed) for r in missed if r.success]
    return {"missed": len(missed), "recovered": len(recovered),
            "rate": len(recovered) / len(missed) if missed else None,
            "interval": list(success_interval(len(recovered), len(missed))) if missed else None,
            "recovered_seeds": recovered}


# --------------------------------------------------------------------------- covariate shift


def moves_by_step(episodes: Sequence[LearnerEpisode], steps: int = DAGGER_ACTION_BUDGET) -> np.ndarray:
    """How often the expert's answer in a labelled state was each move, by the action's index in its episode.

    ``counts[t, m]``: the labelled states at action ``t`` (``0 … steps - 1``) where :func:`expert_step`
    said move ``m`` (:data:`EXPERT_STEP_NAMES`). The oracle's demonstrations fill only the diagonal
    of its first four rows (:func:`oracle_moves_by_step`): every state off it is one no
    demonstration shows, the covariate shift DAgger labels.
    """
    counts = np.zeros((positive_int(steps, "steps"), len(EXPERT_STEP_NAMES)), np.int64)
    for k, ep in enumerate(episodes):
        if not isinstance(ep, LearnerEpisode):
            raise TypeError(f"episode {k} is a {type(ep).__name__}, not a LearnerEpisode")
        for t, move in enumerate(ep.moves[:ep.labelled]):
            if move == MOVE_NOT_RECORDED:
                raise ValueError(f"episode {k} (seed {ep.rollout.seed}) was saved without its expert moves: "
                                 "roll it out again")
            if t < steps:
                counts[t, move] += 1
    return counts


def oracle_moves_by_step(demonstrations: int, steps: int = DAGGER_ACTION_BUDGET) -> np.ndarray:
    """:func:`moves_by_step` of ``demonstrations`` oracle episodes: along the plan, move t at action t.

    The expert's answer equals the oracle's plan at every state of the oracle's episodes (a test holds
    labkit to it), so this is counted, not rolled out.
    """
    counts = np.zeros((positive_int(steps, "steps"), len(EXPERT_STEP_NAMES)), np.int64)
    for t in range(min(ACTIONS_PER_EPISODE, steps)):
        counts[t, t] = int_in_range(demonstrations, "demonstrations", 0, MAX_BUDGET_LABELS)
    return counts


def off_plan_share(counts: np.ndarray) -> float:
    """The share of the states counted in ``counts`` (:func:`moves_by_step`) that no demonstration shows."""
    counts = np.asarray(counts)
    total = int(counts.sum())
    if total == 0:
        raise ValueError("no states counted")
    on_plan = sum(int(counts[t, t]) for t in range(min(ACTIONS_PER_EPISODE, counts.shape[0])))
    return (total - on_plan) / total


# --------------------------------------------------------------------------- a learner rollout


def _check_fraction(value: Any, name: str, low: float = 0.0, high: float = 1.0, open_low: bool = False,
                    open_high: bool = False) -> float:
    """``value`` as a float in the interval, or a SettingError saying what is valid."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) \
        and math.isfinite(float(value))
    if ok:
        v = float(value)
        ok = (v > low if open_low else v >= low) and (v < high if open_high else v <= high)
    if not ok:
        interval = f"{'(' if open_low else '['}{low:g}, {high:g}{')' if open_high else ']'}"
        raise SettingError(f"{name} must be a number in {interval}, got {shown(value)}")
    return float(value)


@dataclass
class LearnerEpisode:
    """One episode the learner (mixed with the expert by ``beta``) lived, every state labelled by the expert.

    ``rollout``: what happened (the actions executed, every observation: the frames frame stacking
    needs). ``labels[t]``: :func:`expert_action` in the state of ``rollout.observations[t]``;
    ``expert_acted[t]``: whether the expert's action was executed there instead of the learner's.
    ``labelled``: how many of the labels, from the first, count as expert labels (all but in the
    episode that fills a round's quota). ``action_budget``: the env's, recorded with the episode.
    ``moves[t]``: :func:`expert_step` in that state (which of :data:`EXPERT_STEP_NAMES` the label is).
    """

    rollout: Rollout
    labels: list[dict[str, Any]]
    expert_acted: list[bool]
    labelled: int
    round: int = 0
    beta: float = 0.0
    action_budget: int = DAGGER_ACTION_BUDGET
    seconds: float = 0.0
    moves: list[int] | None = None

    def __post_init__(self) -> None:
        if self.moves is None:
            self.moves = [MOVE_NOT_RECORDED] * len(self.labels)

    @property
    def first_grasp_missed(self) -> bool:
        """:func:`first_grasp_missed` of the rollout."""
        return first_grasp_missed(self.rollout)

    def save(self, path: str | Path) -> Path:
        """One ``.npz`` (atomic): a saved rollout's arrays (:meth:`Rollout.load` reads it) and :data:`LEARNER_ARRAYS`."""
        r = self.rollout
        if len(self.labels) != len(r.actions) or len(self.expert_acted) != len(r.actions):
            raise ValueError(f"a learner episode has one label and one expert_acted flag per action: "
                             f"{len(r.actions)} actions, {len(self.labels)} labels, {len(self.expert_acted)} flags")
        arrays = step_arrays(r.observations, r.actions, r.infos)
        arrays.update(instruction=np.array(r.instruction), seed=np.array(r.seed, np.int64),
                      success=np.array(bool(r.success)), failure=np.array(r.failure or ""),
                      infos=np.array(json.dumps(r.infos)))
        arrays.update(_label_arrays(self.labels))
        arrays.update(expert_acted=np.array(self.expert_acted, dtype=bool), labelled=np.array(self.labelled, np.int64),
                      round=np.array(self.round, np.int64), beta=np.array(self.beta, np.float64),
                      action_budget=np.array(self.action_budget, np.int64), seconds=np.array(self.seconds, np.float64))
        arrays[MOVES_ARRAY] = np.array(self.moves, np.int64).reshape(-1)
        write_npz_atomic(Path(path), arrays)
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> "LearnerEpisode":
        """A file :meth:`save` wrote; anything else is a :class:`DemoFormatError` naming the file."""
        path = Path(path)
        advice = "delete it and run the same command again to roll that episode out again"
        rollout = Rollout.load(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                extra = {name: data[name] for name in LEARNER_ARRAYS}
                moves = data[MOVES_ARRAY] if MOVES_ARRAY in data.files else None
            steps = len(rollout.actions)
            labels = [{"pos": p, "rot": q, "release": int(rel)} for p, q, rel in
                      zip(extra["label_pos"], extra["label_rot"], extra["label_release"])]
            episode = cls(rollout, labels, [bool(x) for x in extra["expert_acted"]], int(extra["labelled"]),
                          int(extra["round"]), float(extra["beta"]), int(extra["action_budget"]),
                          float(extra["seconds"]), None if moves is None else [int(m) for m in moves])
        except (KeyError, ValueError, TypeError, OSError) as error:
            raise DemoFormatError(f"{path}: not a labkit learner episode ({type(error).__name__}: {error}); "
                                  f"{advice}") from None
        if len(labels) != steps or len(episode.expert_acted) != steps or len(episode.moves) != steps \
                or not 0 <= episode.labelled <= steps:
            raise DemoFormatError(f"{path}: its labels do not match its {steps} actions; {advice}")
        return episode


def _label_arrays(labels: Sequence[dict[str, Any]]) -> dict[str, np.ndarray]:
    return {"label_pos": np.array([a["pos"] for a in labels], np.float32).reshape(-1, 3),
            "label_rot": np.array([a["rot"] for a in labels], np.float32).reshape(-1, 4),
            "label_release": np.array([int(a["release"]) for a in labels], np.uint8)}


def learner_rollout(env: PutInEnv, policy, seed: int, beta: float = 0.0, beta_seed: Any = None,
                    options: dict[str, Any] | None = None, round: int = 0) -> LearnerEpisode:
    """One episode of ``policy`` (anything with ``act(history, instruction)``), every visited state labelled.

    Before each action the expert labels the state (:func:`expert_action`); with probability ``beta``
    (drawn per step from ``numpy.random.default_rng(beta_seed)``) the expert's action is executed,
    else the policy's. The episode runs until it succeeds, fails or spends the env's action budget
    (make the env with ``action_budget=DAGGER_ACTION_BUDGET`` to leave room to recover). Every label
    counts (``labelled``) until a caller says otherwise.
    """
    beta = _check_fraction(beta, "beta (the chance per step that the expert acts)")
    seed = seed_int(seed)
    started = time.perf_counter()
    rng = np.random.default_rng(beta_seed)
    obs, info = env.reset(seed=seed, options=options)
    observations, actions, infos, labels, expert_acted, moves = [obs], [], [info], [], [], []
    done = False
    while not done:
        moves.append(expert_step(env))
        label = expert_action(env)
        by_expert = bool(rng.random() < beta)
        action = label if by_expert else policy.act(observations, info["instruction"])
        obs, _, terminated, truncated, info = env.step(action)
        observations.append(obs)
        actions.append(action)
        infos.append(info)
        labels.append(label)
        expert_acted.append(by_expert)
        done = terminated or truncated
    rollout = Rollout(infos[0]["instruction"], seed, observations, actions, bool(info["success"]), info["failure"], infos)
    return LearnerEpisode(rollout, labels, expert_acted, len(labels), int(round), beta, int(env.unwrapped.action_budget),
                          time.perf_counter() - started, moves)


class MissedGrip:
    """A learner that misses its first grip and is then the expert: notebook 09's picture of a recovery.

    Its first two moves are the oracle's plan (above the object, down onto it) with the cup left
    off for the press, so the cup comes up empty (notebook 02's clumsy learner); from then on it
    makes :func:`expert_action`'s moves. Within the oracle's four actions that cannot succeed; with
    :data:`DAGGER_ACTION_BUDGET` it presses again and finishes.
    """

    def __init__(self, env: PutInEnv) -> None:
        self.env = env

    def act(self, history: Sequence[Any], instruction: str) -> dict[str, Any]:
        t = len(history) - 1
        if t <= GRASP_ACTION:
            target, _ = waypoint(self.env, t)
            return {"pos": target.astype(np.float32), "rot": DOWN_QUAT_XYZW.astype(np.float32),
                    "release": int(t == GRASP_ACTION)}
        return expert_action(self.env)


def dagger_env(task: Task, image_size: tuple[int, int]) -> PutInEnv:
    """The env of learner rollouts and of the comparison's evaluations: ``task``, :data:`DAGGER_ACTION_BUDGET` actions."""
    return PutInEnv(task=task, image_size=tuple(image_size), action_budget=DAGGER_ACTION_BUDGET)


# --------------------------------------------------------------------------- the aggregated data


class AggregatedDataset(DemoDataset):
    """The first ``n_demos`` demonstrations of ``demos`` and the labelled states of learner episodes, as one
    dataset :func:`labkit.training.train` takes.

    A learner episode contributes its first ``labelled`` states, each with its expert label, and its
    frames (frame stacking reads the earlier observations of the same episode, the first one
    repeated before it starts, as :class:`DemoDataset` does). ``repeat``: the transitions are seen
    ``repeat`` times per epoch (``len`` is ``labels * repeat``), so that a small dataset is trained
    as long as a large one. ``tag``: what identifies the data, kept in ``meta["settings"]["dagger_data"]``
    (a training run resumes only on the same data) with the counts and a digest of the labels.
    """

    def __init__(self, demos: DemoDataset, n_demos: int, learner: Sequence[LearnerEpisode] = (),
                 frames: int | None = None, repeat: int = 1, tag: dict[str, Any] | None = None) -> None:
        # not DemoDataset.__init__: the arrays are in memory already, read from a folder once
        if not isinstance(demos, DemoDataset):
            raise TypeError(f"demos must be a labkit DemoDataset, got {type(demos).__name__}")
        n_demos = int_in_range(n_demos, "n_demos", 0, demos.episodes)
        self.path = demos.path
        self.image_size = demos.image_size
        self.frames = positive_int(demos.frames if frames is None else frames, "frames (observations stacked per item)")
        self.repeat = positive_int(repeat, "repeat (passes over the data per epoch)")
        self.summary = None
        self._shrunk = {}
        learner = list(learner)
        for k, ep in enumerate(learner):
            if not isinstance(ep, LearnerEpisode):
                raise TypeError(f"learner episode {k} is a {type(ep).__name__}, not a LearnerEpisode")
            if ep.labelled < 1:
                raise SettingError(f"learner episode {k} (seed {ep.rollout.seed}) has no labelled state to add")
            size = tuple(ep.rollout.observations[0]["rgb_top"].shape[:2])
            if size != tuple(self.image_size):
                raise SettingError(f"learner episode {k} was rendered at {size[0]}x{size[1]}, the demonstrations at "
                                   f"{self.image_size[0]}x{self.image_size[1]}: roll it out at the demonstrations' size")
        if n_demos == 0 and not learner:
            raise SettingError("an aggregated dataset needs at least one demonstration or learner episode")
        self.n_demos, self.learner_episodes = n_demos, len(learner)
        self.obs = {key: np.concatenate([demos.obs[key][:n_demos * OBSERVATIONS_PER_EPISODE]]
                                        + [np.stack([o[key] for o in ep.rollout.observations[:ep.labelled]])
                                           for ep in learner]) for key in OBS_KEYS}
        labels = {"action_pos": [demos.actions["action_pos"][:n_demos * ACTIONS_PER_EPISODE]],
                  "action_rot": [demos.actions["action_rot"][:n_demos * ACTIONS_PER_EPISODE]],
                  "action_release": [demos.actions["action_release"][:n_demos * ACTIONS_PER_EPISODE]]}
        for ep in learner:
            arrays = _label_arrays(ep.labels[:ep.labelled])
            for key in ACTION_KEYS:
                labels[key].append(arrays[key.replace("action_", "label_")])
        self.actions = {key: np.concatenate(parts) for key, parts in labels.items()}
        steps = [ACTIONS_PER_EPISODE] * n_demos + [ep.labelled for ep in learner]
        sizes = [OBSERVATIONS_PER_EPISODE] * n_demos + [ep.labelled for ep in learner]
        bases = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self.transition_episode = np.repeat(np.arange(len(steps)), steps).astype(np.int64)
        self.transition_step = np.concatenate([np.arange(s) for s in steps]).astype(np.int64)
        self._obs_base = bases[self.transition_episode]
        self.frame_index = self._index(self.frames)
        self.episodes = len(steps)
        self.labels = int(sum(steps))
        self.instructions = list(demos.instructions[:n_demos]) + [ep.rollout.instruction for ep in learner]
        self.seeds = np.array([*demos.seeds[:n_demos], *(ep.rollout.seed for ep in learner)], np.int64)
        self.attempts = np.array([*demos.attempts[:n_demos], *([-1] * len(learner))], np.int64)
        digest = hashlib.sha256()
        for array in (self.seeds, self.actions["action_pos"], self.actions["action_rot"],
                      self.actions["action_release"], self.transition_episode):
            digest.update(np.ascontiguousarray(array).tobytes())
        self.tag = {**(tag or {}), "demos": n_demos, "learner_episodes": len(learner), "labels": self.labels,
                    "repeat": self.repeat, "digest": digest.hexdigest()[:16]}
        self.meta = json.loads(json.dumps({**demos.meta, "settings": {**demos.meta["settings"], "dagger_data": self.tag}}))

    def _index(self, frames: int) -> np.ndarray:
        """Row i: the ids in ``self.obs`` of the frames stacked for transition i, oldest first."""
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

    def _rows(self, index: np.ndarray) -> np.ndarray:
        """:meth:`DemoDataset.batch`'s rows: an index past ``labels`` is one of the repeats (taken modulo)."""
        return np.asarray(index, dtype=np.int64) % self.labels

    def _episodes_of(self, rows: np.ndarray) -> np.ndarray:
        """Episodes have different lengths here: each row's episode is looked up."""
        return self.transition_episode[rows]

    def with_frames(self, frames: int) -> "AggregatedDataset":
        """The same data stacking ``frames`` observations (shares the arrays)."""
        other = copy.copy(self)
        other.frames = positive_int(frames, "frames (observations stacked per item)")
        other.frame_index = self._index(other.frames)
        return other

    def episode(self, e: int) -> tuple[list[dict[str, np.ndarray]], list[dict[str, np.ndarray]]]:
        """Episode ``e``'s labelled states and their labels, as ``(observations, actions)``."""
        if not 0 <= e < self.episodes:
            raise IndexError(f"episode {e} out of range for {self.episodes} episodes")
        rows = np.flatnonzero(self.transition_episode == e)
        observations = [{k: v[self._obs_base[i] + self.transition_step[i]] for k, v in self.obs.items()} for i in rows]
        actions = [{"pos": self.actions["action_pos"][i], "rot": self.actions["action_rot"][i],
                    "release": self.actions["action_release"][i]} for i in rows]
        return observations, actions

    def actions_by_step(self) -> dict[str, np.ndarray]:
        """Not for aggregated data: its episodes have different lengths (use :meth:`episode`)."""
        raise ValueError("an aggregated dataset's episodes have different lengths; read them with episode(e)")

    def __repr__(self) -> str:
        h, w = self.image_size
        return (f"AggregatedDataset(frames={self.frames}): {self.n_demos} demonstrations and {self.learner_episodes} "
                f"learner episodes, {self.labels} expert labels (x{self.repeat} per epoch), {h}x{w} images")


# --------------------------------------------------------------------------- the comparison's settings


@dataclass(frozen=True)
class Scale:
    """How large a BC-versus-DAgger comparison is; checked when made (a :class:`SettingError` says what is valid).

    ``budgets``: expert labels per comparison, each a multiple of four (BC: ``budget / 4``
    demonstrations). ``rounds``: DAgger's rounds after its round 0 (BC on ``demo_share`` of the
    budget's labels, in demonstrations); the rest of the labels are split evenly between the rounds,
    each round rolling its policy out on fresh seeds until its quota of labelled states is filled.
    ``beta``: p of Ross et al.'s mixture, the expert acting with probability ``beta ** round`` per
    step (0: the learner alone from round 1). ``eval_episodes``: held-out test episodes per policy.
    ``train_samples``: samples per training run (:data:`TRAIN_SAMPLES`). ``config``, ``recipe``: the
    policy and how it trains (the recipe's epochs, image sizes, optimizer). ``seed``: the
    demonstrations' collection seed and every training's torch seed. ``distractors``: per scene.
    """

    name: str
    budgets: tuple[int, ...]
    rounds: int
    demo_share: float = 0.5
    beta: float = 0.0
    eval_episodes: int = 100
    train_samples: int = TRAIN_SAMPLES
    config: str = "ours"
    recipe: str | Recipe = "notebook"
    seed: int = 0
    distractors: int = DEFAULT_DISTRACTORS

    def __post_init__(self) -> None:
        if isinstance(self.budgets, (str, bytes)) or not isinstance(self.budgets, Sequence) or not self.budgets:
            raise SettingError(f"budgets must be a non-empty sequence of label counts, got {shown(self.budgets)}")
        object.__setattr__(self, "budgets", tuple(self.budgets))  # frozen: a list given is kept as a tuple
        if len(set(self.budgets)) != len(self.budgets):
            raise SettingError(f"budgets must be different label counts, got {shown(self.budgets)}")
        int_in_range(self.rounds, "rounds", 1, MAX_ROUNDS)
        _check_fraction(self.demo_share, "demo_share (the budget's share of demonstration labels)", open_low=True,
                        open_high=True)
        _check_fraction(self.beta, "beta (the chance per step that the expert acts, in round 1)")
        int_in_range(self.eval_episodes, "eval_episodes", 1, MAX_EVAL_EPISODES)
        positive_int(self.train_samples, "train_samples (samples per training run)")
        seed_int(self.seed)
        get_config(self.config)  # a ValueError naming the valid ones
        get_recipe(self.recipe)
        Task(n_distractors=self.distractors)  # a TaskError saying what is valid
        for budget in self.budgets:
            self.plan(budget)

    def plan(self, budget: int) -> tuple[int, list[int]]:
        """DAgger's part of ``budget`` labels: (demonstrations of round 0, each later round's label quota)."""
        if not is_int(budget) or not ACTIONS_PER_EPISODE <= budget <= MAX_BUDGET_LABELS or budget % ACTIONS_PER_EPISODE:
            raise SettingError(f"each budget must be a multiple of {ACTIONS_PER_EPISODE} (labels per demonstration) "
                               f"from {ACTIONS_PER_EPISODE} to {MAX_BUDGET_LABELS}, got {shown(budget)}")
        demos = max(1, round(budget // ACTIONS_PER_EPISODE * self.demo_share))
        rest = budget - ACTIONS_PER_EPISODE * demos
        if rest < self.rounds:
            least = ACTIONS_PER_EPISODE * (demos + 1) + self.rounds
            raise SettingError(f"budget {budget} leaves {rest} label(s) for {self.rounds} DAgger round(s) after "
                               f"{demos} demonstration(s) (demo_share {self.demo_share:g}); valid: at least one "
                               f"label per round, e.g. a budget of {least + (-least) % ACTIONS_PER_EPISODE} or more, "
                               f"fewer rounds, or a smaller demo_share")
        base, extra = divmod(rest, self.rounds)
        quotas = [base + (1 if r < extra else 0) for r in range(self.rounds)]
        if quotas[0] > ROUND_SEED_STRIDE:
            raise SettingError(f"budget {budget} asks {quotas[0]} labels of one round; valid: at most "
                               f"{ROUND_SEED_STRIDE} per round (more rounds, or a smaller budget)")
        return demos, quotas

    @property
    def task(self) -> Task:
        """What every episode asks."""
        return Task(n_distractors=self.distractors)

    def identity(self, device: str | torch.device | None = "auto") -> dict[str, Any]:
        """Everything that decides the results but the budgets (each budget's runs are their own): a
        folder continues only with the same. ``device`` matters through its precision only."""
        recipe = get_recipe(self.recipe)
        settings = {
            "format": STATE_FORMAT, "rounds": self.rounds, "demo_share": self.demo_share, "beta": self.beta,
            "eval_episodes": self.eval_episodes, "train_samples": self.train_samples,
            "config": dataclasses.asdict(trained_config(self.config, recipe, recipe.observation_size)),
            "recipe": dataclasses.asdict(recipe),
            "seed": self.seed, "task": self.task.to_json(), "action_budget": DAGGER_ACTION_BUDGET,
            "rollout_seed": ROLLOUT_SEED, "round_seed_stride": ROUND_SEED_STRIDE, "test_seed": TEST_SEED,
            "expert": {"put_down_clearance_m": PUT_DOWN_CLEARANCE_M, "hover_band_m": list(HOVER_BAND_M)},
            "precision": precision_name(recipe, resolve_device(device)),
        }
        return json.loads(json.dumps(settings))


#: The command line's default: three budgets, three rounds, 100 test episodes per policy (tens of minutes on 2 cores).
CLI_SCALE = Scale("cli", budgets=(80, 160, 320), rounds=3, eval_episodes=100)
#: Notebook 09's: one budget, two rounds, a third of the samples per training and 20 test episodes, as
#: notebooks 04-06 judge theirs (minutes on 2 cores).
NOTEBOOK_SCALE = Scale("notebook", budgets=(160,), rounds=2, eval_episodes=20, train_samples=TRAIN_SAMPLES // 3)
SCALES = {scale.name: scale for scale in (CLI_SCALE, NOTEBOOK_SCALE)}


def default_results(scale: str) -> Path:
    """``data/results/dagger.json`` for the command line's scale, ``dagger_<scale>.json`` for another."""
    return Path("data/results") / ("dagger.json" if scale == CLI_SCALE.name else f"dagger_{scale}.json")


# --------------------------------------------------------------------------- the comparison


@dataclass
class _Context:
    """What every step of one comparison shares."""

    out: Path
    scale: Scale
    device: str | torch.device | None
    demos: DemoDataset
    exclude: set[int]  # the demonstrations' seeds: no learner or test episode uses one
    state: dict[str, Any]
    trainings: int | None = None  # new policies this call may still train (None: all it needs)
    frames: int = field(init=False)

    def __post_init__(self) -> None:
        self.frames = get_config(self.scale.config).frames

    def may_train(self) -> None:
        """Count one new policy; :class:`_Paused` when this call has trained all it was allowed to."""
        if self.trainings is not None:
            if self.trainings <= 0:
                raise _Paused
            self.trainings -= 1

    def save(self) -> None:
        write_text(self.out / STATE_FILE, json.dumps(self.state, indent=1) + "\n")


class _Paused(BaseException):
    """A call of :func:`compare` with ``trainings=k`` has trained its k policies and there are more to train.

    A BaseException, so that it passes through a student's loop (an ``except Exception`` there
    would otherwise swallow it); :func:`compare` catches it and returns None.
    """


def _seeds(base: int, exclude: set[int]) -> Iterator[int]:
    """base, base + 1, … skipping ``exclude``."""
    s = base
    while True:
        if s not in exclude:
            yield s
        s += 1


def _open_state(out: Path, identity: dict[str, Any], locked: bool = False) -> dict[str, Any] | None:
    """The folder's state if it continues these settings; None for a new or empty folder; else an error.

    Empty: but for its lock file and temporaries (:func:`labkit.folderlock.is_bookkeeping`). Not
    ``locked`` (this process does not hold the folder's lock), a folder with a lock file but no
    state yet may be one another run is starting: it is judged once the lock is held.
    """
    path = out / STATE_FILE
    fix = "use the settings it was made with to continue it, or another --out folder for these"
    if path.exists():
        state = read_json(path, "DAgger state file", "delete the folder to start over")
        if not isinstance(state, dict) or not isinstance(state.get("settings"), dict):
            raise UnreadableFileError(f"{path} is not a labkit DAgger state file: delete the folder to start over")
        stored = state["settings"]
        differs = sorted(k for k in set(stored) | set(identity) if stored.get(k) != identity.get(k))
        if differs:
            raise DaggerSettingsError(f"{out} was made with other settings ({', '.join(differs)} differ); {fix}")
        return state
    if not locked and (out / LOCK_FILE).exists():
        return None
    if out.exists() and (not out.is_dir() or any(not is_bookkeeping(entry) for entry in out.iterdir())):
        raise FileExistsError(f"{out} is {'a file' if not out.is_dir() else 'not empty'} and has no {STATE_FILE}: "
                              "not a DAgger folder; give an empty or new folder")
    return None


def _demos(out: Path, scale: Scale, n: int, workers: int) -> tuple[DemoDataset, float]:
    """The folder's demonstrations (collected up to ``n``, or more if it holds more) and the seconds spent collecting."""
    folder = out / "demos"
    recipe = get_recipe(scale.recipe)
    if (folder / "meta.json").exists():
        n = max(n, int(read_meta(folder)["n"]))  # n may grow, never shrink
    data = collect_demos(folder, n, seed=scale.seed, workers=workers, task=scale.task,
                         image_size=recipe.observation_size)
    # a call that found every demonstration on disk collected nothing: it adds no seconds (and so a run
    # that reads a finished folder, or refuses a wrong loop, leaves state.json as it was)
    seconds = float(data.summary.seconds) if data.summary.new_attempts else 0.0
    return data.with_frames(get_config(scale.config).frames), seconds


def _repeat(scale: Scale, labels: int) -> int:
    """Passes over ``labels`` transitions per epoch so that a run sees about ``train_samples`` samples."""
    return max(1, math.ceil(scale.train_samples / (get_recipe(scale.recipe).epochs * labels)))


def _train(ctx: _Context, data: AggregatedDataset, folder: Path) -> TrainResult:
    """From scratch, with the recipe's epochs, no validation rollouts; resumes in ``folder``."""
    recipe = get_recipe(ctx.scale.recipe)
    return train(ctx.scale.config, data, epochs=recipe.epochs, eval_every=0, seed=ctx.scale.seed, out=folder,
                 recipe=recipe, device=ctx.device)


def _judge(ctx: _Context, policy) -> dict[str, Any]:
    """Success (with its interval) and recovery on the held-out test seeds, with the larger action budget."""
    started = time.perf_counter()
    env = dagger_env(ctx.scale.task, tuple(policy.config.observation_size))
    try:
        result = evaluate(policy, episodes=ctx.scale.eval_episodes, seed=TEST_SEED, exclude_seeds=ctx.exclude, env=env)
    finally:
        env.close()
    rollouts = result["rollouts"]
    return {"success_rate": result["success_rate"], "successes": result["successes"], "episodes": result["episodes"],
            "interval": list(success_interval(result["successes"], result["episodes"])),
            "recovery": recovery(rollouts), "actions_mean": round(float(np.mean([len(r.actions) for r in rollouts])), 3),
            "test_seeds": [result["seeds"][0], result["seeds"][-1]], "eval_s": round(time.perf_counter() - started, 2)}


def _bc_folder(out: Path, n: int) -> Path:
    return out / "bc" / f"demos_{n:05d}"


def _round_folder(out: Path, budget: int, r: int) -> Path:
    return Path(out) / "dagger" / f"budget_{budget:05d}" / f"round_{r:02d}"


def policy_folder(out: str | Path, scale: Scale, budget: int, method: str = "dagger", round: int | None = None) -> Path:
    """The checkpoint folder (``last.pt`` in it) of one policy of a comparison in ``out``.

    ``method`` "bc": BC at ``budget`` labels; "dagger": DAgger's policy of ``round`` (0: its BC start;
    None: its last round).
    """
    n0, quotas = scale.plan(budget)
    if method == "bc":
        return _bc_folder(Path(out), budget // ACTIONS_PER_EPISODE)
    if method != "dagger":
        raise SettingError(f"method must be 'bc' or 'dagger', got {shown(method)}")
    r = len(quotas) if round is None else int_in_range(round, "round", 0, len(quotas))
    return _bc_folder(Path(out), n0) if r == 0 else _round_folder(out, budget, r) / "train"


def round_episodes(out: str | Path, budget: int, round: int) -> list[LearnerEpisode]:
    """The learner episodes DAgger's ``round`` (1, 2, …) rolled out and labelled at ``budget`` labels, in order."""
    folder = _round_folder(out, budget, int_in_range(round, "round", 1, MAX_ROUNDS)) / "episodes"
    files = sorted(folder.glob("episode_*.npz"))
    if not files:
        raise FileNotFoundError(f"{folder}: no learner episodes; run the comparison (labkit.dagger.compare) first")
    return [LearnerEpisode.load(f) for f in files]


def _bc(ctx: _Context, n: int) -> dict[str, Any]:
    """BC on the first ``n`` demonstrations, trained and judged once (DAgger's round 0 is one of these)."""
    key = str(n)
    if key not in ctx.state["bc"]:
        ctx.may_train()
        labels = ACTIONS_PER_EPISODE * n
        data = AggregatedDataset(ctx.demos, n, frames=ctx.frames, repeat=_repeat(ctx.scale, labels), tag={"bc": n})
        note(f"dagger: BC on {n} demonstrations ({labels} labels)")
        trained = _train(ctx, data, _bc_folder(ctx.out, n))
        entry = {"demos": n, "labels": labels, "repeat": data.repeat,
                 "train_s": round(sum(h.get("train_s", 0.0) for h in trained.history), 2), **_judge(ctx, trained.policy)}
        note(f"dagger: BC on {n} demonstrations: {entry['successes']}/{entry['episodes']} held-out successes")
        ctx.state["bc"][key] = entry
        ctx.save()
    return ctx.state["bc"][key]


def _round_episodes(ctx: _Context, folder: Path, checkpoint: Path, budget: int, r: int,
                    quota: int) -> list[LearnerEpisode]:
    """Round ``r``'s learner episodes until ``quota`` labels: read from ``folder`` where there, else rolled
    out with the policy of ``checkpoint`` (the previous round's, loaded only if an episode is missing)."""
    folder.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(folder)  # of a killed run (compare holds the lock of the folder above it)
    beta = ctx.scale.beta ** r
    episodes: list[LearnerEpisode] = []
    got, env, policy = 0, None, None
    seeds = _seeds(ROLLOUT_SEED + r * ROUND_SEED_STRIDE, ctx.exclude)
    try:
        for k, seed in enumerate(seeds):
            if got >= quota:
                break
            path = folder / EPISODE_NAME.format(k)
            if path.exists():
                ep = LearnerEpisode.load(path)
                if ep.rollout.seed != seed or ep.round != r or ep.labelled != min(len(ep.labels), quota - got):
                    raise DemoFormatError(f"{path} is not episode {k} of round {r} of this run (seed {seed}, at most "
                                          f"{quota - got} labels); delete it and run the same command again")
            else:
                if env is None:
                    env = dagger_env(ctx.scale.task, ctx.demos.image_size)
                    policy = load_policy(checkpoint)
                ep = learner_rollout(env, policy, seed, beta=beta, beta_seed=[ctx.scale.seed, budget, r, k], round=r)
                ep.labelled = min(len(ep.labels), quota - got)
                ep.save(path)
            got += ep.labelled
            episodes.append(ep)
    finally:
        if env is not None:
            env.close()
    return episodes


def dagger_loop(policy: Any, rounds: int, roll_out: Callable[[Any, int], list[Any]],
                retrain: Callable[[list[Any], int], Any]) -> list[Any]:
    """The DAgger loop (Ross, Gordon and Bagnell, 2011, Algorithm 3.1): the policies of rounds 0 to ``rounds``.

    ``policy``: round 0's (behavioural cloning on the demonstrations). Round r = 1 … ``rounds``
    rolls out the *latest* policy, ``roll_out(policy, r)`` (its visited states, each labelled by the
    expert), adds them to everything the earlier rounds gathered, and trains round r's policy on the
    whole aggregate, ``retrain(episodes, r)`` (the demonstrations are the retrain's own). What a
    policy is, is the caller's: :func:`compare` passes checkpoint folders.
    """
    rounds = int_in_range(rounds, "rounds", 0, MAX_ROUNDS)
    policies, aggregate = [policy], []
    for r in range(1, rounds + 1):
        aggregate = aggregate + list(roll_out(policies[-1], r))
        policies.append(retrain(aggregate, r))
    return policies


def _dagger(ctx: _Context, budget: int, loop: Callable[..., list[Any]] = dagger_loop) -> list[dict[str, Any]]:
    """DAgger at ``budget`` labels: round 0 (BC), then ``loop`` (:func:`dagger_loop`) rolling out, relabelling,
    aggregating and retraining, each round's policy judged. The policies ``loop`` passes around are checkpoint folders."""
    n0, quotas = ctx.scale.plan(budget)
    run = ctx.state["dagger"].setdefault(str(budget), {"rounds": []})
    first = _bc(ctx, n0)
    rounds = [{"round": 0, "demos": n0, "learner_episodes": 0, "new_labels": first["labels"], "labels": first["labels"],
               "rollout_s": 0.0, **{k: v for k, v in first.items() if k not in ("demos", "labels")}}]
    new: dict[int, list[LearnerEpisode]] = {}  # each round's episodes, as rolled out
    made: set[int] = set()  # the rounds retrained

    def policy_of(r: int) -> Path:  # the checkpoint folder of round r's policy
        return _bc_folder(ctx.out, n0) if r == 0 else _round_folder(ctx.out, budget, r) / "train"

    def roll_out(previous: Path, r: int) -> list[LearnerEpisode]:
        # checked here, before anything is written, so that a wrong loop never leaves wrong data in the folder
        if not is_int(r) or not 1 <= r <= len(quotas) or r in new or (r > 1 and r - 1 not in made):
            raise SettingError(f"DAgger's loop rolled out round {shown(r)}: valid are rounds 1 to {len(quotas)}, in "
                               f"order, each once, after the previous round's retraining (rolled out so far: "
                               f"{sorted(new)}, retrained: {sorted(made)})")
        if Path(previous) != policy_of(r - 1):
            raise SettingError(f"DAgger's round {r} rolls out the latest policy, round {r - 1}'s; the loop gave "
                               f"another ({shown(str(previous))})")
        new[r] = _round_episodes(ctx, _round_folder(ctx.out, budget, r) / "episodes", Path(previous) / "last.pt", budget, r,
                                 quotas[r - 1])
        return list(new[r])

    def retrain(learner: list[LearnerEpisode], r: int) -> Path:
        folder = _round_folder(ctx.out, budget, r)
        if not is_int(r) or r not in new or r in made:
            raise SettingError(f"DAgger's loop retrained round {shown(r)}: valid is the round just rolled out, once "
                               f"(rolled out so far: {sorted(new)}, retrained: {sorted(made)})")
        learner = list(learner)
        want = [ep for k in range(1, r + 1) for ep in new[k]]
        if len(learner) != len(want) or any(a is not b for a, b in zip(learner, want)):
            got = sorted({ep.round for ep in learner if isinstance(ep, LearnerEpisode)})
            raise SettingError(f"DAgger's round {r} trains on every learner episode of rounds 1 to {r}, in order "
                               f"({len(want)} episodes); the loop gave {len(learner)} (from rounds {got})")
        made.add(r)
        episodes = new[r]
        if r > len(run["rounds"]):
            ctx.may_train()
            labels = ACTIONS_PER_EPISODE * n0 + sum(ep.labelled for ep in learner)
            data = AggregatedDataset(ctx.demos, n0, learner, frames=ctx.frames, repeat=_repeat(ctx.scale, labels),
                                     tag={"dagger_budget": budget, "round": r})
            note(f"dagger: budget {budget}, round {r}: {quotas[r - 1]} new labels from {len(episodes)} learner "
                 f"episodes, training on {labels}")
            trained = _train(ctx, data, folder / "train")
            missed = [ep for ep in episodes if ep.first_grasp_missed]
            acted = [a for ep in episodes for a in ep.expert_acted]
            entry = {"round": r, "demos": n0, "learner_episodes": len(episodes), "new_labels": quotas[r - 1],
                     "labels": labels, "beta": ctx.scale.beta ** r, "expert_share": round(float(np.mean(acted)), 4),
                     "learner_success_rate": round(float(np.mean([ep.rollout.success for ep in episodes])), 4),
                     "learner_missed_grasp": len(missed), "repeat": data.repeat,
                     "rollout_s": round(sum(ep.seconds for ep in episodes), 2),
                     "train_s": round(sum(h.get("train_s", 0.0) for h in trained.history), 2),
                     **_judge(ctx, trained.policy)}
            note(f"dagger: budget {budget}, round {r}: {entry['successes']}/{entry['episodes']} held-out successes")
            run["rounds"].append(entry)
            ctx.save()
        return folder / "train"

    policies = loop(policy_of(0), len(quotas), roll_out, retrain)
    if made != set(range(1, len(quotas) + 1)) or not isinstance(policies, (list, tuple)) \
            or [Path(p) if isinstance(p, (str, Path)) else p for p in policies] != [policy_of(r) for r in range(len(quotas) + 1)]:
        raise SettingError(f"DAgger's loop must retrain rounds 1 to {len(quotas)} once each and return the policies "
                           f"of rounds 0 to {len(quotas)}, oldest first; it retrained {sorted(made)} and returned "
                           f"{shown(policies)}")
    return rounds + run["rounds"][:len(quotas)]


def _method(rounds_or_entry: dict[str, Any], **extra: Any) -> dict[str, Any]:
    keys = ("demos", "labels", "success_rate", "successes", "episodes", "interval", "recovery", "actions_mean",
            "test_seeds")
    return {**{k: rounds_or_entry[k] for k in keys}, **extra}


def check_run(out: str | Path, scale: Scale, *, workers: int = 1,
              device: str | torch.device | None = "auto") -> tuple[dict[str, Any], dict[str, Any] | None]:
    """What :func:`compare` checks before any work, writing nothing: ``(settings, the folder's state or None)``.

    A refusal says what is valid: a ``scale`` that is no :class:`Scale`, ``workers`` beyond this
    machine's limit, a device it lacks, a folder of other settings (:class:`DaggerSettingsError`) or
    one that is not a DAgger folder (:class:`FileExistsError`). A folder with labkit's lock file and
    no ``state.json`` yet (a run starting in it) passes here: :func:`compare` judges it again, holding its lock.
    """
    if not isinstance(scale, Scale):
        raise TypeError(f"scale must be a labkit.dagger.Scale (e.g. CLI_SCALE, NOTEBOOK_SCALE), got {type(scale).__name__}")
    int_in_range(workers, "workers", 1, max_workers())
    identity = scale.identity(device)
    return identity, _open_state(Path(out), identity)


def compare(out: str | Path, scale: Scale = CLI_SCALE, *, results: str | Path | None = None, workers: int = 1,
            device: str | torch.device | None = "auto", loop: Callable[..., list[Any]] = dagger_loop,
            trainings: int | None = None) -> dict[str, Any] | None:
    """BC against DAgger at each of ``scale.budgets`` expert labels; the results (written to ``results`` if given).

    For each budget B: BC trains on B / 4 demonstrations; DAgger on ``scale.plan(B)``'s
    demonstrations (round 0), then in each round rolls the latest policy out on fresh seeds, labels
    every visited state with :func:`expert_action` up to the round's quota, aggregates with all the
    earlier data and retrains from scratch. Both end with exactly B expert labels. Every policy
    (each round's too) is judged on the same :data:`TEST_SEED` episodes with
    :data:`DAGGER_ACTION_BUDGET` actions, **BC's included**, so that BC gets the same chance to
    retry a missed grip; each has its success rate with a Wilson 95 % interval, its recovery
    (:func:`recovery`: of the episodes whose first grasp missed, how many still succeeded) and its
    seconds. ``out``: the run's folder (demonstrations, checkpoints, learner episodes,
    ``state.json``); the same call on it continues where it stopped, and other settings (but the
    budgets, each its own runs) are refused with :class:`DaggerSettingsError`. ``workers``: the
    demonstrations' collection processes (the data does not depend on them). ``loop``: what runs
    the rounds, :func:`dagger_loop` or an answer to notebook 09's exercise with its arguments.
    One process at a time runs on ``out`` (:mod:`labkit.folderlock`): a second compare waits, saying
    so, then reads what the first made. ``trainings``: train at most this many new policies in this
    call; a call that stops with more left to train returns None, and the next call goes on from
    there (notebook 09 trains one policy a cell, so that a student sees each one's progress).
    """
    check_run(out, scale, workers=workers, device=device)  # a refusal writes nothing, not even the lock file
    if trainings is not None:
        trainings = int_in_range(trainings, "trainings", 0, 10**6)
    with folder_lock(out, "DAgger run"):  # another compare on it: this one waits, then reads what that one made
        try:
            return _compare(Path(out), scale, results, workers, device, loop, trainings)
        except _Paused:
            note(f"dagger: trained {trainings} new polic{'y' if trainings == 1 else 'ies'}; run again to go on")
            return None


def _compare(out: Path, scale: Scale, results: str | Path | None, workers: int, device: str | torch.device | None,
             loop: Callable[..., list[Any]], trainings: int | None = None) -> dict[str, Any]:
    """:func:`compare`'s work, its folder's lock held (so its state is read again: a run may have written it meanwhile)."""
    identity = scale.identity(device)
    state = _open_state(out, identity, locked=True)
    fresh = state is None
    state = state or {"format": STATE_FORMAT, "settings": identity, "bc": {}, "dagger": {},
                                           "demos_s": 0.0}
    started = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    if fresh:  # first of all: a run killed while it collects its demonstrations leaves a folder the next run resumes
        write_text(out / STATE_FILE, json.dumps(state, indent=1) + "\n")
    demos, demos_s = _demos(out, scale, max(scale.budgets) // ACTIONS_PER_EPISODE, workers)
    state["demos_s"] = round(state.get("demos_s", 0.0) + demos_s, 2)
    ctx = _Context(out, scale, device, demos, {int(s) for s in demos.seeds}, state, trainings)
    ctx.save()
    table = []
    for budget in sorted(scale.budgets):
        bc = _bc(ctx, budget // ACTIONS_PER_EPISODE)
        rounds = _dagger(ctx, budget, loop)
        final = rounds[-1]
        seconds = round(sum(r["rollout_s"] + r["train_s"] for r in rounds), 2)
        table.append({
            "labels": budget,
            "bc": _method(bc, train_s=bc["train_s"], eval_s=bc["eval_s"]),
            "dagger": _method(final, learner_episodes=sum(r["learner_episodes"] for r in rounds), rounds=rounds,
                              seconds=seconds),
            "difference": round(final["success_rate"] - bc["success_rate"], 4),
            "intervals_clear": final["interval"][0] > bc["interval"][1],
        })
    out_table = {
        "format": RESULTS_FORMAT, "what": "DAgger against behavioural cloning at equal expert labels",
        "scale": scale.name, "settings": {**identity, "budgets": sorted(scale.budgets)},
        "action_budget": DAGGER_ACTION_BUDGET, "eval_episodes": scale.eval_episodes, "test_seed": TEST_SEED,
        "rollout_seed": ROLLOUT_SEED, "demos_s": state["demos_s"], "wall_s": round(time.perf_counter() - started, 1),
        "device": str(resolve_device(device)), "labkit_version": __version__, "budgets": table,
    }
    if results is not None:
        write_text(results, json.dumps(out_table, indent=1) + "\n")
    return out_table


# --------------------------------------------------------------------------- reading and showing results


def load_results(path: str | Path) -> dict[str, Any]:
    """A results file written by :func:`compare`; a clear error when it is missing or foreign."""
    fix = "run `python -m labkit dagger --out runs/dagger` to make it"
    table = read_json(path, "DAgger results file", fix)
    if not isinstance(table, dict) or table.get("format") != RESULTS_FORMAT or not isinstance(table.get("budgets"), list):
        raise UnreadableFileError(f"{path} is not a labkit DAgger results file (format {RESULTS_FORMAT}): {fix}")
    return table


def _rate(entry: dict[str, Any]) -> str:
    low, high = entry["interval"]
    return f"{entry['success_rate']:.0%} ({entry['successes']}/{entry['episodes']}; {low:.0%}–{high:.0%})"


def _recovered(entry: dict[str, Any]) -> str:
    rec = entry["recovery"]
    return "—" if rec["rate"] is None else f"{rec['rate']:.0%} ({rec['recovered']}/{rec['missed']})"


def format_results(results: dict[str, Any]) -> str:
    """The comparison as Markdown: per budget, BC and DAgger side by side, then DAgger's rounds."""
    lines = ["| labels | BC: demos | BC: success (95 %) | BC: recovery | DAgger: demos + learner states | "
             "DAgger: success (95 %) | DAgger: recovery | difference |", "|---|---|---|---|---|---|---|---|"]
    for row in results["budgets"]:
        bc, dg = row["bc"], row["dagger"]
        lines.append(f"| {row['labels']} | {bc['demos']} | {_rate(bc)} | {_recovered(bc)} | {dg['demos']} + "
                     f"{dg['labels'] - ACTIONS_PER_EPISODE * dg['demos']} | {_rate(dg)} | {_recovered(dg)} | "
                     f"{row['difference']:+.0%} |")
    lines += ["", "| labels | round | labels used | success (95 %) | recovery | seconds |", "|---|---|---|---|---|---|"]
    for row in results["budgets"]:
        for r in row["dagger"]["rounds"]:
            lines.append(f"| {row['labels']} | {r['round']} | {r['labels']} | {_rate(r)} | {_recovered(r)} | "
                         f"{r['rollout_s'] + r['train_s']:.0f} |")
    return "\n".join(lines)


def conclusion(results: dict[str, Any], off_plan: float | None = None) -> str:
    """What a comparison's numbers say, budget by budget, in sentences: who won, by how much, whether
    the 95 % intervals are clear of each other, each of DAgger's rounds, the recoveries, and, where
    DAgger did not win, what it spent its labels on. ``off_plan``: :func:`off_plan_share` of its
    first round's states, if known. Notebook 09's closing cell prints it, so that the verdict is
    the student's own numbers, whichever way they fall."""
    lines = []
    for row in results["budgets"]:
        bc, dg = row["bc"], row["dagger"]
        points = round(100 * (dg["success_rate"] - bc["success_rate"]))
        if dg["interval"][0] > bc["interval"][1]:
            verdict = f"DAgger beat BC by {points} points, and the two intervals are clear of each other"
        elif bc["interval"][0] > dg["interval"][1]:
            verdict = f"BC beat DAgger by {-points} points, and the two intervals are clear of each other"
        elif points == 0:
            verdict = "they tied"
        else:
            verdict = (f"{'DAgger' if points > 0 else 'BC'} is ahead by {abs(points)} points, but the intervals overlap: "
                       f"{bc['episodes']} test episodes cannot tell the two apart")
        lines.append(f"At {row['labels']} labels: BC {_rate(bc)}, DAgger {_rate(dg)}. {verdict}.")
        lines.append("  DAgger's rounds: " + " -> ".join(f"round {r['round']} {r['successes']}/{r['episodes']}"
                                                         for r in dg["rounds"]) + ".")
        lines.append(f"  Recoveries after a missed first grip: BC {_recovered(bc)}, DAgger {_recovered(dg)}.")
        if points <= 0:
            learner_labels = dg["labels"] - ACTIONS_PER_EPISODE * dg["demos"]
            where = "" if off_plan is None else f", {off_plan:.0%} of its first round's off the demonstrations' plan"
            lines.append(f"  DAgger spent {learner_labels} of its labels on the learner's own states{where}; BC spent "
                         f"them on {bc['demos'] - dg['demos']} more demonstrations, every state on the plan.")
    return "\n".join(lines)
