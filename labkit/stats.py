"""Statistics of success rates: what k successes in n episodes say, and what a best-of-many figure adds.

A success rate measured on a few dozen episodes is an estimate, and the paper's Table 2 reports
the best of many such estimates. The Wilson interval (:func:`success_interval`), the mean of the
evaluations from an epoch on (:func:`average_success`) and the best of noisy evaluations of a
policy that never improves (:func:`expected_best`) say how far to trust a figure. Apart from
rolling out (:mod:`labkit.evaluation`) and from the runners that report these figures
(:mod:`labkit.experiment`, :mod:`labkit.generalization`) because they are arithmetic on counts,
which notebooks 04, 05 and 07 and notebook 07's checks use without torch or a simulator.
Notebook 07's exercises are :func:`success_interval` and :func:`average_success`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from labkit.argcheck import positive_int

#: The normal quantile of a two-sided 95 % interval.
Z_95 = 1.959964


def success_interval(successes: int, episodes: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval of a success rate (95 % by default): what ``k/n`` episodes say about p.

    Unlike the textbook p ± z·sqrt(p(1-p)/n) it stays inside [0, 1] and does not collapse to a
    point at 0/n or n/n. 85/100 gives about (0.77, 0.91): two runs of 100 episodes that differ by
    a few successes do not differ.
    """
    if episodes < 1 or not 0 <= successes <= episodes:
        raise ValueError(f"need 0 <= successes <= episodes and episodes >= 1, got {successes}/{episodes}")
    p = successes / episodes
    centre = (p + z * z / (2 * episodes)) / (1 + z * z / episodes)
    half = z * np.sqrt(p * (1 - p) / episodes + z * z / (4 * episodes * episodes)) / (1 + z * z / episodes)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def expected_best(p: float, evaluations: int, episodes: int, trials: int = 20_000, seed: int = 0) -> float:
    """The mean of the best of ``evaluations`` success rates, each measured on ``episodes`` episodes,
    of a policy whose true success rate is ``p`` and never changes (simulated, ``trials`` times).

    What reporting the best validation figure adds to a policy that does not improve at all.
    """
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"need 0 <= p <= 1, got p={p}")
    positive_int(evaluations, "evaluations"), positive_int(episodes, "episodes")
    rates = np.random.default_rng(seed).binomial(episodes, p, size=(trials, evaluations)) / episodes
    return float(rates.max(axis=1).mean())


def average_success(history: list[dict[str, Any]], from_epoch: int) -> float:
    """Mean validation success of the evaluations at epochs >= ``from_epoch`` (the paper's "average after 200")."""
    rates = [h["success_rate"] for h in history if "success_rate" in h and h["epoch"] >= from_epoch]
    if not rates:
        raise ValueError(f"no evaluation at or after epoch {from_epoch}")
    return sum(rates) / len(rates)
