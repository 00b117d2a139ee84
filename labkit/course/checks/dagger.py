"""Checks of notebook 09, ``09_dagger.ipynb``: DAgger, stage module :mod:`labkit.dagger`.

The reference functions a student replaces, each with its check:

- :func:`labkit.dagger.hovering_near` (is the tip where the expert's descent can start?): :func:`check_hovering_near`
- :func:`labkit.dagger.dagger_loop` (roll out the latest policy, label, aggregate, retrain): :func:`check_dagger_loop`

and :func:`guarded_loop`, which notebook 09's cache wraps round the student's loop before the real
comparison runs it, so that a loop that breaks DAgger's rules is refused before it writes anything.

The loop's check runs the answer on stand-ins: ``roll_out`` and ``retrain`` that only record how they
were called and return names ("policy 1", "episode 2b"), so it takes milliseconds and names the
DAgger rule an answer broke.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from labkit.argcheck import SettingError, is_int
from labkit.course.checks.common import CheckFailed, call_answer, passed, shown, time_limit

__all__ = ["check_hovering_near", "check_dagger_loop", "guarded_loop"]

#: Learner episodes each stand-in round rolls out.
EPISODES_PER_ROUND = 2


class _Recorder:
    """``roll_out`` and ``retrain`` stand-ins that record their calls."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, Any, Any]] = []

    def roll_out(self, policy: Any, r: Any) -> list[str]:
        self.calls.append(("roll_out", policy, r))
        return [f"episode {r}{chr(ord('a') + k)}" for k in range(EPISODES_PER_ROUND)]

    def retrain(self, episodes: Any, r: Any) -> str:
        self.calls.append(("retrain", list(episodes) if isinstance(episodes, (list, tuple)) else episodes, r))
        return f"policy {r}"


def _expected(rounds: int) -> list[tuple[str, Any, Any]]:
    calls, aggregate = [], []
    for r in range(1, rounds + 1):
        calls.append(("roll_out", f"policy {r - 1}", r))
        aggregate = aggregate + [f"episode {r}{chr(ord('a') + k)}" for k in range(EPISODES_PER_ROUND)]
        calls.append(("retrain", list(aggregate), r))
    return calls


def _mistake(calls: list[tuple[str, Any, Any]], rounds: int) -> str:
    """What DAgger rule the recorded calls break (they differ from :func:`_expected`)."""
    rolls = [c for c in calls if c[0] == "roll_out"]
    trains = [c for c in calls if c[0] == "retrain"]
    if not calls:
        return ("it returned without calling roll_out or retrain: each round rolls out the current policy, then "
                "retrains on the aggregated episodes")
    if not rolls:
        return "it never called roll_out: each round starts by rolling out the current policy"
    if not trains:
        return "it never called retrain: each round ends by training a new policy on the aggregated episodes"
    if rolls[0][2] == 0:
        return ("its first round is round 0; round 0 is the behavioural-cloning policy you are given, so the rounds "
                "DAgger adds are numbered 1 to rounds")
    if len(rolls) != rounds or len(trains) != rounds:
        return (f"it rolled out {len(rolls)} and retrained {len(trains)} time(s); rounds={rounds} asks for {rounds} "
                f"rounds after round 0, one roll_out and one retrain each")
    if [c[0] for c in calls] != ["roll_out", "retrain"] * rounds:
        return "each round rolls out, then retrains, before the next round begins"
    if [c[2] for c in calls] != [r for r in range(1, rounds + 1) for _ in range(2)]:
        return "roll_out and retrain are told the round they belong to: 1, then 2, …"
    if all(c[1] == "policy 0" for c in rolls[1:]):
        return ("every round rolled out round 0's policy; DAgger rolls out the latest one, the policy the previous "
                "round trained, so that it labels the states *that* policy reaches")
    for r, call in enumerate(rolls, start=1):
        if call[1] != f"policy {r - 1}":
            return f"round {r} rolled out {shown(call[1])}; it rolls out the policy the previous round trained"
    for r, call in enumerate(trains, start=1):
        got = call[1]
        newest = [f"episode {r}{chr(ord('a') + k)}" for k in range(EPISODES_PER_ROUND)]
        if got == newest and r > 1:
            return (f"round {r} retrained on its own episodes only; DAgger aggregates: every round trains on the "
                    "episodes of all the rounds so far (the demonstrations are retrain's own)")
        if not isinstance(got, list):
            return f"retrain was given {type(got).__name__}; give it the list of episodes gathered so far"
    return "the rounds did not roll out, aggregate and retrain in DAgger's order"


