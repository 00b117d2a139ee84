"""Checks of notebook 07, ``07_full_experiment.ipynb``: the full experiment, stage module :mod:`labkit.experiment`.

The reference functions a student replaces, each with its check:

- :func:`labkit.stats.success_interval` (the Wilson interval of a success rate): :func:`check_success_interval`
- :func:`labkit.stats.average_success` (the mean validation success from an epoch on, not the best): :func:`check_average_success`

and the homework's hidden test, :func:`grade_distractor_sweep` (``my_distractor_sweep``), which compares
the answer with :func:`labkit.evaluation.evaluate` run on other counts and episodes than the
notebook's, with a stand-in policy (:mod:`labkit.course.checks.standins`) whose rates change with
the seeds and the count.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from labkit.course.checks.common import CheckFailed, ATOL, finite_numbers, call_answer, passed, close, shown, time_limit
from labkit.course.checks.kinds import WrongKind, not_finite, numbers
from labkit.course.checks.standins import grade_sweep
from labkit.stats import Z_95, success_interval

__all__ = ["check_success_interval", "check_average_success", "grade_distractor_sweep"]

#: The distractor counts and episodes per count the hidden test sweeps (the notebook's are 1 and 4, 20 episodes).
GRADE_DISTRACTORS = (0, 2, 3)
GRADE_EPISODES = 3
#: Seconds the answer's sweep may take (the reference's takes about 2 s).
GRADE_TIME_LIMIT_S = 60.0


@time_limit()
def check_success_interval(fn: Callable[[int, int], tuple[float, float]]) -> None:
    """Check ``fn(successes, episodes) -> (low, high)``: the Wilson score 95 % interval of a success rate.

    The reference is :func:`labkit.stats.success_interval`.
    """
    cases = [(85, 100), (50, 100), (0, 100), (100, 100), (3, 40), (1, 1)]
    for k, n in cases:
        on = f"{k}/{n} successes"
        got = call_answer("success_interval", fn, k, n, on=f"for {on}")
        want = success_interval(k, n)
        low, high = _interval(got, on)
        if close((low, high), want, atol=1e-4):
            continue
        p = k / n
        wald = (p - Z_95 * np.sqrt(p * (1 - p) / n), p + Z_95 * np.sqrt(p * (1 - p) / n))
        if close((low, high), wald, atol=1e-4) or close((low, high), np.clip(wald, 0, 1), atol=1e-4):
            mistake = ("that is the normal (Wald) interval p ± z·sqrt(p(1-p)/n); use Wilson's, whose centre is "
                       "pulled towards 1/2 and which does not collapse at 0/n or n/n")
        elif close((low, high), (100 * want[0], 100 * want[1]), atol=1e-2):
            mistake = "it is in percent; return fractions between 0 and 1"
        elif low > high:
            mistake = "low is above high"
        elif low < 0 or high > 1:
            mistake = "a success rate's interval must stay inside [0, 1]"
        else:
            mistake = "the Wilson centre is (p + z²/2n)/(1 + z²/n), the half-width z·sqrt(p(1-p)/n + z²/4n²)/(1 + z²/n)"
        raise CheckFailed(f"success_interval returned ({low:.4f}, {high:.4f}) for {on}: {mistake}.")
    return passed("success_interval", len(cases))


def _interval(got: object, on: str) -> tuple[float, float]:
    """A success_interval answer as two finite numbers; feedback if it is not that."""
    expected = "return two numbers (low, high)"
    values = finite_numbers(got, (2,), f"success_interval returned {{wrong}} for {on}; {expected}",
                            f"success_interval returned {{shown}} for {on}; {expected}",
                            f"success_interval returned {{values}} for {on}: {{problem}}; {expected}, fractions "
                            "between 0 and 1")
    return float(values[0]), float(values[1])


@time_limit()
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
        got = call_answer("average_success", fn, [dict(h) for h in history], from_epoch, on=f"for {on}")
        got = _one_number(got, on)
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
    return passed("average_success", len(cases))


def _one_number(got: object, on: str) -> float:
    """An average_success answer as one finite number; feedback if it is not that."""
    try:
        values = numbers(got)
    except WrongKind as wrong:
        raise CheckFailed(f"average_success returned {wrong} {on}; return one number") from None
    if values.shape != ():
        raise CheckFailed(f"average_success returned {shown(got)} {on}; return one number")
    problem = not_finite(values)
    if problem:
        raise CheckFailed(f"average_success returned {problem} {on}; return one number, a mean of success rates")
    return float(values)


@time_limit("GRADE_TIME_LIMIT_S")
def grade_distractor_sweep(fn: Callable[[object, tuple[int, ...], int], dict]) -> None:
    """Grade ``fn(policy, counts, episodes) -> {count: success rate}`` (notebook 07's homework, hidden test).

    The reference is :func:`labkit.evaluation.evaluate` with ``n_distractors=count`` on ``episodes``
    seeds from :data:`labkit.experiment.TEST_SEED`, for counts and a number of episodes the notebook
    does not use, with :class:`~labkit.course.checks.standins.ChoosyExpert` as the policy: an answer
    that ignores an argument, uses other seeds, returns counts of successes or drops a count gets
    other rates. Raises :class:`CheckFailed` naming what is wrong.
    """
    from labkit.experiment import TEST_SEED  # labkit.experiment imports torch: notebooks 01-03 import the checks without it

    grade_sweep("distractor_sweep", fn, "counts", GRADE_DISTRACTORS, GRADE_EPISODES, "n_distractors", "distractor count",
                TEST_SEED, "experiment.TEST_SEED")