"""The task's vocabulary (paper Table 1) and the instruction parser.

Every other stage names things through this module: the simulator builds the
items listed here, the segmentation masks use their ``semantic_id``, and a
policy is told what to do by a sentence that :func:`parse_instruction` accepts.
"""

from __future__ import annotations

import difflib
import re
from dataclasses import dataclass

#: Colors and shapes of the object that is moved (Table 1, top half).
OBJECT_COLORS: tuple[str, ...] = ("red", "blue", "orange", "cyan", "purple")
OBJECT_SHAPES: tuple[str, ...] = ("block", "L-shaped block", "round", "star", "flower")
#: Colors and shapes of the container it goes into (Table 1, bottom half).
CONTAINER_COLORS: tuple[str, ...] = ("green", "pink", "yellow", "brown", "white")
CONTAINER_SHAPES: tuple[str, ...] = ("bowl", "frame", "box", "pallet", "pan")

#: The single instruction template of the task (paper §5.1).
TEMPLATE = "put the {color} {object} into the {color} {container}"

#: RGBA of every color, as rendered by the simulator.
RGBA: dict[str, tuple[float, float, float, float]] = {
    "red": (0.86, 0.16, 0.14, 1.0),
    "blue": (0.16, 0.32, 0.86, 1.0),
    "orange": (0.98, 0.55, 0.10, 1.0),
    "cyan": (0.10, 0.80, 0.85, 1.0),
    "purple": (0.55, 0.22, 0.75, 1.0),
    "green": (0.20, 0.65, 0.25, 1.0),
    "pink": (0.96, 0.55, 0.72, 1.0),
    "yellow": (0.95, 0.85, 0.15, 1.0),
    "brown": (0.50, 0.32, 0.16, 1.0),
    "white": (0.95, 0.95, 0.95, 1.0),
}

#: Semantic ids that are not catalog items.
BACKGROUND_ID = 0
ROBOT_ID = 1

Item = tuple[str, str]  # (color, shape)


def _all_items() -> tuple[Item, ...]:
    objects = [(c, s) for s in OBJECT_SHAPES for c in OBJECT_COLORS]
    containers = [(c, s) for s in CONTAINER_SHAPES for c in CONTAINER_COLORS]
    return tuple(objects + containers)


#: Every catalog item, objects first; position + 2 is the item's semantic id.
ITEMS: tuple[Item, ...] = _all_items()
#: Number of distinct values a segmentation mask can hold.
NUM_SEMANTIC_IDS = len(ITEMS) + 2


def semantic_id(item: Item) -> int:
    """The segmentation id of a (color, shape) item; stable across episodes."""
    try:
        return ITEMS.index(tuple(item)) + 2
    except ValueError:
        raise ValueError(f"{item!r} is not a catalog item; see labkit.catalog.ITEMS") from None


def item_name(semantic: int) -> str:
    """Human-readable name of a segmentation id (``"cyan star"``, ``"robot"``…)."""
    if semantic == BACKGROUND_ID:
        return "background"
    if semantic == ROBOT_ID:
        return "robot"
    if not 2 <= semantic < NUM_SEMANTIC_IDS:
        raise ValueError(f"semantic id must be in 0..{NUM_SEMANTIC_IDS - 1}, got {semantic}")
    color, shape = ITEMS[semantic - 2]
    return f"{color} {shape}"


def is_container(item: Item) -> bool:
    """True for the items an object is put into."""
    return item[1] in CONTAINER_SHAPES


def describe() -> str:
    """Table 1 of the paper as text, with the template."""
    rows = [
        ("object to move", OBJECT_COLORS, OBJECT_SHAPES),
        ("container", CONTAINER_COLORS, CONTAINER_SHAPES),
    ]
    lines = [f"template: {TEMPLATE}"]
    for role, colors, shapes in rows:
        lines.append(f"{role:>15}  colors: {', '.join(colors)}")
        lines.append(f"{'':>15}  shapes: {', '.join(shapes)}")
    lines.append(f"{len(ITEMS)} items, {NUM_SEMANTIC_IDS} semantic ids (0 background, 1 robot, 2.. items)")
    return "\n".join(lines)


@dataclass(frozen=True)
class Instruction:
    """A parsed instruction: what to pick and where to place it."""

    pick: Item
    place: Item

    @property
    def text(self) -> str:
        """The canonical sentence, as the template writes it."""
        return format_instruction(self.pick, self.place)


