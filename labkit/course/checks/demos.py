"""Checks of notebook 03, ``03_collecting_demos.ipynb``: collecting demonstrations, stage module :mod:`labkit.demos`.

The reference functions a student replaces, each with its check:

- :func:`labkit.episodes.failure_reason` (the failure filter f_eval): :func:`check_failure_filter`
- :func:`labkit.demos.algorithm_1` (the paper's Algorithm 1): :func:`check_algorithm_1`

and the homework's hidden tests, :func:`grade_held_out_objects` and :func:`grade_split_by_object`
(``my_held_out_objects``, ``my_split_by_object``), on random generators and instruction lists the
notebook does not use.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from labkit import catalog
from labkit.course.checks.common import CheckFailed, call_answer, error_text, passed, shown, time_limit
from labkit.env import PutInEnv
from labkit.episodes import episode_seed, failure_reason
from labkit.oracle import run_episode

__all__ = ["HURRIED_MOVE_STEPS", "check_failure_filter", "check_algorithm_1", "grade_held_out_objects",
           "grade_split_by_object"]

#: Seeds of the generators the hidden test gives ``my_held_out_objects`` (the notebook's is 0).
GRADE_RNG_SEEDS = (1, 2, 3, 11, 12)


def _episode(successes: Sequence[bool], failure: str | None = None) -> tuple[list[dict], list[dict]]:
    """Made-up actions and infos of an episode; ``successes[t]`` is info t's success flag."""
    actions = [{"pos": np.zeros(3, np.float32), "rot": np.array([1, 0, 0, 0], np.float32), "release": int(t == 3)}
               for t in range(len(successes) - 1)]
    infos = [{"instruction": "put the cyan star into the pink pan", "success": bool(s), "failure": None,
              "holding": None, "actions": t} for t, s in enumerate(successes)]
    infos[-1]["failure"] = failure
    return actions, infos


@time_limit()
def check_failure_filter(fn: Callable[[list[dict], list[dict]], str | None]) -> None:
    """Check ``fn(actions, infos) -> None`` (keep) or a reason (drop), line 10 of Algorithm 1.

    The reference is :func:`labkit.episodes.failure_reason`.
    """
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
        want = failure_reason(actions, infos)  # before the answer sees them
        got = call_answer("your failure filter", fn, actions, infos, on=f"for {situation}")
        if got is not None and not (isinstance(got, str) and got):
            raise CheckFailed(f"your failure filter returned {shown(got)} for {situation}; return None to keep "
                              "an episode, or a short reason (a non-empty string) to drop it")
        if (got is None) != (want is None):
            verdict = "kept" if got is None else f"dropped ({shown(got)})"
            raise CheckFailed(f"your failure filter {verdict} {situation}; "
                              + ("keep it: it is a successful demonstration." if want is None else f"{why}."))
    return passed("failure filter", len(cases))


#: Physics steps per move of the arm in :func:`check_algorithm_1`: too few for the oracle to
#: finish every move, so that some attempts fail (at 480, the default, none of them do).
HURRIED_MOVE_STEPS = 90
#: The smallest image the env renders; the check only compares the episodes.
CHECK_IMAGE_SIZE = (16, 32)
#: Seconds check_algorithm_1's calls of the answer may take: it rolls out a few small real episodes
#: (about a second; slow laptops more). Read when the check runs (see ``time_limit``).
ALGORITHM_1_TIME_LIMIT_S = 120.0
#: (n, seed) of the two scenarios, each with failed attempts on the hurried arm.
ALGORITHM_1_SCENARIOS = ((3, 0), (2, 3))


