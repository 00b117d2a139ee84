"""Failure analysis: the failed test rollouts an experiment keeps, and why each one failed.

Table 2 (:mod:`labkit.experiment`) and the generalization table (:mod:`labkit.generalization`)
both keep their first failed test rollouts, with the keypoints a keypoint policy attended to,
and notebooks 07 and 08 read them back and ask what went wrong: the paper's Figure 4 kinds
(:func:`failure_kind`) and the first move that left the oracle's path (:func:`first_wrong_move`,
:func:`wrong_move_cause`). Apart from the runners because it needs neither torch nor a training
run: it replays a rollout in the simulator and reads files.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from labkit.atomic import UnreadableFileError, read_json, write_text
from labkit.catalog import parse_instruction
from labkit.env import PutInEnv
from labkit.expert import GRASP_ACTION
from labkit.oracle import HOLDS_OBJECT_BEFORE, follows_plan, waypoint
from labkit.rollouts import Rollout
from labkit.stats import success_interval
from labkit.tasks import Task, looks_like, resolve_task

#: Failed test rollouts kept per row for Figure 4-style pictures.
FAILURES_KEPT = 3
#: What a kept failure's file is called: ``<row>_seed<seed>.npz``, a name, never a path.
KEPT_NAME = re.compile(r"[A-Za-z0-9_.-]+_seed[0-9]+\.npz")


# --------------------------------------------------------------------------- kept failures, saved and read back


def keep_failures(rollouts, folder: Path, name: str, policy=None) -> list[str]:
    """Save the first few failed test rollouts (for the failure-case pictures); their file names.

    With a keypoint ``policy``, each file gets its :func:`explain_rollout` beside it
    (``<file>.explain.json``), so the pictures can be drawn without the run's checkpoint. The
    row's files from an earlier run are removed first, so the folder holds this run's only.
    """
    folder.mkdir(parents=True, exist_ok=True)
    for stale in [*folder.glob(f"{name}_seed*.npz"), *folder.glob(f"{name}_seed*.explain.json")]:
        stale.unlink()
    kept = []
    for r in [r for r in rollouts if not r.success][:FAILURES_KEPT]:
        path = folder / f"{name}_seed{r.seed}.npz"
        r.save(path)
        if policy is not None and policy.keypoints is not None:
            save_explanation(explain_rollout(policy, r), explanation_path(path))
        kept.append(path.name)
    return kept


def explanation_path(failure: str | Path) -> Path:
    """Where the explanation of a kept failure is stored: beside it, ``<name>.explain.json``."""
    failure = Path(failure)
    return failure.with_name(failure.stem + ".explain.json")


def save_explanation(explanations: list[dict[str, Any]], path: str | Path) -> Path:
    """:func:`explain_rollout`'s output as JSON (atomic): keypoints and weights per view, per action."""
    plain = [{"keypoints": {v: np.asarray(k).round(5).tolist() for v, k in e["keypoints"].items()},
              "weights": {v: np.asarray(w).round(5).tolist() for v, w in e["weights"].items()},
              "image_size": list(e["image_size"])} for e in explanations]
    write_text(path, json.dumps(plain) + "\n")
    return Path(path)


def load_explanation(path: str | Path) -> list[dict[str, Any]]:
    """An explanation written by :func:`save_explanation`, as :func:`labkit.viz.explained_rollout` takes it."""
    path = Path(path)
    fix = "it is written when the experiment keeps the failure; run the experiment again to remake it"
    stored = read_json(path, "explanation", fix)
    try:
        if not isinstance(stored, list):
            raise TypeError("not a list")
        explained = [{"keypoints": {str(v): np.asarray(k, dtype=np.float64) for v, k in e["keypoints"].items()},
                      "weights": {str(v): np.asarray(w, dtype=np.float64) for v, w in e["weights"].items()},
                      "image_size": tuple(int(side) for side in e["image_size"])} for e in stored]
        if any(not e["keypoints"] or set(e["keypoints"]) != set(e["weights"]) or len(e["image_size"]) != 2
               for e in explained):
            raise ValueError("views or image size missing")
    except (TypeError, ValueError, KeyError, AttributeError) as error:
        raise UnreadableFileError(f"{path} is not an explanation labkit wrote ({error}): {fix}") from None
    return explained


