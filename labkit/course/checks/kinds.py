"""What kind of value an answer returned, and whether it changed what it was given.

Why: a check compares an answer's value with the reference's, and a value of the wrong kind (None,
a generator, text, complex numbers, a tensor on the meta device, NaN) would otherwise break that
comparison with a raw exception, or pass it by accident. These helpers say what a value is in a
few words for the feedback, turn numbers into arrays without running the answer's own code (a
generator is not read, an unknown object is not converted), and take a snapshot of an answer's
inputs to tell whether it changed them in place: the notebook goes on using what it passed in.

torch is used only when it is already imported: an answer cannot return a tensor otherwise.
"""

from __future__ import annotations

import inspect
import reprlib
import sys
import types
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

__all__ = ["WrongKind", "shown", "is_lazy", "numbers", "tensor_values", "not_finite", "snapshot", "changed_argument",
           "SHOWN_CHARS_MAX"]

#: The longest a value is shown in feedback (characters): a huge answer is not echoed whole.
SHOWN_CHARS_MAX = 200
#: How deep a snapshot of an answer's inputs looks into nested lists and dicts.
SNAPSHOT_DEPTH_MAX = 6


class WrongKind(Exception):
    """A value is not the kind asked for; ``str()`` says what it is instead ("None", "a generator", …)."""


_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = SHOWN_CHARS_MAX
_REPR.maxlist = _REPR.maxtuple = _REPR.maxset = _REPR.maxfrozenset = _REPR.maxdeque = 12
_REPR.maxdict = 8
_REPR.maxlong = 60
_REPR.maxlevel = 4


def shown(value: Any) -> str:
    """``repr(value)`` for feedback, cut to :data:`SHOWN_CHARS_MAX` characters; short values as ``repr`` gives them."""
    text = _REPR.repr(value)
    return text if len(text) <= SHOWN_CHARS_MAX else text[: SHOWN_CHARS_MAX - 1] + "…"


def is_lazy(value: Any) -> bool:
    """A generator or another one-pass iterator: reading it runs the answer's code, and it is empty afterwards."""
    return isinstance(value, (types.GeneratorType, Iterator))


def _torch() -> Any:
    return sys.modules.get("torch")


def _kind(value: Any) -> str:
    """A few words for what ``value`` is, for a value that is not numbers."""
    if value is None:
        return "None"
    if is_lazy(value):
        return "a generator (it can be read only once)"
    if isinstance(value, (str, bytes)):
        return f"text {shown(value)}"
    return f"{type(value).__name__} {shown(value)}"


def _array_kind(array: np.ndarray) -> str | None:
    """Why an array's values are not numbers (None when they are)."""
    if array.dtype.kind == "c":
        return "complex numbers"
    if array.dtype.kind == "b":
        return "True/False values"
    if array.dtype.kind in "USa":
        return f"text {shown(array.tolist())}"
    if array.dtype.kind not in "iuf":
        return f"an array of {array.dtype} values"
    return None


def numbers(value: Any) -> np.ndarray:
    """``value`` (an array, a tensor, a list or tuple of numbers, a number) as float64; :class:`WrongKind` otherwise.

    The answer's own code is never run: a generator is not read, an object of another type is
    not converted.
    """
    torch = _torch()
    if torch is not None and isinstance(value, torch.Tensor):
        return tensor_values(value).numpy().astype(np.float64)
    if isinstance(value, (str, bytes)) or not isinstance(value, (np.ndarray, np.generic, list, tuple, int, float)):
        raise WrongKind(_kind(value))
    if isinstance(value, (list, tuple)) and any(is_lazy(v) or isinstance(v, (str, bytes)) for v in value):
        raise WrongKind(_kind(value))
    try:
        array = np.asarray(value)
    except (TypeError, ValueError):  # a ragged list
        raise WrongKind(f"{type(value).__name__} {shown(value)}, not a list of numbers") from None
    if array.dtype.kind == "O":
        try:
            array = array.astype(np.float64)
        except (TypeError, ValueError):
            raise WrongKind(f"{type(value).__name__} {shown(value)}, not a list of numbers") from None
    problem = _array_kind(array)
    if problem is not None:
        raise WrongKind(problem)
    return array.astype(np.float64)


