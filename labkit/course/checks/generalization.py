"""Checks of notebook 08, ``08_generalization.ipynb``: does the grounding hold up, stage modules :mod:`labkit.tasks`
and :mod:`labkit.generalization`.

The reference functions a student replaces, each with its check:

- :func:`labkit.tasks.lookalikes` (the items that share a color or a shape with what an instruction names):
  :func:`check_lookalikes`
- :func:`labkit.tasks.wording_of` (the wording a sentence was said in, its two items blanked out): :func:`check_wording_of`

and the homework's hidden test, :func:`grade_wording_sweep` (``my_wording_sweep``), which compares the
answer with :func:`labkit.evaluation.evaluate` on wordings and a number of episodes the notebook does
not use, with a stand-in policy (:mod:`labkit.course.checks.standins`) whose rates change with the
seeds and the wording.
"""

from __future__ import annotations

from collections.abc import Callable

from labkit import catalog
from labkit.catalog import Instruction, Item
from labkit.course.checks.common import CheckFailed, call_answer, item_text, passed, shown, time_limit
from labkit.course.checks.kinds import is_lazy
from labkit.course.checks.standins import grade_sweep
from labkit.tasks import HELD_OUT_WORDINGS, SEEN_WORDINGS, lookalikes, say

__all__ = ["check_lookalikes", "check_wording_of", "grade_wording_sweep"]

#: The wordings and episodes per wording the hidden test sweeps: a held-out one, one of a student's
#: kind (capital, "please", period) and a seen one; none is the notebook's.
GRADE_WORDINGS = ("move the {pick} in the {place}", "Please put the {pick} into the {place}.",
                  "pick up the {pick} and put it in the {place}")
GRADE_EPISODES = 3
#: Seconds the answer's sweep may take (the reference's takes about 2 s).
GRADE_TIME_LIMIT_S = 60.0

#: Instructions the checks ask about: one of the template's, two-word shapes, and a pair whose colors repeat.
_INSTRUCTIONS = (
    Instruction(("cyan", "star"), ("pink", "pan")),
    Instruction(("red", "L-shaped block"), ("white", "pallet")),
    Instruction(("orange", "round"), ("brown", "box")),
)


@time_limit()
def check_lookalikes(fn: Callable[[Item, Item], list[Item]]) -> None:
    """Check ``fn(pick, place) -> items``: every catalog item sharing a color or a shape with the object
    (among the objects) or with the container (among the containers), the two named items left out.

    The reference is :func:`labkit.tasks.lookalikes`.
    """
    for instruction in _INSTRUCTIONS:
        pick, place = instruction.pick, instruction.place
        on = f"for {item_text(pick)} and {item_text(place)}"
        got_set = _items(call_answer("lookalikes", fn, pick, place, on=on), on)
        want = set(lookalikes(pick, place))
        if got_set == want:
            continue
        if pick in got_set or place in got_set:
            mistake = "it lists a named item itself; a look-alike is another item"
        elif got_set - set(catalog.ITEMS):
            mistake = f"{sorted(got_set - set(catalog.ITEMS))[0]!r} is not a catalog item (see labkit.catalog.ITEMS)"
        elif extra := sorted(got_set - want):
            mistake = f"{item_text(extra[0])} shares neither a color nor a shape with the item of its kind"
        else:
            missing = sorted(want - got_set)[0]
            named = place if catalog.is_container(missing) else pick
            what = "color" if missing[0] == named[0] else "shape"
            mistake = f"it misses {item_text(missing)}, which shares the {what} of {item_text(named)}"
        raise CheckFailed(f"lookalikes is wrong {on}: {mistake}.")
    return passed("lookalikes", len(_INSTRUCTIONS))


def _items(got: object, on: str) -> set[Item]:
    """A lookalikes answer as a set of (color, shape) items; feedback if it is not a list of them."""
    expected = "return a list of (color, shape) items"
    if is_lazy(got):
        raise CheckFailed(f"lookalikes returned a generator {on}; {expected} (a generator can be read only once: "
                          "wrap it in list(...))")
    if not isinstance(got, (list, tuple, set, frozenset)):
        raise CheckFailed(f"lookalikes returned {shown(got)} {on}; {expected}")
    items = set()
    for item in got:
        if not (isinstance(item, (tuple, list)) and len(item) == 2 and all(isinstance(word, str) for word in item)):
            raise CheckFailed(f"lookalikes returned {shown(item)} among its items {on}; each item is a (color, shape) "
                              "pair of words, e.g. ('cyan', 'star')")
        items.add(tuple(item))
    return items


@time_limit()
def check_wording_of(fn: Callable[[str, Instruction], str]) -> None:
    """Check ``fn(sentence, instruction) -> wording``: the sentence with the object's name replaced by
    ``{pick}`` and the container's by ``{place}``, for every wording of :data:`labkit.tasks.WORDINGS`.

    The reference is :func:`labkit.tasks.wording_of`.
    """
    cases = 0
    for instruction in _INSTRUCTIONS:
        for wording in (*SEEN_WORDINGS, *HELD_OUT_WORDINGS):
            sentence = say(instruction, wording)
            got = call_answer("wording_of", fn, sentence, instruction, on=f"for {sentence!r}")
            cases += 1
            if isinstance(got, str) and got == wording:
                continue
            if not isinstance(got, str):
                mistake = "return the wording as a string"
            elif "{pick}" not in got or "{place}" not in got:
                mistake = "a wording keeps '{pick}' and '{place}' where the two items' names were"
            elif got.index("{pick}") > got.index("{place}"):
                mistake = "'{pick}' stands for the object and '{place}' for the container, in that order"
            else:
                mistake = "replace the whole names ('" + " ".join(instruction.pick) + "'), and nothing else"
            raise CheckFailed(f"wording_of returned {shown(got)} for {sentence!r}: {mistake}.")
    return passed("wording_of", cases)


@time_limit("GRADE_TIME_LIMIT_S")
def grade_wording_sweep(fn: Callable[[object, tuple[str, ...], int], dict]) -> None:
    """Grade ``fn(policy, wordings, episodes) -> {wording: success rate}`` (notebook 08's homework, hidden test).

    The reference is :func:`labkit.evaluation.evaluate` with ``wording=w`` on ``episodes`` seeds from
    :data:`labkit.generalization.GENERALIZATION_SEED`, for wordings and a number of episodes the
    notebook does not use, with :class:`~labkit.course.checks.standins.ChoosyExpert` as the policy:
    an answer that ignores an argument, uses other seeds, returns counts of successes or drops a
    wording gets other rates. Raises :class:`CheckFailed` naming what is wrong.
    """
    from labkit.generalization import GENERALIZATION_SEED  # it imports torch: notebooks 01-03 import the checks without it

    grade_sweep("wording_sweep", fn, "wordings", GRADE_WORDINGS, GRADE_EPISODES, "wording", "wording", GENERALIZATION_SEED,
                "generalization.GENERALIZATION_SEED")