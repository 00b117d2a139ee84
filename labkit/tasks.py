"""What an episode asks: which object into which container, the distractors beside them, the words.

The env draws every episode's task here, from the episode's seeded generator, so the same
seed gives the same task. Three knobs make the task harder than the paper's single template
with one random distractor (notebook 08, :mod:`labkit.generalization`):

* **distractors**: a count or a range of counts per scene, drawn at random from the catalog
  (``"random"``), or **look-alikes** (``"lookalike"``: items that share the named object's
  color or shape, or the container's — the red star beside a blue star and a red block), or
  either with even odds per episode (``"mixed"``);
* **wording**: the template alone, or a sentence drawn from :data:`SEEN_WORDINGS` (what
  training may use) or :data:`HELD_OUT_WORDINGS` (never used in training), or one wording of
  your own ("shift the {pick} over to the {place}" is refused: the parser reads only its verbs);
* **split**: which object × container pairs may be asked for (:data:`SPLITS`), to test
  combinations a policy never saw.

With the defaults (``"random"``, ``"template"``, ``"all"``) the draws are exactly labkit 0.4's,
so every seed keeps its scene.
"""

from __future__ import annotations

from itertools import product

import numpy as np

from labkit import catalog
from labkit.catalog import Instruction, Item

# --------------------------------------------------------------------------- wordings


def _wordings() -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Every sentence of :data:`catalog.SENTENCE_FORMS`, split into seen and held-out ones.

    Held out: form 1 with (verb + preposition) % 4 == 3 and form 2 with (verb + preposition)
    % 4 == 1 (indices into VERBS and PREPOSITIONS), 8 of the 32. Every verb and every
    preposition is in both halves; only their combinations are new.
    """
    seen, held_out = [], []
    for form, (v, verb), (q, prep) in product(range(2), enumerate(catalog.VERBS), enumerate(catalog.PREPOSITIONS)):
        sentence = catalog.SENTENCE_FORMS[form].format(verb=verb, prep=prep, pick="{pick}", place="{place}")
        (held_out if (v + q) % 4 == (3 if form == 0 else 1) else seen).append(sentence)
    return tuple(seen), tuple(held_out)


#: The paper's template, as a wording ("put the {pick} into the {place}").
TEMPLATE_WORDING = "put the {pick} into the {place}"
#: Wordings a training set may use (24, the template among them) and wordings it never uses (8).
SEEN_WORDINGS, HELD_OUT_WORDINGS = _wordings()
#: The wording sets an env, ``collect`` and ``evaluate`` can be asked for.
WORDINGS: dict[str, tuple[str, ...]] = {"template": (TEMPLATE_WORDING,), "seen": SEEN_WORDINGS,
                                        "held-out": HELD_OUT_WORDINGS}


def say(instruction: Instruction, wording: str = TEMPLATE_WORDING) -> str:
    """The instruction in a wording: ``say(i, "move the {pick} to the {place}")``."""
    return wording.format(pick=" ".join(instruction.pick), place=" ".join(instruction.place))


def wording_of(sentence: str, instruction: Instruction) -> str:
    """The wording ``sentence`` says ``instruction`` in: the object's name → ``{pick}``, then the container's → ``{place}``.

    The inverse of :func:`say`: ``wording_of(say(i, w), i) == w``. It tells which wordings a
    dataset used (notebook 08 checks that no held-out one is among them).
    """
    pick, place = " ".join(instruction.pick), " ".join(instruction.place)
    head, found, tail = sentence.partition(pick)
    if not found or place not in tail:
        raise ValueError(f"{sentence!r} does not name the {pick} and then the {place}")
    return head + "{pick}" + tail.replace(place, "{place}", 1)


# --------------------------------------------------------------------------- splits

OBJECTS: tuple[Item, ...] = tuple(i for i in catalog.ITEMS if not catalog.is_container(i))
CONTAINERS: tuple[Item, ...] = tuple(i for i in catalog.ITEMS if catalog.is_container(i))


def held_out_pair(pick: Item, place: Item) -> bool:
    """The object × container pairs no ``"pairs-train"`` episode asks for: (i + j) % 5 == 0.

    i, j are the pair's positions in :data:`OBJECTS` and :data:`CONTAINERS`: 125 of the 625
    pairs, 5 per object and 5 per container, so every item is still seen with 20 partners.
    """
    return (OBJECTS.index(pick) + CONTAINERS.index(place)) % 5 == 0


def held_out_item(item: Item) -> bool:
    """The color × shape combinations a ``"items-train"`` episode never shows (CLIPort's unseen split).

    (color index + shape index) % 5 == 0 within the item's half of Table 1: 5 objects (red block,
    purple L-shaped block, cyan round, orange star, blue flower) and 5 containers (green bowl,
    white frame, brown box, yellow pallet, pink pan). Every color and every shape is seen in
    training in four other items.
    """
    colors, shapes = ((catalog.CONTAINER_COLORS, catalog.CONTAINER_SHAPES) if catalog.is_container(item)
                      else (catalog.OBJECT_COLORS, catalog.OBJECT_SHAPES))
    return (colors.index(item[0]) + shapes.index(item[1])) % 5 == 0


def _split_pairs() -> dict[str, tuple[tuple[Item, Item], ...]]:
    pairs = list(product(OBJECTS, CONTAINERS))
    unseen_item = [held_out_item(o) or held_out_item(c) for o, c in pairs]
    return {
        "all": tuple(pairs),
        "pairs-train": tuple(p for p in pairs if not held_out_pair(*p)),
        "pairs-test": tuple(p for p in pairs if held_out_pair(*p)),
        "items-train": tuple(p for p, unseen in zip(pairs, unseen_item) if not unseen),
        "items-test": tuple(p for p, unseen in zip(pairs, unseen_item) if unseen),
    }


#: Which (object, container) pairs each split asks for. "-train" splits are what a training
#: set holds; their "-test" twins hold only what training never asked for.
SPLITS: dict[str, tuple[tuple[Item, Item], ...]] = _split_pairs()
#: Splits whose scenes never show a held-out item, not even as a distractor.
ITEM_FREE_SPLITS = ("items-train",)

# --------------------------------------------------------------------------- distractors

DISTRACTOR_SAMPLERS = ("random", "lookalike", "mixed")
#: The task settings of labkit 0.4's episodes; datasets and runs record only the others.
TASK_DEFAULTS: dict[str, str] = {"distractor_sampler": "random", "wording": "template", "split": "all"}


def looks_like(item: Item, named: Item) -> bool:
    """Whether ``item`` is a look-alike of ``named``: another item with its color or its shape."""
    return item != tuple(named) and (item[0] == named[0] or item[1] == named[1])


def lookalikes(pick: Item, place: Item) -> list[Item]:
    """Items that share a color or a shape with the object (other objects) or the container (other containers)."""
    return [item for item in catalog.ITEMS if item not in (pick, place)
            and (looks_like(item, pick) or looks_like(item, place))]


def distractor_count(n_distractors: int | tuple[int, int], rng: np.random.Generator) -> int:
    """A count (kept as it is) or an inclusive range (low, high), drawn uniformly."""
    if isinstance(n_distractors, tuple):
        low, high = n_distractors
        return int(rng.integers(low, high + 1))
    return n_distractors


def choose_distractors(instruction: Instruction, count: int, sampler: str, split: str,
                       rng: np.random.Generator) -> list[Item]:
    """``count`` distinct items besides the task's two, drawn as ``sampler`` says."""
    taken = (instruction.pick, instruction.place)
    pool = [i for i in catalog.ITEMS if i not in taken]
    if split in ITEM_FREE_SPLITS:
        pool = [i for i in pool if not held_out_item(i)]
    if sampler == "mixed":
        sampler = "lookalike" if rng.random() < 0.5 else "random"
    if sampler == "lookalike":
        similar = set(lookalikes(*taken))
        alike = [i for i in pool if i in similar]
        if len(alike) >= count:  # always, for counts the table fits (each item has 16 look-alikes)
            pool = alike
    picks = rng.choice(len(pool), size=count, replace=False)
    return [pool[k] for k in sorted(picks)]


