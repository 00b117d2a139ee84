"""Checks for the notebooks' exercises: ``checks.check_release_rule(my_release_rule)``.

Why this exists: an exercise is only useful if a student learns *what* is wrong with an answer.
Each check runs the student's function on a handful of chosen inputs and compares it with labkit's
reference implementation. When an answer is wrong, :class:`CheckFailed` names the input it got
wrong and says what was expected *in kind* (which rule or which equation the answer broke), and,
where a common mistake explains the result, which one. The expected value itself is never
printed when it would give the answer away. A right answer prints one line saying how many cases
it passed.

An unanswered exercise raises ``NotImplementedError``; a check lets it through, so the notebook's
check cell shows the exercise's hint (the cell is tagged ``raises-exception``, so the notebook runs
on). Every check runs in milliseconds, except :func:`check_algorithm_1`, which rolls out a few
small real episodes (about a second).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from labkit.catalog import Instruction, Item

__all__ = [
    "CheckFailed",
    "check_release_rule",
    "check_to_container_frame",
    "check_rests_inside",
    "check_waypoint",
    "check_yaw_quat",
    "check_failure_filter",
    "check_algorithm_1",
    "check_aligned_input",
    "check_normalize_pos",
    "check_bc_loss",
    "check_stack_frames",
    "check_early_fusion",
    "check_cosine_similarity",
    "check_mean_pool",
    "check_success_interval",
    "check_average_success",
]

#: Absolute tolerance for answers in metres or unitless numbers (float64 round-off is far below).
ATOL = 1e-6
#: Tolerance for float32 tensors (images scaled to [0, 1], losses of values near 1).
TENSOR_ATOL = 1e-5


class CheckFailed(AssertionError):
    """A wrong answer: the message names the input and what was expected in kind."""


def _call(name: str, fn: Callable[..., Any], *args: Any, on: str, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)``; an exception other than NotImplementedError becomes feedback."""
    try:
        return fn(*args, **kwargs)
    except NotImplementedError:
        raise  # unanswered: the student sees the exercise's hint
    except Exception as error:
        raise CheckFailed(f"{name} raised {type(error).__name__}: {error} — {on}") from error


def _passed(name: str, cases: int) -> None:
    print(f"✓ {name}: all {cases} cases pass")


def _fmt(values: Any) -> str:
    """Numbers for people: a short vector with 3 decimals."""
    array = np.asarray(values, dtype=float).reshape(-1)
    return "(" + ", ".join(f"{v:.3f}" for v in array) + ")"


def _close(a: Any, b: Any, atol: float = ATOL) -> bool:
    try:
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    except (TypeError, ValueError):
        return False
    return a.shape == b.shape and bool(np.allclose(a, b, atol=atol, rtol=0.0))


def _item(item: Item | None) -> str:
    return "nothing" if item is None else f"the {item[0]} {item[1]}"


# --------------------------------------------------------------------------- 01 the simulator

STAR: Item = ("cyan", "star")
PAN: Item = ("pink", "pan")


def check_release_rule(fn: Callable[[int, Item | None, Item | None], Item | None]) -> None:
    """Check ``fn(release, held, touched) -> held after the action`` against the suction cup's rule.

    The reference is :func:`labkit.env.release_rule`.
    """
    from labkit.env import release_rule

    # (release, held, touched, the situation in words, why the cup behaves so)
    cases = [
        (0, None, None, "the cup is on and the tip moves through the air",
         "with nothing to touch the cup has nothing to grip"),
        (0, None, STAR, "the cup is on and the tip presses onto the star",
         "with release=0 the cup grips the first item the tip touches"),
        (0, STAR, None, "the cup is on, holding the star, moving through the air",
         "with release=0 the cup keeps what it holds"),
        (0, STAR, PAN, "the cup is on, holding the star, and the tip bumps the pan",
         "a cup that holds something keeps it: it never swaps one item for another"),
        (1, STAR, None, "release=1 while holding the star",
         "release=1 turns the cup off, so it drops what it holds"),
        (1, STAR, PAN, "release=1 while holding the star, over the pan",
         "release=1 turns the cup off, so it drops what it holds"),
        (1, None, STAR, "release=1 and the tip touches the star",
         "with release=1 the cup is off for the whole move, so it cannot grip"),
    ]
    for release, held, touched, situation, why in cases:
        got = _call("your release rule", fn, release, held, touched,
                    on=f"for release={release}, held={held!r}, touched={touched!r}")
        if got is not None:
            if not (isinstance(got, (tuple, list)) and len(got) == 2 and all(isinstance(w, str) for w in got)):
                raise CheckFailed(f"your release rule returned {got!r} when {situation}; return an item "
                                  "as a (color, shape) tuple, or None for an empty cup")
            got = tuple(got)
        if got != release_rule(release, held, touched):
            raise CheckFailed(
                f"your release rule says the cup holds {_item(got)} after an action where {situation} "
                f"(release={release}, held={held!r}, touched={touched!r}); {why}."
            )
    return _passed("release rule", len(cases))


def _yaw_quat_xyzw(yaw_rad: float) -> np.ndarray:
    return np.array([0.0, 0.0, np.sin(yaw_rad / 2.0), np.cos(yaw_rad / 2.0)])