@time_limit("ALGORITHM_1_TIME_LIMIT_S")
def check_algorithm_1(fn: Callable[..., tuple[list, list]]) -> None:
    """Check ``fn(env, n, seed) -> (kept, failed)`` against labkit's Algorithm 1 on a hurried arm.

    The arm gets :data:`HURRIED_MOVE_STEPS` physics steps per move, so some attempts fail and the
    answer must drop them. The reference is :func:`labkit.demos.algorithm_1`, run for both
    scenarios before the answer gets the env, so nothing the answer does to it changes them.
    """
    from labkit.demos import algorithm_1  # the collection module loads when this check runs: the checks stay light

    env = PutInEnv(image_size=CHECK_IMAGE_SIZE, move_step_budget=HURRIED_MOVE_STEPS)
    try:
        references = [(n, seed, *algorithm_1(env, n, seed=seed)) for n, seed in ALGORITHM_1_SCENARIOS]
        for n, seed, want_kept, want_failed in references:
            _check_algorithm_1_case(fn, env, n, seed, want_kept, want_failed)
    finally:
        env.close()
    return passed("algorithm_1", len(ALGORITHM_1_SCENARIOS))


def _check_algorithm_1_case(fn: Callable[..., tuple[list, list]], env, n: int, seed: int, want_kept: list,
                            want_failed: list[int]) -> None:
    """One scenario of :func:`check_algorithm_1`: ``n`` demonstrations from ``seed``, some attempts failing."""
    if not want_failed:
        raise RuntimeError("check_algorithm_1's scenario has no failed attempt any more: "
                           "labkit changed; pick HURRIED_MOVE_STEPS or the seeds again")
    on = (f"n={n}, seed={seed}, with an arm given {HURRIED_MOVE_STEPS} physics steps per move "
          f"(attempts {want_failed} fail)")
    kept, attempts, failed = _algorithm_1_answer(call_answer("algorithm_1", fn, env, n, seed=seed, on=f"for {on}"), on)
    if len(attempts) > n:  # never right, and each unknown attempt would cost an episode to compare
        raise CheckFailed(f"algorithm_1 kept {len(attempts)} trajectories for {on}; it runs until "
                          "it has n successful ones")
    _check_kept_episodes(env, kept, {k: (o, a) for k, o, a in want_kept}, seed, on)
    _check_kept_attempts(attempts, failed, [k for k, _, _ in want_kept], want_failed, n, on)


def _algorithm_1_answer(result: object, on: str) -> tuple[list, list[int], list[int]]:
    """``(kept, kept attempt indices, failed attempt indices)`` of an answer; feedback if it is not that shape."""
    expected = ("return (kept, failed): kept a list of (attempt, observations, actions), failed a list of attempt "
                "indices")
    if not (isinstance(result, (tuple, list)) and len(result) == 2):
        raise CheckFailed(f"algorithm_1 returned {type(result).__name__} for {on}; {expected}")
    kept, failed = result
    if not (isinstance(kept, (list, tuple)) and isinstance(failed, (list, tuple))):
        raise CheckFailed(f"algorithm_1 returned kept as {type(kept).__name__} and failed as "
                          f"{type(failed).__name__} for {on}; {expected} (lists: a generator can be read only once)")
    for entry in kept:
        if not (isinstance(entry, (tuple, list)) and len(entry) == 3):
            raise CheckFailed(f"algorithm_1 kept {type(entry).__name__} entries for {on}; each is "
                              "(attempt, observations, actions)")
        _, observations, actions = entry
        if not (isinstance(observations, (list, tuple)) and all(isinstance(o, dict) for o in observations)
                and isinstance(actions, (list, tuple)) and all(isinstance(a, dict) for a in actions)):
            raise CheckFailed(f"algorithm_1 kept attempt {shown(entry[0])} for {on} with observations "
                              f"{type(observations).__name__} and actions {type(actions).__name__}; keep the lists "
                              "of observation and action dicts that oracle.run_episode returns")
    return kept, [_attempt_index(entry[0], on) for entry in kept], [_attempt_index(k, on) for k in failed]