def explain_rollout(policy, rollout) -> list[dict[str, Any]]:
    """:meth:`labkit.Policy.explain` at every action of a rollout, for :func:`labkit.viz.explained_rollout`."""
    return [policy.explain(rollout.observations[:t + 1], rollout.instruction) for t in range(len(rollout.actions))]


def load_failures(table: dict[str, Any], results: str | Path, row: str) -> list:
    """The failed test rollouts a row kept (files under ``results/failures``)."""
    return [Rollout.load(Path(results) / "failures" / kept_name(name)) for name in table["rows"][row]["failures"]]


def kept_name(name: object) -> str:
    """A kept failure's file name as a results table stores it: a plain ``.npz`` name, never a path."""
    if not isinstance(name, str) or not KEPT_NAME.fullmatch(name):
        raise UnreadableFileError(f"a results table names the kept failure {name!r}; valid: a file name like "
                                  f"'ours_seed2000003.npz' inside the results' failures/ folder")
    return name


def load_explanations(table: dict[str, Any], results: str | Path, row: str) -> list[list[dict[str, Any]]]:
    """The stored explanations of a row's kept failures, in :func:`load_failures` order (keypoint rows only)."""
    return [load_explanation(explanation_path(Path(results) / "failures" / kept_name(name)))
            for name in table["rows"][row]["failures"]]


# --------------------------------------------------------------------------- why a rollout failed


def failure_kind(rollout) -> str:
    """Why a rollout failed, in the paper's Figure 4 terms, read from what the cup held at each step."""
    if rollout.success:
        return "success"
    named = " ".join(parse_instruction(rollout.instruction).pick)
    held = [info.get("holding") for info in rollout.infos if info.get("holding")]
    if not held:
        return "never gripped anything (missed the object)"
    if named not in held:
        return "gripped the wrong item"
    if rollout.failure:
        return f"held the named object, then: {rollout.failure}"
    return "held the named object but did not leave it in the container"


#: A move farther than this from where the oracle would go (on the table, x and y) counts as wrong:
#: the oracle's own noise is 3 mm, and a grasp 20 mm off still grips 98 % of the time.
WRONG_MOVE_TOLERANCE_M = 0.02
#: How far outside an item's footprint (the circle of its ``ShapeInfo.radius_m`` about its base, on
#: the table) a wrong move may land and still count as a move for that item. Farther than this
#: outside every item's footprint, it went to no item. A box's footprint reaches 96 mm from its
#: centre: a move 44 mm off the centre is over the box.
FOOTPRINT_REACH_M = 0.02
#: A wrong move within this fraction of the distance between the item it was for and a look-alike
#: from their midpoint, the middle half of the way between them (so nearer the midpoint than either),
#: was split between the two: the mark of a policy averaging two choices.
SPLIT_FRACTION = 0.25

_TOLERANCE_MM = round(1000 * WRONG_MOVE_TOLERANCE_M)
_REACH_MM = round(1000 * FOOTPRINT_REACH_M)
#: What :func:`wrong_move_cause` answers; the words before `` (`` name the cause, the rest its rule.
CAUSE_NONE = "no wrong move (it went where the oracle would, and the physics failed)"
CAUSE_SPLIT = "split between look-alikes (landed in the middle half between the item and a look-alike)"
CAUSE_LOST = f"went to no item (more than {_REACH_MM} mm outside every item's footprint)"
CAUSE_LOOKALIKE = f"went for a look-alike (over a look-alike or within {_REACH_MM} mm of its footprint)"
CAUSE_OTHER = f"went for another item (over another item or within {_REACH_MM} mm of its footprint)"
CAUSE_IMPRECISE = (f"right item, imprecise (over it or within {_REACH_MM} mm of its footprint, more than "
                   f"{_TOLERANCE_MM} mm from the oracle's target)")
CAUSES = (CAUSE_NONE, CAUSE_SPLIT, CAUSE_LOST, CAUSE_LOOKALIKE, CAUSE_OTHER, CAUSE_IMPRECISE)