@time_limit()
def check_dagger_loop(fn: Callable[..., list[Any]]) -> None:
    """Check ``fn(policy, rounds, roll_out, retrain) -> [the policies of rounds 0 … rounds]``.

    The reference is :func:`labkit.dagger.dagger_loop`.
    """
    cases = 0
    for rounds in (3, 1, 0):
        recorder = _Recorder()
        on = f"for rounds={rounds}, starting from 'policy 0'"
        got = call_answer("dagger_loop", fn, "policy 0", rounds, recorder.roll_out, recorder.retrain, on=on)
        if recorder.calls != _expected(rounds):
            raise CheckFailed(f"dagger_loop is wrong {on}: {_mistake(recorder.calls, rounds)}.")
        want = [f"policy {r}" for r in range(rounds + 1)]
        if isinstance(got, tuple):
            got = list(got)
        if not isinstance(got, list):
            raise CheckFailed(f"dagger_loop returned {type(got).__name__} {on}; return the list of policies, "
                              "round 0's first")
        if got != want:
            if got == want[1:]:
                mistake = "the list starts with round 0's policy, the one the loop was given"
            elif len(got) != len(want):
                mistake = f"it returned {len(got)} policies; rounds={rounds} gives {len(want)}: round 0's and one per round"
            else:
                mistake = "return every round's policy, oldest first, as retrain returned them"
            raise CheckFailed(f"dagger_loop returned the wrong policies {on}: {mistake}.")
        cases += 1
    return passed("dagger_loop", cases)


#: (aside, above) of the tip from the point, metres: on the table and in height.
HOVER_CASES_M = ((0.0, 0.1), (0.03, 0.1), (0.08, 0.1), (0.12, 0.1), (0.0, 0.2), (0.0, 0.03), (0.05, 0.06),
                 (0.07, 0.06), (0.02, 0.15), (0.0, -0.1))


@time_limit()
def check_hovering_near(fn: Callable[[Any, Any], bool]) -> None:
    """Check ``fn(tip, point) -> whether the tip hovers where the descent onto point can start``.

    The reference is :func:`labkit.dagger.hovering_near`.
    """
    from labkit.expert import HOVER_BAND_M, hovering_near  # the simulator only when a check runs

    point = np.array([0.5, -0.1, 0.03])
    cases = 0
    for k, (aside, above) in enumerate(HOVER_CASES_M):
        direction = np.array([np.cos(k), np.sin(k), 0.0])  # aside in a different direction each case
        tip = point + aside * direction + [0.0, 0.0, above]
        on = f"for a tip {aside * 100:.0f} cm aside and {above * 100:.0f} cm above the point"
        got = call_answer("hovering_near", fn, tip.copy(), point.copy(), on=on)
        if not isinstance(got, (bool, np.bool_)):
            raise CheckFailed(f"hovering_near returned {type(got).__name__} {on}; return True or False")
        want = hovering_near(tip, point)
        if bool(got) == want:
            cases += 1
            continue
        low, high = HOVER_BAND_M
        if not low <= above <= high:
            mistake = (f"the tip is {'below' if above < low else 'above'} the band dagger.HOVER_BAND_M of heights above "
                       "the point where it hovers")
        elif want:
            mistake = ("it is within the band and no farther aside (on the table: x and y only, not the distance in "
                       "3-D) than above, so it hovers near the point")
        else:
            mistake = "it is farther aside than above: the straight move down would be flatter than 45°"
        raise CheckFailed(f"hovering_near is wrong {on}: {mistake}.")
    return passed("hovering_near", cases)


