"""Checks of integer and path settings, one message style for the library and the command line.

Why this exists: every count (episodes, epochs, workers, budgets, …), every seed and every path
a command reads or writes used to be checked by hand, each check with its own wording, and some
not at all: a command ran for an hour and then failed on a setting it could have refused at once.
Here each check is written once and says what is valid: ``epochs must be a positive integer (at
least 1), got 0``. The library calls the checks directly (:class:`SettingError`, a ValueError);
the command line uses the integer checks as argparse ``type=`` (:func:`cli_int`; argparse prints
the message after ``argument --epochs:``) and the path checks right after parsing
(:func:`check_paths`), and :class:`Parser` keeps every refusal to one line, exit status 2.

The checks look and never write: an output path is refused when its folder is missing or not
writable, before any work starts, and nothing is created until the work writes it (atomically,
:mod:`labkit.atomic`).
"""

from __future__ import annotations

import argparse
import math
import numbers
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

#: The largest count: numpy's and torch's int64, which hold labkit's counts.
MAX_INT = 2**63 - 1
#: The largest seed: what ``torch.manual_seed`` takes (numpy's SeedSequence takes any non-negative int).
MAX_SEED = 2**64 - 1

_WHOLE_NUMBER = re.compile(r"[+-]?[0-9]+")
#: Digits beyond which a number's text is refused unread (Python refuses to read over 4300 of them).
MAX_DIGITS = 40
#: Characters of a refused value a message quotes (a longer one is cut short).
SHOWN_CHARS = 200


class SettingError(ValueError, argparse.ArgumentTypeError):
    """A setting that is not valid; the message says what is (argparse prints it as it is)."""


def _refuse(name: str, valid: str, value: object, why: str = "") -> NoReturn:
    """Raise ``<name> must be <valid>, got <value> (<why>)``; no name: the message starts at "must"."""
    said = f"{name} must be" if name else "must be"
    raise SettingError(f"{said} {valid}, got {shown(value)}" + (f" ({why})" if why else ""))


def is_int(value: object) -> bool:
    """A whole number as a setting may be: a Python or numpy integer, never a bool (``True`` is not 1 setting)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def shown(value: object) -> str:
    """``repr(value)``, cut short if long; a huge integer by its size (Python will not print over 4300 digits)."""
    if isinstance(value, numbers.Integral) and not isinstance(value, bool) and abs(int(value)) >= 10**MAX_DIGITS:
        return f"an integer of {int(value).bit_length()} bits"
    text = repr(value)
    return text if len(text) <= SHOWN_CHARS else f"{text[:SHOWN_CHARS]}..."


def _written(number: int) -> str:
    """``2**63 - 1`` rather than 9223372036854775807."""
    return f"2**{number.bit_length()} - 1" if number >= 2**32 and number & (number + 1) == 0 else str(number)


def int_rule(least: int, most: int = MAX_INT, too_large: bool = False) -> str:
    """What an integer setting from ``least`` to ``most`` may be, in words (the ceiling of a count: ``too_large``)."""
    if most != MAX_INT or least not in (0, 1):
        return f"an integer from {least} to {_written(most)}"
    kind = "a positive integer" if least == 1 else "a non-negative integer"
    return f"{kind} (at least {least}" + (f", at most {_written(MAX_INT)})" if too_large else ")")


def int_in_range(value: object, name: str, least: int, most: int = MAX_INT) -> int:
    """``value`` as an int if it is a whole number (not a bool, not a float) from ``least`` to ``most``."""
    if not isinstance(value, numbers.Integral) or isinstance(value, bool) or not least <= value <= most:
        _refuse(name, int_rule(least, most, too_large=isinstance(value, numbers.Integral) and value > MAX_INT), value)
    return int(value)


def positive_int(value: object, name: str = "value") -> int:
    """``value`` as an int if it is a whole number of at least 1 (a count of something)."""
    return int_in_range(value, name, 1)


def non_negative_int(value: object, name: str = "value") -> int:
    """``value`` as an int if it is a whole number of at least 0 (a seed, a count that may be none)."""
    return int_in_range(value, name, 0)


def seed_int(value: object, name: str = "seed") -> int:
    """``value`` as an int if it is a seed: a whole number from 0 to :data:`MAX_SEED`."""
    return int_in_range(value, name, 0, MAX_SEED)


def number_in_interval(value: object, name: str, low: float = 0.0, high: float = 1.0, open_low: bool = False,
                       open_high: bool = False) -> float:
    """``value`` as a float in the interval from ``low`` to ``high`` (each end open or closed), or a
    :class:`SettingError` saying what is valid (a bool, NaN or infinity is no number here)."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(float(value))
    if ok:
        v = float(value)
        ok = (v > low if open_low else v >= low) and (v < high if open_high else v <= high)
    if not ok:
        interval = f"{'(' if open_low else '['}{low:g}, {high:g}{')' if open_high else ']'}"
        raise SettingError(f"{name} must be a number in {interval}, got {shown(value)}")
    return float(value)


