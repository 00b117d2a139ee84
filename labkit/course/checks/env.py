"""Checks of notebook 01, ``01_build_the_env.ipynb``: the simulator, stage module :mod:`labkit.env`.

The reference functions a student replaces, each with its check:

- :func:`labkit.env.release_rule` (what the suction cup holds after an action): :func:`check_release_rule`
- :func:`labkit.env.to_container_frame` (a point in a container's frame): :func:`check_to_container_frame`
- :func:`labkit.env.rests_inside` (the success test): :func:`check_rests_inside`

and the homework's hidden test, :func:`grade_closest_gap` (``my_closest_gap``), which compares the
answer with an independent computation on scenes the notebook does not build.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from labkit.catalog import Item
from labkit.course.checks.common import (CheckFailed, finite_numbers, STAR, PAN, call_answer, passed, fmt, close, item_text, shown,
                                         time_limit)
from labkit.env import INSIDE_Z_TOLERANCE_M, PutInEnv, release_rule, rests_inside, to_container_frame
from labkit.kinematics import quat_to_matrix

__all__ = ["check_release_rule", "check_to_container_frame", "check_rests_inside", "grade_closest_gap"]

#: The scenes the homework's hidden test asks about: (distractors, seeds). The notebook's are 4 distractors, seeds 0-39.
GRADE_SCENES = ((1, (9_100, 9_101)), (2, (9_200, 9_201, 9_202)), (3, (9_300, 9_301, 9_302)))


@time_limit()
def check_release_rule(fn: Callable[[int, Item | None, Item | None], Item | None]) -> None:
    """Check ``fn(release, held, touched) -> held after the action`` against the suction cup's rule.

    The reference is :func:`labkit.env.release_rule`.
    """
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
        got = call_answer("your release rule", fn, release, held, touched,
                    on=f"for release={release}, held={held!r}, touched={touched!r}")
        if got is not None:
            if not (isinstance(got, (tuple, list)) and len(got) == 2 and all(isinstance(w, str) for w in got)):
                raise CheckFailed(f"your release rule returned {shown(got)} when {situation}; return an item "
                                  "as a (color, shape) tuple, or None for an empty cup")
            got = tuple(got)
        if got != release_rule(release, held, touched):
            raise CheckFailed(
                f"your release rule says the cup holds {item_text(got)} after an action where {situation} "
                f"(release={release}, held={held!r}, touched={touched!r}); {why}."
            )
    return passed("release rule", len(cases))


def _yaw_quat_xyzw(yaw_rad: float) -> np.ndarray:
    return np.array([0.0, 0.0, np.sin(yaw_rad / 2.0), np.cos(yaw_rad / 2.0)])


def _tilt_quat_xyzw(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Quaternion of extrinsic x-y-z Euler angles (PyBullet's getQuaternionFromEuler), numpy only."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    return np.array([sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy])


@time_limit()
def check_to_container_frame(fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]) -> None:
    """Check ``fn(obj_pos, container_pos, container_quat) -> position in the container's frame``.

    The reference is :func:`labkit.env.to_container_frame`.
    """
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
        on = (f"object at {fmt(obj)}, container at {fmt(container)}, {orientation} "
              f"(quaternion {fmt(quat)})")
        got = call_answer("to_container_frame", fn, obj.copy(), container.copy(), quat.copy(), on=on)
        want = to_container_frame(obj, container, quat)
        got = _position(got, on)
        if close(got, want):
            continue
        rot = quat_to_matrix(quat)
        if close(got, offset):
            mistake = ("that is the world offset, not yet turned into the container's axes; its frame "
                       "turns with it")
        elif close(got, rot @ offset):
            mistake = ("you turned the offset by the container's rotation R; going *into* the container's "
                       "frame undoes that rotation, so use R's inverse (for a rotation, its transpose)")
        elif close(got, -want):
            mistake = "the offset points from the object to the container: subtract the container's position"
        elif close(got, rot.T @ obj - container) or close(got, rot.T @ obj):
            mistake = "turn the offset (object minus container), not the object's world position"
        else:
            mistake = ("it is not the object's position seen from the container (x, y along its sides, "
                       "z up from its base)")
        raise CheckFailed(f"to_container_frame returned {fmt(got)} for the {on}: {mistake}.")
    return passed("to_container_frame", len(cases))


def _position(got: object, on: str) -> np.ndarray:
    """A to_container_frame answer as 3 finite numbers; feedback if it is not that."""
    expected = "return the 3 numbers x, y, z of the object's position in the container's frame"
    return finite_numbers(got, (3,), f"to_container_frame returned {{wrong}} for the {on}; {expected}",
                          f"to_container_frame returned shape {{shape}} for the {on}; {expected}",
                          f"to_container_frame returned {{values}} for the {on}: {{problem}}; {expected}")


@time_limit()
def check_rests_inside(fn: Callable[..., bool]) -> None:
    """Check ``fn(local_pos, inner_half_extent_m, floor_m, z_tolerance_m=...) -> bool``.

    The reference is :func:`labkit.env.rests_inside`.
    """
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
        on = (f"local_pos={fmt(local)}, inner_half_extent_m={half}, floor_m={floor}"
              + (f", z_tolerance_m={z_tol}" if z_tol is not None else ""))
        got = call_answer("rests_inside", fn, np.array(local), half, floor, on=on, **kwargs)
        if not isinstance(got, (bool, np.bool_)):
            raise CheckFailed(f"rests_inside returned {type(got).__name__} {shown(got)} for {where} ({on}); "
                              "return True or False")
        want = rests_inside(np.array(local), half, floor, z_tol if z_tol is not None else tol)
        if bool(got) != want:
            raise CheckFailed(f"rests_inside returned {bool(got)} for {where} ({on}); {rule}.")
    return passed("rests_inside", len(cases))


def _gaps(env: object) -> list[tuple[float, tuple[Item, Item], float, float]]:
    """Every pair of the scene's items: (gap, pair, centre distance, sum of radii), in ``env.items`` order."""
    pairs = []
    for i, a in enumerate(env.items):
        for b in env.items[i + 1:]:
            (xa, ya, _), _ = env.item_pose(a)
            (xb, yb, _), _ = env.item_pose(b)
            centre = float(np.hypot(xa - xb, ya - yb))
            radii = env.shape_info(a).radius_m + env.shape_info(b).radius_m
            pairs.append((centre - radii, (a, b), centre, radii))
    return pairs