def choose_instruction(split: str, rng: np.random.Generator) -> Instruction:
    """A random (object, container) pair of ``split``; for "all" the draws of labkit 0.4."""
    if split == "all":
        return Instruction(pick=OBJECTS[rng.integers(len(OBJECTS))], place=CONTAINERS[rng.integers(len(CONTAINERS))])
    pick, place = SPLITS[split][rng.integers(len(SPLITS[split]))]
    return Instruction(pick=pick, place=place)


def choose_wording(wording: str, rng: np.random.Generator) -> str:
    """One wording of the set ``wording``, or ``wording`` itself when it is one sentence (which draws nothing)."""
    choices = WORDINGS.get(wording, (wording,))
    return choices[0] if len(choices) == 1 else choices[rng.integers(len(choices))]


def check_wording(wording: object) -> None:
    """A wording set's name, or one wording of your own: a sentence with ``{pick}`` and ``{place}`` the parser reads."""
    if wording in WORDINGS:
        return
    valid = (f"wording must be one of {', '.join(WORDINGS)}, or a sentence with {{pick}} and {{place}} that "
             f"labkit.parse_instruction reads, e.g. 'move the {{pick}} to the {{place}}'; got {wording!r}")
    if not isinstance(wording, str) or "{pick}" not in wording or "{place}" not in wording:
        raise ValueError(valid)
    try:
        catalog.parse_instruction(say(Instruction(OBJECTS[0], CONTAINERS[0]), wording))
    except (KeyError, IndexError, ValueError) as error:  # other braces, or a sentence the parser refuses
        raise ValueError(f"{valid} ({error})") from None


def check_task_settings(n_distractors: object, distractor_sampler: object, wording: object, split: object,
                        most: int) -> int | tuple[int, int]:
    """Validate the env's task settings; returns ``n_distractors`` as an int or a (low, high) tuple."""
    count = n_distractors
    if isinstance(count, (list, tuple)) and len(count) == 2 and all(
            isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in count) and count[0] <= count[1]:
        count = (int(count[0]), int(count[1]))
        values = count
    elif isinstance(count, (int, np.integer)) and not isinstance(count, bool):
        count = int(count)
        values = (count, count)
    else:
        values = None
    if values is None or not 0 <= values[0] <= values[1] <= most:
        raise ValueError(f"n_distractors must be an integer from 0 to {most}, or a range (low, high) within it "
                         f"(more do not fit on the table beside the object and container), got {n_distractors!r}")
    for name, value, valid in (("distractor_sampler", distractor_sampler, DISTRACTOR_SAMPLERS),
                               ("split", split, tuple(SPLITS))):
        if value not in valid:
            raise ValueError(f"{name} must be one of {', '.join(valid)}; got {value!r}")
    check_wording(wording)
    return count