def _attempt_index(k: object, on: str) -> int:
    """An attempt's index as the answer gave it: a whole number 0, 1, 2, …; feedback otherwise."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
        raise CheckFailed(f"algorithm_1 gave the attempt index {shown(k)} for {on}; attempts are numbered "
                          "k = 0, 1, 2, …")
    return int(k)


def _check_kept_episodes(env, kept: list, reference: dict, seed: int, on: str) -> None:
    """Every kept entry is the oracle's episode of its attempt (``reference``: attempt → (observations, actions))."""
    for entry in kept:
        k, observations, actions = int(entry[0]), entry[1], entry[2]
        if k not in reference:
            try:
                want_obs, want_actions, _ = run_episode(env, seed=episode_seed(seed, k))
            except Exception as error:  # noqa: BLE001 - the env the answer had: closed or broken by it
                raise CheckFailed(f"algorithm_1 kept attempt {k} for {on}, and the env it was lent no longer "
                                  f"runs an episode ({type(error).__name__}: {error_text(error)}); leave the env "
                                  "open and as it was") from error
            reference[k] = (want_obs, want_actions)
        want_obs, want_actions = reference[k]
        same = (len(actions) == len(want_actions) and len(observations) == len(want_obs)
                and all(_same_array(a.get("pos"), b["pos"]) for a, b in zip(actions, want_actions))
                and all(_same_array(o.get("rgb_top"), b["rgb_top"]) for o, b in zip(observations, want_obs)))
        if not same:
            raise CheckFailed(f"attempt {k} kept by algorithm_1 for {on} is not the oracle's episode of "
                              "that attempt: roll attempt k out with oracle.run_episode(env, "
                              "seed=demos.episode_seed(seed, k)) and keep its observations and actions")


def _same_array(got: object, want: np.ndarray) -> bool:
    """``got`` holds ``want``'s numbers (False for anything that is not an array of them)."""
    return isinstance(got, np.ndarray) and got.shape == want.shape and bool(np.array_equal(got, want))


def _check_kept_attempts(attempts: list[int], failed: list[int], want_attempts: list[int], want_failed: list[int],
                         n: int, on: str) -> None:
    """The right attempts kept (none that f_eval rejects, exactly ``n``, the first successful ones) and counted failed."""
    wrongly_kept = sorted(set(attempts) & set(want_failed))
    if wrongly_kept:
        raise CheckFailed(f"algorithm_1 kept attempt(s) {wrongly_kept} for {on}, which f_eval "
                          "rejects; only trajectories that pass the failure filter enter the dataset")
    if len(attempts) != n:
        raise CheckFailed(f"algorithm_1 kept {len(attempts)} trajectories for {on}; it runs until "
                          "it has n successful ones")
    if attempts != want_attempts or failed != want_failed:
        raise CheckFailed(f"algorithm_1 kept attempts {attempts} and counted {failed} as failed for "
                          f"{on}; attempts k = 0, 1, 2, … are tried in order, the first n successful "
                          "ones are kept, and every failed attempt before the last kept one is counted")