@time_limit()
def grade_closest_gap(fn: Callable[[object], tuple[float, tuple[Item, Item]]]) -> None:
    """Grade ``fn(env) -> (gap, (item, item))`` (notebook 01's homework, hidden test).

    The reference is computed here: over every pair of ``env.items``, the distance between the two
    centres on the table (x, y) less both footprint radii, the smallest; on scenes of 1 to 3
    distractors and seeds the notebook does not use. Raises :class:`CheckFailed` naming what is wrong;
    prints nothing (a hidden test's cell keeps the output it has).
    """
    for distractors, seeds in GRADE_SCENES:
        env = PutInEnv(n_distractors=distractors)
        try:
            for seed in seeds:
                env.reset(seed=seed)
                _grade_one_gap(fn, env, f"for the scene of seed {seed} with {distractors} distractor(s)")
        finally:
            env.close()


def _grade_one_gap(fn: Callable[[object], tuple[float, tuple[Item, Item]]], env: object, on: str) -> None:
    """One scene: the answer's gap and pair against the smallest of :func:`_gaps`."""
    got = call_answer("closest_gap", fn, env, on=on)
    pairs = _gaps(env)
    gap, pair, centre, radii = min(pairs, key=lambda p: p[0])
    expected = "return (gap in metres, (item, item))"
    if not (isinstance(got, (tuple, list)) and len(got) == 2):
        raise CheckFailed(f"closest_gap returned {shown(got)} {on}; {expected}")
    got_gap, got_pair = got
    try:
        got_gap = float(got_gap)
    except (TypeError, ValueError):
        raise CheckFailed(f"closest_gap returned the gap {shown(got_gap)} {on}; {expected}") from None
    if not (isinstance(got_pair, (tuple, list)) and len(got_pair) == 2
            and all(isinstance(item, (tuple, list)) and len(item) == 2 for item in got_pair)):
        raise CheckFailed(f"closest_gap returned the pair {shown(got_pair)} {on}; {expected}, each item a "
                          "(color, shape) pair as env.items lists them")
    got_items = {tuple(item) for item in got_pair}
    if abs(got_gap - gap) > ATOL_GAP_M:
        if any(abs(got_gap - c) < ATOL_GAP_M for _, _, c, _ in pairs):
            mistake = "that is a distance between two centres; a gap takes both footprint radii away from it"
        elif any(abs(got_gap - (c - env.shape_info(p[0]).radius_m)) < ATOL_GAP_M or
                abs(got_gap - (c - env.shape_info(p[1]).radius_m)) < ATOL_GAP_M for _, p, c, _ in pairs):
            mistake = "it takes one radius away; a gap takes away both items' footprint radii"
        elif abs(got_gap - max(p[0] for p in pairs)) < ATOL_GAP_M:
            mistake = "that is the largest gap; the homework asks for the pair that comes closest"
        elif any(abs(got_gap - p[0]) < ATOL_GAP_M for p in pairs):
            mistake = "that is the gap of another pair, not the smallest of all pairs of env.items"
        else:
            mistake = ("a gap is the distance between two items' centres on the table (x and y) less both "
                       "footprint radii (env.shape_info(item).radius_m), the smallest over every pair of env.items")
        raise CheckFailed(f"closest_gap returned a gap of {1000 * got_gap:.1f} mm {on}: {mistake}.")
    if got_items != set(pair):
        raise CheckFailed(f"closest_gap returned the right gap {on} but the pair {item_text(tuple(got_pair[0]))} and "
                          f"{item_text(tuple(got_pair[1]))}; return the two items whose gap it is")


#: Tolerance on a gap (metres): float32 positions, a float64 sum.
ATOL_GAP_M = 1e-6