def tensor_values(value: Any) -> Any:
    """A tensor's values as a detached float32 CPU tensor, for comparing; :class:`WrongKind` when it has none to compare.

    A tensor on a GPU is read there; one on the meta device, a sparse one, or complex or True/False
    values are a wrong kind.
    """
    torch = _torch()
    if torch is None or not isinstance(value, torch.Tensor):
        raise WrongKind(_kind(value))
    if value.device.type == "meta":
        raise WrongKind("a tensor on the meta device, which holds no values")
    if value.layout != torch.strided:
        raise WrongKind(f"a {str(value.layout).removeprefix('torch.')} tensor: return a dense one")
    if value.is_complex():
        raise WrongKind(f"a tensor of complex numbers (dtype {value.dtype})")
    if value.dtype == torch.bool:
        raise WrongKind("a tensor of True/False values")
    try:
        return value.detach().to("cpu", torch.float32)
    except (RuntimeError, TypeError, NotImplementedError) as error:
        raise WrongKind(f"a tensor on the {value.device} device that cannot be read ({error})") from None


def not_finite(values: Any) -> str | None:
    """"NaN" or "infinite values" where ``values`` (an array or tensor of numbers) has them, else None."""
    array = np.asarray(values.numpy() if hasattr(values, "numpy") else values, dtype=np.float64)
    if np.isnan(array).any():
        return "NaN (not a number)"
    if np.isinf(array).any():
        return "infinite values"
    return None


# --------------------------------------------------------------------------- inputs changed in place

_NOT_COMPARED = object()


def snapshot(value: Any, depth: int = 0) -> Any:
    """A copy of ``value`` to compare with later: arrays, tensors, lists, tuples, dicts and plain values.

    Other objects (an env, a module, a scene) are not compared: :data:`_NOT_COMPARED`.
    """
    torch = _torch()
    if depth > SNAPSHOT_DEPTH_MAX:
        return _NOT_COMPARED
    if isinstance(value, np.ndarray):
        return ("array", value.copy())
    if torch is not None and isinstance(value, torch.Tensor):
        return ("tensor", value.detach().clone()) if value.layout == torch.strided and value.device.type != "meta" \
            else _NOT_COMPARED
    if isinstance(value, (list, tuple)):
        return (type(value), [snapshot(v, depth + 1) for v in value])
    if isinstance(value, dict):
        return (dict, {k: snapshot(v, depth + 1) for k, v in value.items()})
    if value is None or isinstance(value, (str, bytes, int, float, complex, np.generic)):
        return ("value", value)
    return _NOT_COMPARED


def _changed(before: Any, value: Any) -> bool:
    """Whether ``value`` differs from its :func:`snapshot` ``before``."""
    if before is _NOT_COMPARED:
        return False
    kind, data = before
    if kind == "array":
        return not (isinstance(value, np.ndarray) and value.shape == data.shape and value.dtype == data.dtype
                    and _arrays_equal(value, data))
    if kind == "tensor":
        torch = _torch()
        return not (isinstance(value, torch.Tensor) and value.shape == data.shape and value.dtype == data.dtype
                    and bool(torch.equal(value.detach(), data)))
    if kind in (list, dict) or isinstance(kind, type) and issubclass(kind, tuple):
        if type(value) is not kind or len(value) != len(data):
            return True
        if kind is dict:
            return value.keys() != data.keys() or any(_changed(data[k], value[k]) for k in data)
        return any(_changed(b, v) for b, v in zip(data, value))
    try:
        return not (value is data or bool(value == data))
    except (TypeError, ValueError):
        return True


def _arrays_equal(a: np.ndarray, b: np.ndarray) -> bool:
    try:
        return bool(np.array_equal(a, b, equal_nan=True))
    except TypeError:  # object or text arrays: no NaN to speak of
        return bool(np.array_equal(a, b))


def changed_argument(fn: Callable[..., Any], args: tuple, kwargs: dict, before: tuple[list, dict]) -> str | None:
    """The name of the first argument the answer changed in place (``before``: :func:`snapshot` of each), or None."""
    before_args, before_kwargs = before
    for index, (was, value) in enumerate(zip(before_args, args)):
        if _changed(was, value):
            return _parameter_name(fn, index)
    for name, value in kwargs.items():
        if _changed(before_kwargs[name], value):
            return name
    return None


def _parameter_name(fn: Callable[..., Any], index: int) -> str:
    """The answer's own name for its positional argument ``index`` ("argument 2" when it has none)."""
    try:
        parameters = list(inspect.signature(fn).parameters.values())
    except (TypeError, ValueError):
        parameters = []
    positional = [p.name for p in parameters if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    return positional[index] if index < len(positional) else f"argument {index + 1}"
