"""The homeworks' hidden tests grade: the reference answer passes, a student's plausible mistakes fail.

Why: a hidden test that checks only properties (a gap at least the placement gap, fractions that
rise to 1, rates in [0, 1]) passes many wrong answers. Each grading function of
``labkit/course/checks/`` that a hidden-test region calls is run here, without the notebook, on
the instructor's answer and on wrong ones as a student would write them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

import labkit
from labkit import catalog, evaluation, experiment, generalization
from labkit.course.checks import CheckFailed
from labkit.course.checks.demos import grade_held_out_objects, grade_split_by_object
from labkit.course.checks.embedding import grade_bins
from labkit.course.checks.env import grade_closest_gap
from labkit.course.checks.experiment import grade_distractor_sweep
from labkit.course.checks.generalization import grade_wording_sweep
from labkit.course.checks.stacking import grade_clear_view_fraction


def _fails(grade: Callable[[Callable[..., Any]], None], answer: Callable[..., Any], says: str) -> None:
    """``grade(answer)`` raises feedback (an AssertionError) whose message holds ``says``."""
    with pytest.raises(AssertionError) as raised:
        grade(answer)
    assert isinstance(raised.value, CheckFailed), raised.value
    assert says in str(raised.value), str(raised.value)


# --------------------------------------------------------------------------- 01: my_closest_gap


def _pairs(env, distance: Callable[[np.ndarray, np.ndarray], float], radii: Callable[[float, float], float]):
    out = []
    for i, a in enumerate(env.items):
        for b in env.items[i + 1:]:
            pa, _ = env.item_pose(a)
            pb, _ = env.item_pose(b)
            out.append((float(distance(pa, pb) - radii(env.shape_info(a).radius_m, env.shape_info(b).radius_m)), (a, b)))
    return out


def _xy(pa, pb):
    return np.hypot(pa[0] - pb[0], pa[1] - pb[1])


def closest_gap(env):
    return min(_pairs(env, _xy, lambda ra, rb: ra + rb), key=lambda p: p[0])


CLOSEST_GAP_WRONG = {
    "centre distance": (lambda env: min(_pairs(env, _xy, lambda ra, rb: 0.0), key=lambda p: p[0]), "between two centres"),
    "one radius": (lambda env: min(_pairs(env, _xy, lambda ra, rb: ra), key=lambda p: p[0]), "one radius"),
    "3-D distance": (lambda env: min(_pairs(env, lambda pa, pb: np.linalg.norm(np.subtract(pa, pb)),
                                            lambda ra, rb: ra + rb), key=lambda p: p[0]), "closest_gap returned a gap"),
    "largest gap": (lambda env: max(_pairs(env, _xy, lambda ra, rb: ra + rb), key=lambda p: p[0]), "largest gap"),
    "first pair": (lambda env: _pairs(env, _xy, lambda ra, rb: ra + rb)[0], "closest_gap returned a gap"),
    "wrong pair": (lambda env: (closest_gap(env)[0], tuple(env.items[:2])), "the pair"),
    "constant": (lambda env: (lkenv_gap(), tuple(env.items[:2])), "closest_gap returned a gap"),
}


def lkenv_gap() -> float:
    from labkit import env as lkenv

    return lkenv.PLACEMENT_GAP_M


def test_closest_gap_reference_passes() -> None:
    grade_closest_gap(closest_gap)
    grade_closest_gap(lambda env: (closest_gap(env)[0], closest_gap(env)[1][::-1]))  # either order of the pair


@pytest.mark.parametrize("mistake", CLOSEST_GAP_WRONG)
def test_closest_gap_wrong_answers_fail(mistake: str) -> None:
    answer, says = CLOSEST_GAP_WRONG[mistake]
    _fails(grade_closest_gap, answer, says)


# --------------------------------------------------------------------------- 05: my_clear_view_fraction


def _stack(t: int, n: int) -> list[int]:
    return [max(0, t - n + 1 + k) for k in range(n)]


def clear_view_fraction(counts, n):
    return float(np.mean([counts[:, _stack(t, n)].max(axis=1) >= counts[:, 0] for t in range(4)]))


CLEAR_VIEW_WRONG = {
    "n alone": (lambda counts, n: min(n / 4, 1.0), "depends on n alone"),
    "strictly clearer": (lambda counts, n: float(np.mean([counts[:, _stack(t, n)].max(axis=1) > counts[:, 0]
                                                          for t in range(4)])), "at least, not more than"),
    "newest frame only": (lambda counts, n: float(np.mean([counts[:, t] >= counts[:, 0] for t in range(4)])),
                          "newest frame only"),
    "five steps": (lambda counts, n: float(np.mean([counts[:, _stack(t, n)].max(axis=1) >= counts[:, 0]
                                                    for t in range(5)])), "5 steps"),
    "percent": (lambda counts, n: 100 * clear_view_fraction(counts, n), "percent"),
    "against the clearest view": (lambda counts, n: float(np.mean([counts[:, _stack(t, n)].max(axis=1)
                                                                   >= counts.max(axis=1) for t in range(4)])),
                                  "clear_view_fraction returned"),
    "stack one step late": (lambda counts, n: float(np.mean([counts[:, _stack(t + 1, n)].max(axis=1) >= counts[:, 0]
                                                             for t in range(4)])), "clear_view_fraction returned"),
}


def test_clear_view_fraction_reference_passes() -> None:
    grade_clear_view_fraction(clear_view_fraction)


@pytest.mark.parametrize("mistake", CLEAR_VIEW_WRONG)
def test_clear_view_fraction_wrong_answers_fail(mistake: str) -> None:
    answer, says = CLEAR_VIEW_WRONG[mistake]
    _fails(grade_clear_view_fraction, answer, says)


def test_n_alone_passes_the_notebooks_own_table() -> None:
    """Why the hidden test needs other tables: on a table like the notebook's (only the first view is
    clear), a formula of n alone gives the right fractions."""
    counts = np.array([[100, 20, 30, 40, 50], [80, 10, 10, 70, 79]])
    assert all(CLEAR_VIEW_WRONG["n alone"][0](counts, n) == clear_view_fraction(counts, n) for n in range(1, 5))


# --------------------------------------------------------------------------- 07: my_distractor_sweep


def _rate(policy, episodes: int, seed: int, **setting: Any) -> float:
    return evaluation.evaluate(policy, episodes=episodes, seed=seed, keep_rollouts=False, **setting)["success_rate"]


def distractor_sweep(policy, counts, episodes):
    return {n: _rate(policy, episodes, experiment.TEST_SEED, n_distractors=n) for n in counts}


DISTRACTOR_WRONG = {
    "constant": (lambda policy, counts, episodes: {n: 1.0 for n in counts}, "is not the policy's"),
    "the notebook's counts": (lambda policy, counts, episodes: distractor_sweep(policy, experiment.HOMEWORK_DISTRACTORS,
                                                                                episodes), "keys"),
    "count not passed": (lambda policy, counts, episodes: {n: _rate(policy, episodes, experiment.TEST_SEED)
                                                           for n in counts}, "is not the policy's"),
    "seeds from 0": (lambda policy, counts, episodes: {n: _rate(policy, episodes, 0, n_distractors=n) for n in counts},
                     "is not the policy's"),
    "validation seeds": (lambda policy, counts, episodes: {n: _rate(policy, episodes, evaluation.VALIDATION_SEED,
                                                                    n_distractors=n) for n in counts},
                         "is not the policy's"),
    "other seeds per count": (lambda policy, counts, episodes: {n: _rate(policy, episodes, experiment.TEST_SEED + 100 * n,
                                                                         n_distractors=n) for n in counts},
                              "is not the policy's"),
    "successes, not rates": (lambda policy, counts, episodes: {
        n: evaluation.evaluate(policy, episodes=episodes, seed=experiment.TEST_SEED, n_distractors=n,
                               keep_rollouts=False)["successes"] for n in counts}, "not a count"),
    "last count dropped": (lambda policy, counts, episodes: distractor_sweep(policy, counts[:-1], episodes), "missing"),
    "the notebook's episodes": (lambda policy, counts, episodes: distractor_sweep(policy, counts,
                                                                                  experiment.HOMEWORK_EPISODES // 2),
                                "is not the policy's"),
}


def test_distractor_sweep_reference_passes() -> None:
    grade_distractor_sweep(distractor_sweep)


@pytest.mark.parametrize("mistake", DISTRACTOR_WRONG)
def test_distractor_sweep_wrong_answers_fail(mistake: str) -> None:
    answer, says = DISTRACTOR_WRONG[mistake]
    _fails(grade_distractor_sweep, answer, says)


# --------------------------------------------------------------------------- 08: my_wording_sweep


def wording_sweep(policy, wordings, episodes):
    return {w: _rate(policy, episodes, generalization.GENERALIZATION_SEED, wording=w) for w in wordings}


WORDING_WRONG = {
    "constant": (lambda policy, wordings, episodes: dict.fromkeys(wordings, 1.0), "is not the policy's"),
    "wording not passed": (lambda policy, wordings, episodes: {w: _rate(policy, episodes, generalization.GENERALIZATION_SEED)
                                                               for w in wordings}, "is not the policy's"),
    "notebook 07's seeds": (lambda policy, wordings, episodes: {w: _rate(policy, episodes, experiment.TEST_SEED, wording=w)
                                                                for w in wordings}, "is not the policy's"),
    "seeds from 0": (lambda policy, wordings, episodes: {w: _rate(policy, episodes, 0, wording=w) for w in wordings},
                     "is not the policy's"),
    "successes, not rates": (lambda policy, wordings, episodes: {
        w: evaluation.evaluate(policy, episodes=episodes, seed=generalization.GENERALIZATION_SEED, wording=w,
                               keep_rollouts=False)["successes"] for w in wordings}, "not a count"),
    "indices as keys": (lambda policy, wordings, episodes: dict(enumerate(wording_sweep(policy, wordings, episodes).values())),
                        "keys"),
    "last wording dropped": (lambda policy, wordings, episodes: wording_sweep(policy, wordings[:-1], episodes), "missing"),
    "a list of rates": (lambda policy, wordings, episodes: list(wording_sweep(policy, wordings, episodes).values()),
                        "return a dict"),
}


def test_wording_sweep_reference_passes() -> None:
    grade_wording_sweep(wording_sweep)


@pytest.mark.parametrize("mistake", WORDING_WRONG)
def test_wording_sweep_wrong_answers_fail(mistake: str) -> None:
    answer, says = WORDING_WRONG[mistake]
    _fails(grade_wording_sweep, answer, says)


# --------------------------------------------------------------------------- 03: my_held_out_objects, my_split_by_object


def held_out_objects(rng):
    return [(color, catalog.OBJECT_SHAPES[s]) for color, s in zip(catalog.OBJECT_COLORS, rng.permutation(5))]


HELD_OUT_WRONG = {
    "no randomness": (lambda rng: list(zip(catalog.OBJECT_COLORS, catalog.OBJECT_SHAPES)), "same pairing"),
    "shapes with repeats": (lambda rng: [(c, str(rng.choice(catalog.OBJECT_SHAPES))) for c in catalog.OBJECT_COLORS],
                            "one-to-one"),
    "numpy's global generator": (lambda rng: [(c, catalog.OBJECT_SHAPES[s]) for c, s in
                                              zip(catalog.OBJECT_COLORS, np.random.permutation(5))], "same seed"),
    "four objects": (lambda rng: held_out_objects(rng)[:4], "one-to-one"),
}


def _picks(instructions):
    return [labkit.parse_instruction(text).pick for text in instructions]


def split_by_object(instructions, held_out):
    picks = _picks(instructions)
    return [e for e, p in enumerate(picks) if p not in held_out], [e for e, p in enumerate(picks) if p in held_out]


SPLIT_WRONG = {
    "nothing held out": (lambda instructions, held_out: (list(range(len(instructions))), []), "moves a held-out object"),
    "by color only": (lambda instructions, held_out: (
        [e for e, p in enumerate(_picks(instructions)) if p[0] not in {c for c, _ in held_out}],
        [e for e, p in enumerate(_picks(instructions)) if p[0] in {c for c, _ in held_out}]), "is not held out"),
    "swapped": (lambda instructions, held_out: split_by_object(instructions, held_out)[::-1], "swapped"),
    "from 1": (lambda instructions, held_out: tuple([e + 1 for e in ids] for ids in split_by_object(instructions, held_out)),
               "indexed from 0"),
    "a word in the sentence": (lambda instructions, held_out: (
        [e for e, t in enumerate(instructions) if not any(s in t for _, s in held_out)],
        [e for e, t in enumerate(instructions) if any(s in t for _, s in held_out)]), "is not held out"),
}


def test_held_out_objects_reference_passes() -> None:
    grade_held_out_objects(held_out_objects)
    grade_held_out_objects(lambda rng: [(catalog.OBJECT_COLORS[c], s) for c, s in  # the other list shuffled
                                        zip(rng.permutation(5), catalog.OBJECT_SHAPES)])


@pytest.mark.parametrize("mistake", HELD_OUT_WRONG)
def test_held_out_objects_wrong_answers_fail(mistake: str) -> None:
    answer, says = HELD_OUT_WRONG[mistake]
    _fails(grade_held_out_objects, answer, says)


def test_split_by_object_reference_passes() -> None:
    grade_split_by_object(split_by_object)


@pytest.mark.parametrize("mistake", SPLIT_WRONG)
def test_split_by_object_wrong_answers_fail(mistake: str) -> None:
    answer, says = SPLIT_WRONG[mistake]
    _fails(grade_split_by_object, answer, says)


# --------------------------------------------------------------------------- 04: my_to_bins, my_from_bins


def _to_bins(units, bins):
    import torch

    return torch.floor((units + 1.0) / 2.0 * bins).long().clamp(0, bins - 1)


def _from_bins(index, bins):
    return (index.float() + 0.5) / bins * 2.0 - 1.0


def test_the_bins_homework_grades_the_reference():
    grade_bins(_to_bins, _from_bins)


@pytest.mark.parametrize("to_bins, from_bins, says", [
    (lambda u, b: __import__("torch").round((u + 1) / 2 * b).long().clamp(0, b - 1), _from_bins, "round down"),
    (lambda u, b: __import__("torch").floor((u + 1) / 2 * b).long(), _from_bins, "one past the last bin"),
    (lambda u, b: __import__("torch").floor((u + 1) / 2 * b).clamp(0, b - 1), _from_bins, "is an integer"),
    (lambda u, b: __import__("torch").floor((u + 1) / 2 * (b - 1)).long().clamp(0, b - 1), _from_bins, "round down"),
    (lambda u, b: __import__("torch").floor(u * b).long().clamp(0, b - 1), _from_bins, "round down"),
    (_to_bins, lambda i, b: i.float() / b * 2.0 - 1.0, "lower edge"),
    (_to_bins, lambda i, b: (i.float() + 0.5) / b * 2.0, "half a bin's width above"),
    (_to_bins, lambda i, b: (i + 0.5) / (b - 1) * 2.0 - 1.0, "half a bin's width above"),
], ids=["rounds to nearest", "no clamp", "float indices", "bins - 1 wide", "no shift", "lower edges", "no shift back",
        "bins - 1 back"])
def test_the_bins_homework_fails_a_students_mistakes(to_bins, from_bins, says):
    _fails(lambda _: grade_bins(to_bins, from_bins), None, says)