def scene_lookalikes(item: tuple[str, str], items) -> list[tuple[str, str]]:
    """The items of a scene that share a color or a shape with ``item`` (and are not it).

    Not :func:`labkit.tasks.lookalikes`, which lists the catalog's look-alikes of an instruction's two items.
    """
    return [other for other in items if looks_like(other, item)]


def first_wrong_move(rollout, task: Task | None = None, **settings: Any) -> dict[str, Any] | None:
    """The first move of a rollout that lands more than WRONG_MOVE_TOLERANCE_M from the oracle's target.

    The rollout is replayed in its scene (same seed, same actions: the simulator is deterministic)
    and, before each move, the oracle's noiseless waypoint is read, while the episode follows the
    oracle's plan (:func:`labkit.oracle.follows_plan`: the cup holds what the script has it hold).
    Returns ``None`` if no move was wrong before the plan was left (a grip missed or made early by
    moves within the tolerance: moves after that are not judged) or the rollout ended. Else a dict:
    ``step`` (0-based), ``for`` (the item the move was for), ``error_mm`` (from the oracle's
    target), ``nearest`` (the item whose footprint the move landed nearest, ties to the nearest
    centre; never what hangs from the cup), ``nearest_mm`` (from its centre), ``outside_mm`` (how far
    outside its footprint, 0 over it), ``midpoint_mm`` (for every look-alike of ``for``, same color
    or shape: the distance from the move to the midpoint of the two), and what :func:`move_cause`
    reads: ``went_xy_m``, ``target_xy_m`` and ``items`` (name -> ``centre_xy_m``, ``radius_m``).
    ``task``: what the rollout's episode asked (a :class:`labkit.tasks.Task`; default: one
    random distractor, the template), or its settings as keywords (``n_distractors``,
    ``distractor_sampler``, ``wording``, ``split``: notebook 08 passes a row's ``**task``).
    """
    task = resolve_task(task, **settings)
    size = tuple(np.asarray(rollout.observations[0]["rgb_top"]).shape[:2])
    env = PutInEnv(task=task, image_size=size)
    _, info = env.reset(seed=rollout.seed)
    try:
        if info["instruction"] != rollout.instruction:
            raise ValueError(f"seed {rollout.seed} with {task.describe()} is not this rollout's scene "
                             f"({info['instruction']!r}, not {rollout.instruction!r}); replay needs an episode of "
                             "labkit.evaluate (seeded scene, sampled instruction)")
        for t, action in enumerate(rollout.actions):
            if not follows_plan(env, t):
                break
            target, _ = waypoint(env, t)
            went = np.asarray(action["pos"], dtype=float)[:2]
            if np.linalg.norm(went - target[:2]) > WRONG_MOVE_TOLERANCE_M:
                return _wrong_move(env, t, went, target[:2])
            env.step(action)
    finally:
        env.close()
    return None


def _wrong_move(env: PutInEnv, step: int, went: np.ndarray, target: np.ndarray) -> dict[str, Any]:
    """:func:`first_wrong_move`'s record of a wrong move ``step``, in the state before it."""
    aim = env.instruction.place if HOLDS_OBJECT_BEFORE[step] else env.instruction.pick
    candidates = [item for item in env.items if item != env.holding]  # not what hangs from the cup
    centre = {item: env.item_pose(item)[0][:2] for item in candidates}
    items = {" ".join(item): (centre[item], env.shape_info(item).radius_m) for item in candidates}
    nearest, outside_m = _nearest_item(went, items)
    split = {" ".join(other): 1000 * float(np.linalg.norm(went - (centre[aim] + centre[other]) / 2))
             for other in scene_lookalikes(aim, candidates)}
    return {"step": step, "for": " ".join(aim), "error_mm": 1000 * float(np.linalg.norm(went - target)),
            "nearest": nearest, "nearest_mm": 1000 * float(np.linalg.norm(went - items[nearest][0])),
            "outside_mm": 1000 * outside_m, "midpoint_mm": split,
            "went_xy_m": went.tolist(), "target_xy_m": np.asarray(target, dtype=float).tolist(),
            "items": {name: {"centre_xy_m": c.tolist(), "radius_m": float(r)} for name, (c, r) in items.items()}}