@time_limit()
def grade_held_out_objects(fn: Callable[[np.random.Generator], list]) -> None:
    """Grade ``fn(rng) -> five (color, shape) objects, each color and each shape once`` (notebook 03's homework).

    A random pairing has no one right value: each answer must be a one-to-one pairing of
    :data:`labkit.catalog.OBJECT_COLORS` with :data:`~labkit.catalog.OBJECT_SHAPES`, drawn from the
    generator it is given (the same generator state gives the same pairing, and other seeds other
    pairings). Raises :class:`CheckFailed` naming what is wrong; prints nothing.
    """
    colors, shapes = set(catalog.OBJECT_COLORS), set(catalog.OBJECT_SHAPES)
    pairings = set()
    for seed in GRADE_RNG_SEEDS:
        on = f"for np.random.default_rng({seed})"
        got = call_answer("held_out_objects", fn, np.random.default_rng(seed), on=on)
        if not (isinstance(got, (list, tuple)) and all(isinstance(o, (list, tuple)) and len(o) == 2 for o in got)):
            raise CheckFailed(f"held_out_objects returned {shown(got)} {on}; return a list of (color, shape) objects")
        objects = [tuple(o) for o in got]
        if len(objects) != len(colors) or {c for c, _ in objects} != colors or {s for _, s in objects} != shapes:
            raise CheckFailed(f"held_out_objects returned {objects} {on}; each of the {len(colors)} object colors and "
                              f"each of the {len(shapes)} object shapes once (a one-to-one pairing)")
        again = [tuple(o) for o in call_answer("held_out_objects", fn, np.random.default_rng(seed), on=on)]
        if sorted(again) != sorted(objects):
            raise CheckFailed(f"held_out_objects gave two pairings for two generators of the same seed {on}; draw "
                              "the pairing from the rng it is given, not from another source of randomness")
        pairings.add(frozenset(objects))
    if len(pairings) == 1:
        raise CheckFailed(f"held_out_objects gave the same pairing for the generators of seeds {GRADE_RNG_SEEDS}; "
                          "the pairing is random: draw it from the rng it is given")


def _grade_instructions() -> list[str]:
    """Instructions the notebook's demonstrations do not have: every object once or more, random containers."""
    rng = np.random.default_rng(303)
    objects = [item for item in catalog.ITEMS if not catalog.is_container(item)]
    containers = [item for item in catalog.ITEMS if catalog.is_container(item)]
    picks = objects + [objects[i] for i in rng.integers(0, len(objects), size=7)]
    order = rng.permutation(len(picks))
    places = [containers[i] for i in rng.integers(0, len(containers), size=len(picks))]
    return [catalog.format_instruction(picks[i], place) for i, place in zip(order, places)]


@time_limit()
def grade_split_by_object(fn: Callable[[list[str], list], tuple[list[int], list[int]]]) -> None:
    """Grade ``fn(instructions, held_out) -> (train, test)`` episode indices (notebook 03's homework).

    The reference is computed here: an episode is a test episode when its instruction's object to
    move (its color and its shape) is held out, a training one otherwise; on instruction lists and
    held-out sets the notebook does not use. Raises :class:`CheckFailed` naming what is wrong.
    """
    instructions = _grade_instructions()
    for held_out in ([("red", "star"), ("blue", "round"), ("cyan", "flower"), ("orange", "block"),
                      ("purple", "L-shaped block")], [("blue", "star")], []):
        on = f"for {len(instructions)} instructions and held_out={held_out}"
        got = call_answer("split_by_object", fn, list(instructions), [tuple(o) for o in held_out], on=on)
        picks = [catalog.parse_instruction(text).pick for text in instructions]
        want_test = [e for e, pick in enumerate(picks) if pick in held_out]
        want_train = [e for e, pick in enumerate(picks) if pick not in held_out]
        if not (isinstance(got, (list, tuple)) and len(got) == 2
                and all(isinstance(ids, (list, tuple, range)) for ids in got)):
            raise CheckFailed(f"split_by_object returned {shown(got)} {on}; return (train, test), two lists of "
                              "episode indices")
        train, test = (sorted(int(e) for e in ids) for ids in got)
        if (train, test) == (want_train, want_test):
            continue
        if (train, test) == (want_test, want_train):
            mistake = "train and test are swapped: the test episodes are those whose object is held out"
        elif sorted(train + test) != list(range(len(instructions))):
            mistake = "every episode is in exactly one of the two lists, indexed from 0"
        elif any(e not in want_test for e in test):
            e = next(e for e in test if e not in want_test)
            mistake = (f"episode {e} ({instructions[e]!r}) is a test episode, but its object to move is not held out: "
                       "both its color and its shape must match a held-out object")
        else:
            e = next(e for e in want_test if e not in test)
            mistake = f"episode {e} ({instructions[e]!r}) moves a held-out object: it is a test episode"
        raise CheckFailed(f"split_by_object is wrong {on}: {mistake}.")
