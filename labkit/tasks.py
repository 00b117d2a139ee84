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

The four settings travel together as one :class:`Task`: validated once when it is made, written
to JSON and read back (every form labkit ever stored a task in), parsed from the command line.
"""

from __future__ import annotations

import argparse
import functools
import string
from collections.abc import Mapping
from dataclasses import dataclass
from itertools import product
from typing import Any

import numpy as np

from labkit.argcheck import is_int, shown
from labkit import catalog
from labkit.catalog import Instruction, InstructionError, Item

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


# --------------------------------------------------------------------------- checks


class TaskError(ValueError):
    """Task settings no episode can be drawn with; the message says what is valid."""


#: Distractors per scene unless asked otherwise: the paper's one random distractor.
DEFAULT_DISTRACTORS = 1
#: Most distractors a scene holds beside the object and the container (the env proves its table fits them).
MAX_DISTRACTORS = 4
#: Longest wording of one's own, in characters: one sentence (the library's are under 60).
MAX_WORDING_CHARS = 200
#: A task's settings, in order: the fields of :class:`Task` and the keys of its JSON.
TASK_KEYS = ("n_distractors", "distractor_sampler", "wording", "split")
#: The format fields a wording has, each exactly once and written as it is.
WORDING_FIELDS = ("pick", "place")
#: Distinct (wording, split) pairs whose every sentence has been checked, remembered (a few ms each).
CHECKED_WORDINGS_KEPT = 256





def _check_count(value: object, most: int) -> int | tuple[int, int]:
    """A count as an int, or an inclusive range as an (int, int) tuple; both within 0..``most``."""
    if is_int(value):
        count: int | tuple[int, int] = int(value)
        low = high = int(value)
    elif isinstance(value, (list, tuple)) and len(value) == 2 and all(is_int(v) for v in value):
        count = low, high = int(value[0]), int(value[1])
    else:
        low, high = -1, -1
    if not 0 <= low <= high <= most:
        raise TaskError(f"n_distractors must be an integer from 0 to {most}, or a range (low, high) within it "
                        f"(more do not fit on the table beside the object and container), got {shown(value)}")
    return count


@functools.cache
def most_distractors(split: str) -> int:
    """How many distractors every scene of ``split`` has items for: its fewest spare items (the table allows fewer)."""
    _check_name("split", split, tuple(SPLITS))

    def spare(pick: Item, place: Item) -> int:
        return sum(1 for i in catalog.ITEMS if i not in (pick, place)
                   and not (split in ITEM_FREE_SPLITS and held_out_item(i)))
    return min(spare(pick, place) for pick, place in SPLITS[split])


def _wording_problem(wording: str) -> str | None:
    """What keeps ``wording`` from being a sentence with ``{pick}`` and ``{place}``, as they are, once each."""
    if not wording.strip():
        return "it is empty"
    if len(wording) > MAX_WORDING_CHARS:
        return f"it has {len(wording)} characters; a wording is one sentence of at most {MAX_WORDING_CHARS}"
    unprinted = [c for c in wording if not c.isprintable()]
    if unprinted:
        return (f"it holds {unprinted[0]!r}; a wording is one line of printed characters (no line break, tab, "
                f"or other control or spacing character but the plain space)")
    try:
        parts = list(string.Formatter().parse(wording))
    except ValueError as error:  # a lone brace
        return f"its braces do not pair up ({error})"
    fields = []
    for literal, field, spec, conversion in parts:
        if "{" in literal or "}" in literal:
            return "it has literal braces ('{{' or '}}'); the only braces are those of {pick} and {place}"
        if field is None:
            continue
        if field not in WORDING_FIELDS:
            return (f"{{{field}}} is no field; the fields are {{pick}} and {{place}}, by name, with no position, "
                    f"index or attribute")
        if conversion is not None or spec:
            return f"write {{{field}}} as it is, with no conversion ('!r') or format spec (':...')"
        fields.append(field)
    for field in WORDING_FIELDS:
        if fields.count(field) != 1:
            return f"it has {{{field}}} {fields.count(field)} times; a wording names each item exactly once"
    if "".join(literal + ("" if field is None else f"{{{field}}}") for literal, field, _, _ in parts) != wording:
        return "write {pick} and {place} as they are (no empty format spec, e.g. '{pick:}')"
    return None


def _valid_wordings(wording: object) -> str:
    return (f"wording must be one of {', '.join(WORDINGS)}, or a sentence with {{pick}} and {{place}} that "
            f"labkit.parse_instruction reads, e.g. 'move the {{pick}} to the {{place}}'; got {shown(wording)}")


@functools.lru_cache(maxsize=CHECKED_WORDINGS_KEPT)
def _check_sentences(wording: str, split: str) -> None:
    """Say ``wording`` with every pair ``split`` can ask for; each must parse back to that pair."""
    for pick, place in SPLITS[split]:
        instruction = Instruction(pick, place)
        sentence = say(instruction, wording)
        try:
            parsed = catalog.parse_instruction(sentence)
        except InstructionError as error:
            raise TaskError(f"{_valid_wordings(wording)} ({error})") from None
        if parsed != instruction:
            raise TaskError(f"{_valid_wordings(wording)} ({sentence!r} reads as {parsed.text!r}, "
                            f"not {instruction.text!r})")


def check_wording(wording: object, split: str = "all") -> None:
    """A wording set's name, or one wording of your own that says every pair of ``split`` so the parser reads it.

    One's own is a line with ``{pick}`` and ``{place}`` once each, as they are (no index, attribute,
    conversion or format spec, no other braces), and each of its sentences must parse back to its pair.
    """
    if isinstance(wording, str) and wording in WORDINGS:
        return
    if not isinstance(wording, str):
        raise TaskError(f"{_valid_wordings(wording)} (of type {type(wording).__name__}, not str)")
    problem = _wording_problem(wording)
    if problem is not None:
        raise TaskError(f"{_valid_wordings(wording)}: {problem}")
    _check_sentences(str(wording), _check_name("split", split, tuple(SPLITS)))


def _check_name(name: str, value: object, valid: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in valid:
        raise TaskError(f"{name} must be one of {', '.join(valid)}; got {shown(value)}")
    return str(value)


# --------------------------------------------------------------------------- the task


@dataclass(frozen=True)
class Task:
    """What every episode of an env asks: its distractors, their sampler, the wording and the split.

    ``n_distractors`` is a count or an inclusive ``(low, high)`` range drawn per episode. Validated when
    made (:class:`TaskError` says what is valid); numpy ints become ints and lists tuples, so equal
    settings make equal tasks. ``dataclasses.replace(task, ...)`` makes a changed one, validated too.
    """

    n_distractors: int | tuple[int, int] = DEFAULT_DISTRACTORS
    distractor_sampler: str = TASK_DEFAULTS["distractor_sampler"]
    wording: str = TASK_DEFAULTS["wording"]
    split: str = TASK_DEFAULTS["split"]

    def __post_init__(self) -> None:
        set_ = functools.partial(object.__setattr__, self)
        set_("n_distractors", _check_count(self.n_distractors, MAX_DISTRACTORS))
        set_("distractor_sampler", _check_name("distractor_sampler", self.distractor_sampler, DISTRACTOR_SAMPLERS))
        set_("split", _check_name("split", self.split, tuple(SPLITS)))
        most = most_distractors(self.split)
        if self.distractor_range[1] > most:
            raise TaskError(f"n_distractors: split {self.split!r} has items for at most {most} distractors in some "
                            f"scenes, got {self.n_distractors!r}")
        check_wording(self.wording, self.split)
        set_("wording", str(self.wording))

    @property
    def distractor_range(self) -> tuple[int, int]:
        """The fewest and the most distractors a scene gets (equal for a count)."""
        count = self.n_distractors
        return count if isinstance(count, tuple) else (count, count)

    def to_json(self, omit_defaults: bool = False) -> dict[str, Any]:
        """Plain JSON: ``n_distractors`` a count or ``[low, high]``, the three names or the sentence.

        ``omit_defaults``: leave out the sampler, wording and split where they are labkit 0.4's (what
        a dataset's meta.json and a training run's settings record, so older ones still match).
        """
        count = self.n_distractors
        out = {"n_distractors": list(count) if isinstance(count, tuple) else count,
               "distractor_sampler": self.distractor_sampler, "wording": self.wording, "split": self.split}
        if omit_defaults:
            out = {key: value for key, value in out.items() if key not in TASK_DEFAULTS or value != TASK_DEFAULTS[key]}
        return out

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Task:
        """The task :meth:`to_json` wrote, or the one a record labkit stored holds; missing settings are defaults.

        Records read: a dataset's ``meta.json`` (and its ``settings``), ``evaluate``'s result JSON, a
        generalization row or training record (``task``, beside the training's ``split``), a training
        run's settings (``validation_task``, else its ``n_distractors``), ``history.json`` and a
        checkpoint's extras (their ``settings``), a Table 2 row (no task: the defaults). A record's
        other keys are ignored; the task's settings are validated as :class:`Task` does.
        """
        if not isinstance(data, Mapping):
            raise TaskError(f"a stored task is a JSON object with some of {', '.join(TASK_KEYS)}, got {shown(data)}")
        stored = _stored_task(data)
        return cls(**{key: stored[key] for key in TASK_KEYS if key in stored})

    @classmethod
    def from_cli(cls, args: argparse.Namespace) -> Task:
        """The task of parsed :func:`add_task_options` (``distractors``, ``distractor_sampler``, ``wording``, ``split``)."""
        return cls(args.distractors, args.distractor_sampler, args.wording, args.split)

    def describe(self) -> str:
        """One line: ``0-4 distractors (mixed), wording seen, split items-train``."""
        low, high = self.distractor_range
        count = f"{low}-{high}" if isinstance(self.n_distractors, tuple) else f"{low}"
        plural = "" if count == "1" else "s"
        wording = self.wording if self.wording in WORDINGS else repr(self.wording)  # a sentence of one's own, quoted
        return f"{count} distractor{plural} ({self.distractor_sampler}), wording {wording}, split {self.split}"


def _stored_task(data: Mapping[str, Any]) -> Mapping[str, Any]:
    """Where in a stored record its task's settings are (see :meth:`Task.from_json`)."""
    if "validation_task" in data:  # a training run's settings, its task beyond labkit 0.4's
        if not isinstance(data["validation_task"], Mapping):
            raise TaskError(f"validation_task is a JSON object of task settings, got {shown(data['validation_task'])}")
        return data["validation_task"]
    task = data.get("task")
    if isinstance(task, Mapping):  # a generalization row; a training record keeps its split beside the task
        return {"split": data["split"], **task} if "split" in data and "split" not in task else task
    if not any(key in data for key in TASK_KEYS) and isinstance(data.get("settings"), Mapping):
        return _stored_task(data["settings"])  # meta.json, history.json, a checkpoint's extras, a Table 2 row
    return data


def resolve_task(task: Task | None = None, **settings: Any) -> Task:
    """``task``, or a :class:`Task` of ``settings`` (those that are None left at their defaults); never both."""
    given = {key: value for key, value in settings.items() if value is not None}
    if task is None:
        return Task(**given)
    if not isinstance(task, Task):
        raise TypeError(f"task must be a labkit.tasks.Task, got {type(task).__name__}")
    if given:
        raise TypeError(f"give the task as task=Task(...) or as {', '.join(given)}, not both")
    return task


# --------------------------------------------------------------------------- command line


def parse_distractors(text: str) -> int | tuple[int, int]:
    """``"N"`` or ``"LOW-HIGH"`` (a range drawn per episode), as the command line's ``--distractors`` takes it.

    Only the form is read here; whether the values are valid, :class:`Task` says.
    """
    try:
        parts = [int(part) for part in str(text).split("-")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        return parts[0]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise TaskError(f"distractors is a count N or a range LOW-HIGH (e.g. 0-4), got {shown(text)}")


def _distractors_argument(text: str) -> int | tuple[int, int]:
    try:
        return parse_distractors(text)
    except TaskError as error:  # argparse shows only this error's message
        raise argparse.ArgumentTypeError(str(error)) from None


def add_distractors_option(parser: argparse.ArgumentParser, ranges: bool, default: int | None = DEFAULT_DISTRACTORS,
                           help: str | None = None) -> None:
    """``--distractors N`` (with ``ranges``: also ``LOW-HIGH``), read as :func:`parse_distractors` reads it.

    Only the form is checked here; the :class:`Task` made of it says whether the values are valid.
    """
    said = f"distractors per scene, 0-{MAX_DISTRACTORS}" + (", or a range LOW-HIGH drawn per episode" if ranges else "")
    parser.add_argument("--distractors", type=_distractors_argument if ranges else int, default=default,
                        help=help or said + " (default: %(default)s)")


def add_task_options(parser: argparse.ArgumentParser, ranges: bool) -> None:
    """``--distractors`` (with ``ranges``: also ``LOW-HIGH``), ``--lookalikes``, ``--distractor-sampler``,
    ``--wording``, ``--split``; :meth:`Task.from_cli` makes their :class:`Task` (after parsing, so a bad
    value is the command's error, not argparse's)."""
    add_distractors_option(parser, ranges)
    parser.add_argument("--lookalikes", action="store_const", const="lookalike", dest="distractor_sampler",
                        default=TASK_DEFAULTS["distractor_sampler"],
                        help="distractors that share a color or a shape with the named object or container")
    parser.add_argument("--distractor-sampler", choices=DISTRACTOR_SAMPLERS, dest="distractor_sampler",
                        help="random (default), lookalike (= --lookalikes), or mixed: either, even odds per episode")
    parser.add_argument("--wording", default=TASK_DEFAULTS["wording"], metavar="|".join(WORDINGS) + "|SENTENCE",
                        help="template (default): the paper's sentence; seen: the wordings training may use; "
                             "held-out: wordings no training uses; or one of your own with {pick} and {place}, "
                             "e.g. 'move the {pick} to the {place}'")
    parser.add_argument("--split", choices=list(SPLITS), default=TASK_DEFAULTS["split"],
                        help="which object x container pairs the episodes ask for (default: all)")