def _tilt_quat_xyzw(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Quaternion of extrinsic x-y-z Euler angles (PyBullet's getQuaternionFromEuler), numpy only."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    return np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy])


def check_to_container_frame(fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]) -> None:
    """Check ``fn(obj_pos, container_pos, container_quat) -> position in the container's frame``.

    The reference is :func:`labkit.env.to_container_frame`.
    """
    from labkit.env import to_container_frame
    from labkit.kinematics import quat_to_matrix

    container = np.array([0.5, -0.2, 0.0])
    # (container orientation in words, its quaternion (x, y, z, w), the object's offset in world axes)
    cases = [
        ("not turned", np.array([0.0, 0.0, 0.0, 1.0]), np.array([0.03, 0.02, 0.01])),
        ("turned 90 degrees about the vertical", _yaw_quat_xyzw(np.pi / 2), np.array([0.03, 0.0, 0.01])),
        ("turned -35 degrees about the vertical", _yaw_quat_xyzw(-0.61), np.array([0.02, -0.04, 0.005])),
        ("tilted and turned", _tilt_quat_xyzw(0.3, -0.2, 1.1), np.array([-0.01, 0.025, 0.02])),
    ]
    for orientation, quat, offset in cases:
        obj = container + offset
        on = (f"object at {_fmt(obj)}, container at {_fmt(container)}, {orientation} "
              f"(quaternion {_fmt(quat)})")
        got = _call("to_container_frame", fn, obj.copy(), container.copy(), quat.copy(), on=on)
        want = to_container_frame(obj, container, quat)
        if np.asarray(got).shape != (3,):
            raise CheckFailed(f"to_container_frame returned shape {np.asarray(got).shape} for the {on}; "
                              "return the 3 numbers x, y, z of the object's position in the container's frame")
        if _close(got, want):
            continue
        rot = quat_to_matrix(quat)
        if _close(got, offset):
            mistake = ("that is the world offset, not yet turned into the container's axes; its frame "
                       "turns with it")
        elif _close(got, rot @ offset):
            mistake = ("you turned the offset by the container's rotation R; going *into* the container's "
                       "frame undoes that rotation, so use R's inverse (for a rotation, its transpose)")
        elif _close(got, -want):
            mistake = "the offset points from the object to the container: subtract the container's position"
        elif _close(got, rot.T @ obj - container) or _close(got, rot.T @ obj):
            mistake = "turn the offset (object minus container), not the object's world position"
        else:
            mistake = ("it is not the object's position seen from the container (x, y along its sides, "
                       "z up from its base)")
        raise CheckFailed(f"to_container_frame returned {_fmt(got)} for the {on}: {mistake}.")
    return _passed("to_container_frame", len(cases))


def check_rests_inside(fn: Callable[..., bool]) -> None:
    """Check ``fn(local_pos, inner_half_extent_m, floor_m, z_tolerance_m=...) -> bool``.

    The reference is :func:`labkit.env.rests_inside`.
    """
    from labkit.env import INSIDE_Z_TOLERANCE_M, rests_inside

    half = (0.05, 0.03)
    floor = 0.01
    tol = INSIDE_Z_TOLERANCE_M
    inside = "it lies over the inner region (|x| <= h_x and |y| <= h_y) at floor height, so it is inside"
    beyond = "a point counts as inside only over the inner region, |x| <= h_x and |y| <= h_y"
    near = "it is within z_tolerance_m of the floor, which counts as resting on it"
    off = "a point counts as inside only within z_tolerance_m of the floor, above or below it"
    # (local point, z tolerance or None for the default, the point in words, the rule it tests)
    cases = [
        ((0.0, 0.0, floor), None, "the middle of the floor", inside),
        ((0.049, -0.029, floor), None, "a corner just inside the inner region", inside),
        ((-0.04, 0.02, floor), None, "a point on the negative x side of the floor", inside),
        ((0.051, 0.0, floor), None, "a point just beyond the inner region along +x", beyond),
        ((-0.051, 0.0, floor), None, "a point just beyond the inner region along -x", beyond),
        ((0.0, -0.031, floor), None, "a point just beyond the inner region along -y", beyond),
        ((0.0, 0.0, floor + 0.8 * tol), None, "a point a little above the floor", near),
        ((0.0, 0.0, floor + 1.2 * tol), None, "a point hovering above the floor", off),
        ((0.0, 0.0, floor - 1.2 * tol), None, "a point sunk below the floor", off),
        ((0.0, 0.0, floor + 0.01), 0.005, "a point 1 cm above the floor with a tighter z_tolerance_m",
         "use the z_tolerance_m you are given"),
    ]
    for local, z_tol, where, rule in cases:
        kwargs = {} if z_tol is None else {"z_tolerance_m": z_tol}
        on = (f"local_pos={_fmt(local)}, inner_half_extent_m={half}, floor_m={floor}"
              + (f", z_tolerance_m={z_tol}" if z_tol is not None else ""))
        got = _call("rests_inside", fn, np.array(local), half, floor, on=on, **kwargs)
        if not isinstance(got, (bool, np.bool_)):
            raise CheckFailed(f"rests_inside returned {type(got).__name__} {got!r} for {where} ({on}); "
                              "return True or False")
        want = rests_inside(np.array(local), half, floor, z_tol if z_tol is not None else tol)
        if bool(got) != want:
            raise CheckFailed(f"rests_inside returned {bool(got)} for {where} ({on}); {rule}.")
    return _passed("rests_inside", len(cases))


# --------------------------------------------------------------------------- 02 the oracle


class PlanningScene:
    """What ``waypoint(env, step)`` may read from a simulator, with made-up poses (no physics).

    Its ``grasp_point`` and ``drop_point`` follow the env's conventions, so a plan that reads them
    right is right in the real simulator too; a check on it takes microseconds.
    """

    def __init__(self, pick: Item, place: Item, pick_pos_m: Sequence[float], place_pos_m: Sequence[float]) -> None:
        self.instruction = Instruction(pick, place)
        self._pos = {pick: np.asarray(pick_pos_m, dtype=float), place: np.asarray(place_pos_m, dtype=float)}
        self._height = {pick: 0.02, place: 0.01}  # top face above the base; a container's floor

    @property
    def unwrapped(self) -> PlanningScene:
        return self

    @property
    def items(self) -> tuple[Item, ...]:
        return tuple(self._pos)

    def _known(self, item: Item) -> Item:
        item = tuple(item)  # type: ignore[assignment]
        if item not in self._pos:
            raise KeyError(f"{item!r} is not in this scene; it holds {list(self._pos)}")
        return item

    def grasp_point(self, item: Item) -> np.ndarray:
        item = self._known(item)
        return self._pos[item] + [0.003, -0.002, self._height[item]]

    def drop_point(self, container: Item, held: Item, clearance_m: float = 0.02) -> np.ndarray:
        container, held = self._known(container), self._known(held)
        return self._pos[container] + [0.0, 0.0, self._height[container] + self._height[held] + clearance_m]


def check_waypoint(fn: Callable[[Any, int], tuple[np.ndarray, int]]) -> None:
    """Check ``fn(env, step) -> (target, release)``, the oracle's plan, on two made-up scenes.

    The reference is :func:`labkit.oracle.waypoint`.
    """
    from labkit.oracle import APPROACH_HEIGHT_M, PRESS_DEPTH_M, STEP_NAMES, waypoint

    scenes = [PlanningScene(STAR, PAN, (0.52, 0.17, 0.0), (0.54, -0.18, 0.0)),
              PlanningScene(("red", "block"), ("green", "bowl"), (0.40, -0.25, 0.0), (0.62, 0.21, 0.0))]
    up = np.array([0.0, 0.0, APPROACH_HEIGHT_M])
    press = np.array([0.0, 0.0, PRESS_DEPTH_M])
    cases = 0
    for scene in scenes:
        pick, place = scene.instruction.pick, scene.instruction.place
        grasp, drop = scene.grasp_point(pick), scene.drop_point(place, pick)
        swapped = scene.drop_point(pick, place)
        for step, name in enumerate(STEP_NAMES):
            on = f"action {step + 1} ({name}) of '{scene.instruction.text}'"
            result = _call("waypoint", fn, scene, step, on=on)
            try:
                target, release = result
            except (TypeError, ValueError):
                raise CheckFailed(f"waypoint returned {result!r} for {on}; return (target, release)") from None
            want_target, want_release = waypoint(scene, step)
            if np.asarray(target).shape != (3,):
                raise CheckFailed(f"waypoint's target for {on} has shape {np.asarray(target).shape}; "
                                  "give the tip's x, y, z in metres")
            if not _close(target, want_target):
                guesses = {
                    "the grasp point itself": grasp, "below the grasp point": grasp - up,
                    "above the grasp point": grasp + up, "the drop point itself": drop,
                    "above the drop point": drop + up, "below the table top": grasp - press,
                    "drop_point with its arguments swapped": swapped,
                    "above drop_point with its arguments swapped": swapped + up,
                }
                seen = next((what for what, point in guesses.items() if _close(target, point)), None)
                what = f"it goes to {seen}" if seen else "it is none of the points the plan is made of"
                rule = {
                    0: "the first action approaches from APPROACH_HEIGHT_M above the object's grasp point",
                    1: "the second goes PRESS_DEPTH_M below the grasp point, so that the cup is sure to touch it, "
                       "but never below the table top (z = TABLE_TOP_Z_M)",
                    2: "the third carries the object to APPROACH_HEIGHT_M above where it will be dropped "
                       "(drop_point takes the container first, then the item the cup holds)",
                    3: "the fourth goes down to the drop point (drop_point(container, held))",
                }[step]
                raise CheckFailed(f"waypoint's target {_fmt(target)} for {on} is wrong: {what}; {rule}.")
            if int(release) != want_release:
                why = ("the cup lets go only at the drop point, in the last action" if want_release
                       else "the cup must stay on here: release=1 turns it off, so it would grip nothing "
                            "or drop the object")
                raise CheckFailed(f"waypoint's release flag {int(release)} for {on} is wrong: {why}.")
            cases += 1
    return _passed("waypoint", cases)


def check_yaw_quat(fn: Callable[[float], np.ndarray]) -> None:
    """Check ``fn(yaw_rad) -> quaternion (x, y, z, w)``: the tip straight down, turned about the vertical.

    ``q`` and ``-q`` are the same rotation, so either is accepted. The reference is
    :func:`labkit.oracle.yaw_quat`.
    """
    from labkit.kinematics import quat_to_matrix
    from labkit.oracle import yaw_quat

    def turned_by(matrix: np.ndarray) -> float:
        return float(np.arctan2(matrix[1, 0], matrix[0, 0]))  # where the tip's x axis points

    def same_angle(a: float, b: float) -> bool:
        return abs(np.angle(np.exp(1j * (a - b)))) < 1e-6

    yaws = [0.0, 0.4, -1.2, np.pi / 2]
    for yaw in yaws:
        on = f"yaw_rad={yaw:.3f}"
        got = np.asarray(_call("yaw_quat", fn, yaw, on=f"for {on}"), dtype=float)
        if got.shape != (4,):
            raise CheckFailed(f"yaw_quat returned shape {got.shape} for {on}; return 4 numbers (x, y, z, w)")
        norm = float(np.linalg.norm(got))
        if abs(norm - 1.0) > ATOL:
            raise CheckFailed(f"yaw_quat returned a quaternion of norm {norm:.4f} for {on}; "
                              "a rotation's quaternion has norm 1 (cos² + sin² of the half angle)")
        matrix, want = quat_to_matrix(got), quat_to_matrix(yaw_quat(yaw))
        if np.allclose(matrix, want, atol=ATOL):
            continue
        if np.allclose(quat_to_matrix(np.roll(got, -1)), want, atol=ATOL):  # read as (w, x, y, z)
            raise CheckFailed(f"yaw_quat({yaw:.3f}) puts w first; PyBullet orders a quaternion "
                              "(x, y, z, w), with the cosine of the half angle last")
        tip_axis = matrix[:, 2]
        if not np.allclose(tip_axis, [0.0, 0.0, -1.0], atol=1e-4):
            raise CheckFailed(f"yaw_quat({yaw:.3f}) does not point the tip straight down: the tip's axis "
                              f"points along {_fmt(tip_axis)} instead of (0, 0, -1)")
        turned = turned_by(matrix)
        if same_angle(turned, -yaw):
            mistake = "it turns the tip the other way about the vertical"
        elif same_angle(turned, 2 * yaw):
            mistake = "it turns the tip by twice the angle: a quaternion holds half angles"
        elif same_angle(turned, yaw / 2):
            mistake = "it turns the tip by half the angle"
        else:
            mistake = f"it points down but is turned by {np.degrees(turned):.1f} degrees"
        raise CheckFailed(f"yaw_quat({yaw:.3f}) is wrong: {mistake}.")
    return _passed("yaw_quat", len(yaws))


# --------------------------------------------------------------------------- 03 demonstrations


def _episode(successes: Sequence[bool], failure: str | None = None) -> tuple[list[dict], list[dict]]:
    """Made-up actions and infos of an episode; ``successes[t]`` is info t's success flag."""
    actions = [{"pos": np.zeros(3, np.float32), "rot": np.array([1, 0, 0, 0], np.float32), "release": int(t == 3)}
               for t in range(len(successes) - 1)]
    infos = [{"instruction": "put the cyan star into the pink pan", "success": bool(s), "failure": None,
              "holding": None, "actions": t} for t, s in enumerate(successes)]
    infos[-1]["failure"] = failure
    return actions, infos


def check_failure_filter(fn: Callable[[list[dict], list[dict]], str | None]) -> None:
    """Check ``fn(actions, infos) -> None`` (keep) or a reason (drop), line 10 of Algorithm 1.

    The reference is :func:`labkit.episodes.failure_reason`.
    """
    from labkit.episodes import failure_reason

    cases = [
        ("a clean success: four actions, the last observation passes f_eval",
         _episode([False, False, False, False, True]), "keep"),
        ("an episode whose object missed the container (f_eval = 0 at the end)",
         _episode([False] * 5), "f_eval judges the last observation of a trajectory"),
        ("an episode in which the object left the table",
         _episode([False] * 5, failure="the cyan star left the table"), "such a trajectory is not a success"),
        ("an episode that passed f_eval in the middle but not at the end",
         _episode([False, False, True, False, False]), "f_eval judges the last observation of a trajectory"),
        ("an episode that ended in success after three actions",
         _episode([False, False, False, True]),
         "Algorithm 1 keeps only whole demonstrations of the oracle's four actions"),
    ]
    for situation, (actions, infos), why in cases:
        got = _call("your failure filter", fn, actions, infos, on=f"for {situation}")
        want = failure_reason(actions, infos)
        if got is not None and not (isinstance(got, str) and got):
            raise CheckFailed(f"your failure filter returned {got!r} for {situation}; return None to keep "
                              "an episode, or a short reason (a non-empty string) to drop it")
        if (got is None) != (want is None):
            verdict = "kept" if got is None else f"dropped ({got!r})"
            raise CheckFailed(f"your failure filter {verdict} {situation}; "
                              + ("keep it: it is a successful demonstration." if want is None else f"{why}."))
    return _passed("failure filter", len(cases))


#: Physics steps per move of the arm in :func:`check_algorithm_1`: too few for the oracle to
#: finish every move, so that some attempts fail (at 480, the default, none of them do).
HURRIED_MOVE_STEPS = 90
#: The smallest image the env renders; the check only compares the episodes.
CHECK_IMAGE_SIZE = (16, 32)


def check_algorithm_1(fn: Callable[..., tuple[list, list]]) -> None:
    """Check ``fn(env, n, seed) -> (kept, failed)`` against labkit's Algorithm 1 on a hurried arm.

    The arm gets :data:`HURRIED_MOVE_STEPS` physics steps per move, so some attempts fail and the
    answer must drop them. The reference is :func:`labkit.demos.algorithm_1`.
    """
    from labkit.demos import algorithm_1, episode_seed
    from labkit.env import PutInEnv
    from labkit.oracle import run_episode

    env = PutInEnv(image_size=CHECK_IMAGE_SIZE, move_step_budget=HURRIED_MOVE_STEPS)
    try:
        for n, seed in ((3, 0), (2, 3)):
            want_kept, want_failed = algorithm_1(env, n, seed=seed)
            if not want_failed:
                raise RuntimeError("check_algorithm_1's scenario has no failed attempt any more: "
                                   "labkit changed; pick HURRIED_MOVE_STEPS or the seeds again")
            on = (f"n={n}, seed={seed}, with an arm given {HURRIED_MOVE_STEPS} physics steps per move "
                  f"(attempts {want_failed} fail)")
            result = _call("algorithm_1", fn, env, n, seed=seed, on=f"for {on}")
            try:
                kept, failed = result
                attempts = [int(k[0]) for k in kept]
                failed = [int(k) for k in failed]
            except (TypeError, ValueError, IndexError):
                raise CheckFailed(f"algorithm_1 returned {type(result).__name__} for {on}; return (kept, failed): "
                                  "kept a list of (attempt, observations, actions), failed a list of attempt "
                                  "indices") from None
            reference = {k: (o, a) for k, o, a in want_kept}
            for entry in kept:
                try:
                    k, observations, actions = entry
                except (TypeError, ValueError):
                    raise CheckFailed(f"algorithm_1 kept {type(entry).__name__} entries for {on}; each is "
                                      "(attempt, observations, actions)") from None
                k = int(k)
                if k not in reference:
                    want_obs, want_actions, _ = run_episode(env, seed=episode_seed(seed, k))
                    reference[k] = (want_obs, want_actions)
                want_obs, want_actions = reference[k]
                same = (len(actions) == len(want_actions) and len(observations) == len(want_obs)
                        and all(np.array_equal(a["pos"], b["pos"]) for a, b in zip(actions, want_actions))
                        and all(np.array_equal(o["rgb_top"], b["rgb_top"]) for o, b in zip(observations, want_obs)))
                if not same:
                    raise CheckFailed(f"attempt {k} kept by algorithm_1 for {on} is not the oracle's episode of "
                                      "that attempt: roll attempt k out with oracle.run_episode(env, "
                                      "seed=demos.episode_seed(seed, k)) and keep its observations and actions")
            wrongly_kept = sorted(set(attempts) & set(want_failed))
            if wrongly_kept:
                raise CheckFailed(f"algorithm_1 kept attempt(s) {wrongly_kept} for {on}, which f_eval "
                                  "rejects; only trajectories that pass the failure filter enter the dataset")
            if len(attempts) != n:
                raise CheckFailed(f"algorithm_1 kept {len(attempts)} trajectories for {on}; it runs until "
                                  "it has n successful ones")
            if attempts != [k for k, _, _ in want_kept] or failed != want_failed:
                raise CheckFailed(f"algorithm_1 kept attempts {attempts} and counted {failed} as failed for "
                                  f"{on}; attempts k = 0, 1, 2, … are tried in order, the first n successful "
                                  "ones are kept, and every failed attempt before the last kept one is counted")
    finally:
        env.close()
    return _passed("algorithm_1", 2)


# --------------------------------------------------------------------------- 04 object embeddings


def check_aligned_input(fn: Callable[..., Any]) -> None:
    """Check ``fn(rgb, masks, table) -> F = [I; M']`` on small made-up images, with and without a table.

    The reference is :func:`labkit.embedding.aligned_input`.
    """
    import torch

    from labkit.embedding import ObjectEmbedding, aligned_input

    generator = torch.Generator().manual_seed(0)
    torch_state = torch.random.get_rng_state()
    torch.manual_seed(0)
    table = ObjectEmbedding(num_ids=5, dim=3)
    torch.random.set_rng_state(torch_state)  # the student's own random numbers stay as they were
    height, width = 2, 3  # unequal, so that swapped axes show
    # (the input in words, RGB shape without the channel axis)
    shapes = [("a batch of 2 images, (B, H, W, 3)", (2, height, width)),
              ("a batch of 2 stacks of 4 frames, (B, n, H, W, 3)", (2, 4, height, width))]
    cases = 0
    for what, lead in shapes:
        rgb = torch.randint(0, 256, (*lead, 3), dtype=torch.uint8, generator=generator)
        masks = torch.randint(0, 5, lead, dtype=torch.uint8, generator=generator)
        for with_table in (True, False):
            name = f"{what} {'with' if with_table else 'without'} an embedding table (D = 3)"
            with torch.no_grad():
                got = _call("aligned_input", fn, rgb.clone(), masks.clone() if with_table else None,
                            table if with_table else None, on=f"for {name}")
                want = aligned_input(rgb, masks if with_table else None, table if with_table else None)
            if not isinstance(got, torch.Tensor):
                raise CheckFailed(f"aligned_input returned {type(got).__name__} for {name}; return a tensor")
            if not got.dtype.is_floating_point:
                raise CheckFailed(f"aligned_input returned dtype {got.dtype} for {name}; F holds floats "
                                  "(the RGB part scaled to [0, 1])")
            if tuple(got.shape) != tuple(want.shape):
                expected = "(..., 3 + D, H, W)" if with_table else "(..., 3, H, W)"
                raise CheckFailed(f"aligned_input returned shape {tuple(got.shape)} for {name} of shape "
                                  f"{tuple(rgb.shape)}; F is {expected}: every leading axis kept, the channels "
                                  "moved in front of H and W")
            if torch.allclose(got.float(), want, atol=TENSOR_ATOL):
                cases += 1
                continue
            image, want_image = got[..., :3, :, :].float(), want[..., :3, :, :]
            if with_table and torch.allclose(got[..., -3:, :, :].float(), want_image, atol=TENSOR_ATOL):
                mistake = "the embedding channels come first; F = [I; M'] puts the 3 RGB channels first"
            elif torch.allclose(image, want_image * 255.0, atol=1e-3):
                mistake = f"its RGB channels go up to {float(image.max()):.0f}: scale the uint8 image to [0, 1]"
            elif not torch.allclose(image, want[..., :3, :, :], atol=TENSOR_ATOL):
                mistake = ("its RGB channels hold other numbers than the image's: move the channel axis "
                           "(the last) in front of H and W without mixing pixels up")
            else:
                mistake = "its embedding channels are not the table's vectors of the mask's ids"
            raise CheckFailed(f"aligned_input is wrong for {name}: {mistake}.")
    return _passed("aligned_input", cases)


def check_normalize_pos(fn: Callable[[Any], Any]) -> None:
    """Check ``fn(pos_m) -> workspace units``: each workspace axis [low, high] mapped onto [-1, 1].

    The reference is :func:`labkit.policy.normalize_pos`.
    """
    import torch

    from labkit.env import WORKSPACE_M
    from labkit.policy import normalize_pos

    low, high = WORKSPACE_M[:, 0], WORKSPACE_M[:, 1]
    generator = torch.Generator().manual_seed(1)
    span = torch.tensor(high - low, dtype=torch.float32)
    cases = [
        ("the workspace's low corner", torch.tensor(low, dtype=torch.float32)),
        ("the workspace's high corner", torch.tensor(high, dtype=torch.float32)),
        ("the workspace's centre", torch.tensor((low + high) / 2, dtype=torch.float32)),
        ("a batch of 5 positions, shape (5, 3)",
         torch.tensor(low, dtype=torch.float32) + torch.rand(5, 3, generator=generator) * span),
    ]
    for where, pos in cases:
        on = f"{where} {_fmt(pos) if pos.dim() == 1 else ''}".strip()
        got = _call("normalize_pos", fn, pos.clone(), on=f"for {on}")
        want = normalize_pos(pos)
        if not isinstance(got, torch.Tensor) or tuple(got.shape) != tuple(pos.shape):
            shape = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
            raise CheckFailed(f"normalize_pos returned {shape} for {on}; return a tensor of the input's "
                              "shape, one number per coordinate")
        if torch.allclose(got.float(), want, atol=TENSOR_ATOL):
            continue
        if torch.allclose(got.float(), (want + 1) / 2, atol=TENSOR_ATOL):
            mistake = "it maps the workspace onto [0, 1]; the units run from -1 to 1"
        else:
            mistake = (f"each axis's low end {_fmt(low)} m must map to -1 and its high end {_fmt(high)} m "
                       "to 1, linearly in between")
        raise CheckFailed(f"normalize_pos returned {_fmt(got)} for {on}: {mistake}.")
    return _passed("normalize_pos", len(cases))


def check_bc_loss(fn: Callable[..., Any]) -> None:
    """Check ``fn(pred, target, weights) -> (total, {"pos", "rot", "release"})``, equations (1)–(3).

    The reference is :func:`labkit.policy.bc_loss`.
    """
    import torch

    from labkit.policy import bc_loss

    generator = torch.Generator().manual_seed(2)
    batch = 5

    def draw(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=generator)

    target = {"pos": draw(batch, 3), "rot": draw(batch, 4), "release": (draw(batch) > 0).float()}
    pred = {"pos": draw(batch, 3), "rot": draw(batch, 4), "release": draw(batch)}
    column = dict(target, release=target["release"].reshape(batch, 1))  # as a DemoDataset batch holds it
    cases = [("a batch of 5, equal weights", pred, target, (1.0, 1.0, 1.0)),
             ("a batch of 5, weights (2, 0.5, 3)", pred, target, (2.0, 0.5, 3.0)),
             ("a batch of 5 whose target release has shape (5, 1) and prediction shape (5,)",
              pred, column, (1.0, 1.0, 1.0))]
    equation = {"pos": "(1): the mean over x, y, z of the squared differences (the 1/3)",
                "rot": "(2): the mean over the 4 quaternion numbers of the squared differences (the 1/4)",
                "release": "(3): the squared difference of the release flags"}
    for situation, p, t, weights in cases:
        p = {k: v.clone().requires_grad_(True) for k, v in p.items()}
        result = _call("bc_loss", fn, p, {k: v.clone() for k, v in t.items()}, weights, on=f"for {situation}")
        want_total, want_terms = bc_loss({k: v.detach() for k, v in p.items()}, t, weights)
        try:
            total, terms = result
            got_terms = {key: terms[key] for key in ("pos", "rot", "release")}
        except (TypeError, ValueError, KeyError):
            raise CheckFailed(f"bc_loss returned {type(result).__name__} for {situation}; return (total, terms) "
                              "with terms a dict of the 'pos', 'rot' and 'release' losses") from None
        for key, got in got_terms.items():
            got = torch.as_tensor(got).detach().float()
            want = want_terms[key]
            if got.numel() != 1:
                raise CheckFailed(f"the {key} term of bc_loss for {situation} has shape {tuple(got.shape)}; "
                                  "each term is one number, averaged over the batch")
            if torch.allclose(got.reshape(()), want, atol=TENSOR_ATOL):
                continue
            width = {"pos": 3, "rot": 4, "release": 1}[key]
            ratio = float(got.reshape(())) / float(want)
            if width > 1 and abs(ratio - width) < 1e-4:
                mistake = f"it sums the {width} squared differences instead of averaging them"
            elif abs(ratio - batch) < 1e-4:
                mistake = "it sums over the batch instead of averaging"
            elif abs(float(got.reshape(())) ** 2 - float(want)) < TENSOR_ATOL:
                mistake = "it takes a square root: the L2 loss here is the squared error itself"
            elif key == "release" and t["release"].dim() == 2:
                mistake = ("a (5, 1) target minus a (5,) prediction broadcasts to (5, 5): flatten both "
                           "release tensors first")
            else:
                mistake = "it is not what the equation says"
            raise CheckFailed(f"the {key} term of bc_loss for {situation} is wrong: {mistake}. Equation "
                              f"{equation[key]}, averaged over the batch.")
        total = torch.as_tensor(total)
        if total.numel() != 1 or not torch.allclose(total.detach().float().reshape(()), want_total, atol=TENSOR_ATOL):
            raise CheckFailed(f"bc_loss's total for {situation} is wrong although its three terms are right: "
                              "the loss is the weighted sum w_pos·L_pos + w_rot·L_rot + w_release·L_release")
        if not total.requires_grad:
            raise CheckFailed(f"bc_loss's total for {situation} carries no gradient: compute it with torch "
                              "operations on the prediction (no .item(), no numpy), so training can "
                              "backpropagate through it")
    return _passed("bc_loss", len(cases))


# --------------------------------------------------------------------------- 05 frame stacking


def check_stack_frames(fn: Callable[[Sequence[Any], int], list[Any]]) -> None:
    """Check ``fn(history, n) -> the last n entries, oldest first, the first repeated where fewer exist``.

    The reference is :func:`labkit.stacking.stack_frames`.
    """
    from labkit.stacking import stack_frames

    cases = 0
    for n in (4, 1, 3):
        for length in range(1, 7):
            history = [f"o{t}" for t in range(length)]
            on = f"history of {length} observation(s) {history} and n={n}"
            got = _call("stack_frames", fn, list(history), n, on=f"for a {on}")
            want = stack_frames(history, n)
            got = list(got) if isinstance(got, (list, tuple)) else got
            if got == want:
                cases += 1
                continue
            if not isinstance(got, list):
                mistake = f"it returned {type(got).__name__}; return a list of n entries of history"
            elif len(got) != n:
                mistake = f"it returned {len(got)} entries; the stack always holds n"
            elif got == want[::-1]:
                mistake = "the entries are newest first; the stack is oldest first, the current observation last"
            elif got[-1] != history[-1]:
                mistake = "the last entry must be the current observation, history[-1]"
            elif any(entry not in history for entry in got):
                mistake = "it holds something that is not an entry of history: repeat the first entry instead"
            elif length < n:
                mistake = "before n observations exist, the missing older ones are copies of the first, history[0]"
            else:
                mistake = "these are not the last n entries"
            raise CheckFailed(f"stack_frames is wrong for a {on}: {mistake}.")
    return _passed("stack_frames", cases)


def check_early_fusion(fn: Callable[[Any], Any]) -> None:
    """Check ``fn(frames) -> (B, n·C, H, W)`` for stacked frames (B, n, C, H, W).

    The reference is :func:`labkit.stacking.early_fusion`.
    """
    import torch

    from labkit.stacking import early_fusion

    cases = [(2, 3, 2, 2, 3), (1, 4, 11, 2, 2), (3, 1, 3, 2, 4)]
    for shape in cases:
        frames = torch.arange(int(np.prod(shape)), dtype=torch.float32).reshape(shape)
        on = f"frames of shape (B, n, C, H, W) = {shape}"
        got = _call("early_fusion", fn, frames.clone(), on=f"for {on}")
        want = early_fusion(frames)
        if not isinstance(got, torch.Tensor) or tuple(got.shape) != tuple(want.shape):
            shape_got = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
            raise CheckFailed(f"early_fusion returned {shape_got} for {on}; the result is (B, n·C, H, W): "
                              "one image per batch element with n·C channels")
        if torch.equal(got, want):
            continue
        interleaved = frames.transpose(1, 2).reshape(want.shape)
        if torch.equal(got, interleaved):
            mistake = ("it interleaves the frames (channel 0 of every frame, then channel 1, …); keep each "
                       "frame's C channels together, frame 0's first")
        else:
            mistake = "its pixels are mixed up: only the frame and channel axes are merged, in that order"
        raise CheckFailed(f"early_fusion is wrong for {on}: {mistake}.")
    return _passed("early_fusion", len(cases))


# --------------------------------------------------------------------------- 06 language conditioning


def _as_tensor(got: Any) -> Any:
    """A student's answer as a float tensor, or None when it is not a tensor or an array."""
    import torch

    if isinstance(got, torch.Tensor):
        return got.detach().float()
    if isinstance(got, np.ndarray):
        return torch.from_numpy(got).float()
    return None


def check_cosine_similarity(fn: Callable[[Any, Any], Any]) -> None:
    """Check ``fn(a, b) -> (n, m)`` cosines between the rows of ``a`` (n, d) and of ``b`` (m, d).

    The reference is :func:`labkit.language.cosine_similarity`.
    """
    import torch

    from labkit.language import cosine_similarity

    generator = torch.Generator().manual_seed(6)

    def rows(n: int, d: int, scale: float) -> torch.Tensor:
        return torch.randn(n, d, generator=generator) * scale

    a1 = rows(1, 5, 3.0)
    # (the input in words, a, b); the square b comes first, so a missing transpose shows as such
    cases = [
        ("a of shape (2, 3) and b of shape (3, 3)", rows(2, 3, 2.0), rows(3, 3, 0.5)),
        ("a of shape (3, 4) and b of shape (2, 4)", rows(3, 4, 4.0), rows(2, 4, 1.5)),
        ("a of shape (1, 5) and b of shape (3, 5) whose row 1 is 10·a and row 2 is -a",
         a1, torch.cat([rows(1, 5, 1.0), 10.0 * a1, -a1])),
    ]
    for what, a, b in cases:
        got_raw = _call("cosine_similarity", fn, a.clone(), b.clone(), on=f"for {what}")
        want = cosine_similarity(a, b)
        got = _as_tensor(got_raw)
        if got is None:
            raise CheckFailed(f"cosine_similarity returned {type(got_raw).__name__} for {what}; return a tensor")
        if tuple(got.shape) != tuple(want.shape):
            if tuple(got.shape) == tuple(want.T.shape):
                mistake = "rows and columns are swapped: entry (i, j) is row i of a against row j of b"
            else:
                mistake = "the result has one row per row of a and one column per row of b, (n, m)"
            raise CheckFailed(f"cosine_similarity returned shape {tuple(got.shape)} for {what}: {mistake}.")
        if torch.allclose(got, want, atol=TENSOR_ATOL):
            continue

        def unit(x: torch.Tensor, dim: int) -> torch.Tensor:
            return x / x.norm(dim=dim, keepdim=True)

        if torch.allclose(got, a @ b.T, atol=1e-4):
            mistake = (f"these are plain dot products u·v (yours reach {float(got.abs().max()):.2f}): divide each "
                       "vector by its length, ‖u‖ ‖v‖, so that a cosine lies in [-1, 1]")
        elif torch.allclose(got, unit(a, 0) @ unit(b, 0).T, atol=1e-4):
            mistake = ("it divides each column by its norm (dim=0); a vector is a row here, so take each row's "
                       "norm, over the last axis (dim=-1)")
        elif b.shape[0] == b.shape[1] and torch.allclose(got, unit(a, -1) @ unit(b, -1), atol=1e-4):
            mistake = ("it multiplies by b, not by its transpose: entry (i, j) is the dot product of row i of a "
                       "and row j of b, so a @ b.T")
        elif torch.allclose(got, unit(a, -1) @ b.T, atol=1e-4) or torch.allclose(got, a @ unit(b, -1).T, atol=1e-4):
            mistake = "only one of a and b is normalised; the cosine divides by both lengths"
        else:
            mistake = "it is not u·v / (‖u‖ ‖v‖) for each row u of a and row v of b"
        raise CheckFailed(f"cosine_similarity is wrong for {what}: {mistake}.")
    return _passed("cosine_similarity", len(cases))


def check_mean_pool(fn: Callable[[Any, Any], Any]) -> None:
    """Check ``fn(token_vectors, attention_mask) -> (B, d)``: each text's mean over its real tokens.

    ``token_vectors`` is (B, T, d) float, ``attention_mask`` (B, T) integers, 1 for a real token and 0
    for padding, as the tokenizer gives them. The reference is :func:`labkit.language.mean_pool`.
    """
    import torch

    from labkit.language import mean_pool

    generator = torch.Generator().manual_seed(66)

    def batch(lengths: Sequence[int], d: int) -> tuple[torch.Tensor, torch.Tensor]:
        t = max(lengths)
        vectors = torch.randn(len(lengths), t, d, generator=generator)
        mask = torch.tensor([[1] * n + [0] * (t - n) for n in lengths], dtype=torch.int64)
        vectors = vectors + 5.0 * (1 - mask).unsqueeze(-1)  # padding vectors are not zero in a transformer either
        return vectors, mask

    # (the input in words, token lengths, d)
    cases = [
        ("one text of 3 tokens, no padding (B, T, d) = (1, 3, 4)", (3,), 4),
        ("two texts of 5 and 3 tokens, the second padded to T = 5, d = 6", (5, 3), 6),
        ("three texts of 2, 4 and 3 tokens, padded to T = 4, d = 4", (2, 4, 3), 4),
    ]
    for what, lengths, d in cases:
        vectors, mask = batch(lengths, d)
        try:
            got_raw = _call("mean_pool", fn, vectors.clone(), mask.clone(), on=f"for {what}")
        except CheckFailed as failed:
            if "must match the size" not in str(failed):
                raise
            raise CheckFailed(f"{failed}; the number of real tokens per text, (B,), divides (B, d) vectors only "
                              "with its axis kept: sum(dim=1, keepdim=True)") from failed.__cause__
        want = mean_pool(vectors, mask)
        got = _as_tensor(got_raw)
        if got is None:
            raise CheckFailed(f"mean_pool returned {type(got_raw).__name__} for {what}; return a tensor")
        m = mask.unsqueeze(-1).float()
        if tuple(got.shape) != tuple(want.shape):
            if tuple(got.shape) == tuple(mask.shape):
                mistake = ("it averages over the vector axis (d); average over the token axis (dim 1), so each "
                           "text keeps a d-dimensional vector")
            else:
                mistake = "the result is one d-dimensional vector per text, (B, d): average over the token axis (dim 1)"
            raise CheckFailed(f"mean_pool returned shape {tuple(got.shape)} for {what}: {mistake}.")
        if torch.allclose(got, want, atol=TENSOR_ATOL):
            continue
        if torch.allclose(got, vectors.mean(dim=1), atol=1e-4):
            mistake = ("the padding tokens are included: their vectors are not zero, so multiply by the mask "
                       "before summing, m_t·h_t")
        elif torch.allclose(got, (vectors * m).sum(dim=1) / vectors.shape[1], atol=1e-4):
            mistake = ("it divides by T, the padded length, so a text in a batch with longer ones shrinks; divide "
                       "by its number of real tokens, Σ_t m_t")
        elif torch.allclose(got, (vectors * m).sum(dim=1), atol=1e-4):
            mistake = "it is the sum over the real tokens; divide by their number, Σ_t m_t"
        elif got.shape[1] == vectors.shape[1] and torch.allclose(
                got, (vectors * m).sum(dim=2) / m.sum(dim=1), atol=1e-4):
            mistake = "it sums over the vector axis (d); the mean runs over the token axis (dim 1)"
        else:
            mistake = "it is not Σ_t m_t h_t / Σ_t m_t, the mean of each text's real token vectors"
        raise CheckFailed(f"mean_pool is wrong for {what}: {mistake}.")
    return _passed("mean_pool", len(cases))


# --------------------------------------------------------------------------- notebook 07: the full experiment

def check_success_interval(fn: Callable[[int, int], tuple[float, float]]) -> None:
    """Check ``fn(successes, episodes) -> (low, high)``: the Wilson score 95 % interval of a success rate.

    The reference is :func:`labkit.evaluation.success_interval`.
    """
    from labkit.evaluation import Z_95, success_interval

    cases = [(85, 100), (50, 100), (0, 100), (100, 100), (3, 40), (1, 1)]
    for k, n in cases:
        on = f"{k}/{n} successes"
        got = _call("success_interval", fn, k, n, on=f"for {on}")
        want = success_interval(k, n)
        try:
            low, high = (float(v) for v in got)
        except (TypeError, ValueError):
            raise CheckFailed(f"success_interval returned {got!r} for {on}; return two numbers (low, high)") from None
        if _close((low, high), want, atol=1e-4):
            continue
        p = k / n
        wald = (p - Z_95 * np.sqrt(p * (1 - p) / n), p + Z_95 * np.sqrt(p * (1 - p) / n))
        if _close((low, high), wald, atol=1e-4) or _close((low, high), np.clip(wald, 0, 1), atol=1e-4):
            mistake = ("that is the normal (Wald) interval p ± z·sqrt(p(1-p)/n); use Wilson's, whose centre is "
                       "pulled towards 1/2 and which does not collapse at 0/n or n/n")
        elif _close((low, high), (100 * want[0], 100 * want[1]), atol=1e-2):
            mistake = "it is in percent; return fractions between 0 and 1"
        elif low > high:
            mistake = "low is above high"
        elif low < 0 or high > 1:
            mistake = "a success rate's interval must stay inside [0, 1]"
        else:
            mistake = "the Wilson centre is (p + z²/2n)/(1 + z²/n), the half-width z·sqrt(p(1-p)/n + z²/4n²)/(1 + z²/n)"
        raise CheckFailed(f"success_interval returned ({low:.4f}, {high:.4f}) for {on}: {mistake}.")
    return _passed("success_interval", len(cases))


def check_average_success(fn: Callable[[list[dict], int], float]) -> None:
    """Check ``fn(history, from_epoch) -> float``: mean validation success of the evaluations at epochs >= from_epoch.

    A training history has one record per epoch; only some carry a ``success_rate`` (every k epochs).
    """
    history = [{"epoch": e, "loss": 1.0 / e} for e in range(1, 21)]
    for record, rate in zip(history[4::5], (0.2, 0.5, 0.75, 0.9)):
        record["success_rate"] = rate
    cases = [(1, (0.2 + 0.5 + 0.75 + 0.9) / 4), (10, (0.5 + 0.75 + 0.9) / 3), (11, (0.75 + 0.9) / 2), (20, 0.9)]
    for from_epoch, want in cases:
        on = f"from epoch {from_epoch} of a 20-epoch history evaluated every 5 epochs"
        got = _call("average_success", fn, [dict(h) for h in history], from_epoch, on=f"for {on}")
        try:
            got = float(got)
        except (TypeError, ValueError):
            raise CheckFailed(f"average_success returned {got!r} {on}; return one number") from None
        if abs(got - want) < ATOL:
            continue
        evaluated = [h for h in history if "success_rate" in h]
        strict = [h["success_rate"] for h in evaluated if h["epoch"] > from_epoch]
        if strict and abs(got - np.mean(strict)) < ATOL:
            mistake = f"it leaves out the evaluation at epoch {from_epoch} itself; 'from' includes it"
        elif abs(got - np.mean([h.get("success_rate", 0.0) for h in history if h["epoch"] >= from_epoch])) < ATOL:
            mistake = "it counts epochs without an evaluation as 0 % success; average only the evaluated ones"
        else:
            mistake = "average the success_rate of the records that have one, at epochs from from_epoch on"
        raise CheckFailed(f"average_success returned {got:.4f} {on}: {mistake}.")
    return _passed("average_success", len(cases))