def _nearest_item(went: np.ndarray, items: dict[str, tuple[np.ndarray, float]]) -> tuple[str, float]:
    """The item whose footprint ``went`` is nearest (ties: the nearest centre), and how far outside it (m)."""
    def key(name: str) -> tuple[float, float]:
        centre, radius = items[name]
        distance = float(np.linalg.norm(went - centre))
        return max(0.0, distance - radius), distance

    nearest = min(items, key=key)
    return nearest, key(nearest)[0]


def move_cause(went_xy_m, target_xy_m, aim: str, items: Mapping[str, tuple[Any, float]],
               lookalikes: Iterable[str] = ()) -> str:
    """Why a move went wrong, from positions alone (no physics): one of :data:`CAUSES`.

    ``went_xy_m``: where the move put the tip, ``target_xy_m``: where the oracle would have (x, y,
    metres); ``aim``: the item the move was for; ``items``: every item it could have gone for,
    ``aim`` among them, name -> (centre (x, y) m, footprint radius m); ``lookalikes``: those of them
    that look like ``aim``. The rules, in order: within WRONG_MOVE_TOLERANCE_M of the target, no
    wrong move; within SPLIT_FRACTION of their distance from the midpoint of ``aim`` and a
    look-alike, split; then, by the item whose footprint it landed nearest (ties: the nearest
    centre): more than FOOTPRINT_REACH_M outside it (so outside every one), no item; ``aim``, the
    right item but imprecise; else a look-alike, or another item.
    """
    lookalikes = list(lookalikes)
    if aim not in items:
        raise ValueError(f"the move was for {aim!r}, which is not among the items {sorted(items)}; "
                         "items must hold every item it could have gone for, the one it was for too")
    strangers = [name for name in lookalikes if name not in items or name == aim]
    if strangers:
        raise ValueError(f"look-alikes {strangers} are not other items of {sorted(items)}; valid: names "
                         "of items other than the one the move was for")
    points = {name: (_xy(centre, f"the centre of {name!r}"), float(radius)) for name, (centre, radius) in items.items()}
    if any(not radius >= 0 for _, radius in points.values()):
        raise ValueError("a footprint radius is negative or NaN; valid: a radius of at least 0 m")
    went, target = _xy(went_xy_m, "went_xy_m"), _xy(target_xy_m, "target_xy_m")
    if np.linalg.norm(went - target) <= WRONG_MOVE_TOLERANCE_M:
        return CAUSE_NONE
    mine = points[aim][0]
    for other in lookalikes:
        theirs = points[other][0]
        if np.linalg.norm(went - (mine + theirs) / 2) <= SPLIT_FRACTION * np.linalg.norm(mine - theirs):
            return CAUSE_SPLIT
    nearest, outside_m = _nearest_item(went, points)
    if outside_m > FOOTPRINT_REACH_M:
        return CAUSE_LOST
    if nearest == aim:
        return CAUSE_IMPRECISE
    return CAUSE_LOOKALIKE if nearest in lookalikes else CAUSE_OTHER


def _xy(point, what: str) -> np.ndarray:
    """The (x, y) of a point on the table, checked: 2 (or 3: z is dropped) finite numbers."""
    xy = np.asarray(point, dtype=float).reshape(-1)
    if xy.size not in (2, 3) or not np.all(np.isfinite(xy)):
        raise ValueError(f"{what} is {point!r}; valid: finite (x, y) or (x, y, z) in metres")
    return xy[:2]


def wrong_move_cause(move: dict[str, Any] | None) -> str:
    """What a :func:`first_wrong_move` says went wrong (:func:`move_cause`): grounding or precision."""
    if move is None:
        return CAUSE_NONE
    missing = {"went_xy_m", "target_xy_m", "for", "items", "midpoint_mm"} - set(move)
    if missing:
        raise ValueError(f"this move lacks {sorted(missing)}; wrong_move_cause reads a move of first_wrong_move")
    items = {name: (item["centre_xy_m"], item["radius_m"]) for name, item in move["items"].items()}
    return move_cause(move["went_xy_m"], move["target_xy_m"], move["for"], items, move["midpoint_mm"])


# --------------------------------------------------------------------------- recovery after a missed grip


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
