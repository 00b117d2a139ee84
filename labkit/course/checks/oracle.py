"""Checks of notebook 02, ``02_the_oracle.ipynb``: the scripted expert, stage module :mod:`labkit.oracle`.

The reference functions a student replaces, each with its check:

- :func:`labkit.oracle.waypoint` (a waypoint of the oracle's plan): :func:`check_waypoint`
- :func:`labkit.oracle.yaw_quat` (the tip pointing down, turned by a yaw, as a quaternion): :func:`check_yaw_quat`
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from labkit.catalog import Instruction, Item
from labkit.course.checks.common import (CheckFailed, finite_numbers, ATOL, STAR, PAN, call_answer, passed, fmt, close, error_text,
                                         shown, time_limit)
from labkit.env import WORKSPACE_M, ActionError, validate_action
from labkit.kinematics import quat_to_matrix
from labkit.oracle import APPROACH_HEIGHT_M, PRESS_DEPTH_M, STEP_NAMES, waypoint, yaw_quat

__all__ = ["check_waypoint", "check_yaw_quat"]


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


@time_limit()
def check_waypoint(fn: Callable[[Any, int], tuple[np.ndarray, int]]) -> None:
    """Check ``fn(env, step) -> (target, release)``, the oracle's plan, on two made-up scenes.

    The reference is :func:`labkit.oracle.waypoint`.
    """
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
            want_target, want_release = waypoint(scene, step)  # before the answer has the scene
            result = call_answer("waypoint", fn, scene, step, on=on)
            if not (isinstance(result, (tuple, list)) and len(result) == 2):
                raise CheckFailed(f"waypoint returned {shown(result)} for {on}; return (target, release)")
            target, release = _target(result[0], on), _release(result[1], on)
            if not close(target, want_target):
                guesses = {
                    "the grasp point itself": grasp, "below the grasp point": grasp - up,
                    "above the grasp point": grasp + up, "the drop point itself": drop,
                    "above the drop point": drop + up, "below the table top": grasp - press,
                    "drop_point with its arguments swapped": swapped,
                    "above drop_point with its arguments swapped": swapped + up,
                }
                seen = next((what for what, point in guesses.items() if close(target, point)), None)
                what = f"it goes to {seen}" if seen else "it is none of the points the plan is made of"
                rule = {
                    0: "the first action approaches from APPROACH_HEIGHT_M above the object's grasp point",
                    1: "the second goes PRESS_DEPTH_M below the grasp point, so that the cup is sure to touch it, "
                       "but never below the table top (z = TABLE_TOP_Z_M)",
                    2: "the third carries the object to APPROACH_HEIGHT_M above where it will be dropped "
                       "(drop_point takes the container first, then the item the cup holds)",
                    3: "the fourth goes down to the drop point (drop_point(container, held))",
                }[step]
                raise CheckFailed(f"waypoint's target {fmt(target)} for {on} is wrong: {what}; {rule}.")
            if release != want_release:
                why = ("the cup lets go only at the drop point, in the last action" if want_release
                       else "the cup must stay on here: release=1 turns it off, so it would grip nothing "
                            "or drop the object")
                raise CheckFailed(f"waypoint's release flag {release} for {on} is wrong: {why}.")
            cases += 1
    return passed("waypoint", cases)


def _target(target: Any, on: str) -> np.ndarray:
    """A waypoint's target as 3 finite numbers (metres); feedback if it is not that."""
    expected = "give the tip's x, y, z in metres"
    return finite_numbers(target, (3,), f"waypoint's target for {on} is {{wrong}}; {expected}",
                          f"waypoint's target for {on} has shape {{shape}}; {expected}",
                          f"waypoint's target {{values}} for {on} holds {{problem}}; {expected}")


#: Where :func:`_release` puts the tip while it asks the env about a release flag: the workspace's centre.
_PROBE_POS_M = WORKSPACE_M.mean(axis=1)


def _release(release: Any, on: str) -> int:
    """A waypoint's release flag as the env takes it (:func:`labkit.env.validate_action`: exactly 0 or 1)."""
    try:
        _, _, released = validate_action({"pos": _PROBE_POS_M, "rot": (0.0, 0.0, 0.0, 1.0), "release": release})
    except ActionError as error:
        raise CheckFailed(f"waypoint's release flag for {on} is one the env refuses: {error_text(error)}") from None
    return int(released)


@time_limit()
def check_yaw_quat(fn: Callable[[float], np.ndarray]) -> None:
    """Check ``fn(yaw_rad) -> quaternion (x, y, z, w)``: the tip straight down, turned about the vertical.

    ``q`` and ``-q`` are the same rotation, so either is accepted. The reference is
    :func:`labkit.oracle.yaw_quat`.
    """
    def turned_by(matrix: np.ndarray) -> float:
        return float(np.arctan2(matrix[1, 0], matrix[0, 0]))  # where the tip's x axis points

    def same_angle(a: float, b: float) -> bool:
        return abs(np.angle(np.exp(1j * (a - b)))) < 1e-6

    yaws = [0.0, 0.4, -1.2, np.pi / 2]
    for yaw in yaws:
        on = f"yaw_rad={yaw:.3f}"
        got = _quaternion(call_answer("yaw_quat", fn, yaw, on=f"for {on}"), on)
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
                              f"points along {fmt(tip_axis)} instead of (0, 0, -1)")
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
    return passed("yaw_quat", len(yaws))


def _quaternion(got: Any, on: str) -> np.ndarray:
    """A yaw_quat answer as 4 finite numbers; feedback if it is not that."""
    expected = "return 4 numbers (x, y, z, w)"
    return finite_numbers(got, (4,), f"yaw_quat returned {{wrong}} for {on}; {expected}",
                          f"yaw_quat returned shape {{shape}} for {on}; {expected}",
                          f"yaw_quat returned {{values}} for {on}: {{problem}}; {expected}")
