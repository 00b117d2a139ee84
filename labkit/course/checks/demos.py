"""Checks of notebook 03, ``03_collecting_demos.ipynb``: collecting demonstrations, stage module :mod:`labkit.demos`.

The reference functions a student replaces, each with its check:

- :func:`labkit.episodes.failure_reason` (the failure filter f_eval): :func:`check_failure_filter`
- :func:`labkit.demos.algorithm_1` (the paper's Algorithm 1): :func:`check_algorithm_1`
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from labkit.course.checks.common import CheckFailed, call_answer, error_text, passed, shown, time_limit
from labkit.env import PutInEnv
from labkit.episodes import episode_seed, failure_reason
from labkit.oracle import run_episode

__all__ = ["HURRIED_MOVE_STEPS", "check_failure_filter", "check_algorithm_1"]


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