def existing_folder(path: str | os.PathLike, name: str = "folder") -> Path:
    """``path`` if it is a folder that exists."""
    path = Path(path)
    if not path.is_dir():
        _refuse(name, "an existing folder", str(path), "a file" if path.exists() else "nothing is there")
    return path


def existing_file(path: str | os.PathLike, name: str = "file") -> Path:
    """``path`` if it is a file that exists."""
    path = Path(path)
    if not path.is_file():
        _refuse(name, "an existing file", str(path), "a folder" if path.is_dir() else "nothing is there")
    return path


def _writable_folder(folder: Path) -> str:
    """Why ``folder`` cannot take a new file; "" if it can."""
    if not folder.exists():
        return f"{folder} does not exist"
    if not folder.is_dir():
        return f"{folder} is a file, not a folder"
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"{folder} is not writable"
    return ""


def output_file(path: str | os.PathLike, name: str = "output file") -> Path:
    """``path`` if a file can be written there: not a folder, in an existing writable folder."""
    path = Path(path)
    valid = "a file path in an existing, writable folder"
    if path.is_dir():
        _refuse(name, valid, str(path), "it is a folder")
    why = _writable_folder(path.parent)
    if why:
        _refuse(name, valid, str(path), why)
    if path.exists() and not os.access(path, os.W_OK):
        _refuse(name, valid, str(path), "it is read-only")
    return path


def output_folder(path: str | os.PathLike, name: str = "output folder") -> Path:
    """``path`` if it is a writable folder, or one that can be made: its nearest existing parent is."""
    path = Path(path)
    valid = "a writable folder, or one that can be created"
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if existing == path and not path.is_dir():
        _refuse(name, valid, str(path), "it is a file")
    why = _writable_folder(existing)
    if why:
        _refuse(name, valid, str(path), why)
    return path


def cli_int(least: int = 1, most: int = MAX_INT) -> Callable[[str], int]:
    """An argparse ``type=``: the option's text as a whole number from ``least`` to ``most``."""

    def parse(text: str) -> int:
        if not _WHOLE_NUMBER.fullmatch(text.strip()):
            _refuse("", int_rule(least, most), text)  # "1.5", "1e3", "nan", "true", ""
        if len(text.strip()) > MAX_DIGITS:
            too_large = not text.strip().startswith("-")
            _refuse("", int_rule(least, most, too_large), f"{text.strip()[:MAX_DIGITS]}...")
        return int_in_range(int(text), "", least, most)

    parse.__name__ = f"int_from_{least}"
    return parse


def check_paths(parser: argparse.ArgumentParser, args: argparse.Namespace,
                **checks: Callable[[str | os.PathLike, str], Path]) -> None:
    """After parsing, each path option ``dest=check`` (:func:`existing_folder`, :func:`output_file`, …), in place.

    The options' values become Paths (a list for ``nargs``); a refused one is the parser's error (one
    line, exit 2). After parsing, not as ``type=``: argparse's own refusals (a bad ``--device``) come first.
    """
    for dest, check in checks.items():
        value = getattr(args, dest)
        if value is None:
            continue
        try:
            setattr(args, dest, [check(v, "") for v in value] if isinstance(value, list) else check(value, ""))
        except SettingError as error:
            parser.error(f"argument --{dest.replace('_', '-')}: {error}")


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose refusals are one line on stderr, ``<prog>: error: <what is valid>``, exit 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def refuse(error: BaseException | str) -> int:
    """Print ``error: <message>`` as one line on stderr; the exit status of a refused setting (2)."""
    print(f"error: {' '.join(str(error).split())}", file=sys.stderr)
    return 2