def format_instruction(pick: Item, place: Item) -> str:
    """Fill the template; ``format_instruction(("cyan","star"), ("pink","pan"))``."""
    return f"put the {pick[0]} {pick[1]} into the {place[0]} {place[1]}"


class InstructionError(ValueError):
    """An instruction the task cannot carry out; the message says what is valid."""


#: The verbs and prepositions an instruction may use (documented in the README, "Wordings").
VERBS: tuple[str, ...] = ("put", "place", "move", "drop")
PREPOSITIONS: tuple[str, ...] = ("into", "in", "onto", "to")
#: The two sentence forms; {verb}, {prep} from the lists above, {pick}/{place} an item's "color shape".
SENTENCE_FORMS: tuple[str, ...] = ("{verb} the {pick} {prep} the {place}",
                                   "pick up the {pick} and {verb} it {prep} the {place}")

_VERB = "|".join(VERBS)
_PREP = "|".join(PREPOSITIONS)
_SENTENCE = re.compile(
    rf"^(?:please )?(?:(?:{_VERB}) the (?P<pick>.+?)|pick up the (?P<picked>.+?) and (?:{_VERB}) it)"
    rf" (?:{_PREP}) the (?P<place>.+?)(?: please)?$"
)
_WORDINGS_HELP = (f"'<verb> the <color> <object> <preposition> the <color> <container>' or "
                  f"'pick up the <color> <object> and <verb> it <preposition> the <color> <container>', "
                  f"<verb> one of {', '.join(VERBS)}, <preposition> one of {', '.join(PREPOSITIONS)}")


def _did_you_mean(word: str, valid: tuple[str, ...]) -> str:
    close = difflib.get_close_matches(word, valid, n=1, cutoff=0.6)
    return f" Did you mean {close[0]!r}?" if close else ""


def _parse_phrase(phrase: str, colors: tuple[str, ...], shapes: tuple[str, ...], role: str) -> Item:
    color, _, shape = phrase.partition(" ")
    if not shape:
        raise InstructionError(
            f"the {role} is missing after {color!r}: name a color and a {role}, "
            f"one of {', '.join(shapes)}; template {TEMPLATE!r}."
        )
    if color not in colors:
        raise InstructionError(
            f"unknown {role} color {color!r}.{_did_you_mean(color, colors)} "
            f"Valid {role} colors: {', '.join(colors)}."
        )
    canonical = {s.lower(): s for s in shapes}
    if shape not in canonical:
        raise InstructionError(
            f"unknown {role} {shape!r}.{_did_you_mean(shape, tuple(canonical))} "
            f"Valid {role}s: {', '.join(shapes)}."
        )
    return (color, canonical[shape])


def parse_instruction(text: str) -> Instruction:
    """Validate and parse ``"put the cyan star into the pink pan"``, or the same in other words.

    Accepted: the template and every sentence of :data:`SENTENCE_FORMS` ("place the cyan star in
    the pink pan", "pick up the cyan star and drop it onto the pink pan"). Case, surrounding
    blanks, repeated spaces, a leading or final "please" and a final period are forgiven. The
    result is the canonical :class:`Instruction` whatever the wording. Anything else raises
    :class:`InstructionError` naming the offending word and listing what is valid.
    """
    if not isinstance(text, str):
        raise InstructionError(f"an instruction is a string, got {type(text).__name__}")
    cleaned = " ".join(text.strip().lower().rstrip(".").split())
    match = _SENTENCE.match(cleaned)
    if match is None:
        first = cleaned.split(" ", 1)[0]
        hint = "" if first in (*VERBS, "pick", "please") else _did_you_mean(first, VERBS)
        raise InstructionError(
            f"{text!r} does not follow the template {TEMPLATE!r}, "
            f"e.g. 'put the cyan star into the pink pan'.{hint} Other wordings: {_WORDINGS_HELP}."
        )
    picked = match["pick"] if match["pick"] is not None else match["picked"]
    for phrase, role in ((picked, "object to move"), (match["place"], "container")):
        if re.search(r"\b(and|or)\b|,", phrase):
            raise InstructionError(
                f"{text!r} names more than one {role} ({phrase!r}): an instruction moves one object into one "
                f"container, e.g. 'put the cyan star into the pink pan'."
            )
    pick = _parse_phrase(picked, OBJECT_COLORS, OBJECT_SHAPES, "object")
    place = _parse_phrase(match["place"], CONTAINER_COLORS, CONTAINER_SHAPES, "container")
    return Instruction(pick=pick, place=place)
