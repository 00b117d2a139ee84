"""The state-reading expert: what the oracle would do from *any* state, the labels DAgger asks for.

Why apart from the oracle (:mod:`labkit.oracle`): the oracle plays a script, counting its four
actions, so it can only label the states of its own episodes. A learner drifts into others (a grip
just missed, the tip beside the object), and DAgger (:mod:`labkit.dagger`) needs a label there
too. This expert reads what the cup holds and where the tip is, and answers with one of the
oracle's waypoints (:func:`labkit.oracle.waypoint`), without its noise; with a wrong item on the
cup it puts that item down. Notebook 02's homework ``expert_action(env)`` is this module's
:func:`expert_action`, written by the student.

:func:`label` is what :func:`labkit.rollouts.rollout` takes as its ``expert``: the move and the
action in the current state, so that a rollout records a label for every state it visits.
:func:`moves_by_step` counts those moves by step: the covariate shift, in one table.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from labkit.argcheck import int_in_range, positive_int
from labkit.env import DEFAULT_ACTION_BUDGET, DOWN_QUAT_XYZW, WORKSPACE_M, PutInEnv
from labkit.oracle import APPROACH_HEIGHT_M, STEP_NAMES, waypoint
from labkit.rollouts import ACTIONS_PER_EPISODE, MOVE_NOT_RECORDED, Rollout

__all__ = ["EXPERT_STEP_NAMES", "HOVER_BAND_M", "MOVE_NOT_RECORDED", "MissedGrip", "PUT_DOWN", "PUT_DOWN_CLEARANCE_M",
           "expert_action", "expert_step", "expert_waypoint", "hovering_near", "label", "moves_by_step",
           "off_plan_share", "oracle_moves_by_step"]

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
#: Most demonstrations :func:`oracle_moves_by_step` counts.
MAX_DEMONSTRATIONS = 100_000


def _aside_m(tip: Sequence[float], point: Sequence[float]) -> float:
    """How far the tip is from ``point`` on the table (x and y), in metres; ``math`` for scalars, so that
    the expert's labels are the same bits on every CPU (as the simulator's geometry, :mod:`labkit.geometry`)."""
    return math.hypot(float(tip[0]) - float(point[0]), float(tip[1]) - float(point[1]))


def _over(tip: np.ndarray, point: np.ndarray, radius_m: float) -> bool:
    """Whether the tip is over ``point``: closer on the table (x, y) than ``radius_m``."""
    return _aside_m(tip, point) < radius_m


def hovering_near(tip: Sequence[float], point: Sequence[float]) -> bool:
    """Whether the tip hovers where the descent onto ``point`` can start: :data:`HOVER_BAND_M` above it,
    and no farther aside (on the table) than it is above, so that the straight move down is steeper than 45°."""
    above_m = float(tip[2]) - float(point[2])
    aside_m = _aside_m(tip, point)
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


def label(env: PutInEnv) -> tuple[int, dict[str, Any]]:
    """The expert's move (:func:`expert_step`) and action (:func:`expert_action`) in the current state:
    what :func:`labkit.rollouts.rollout` records, as its ``expert``, before each action."""
    return expert_step(env), expert_action(env)


class MissedGrip:
    """A learner that misses its first grip and is then the expert: notebook 09's picture of a recovery.

    Its first two moves are the oracle's plan (above the object, down onto it) with the cup left
    off for the press, so the cup comes up empty (notebook 02's clumsy learner); from then on it
    makes :func:`expert_action`'s moves. Within the oracle's four actions that cannot succeed; with
    room for four more it presses again and finishes.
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


# --------------------------------------------------------------------------- covariate shift, counted


def moves_by_step(episodes: Sequence[Rollout], steps: int = DEFAULT_ACTION_BUDGET) -> np.ndarray:
    """How often the expert's answer in a labelled state was each move, by the action's index in its episode.

    ``counts[t, m]``: the labelled states at action ``t`` (``0 … steps - 1``) of learner episodes
    (rollouts recorded with the expert) where :func:`expert_step` said move ``m``
    (:data:`EXPERT_STEP_NAMES`); ``steps`` defaults to the env's action budget. The oracle's demonstrations fill only the diagonal of its first four
    rows (:func:`oracle_moves_by_step`): every state off it is one no demonstration shows, the
    covariate shift DAgger labels.
    """
    counts = np.zeros((positive_int(steps, "steps"), len(EXPERT_STEP_NAMES)), np.int64)
    for k, episode in enumerate(episodes):
        if not isinstance(episode, Rollout) or episode.moves is None:
            raise TypeError(f"episode {k} is not a learner episode (a Rollout recorded with the expert): "
                            f"{type(episode).__name__}{'' if isinstance(episode, Rollout) else ''} without expert moves")
        for t, move in enumerate(episode.moves):
            if move == MOVE_NOT_RECORDED:
                raise ValueError(f"episode {k} (seed {episode.seed}) was saved without its expert moves: "
                                 "roll it out again")
            if t < steps:
                counts[t, move] += 1
    return counts


def oracle_moves_by_step(demonstrations: int, steps: int = DEFAULT_ACTION_BUDGET) -> np.ndarray:
    """:func:`moves_by_step` of ``demonstrations`` oracle episodes: along the plan, move t at action t.

    The expert's answer equals the oracle's plan at every state of the oracle's episodes (a test holds
    labkit to it), so this is counted, not rolled out.
    """
    counts = np.zeros((positive_int(steps, "steps"), len(EXPERT_STEP_NAMES)), np.int64)
    for t in range(min(ACTIONS_PER_EPISODE, steps)):
        counts[t, t] = int_in_range(demonstrations, "demonstrations", 0, MAX_DEMONSTRATIONS)
    return counts


def off_plan_share(counts: np.ndarray) -> float:
    """The share of the states counted in ``counts`` (:func:`moves_by_step`) that no demonstration shows."""
    counts = np.asarray(counts)
    total = int(counts.sum())
    if total == 0:
        raise ValueError("no states counted")
    on_plan = sum(int(counts[t, t]) for t in range(min(ACTIONS_PER_EPISODE, counts.shape[0])))
    return (total - on_plan) / total
