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
from pathlib import Path
from typing import Any

import numpy as np

from labkit.atomic import UnreadableFileError, read_json, write_text
from labkit.catalog import parse_instruction
from labkit.env import PutInEnv
from labkit.oracle import waypoint
from labkit.rollouts import ACTIONS_PER_EPISODE, Rollout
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


def scene_lookalikes(item: tuple[str, str], items) -> list[tuple[str, str]]:
    """The items of a scene that share a color or a shape with ``item`` (and are not it).

    Not :func:`labkit.tasks.lookalikes`, which lists the catalog's look-alikes of an instruction's two items.
    """
    return [other for other in items if looks_like(other, item)]


def first_wrong_move(rollout, task: Task | None = None, **settings: Any) -> dict[str, Any] | None:
    """The first move of a rollout that lands more than WRONG_MOVE_TOLERANCE_M from the oracle's target.

    The rollout is replayed in its scene (same seed, same actions: the simulator is deterministic)
    and, before each move, the oracle's noiseless waypoint is read. Returns ``None`` if no move
    was wrong, else the step (0-based), the item the move was for, the error, the scene item nearest
    to where the tip went, and the look-alikes of the target (same color or shape) with the distance
    from the move to the midpoint between each and the target, the mark of a choice split between
    them. ``task``: what the rollout's episode asked (a :class:`labkit.tasks.Task`; default: one
    random distractor, the template), or its settings as keywords (``n_distractors``,
    ``distractor_sampler``, ``wording``, ``split``: notebook 08 passes a row's ``**task``).
    """
    task = resolve_task(task, **settings)
    size = tuple(np.asarray(rollout.observations[0]["rgb_top"]).shape[:2])
    env = PutInEnv(task=task, image_size=size)
    _, info = env.reset(seed=rollout.seed)
    named = parse_instruction(rollout.instruction)
    try:
        if info["instruction"] != rollout.instruction:
            raise ValueError(f"seed {rollout.seed} with {task.describe()} is not this rollout's scene "
                             f"({info['instruction']!r}, not {rollout.instruction!r}); replay needs an episode of "
                             "labkit.evaluate (seeded scene, sampled instruction)")
        for t, action in enumerate(rollout.actions):
            target, _ = waypoint(env, min(t, ACTIONS_PER_EPISODE - 1))
            went = np.asarray(action["pos"], dtype=float)[:2]
            error_m = float(np.linalg.norm(went - target[:2]))
            if error_m > WRONG_MOVE_TOLERANCE_M:
                aim = named.pick if env.holding is None else named.place
                centre = {item: env.item_pose(item)[0][:2] for item in env.items}
                candidates = [item for item in env.items if item != env.holding]  # not what hangs from the cup
                nearest = min(candidates, key=lambda item: np.linalg.norm(went - centre[item]))
                split = {" ".join(other): 1000 * float(np.linalg.norm(went - (centre[aim] + centre[other]) / 2))
                         for other in scene_lookalikes(aim, env.items)}
                return {"step": t, "for": " ".join(aim), "error_mm": 1000 * error_m, "nearest": " ".join(nearest),
                        "nearest_mm": 1000 * float(np.linalg.norm(went - centre[nearest])),
                        "midpoint_mm": split}
            env.step(action)
    finally:
        env.close()
    return None


#: How close to an item's centre a move must land to count as going for that item.
ITEM_REACH_M = 0.04


def wrong_move_cause(move: dict[str, Any] | None) -> str:
    """What a :func:`first_wrong_move` says went wrong, in a few words (grounding or precision)."""
    if move is None:
        return "no wrong move (it went where the oracle would, and the physics failed)"
    split = min(move["midpoint_mm"].values(), default=float("inf"))
    if split < move["error_mm"] / 2:
        return "split between look-alikes (the move landed near their midpoint)"
    if move["nearest_mm"] > 1000 * ITEM_REACH_M:
        return "went to no item (lost)"
    if move["nearest"] != move["for"]:
        alike = move["nearest"] in move["midpoint_mm"]
        return "went for a look-alike" if alike else "went for another item"
    return "imprecise (near the right item, too far to succeed)"