def guarded_loop(loop: Callable[..., list[Any]]) -> Callable[..., list[Any]]:
    """``loop`` (a DAgger loop, :func:`labkit.dagger.dagger_loop`'s signature) refused as soon as it breaks a rule.

    :func:`labkit.dagger.compare` trusts its loop. This wraps the ``roll_out`` and ``retrain`` it
    is given, so that each call is checked *before* it runs: rounds 1 to ``rounds`` in order, each
    rolled out once and then retrained once; each round rolls out the policy the previous round's
    retrain returned (round 0's: the one the loop was given); each retrain gets every episode of the
    rounds so far, in order. At the end it must have retrained every round and return the policies
    of rounds 0 to ``rounds``. A break is a :class:`labkit.argcheck.SettingError` that names the rule.
    """
    def guarded(policy: Any, rounds: int, roll_out: Callable[[Any, int], list[Any]],
                retrain: Callable[[list[Any], int], Any]) -> list[Any]:
        policies: list[Any] = [policy]  # the policy of each round so far, as retrain returned it
        rolled: dict[int, list[Any]] = {}  # each round's episodes, as rolled out

        def checked_roll_out(previous: Any, r: Any) -> list[Any]:
            if not is_int(r) or not 1 <= r <= rounds or r in rolled or r != len(policies):
                raise SettingError(f"DAgger's loop rolled out round {shown(r)}: valid are rounds 1 to {rounds}, in "
                                   f"order, each once, after the previous round's retraining (rolled out so far: "
                                   f"{sorted(rolled)}, retrained: {list(range(1, len(policies)))})")
            if previous is not policies[r - 1]:
                given = next((f"round {k}'s" for k, p in enumerate(policies) if p is previous), shown(previous))
                raise SettingError(f"DAgger's round {r} rolls out the latest policy, round {r - 1}'s; the loop gave "
                                   f"another ({given})")
            rolled[r] = list(roll_out(previous, r))
            return list(rolled[r])

        def checked_retrain(episodes: Any, r: Any) -> Any:
            if not is_int(r) or r not in rolled or r != len(policies):
                raise SettingError(f"DAgger's loop retrained round {shown(r)}: valid is the round just rolled out, "
                                   f"once (rolled out so far: {sorted(rolled)}, retrained: "
                                   f"{list(range(1, len(policies)))})")
            given = list(episodes) if isinstance(episodes, (list, tuple)) else None
            want = [episode for k in range(1, r + 1) for episode in rolled[k]]
            if given is None or len(given) != len(want) or any(a is not b for a, b in zip(given, want)):
                got = sorted({k for k, part in rolled.items() for episode in given or () if any(episode is e for e in part)})
                raise SettingError(f"DAgger's round {r} trains on every learner episode of rounds 1 to {r}, in order "
                                   f"({len(want)} episodes); the loop gave {len(given or ())} (from rounds {got})")
            policies.append(retrain(given, r))
            return policies[-1]

        returned = loop(policy, rounds, checked_roll_out, checked_retrain)
        if len(policies) != rounds + 1 or not isinstance(returned, (list, tuple)) or len(returned) != len(policies) \
                or any(a is not b for a, b in zip(returned, policies)):
            raise SettingError(f"DAgger's loop must retrain rounds 1 to {rounds} once each and return the policies "
                               f"of rounds 0 to {rounds}, oldest first; it retrained {list(range(1, len(policies)))} "
                               f"and returned {shown(returned)}")
        return list(returned)

    guarded.__name__ = getattr(loop, "__name__", "loop")
    guarded.__doc__ = getattr(loop, "__doc__", None)
    return guarded
