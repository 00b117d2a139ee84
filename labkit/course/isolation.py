"""Grading that a submission cannot talk into a pass: each call of an answer runs in a sealed child.

Why this exists: the graders once ran the student's answer cells in the kernel that then ran the
checks and the hidden tests, so a few lines in an answer cell (``checks.check_x = lambda f: None``,
a patched ``builtins``, a rebound name) passed every check. Now no student code runs in the
grading process at all:

- The grading kernel runs the instructor's cells only. In place of an answer cell it runs the
  instructor's stub of it (the student copy's cell: ``def my_x(...): raise NotImplementedError``)
  and then :func:`answer`, which binds each function the stub defines to an :class:`Isolated`
  holding the submitted cell's source as text. The kernel never executes that text.
- Each call of an :class:`Isolated` forks the grading process. The child seals itself
  (:func:`labkit.course.sandbox.seal`: no descriptor but its pipes, no shared memory, no file it
  can write, no socket, no other process to signal or trace, no new process), then executes the
  submitted cell in a copy of the notebook's globals and calls the student's function there with
  the arguments the check gave (already in its memory: nothing is copied in). Whatever the cell's
  top level or the function's body patches (labkit, ``builtins``, a check, another exercise's
  function, ``sys.exit``) is patched in the child's memory only, which ends with the call.
- What comes back is data: the child pickles its reply, and the grader reads it with an unpickler
  that builds only plain values (numbers, strings, bytes, ``None``, lists, tuples, dicts, sets,
  numpy arrays and scalars, tensors rebuilt from numpy arrays) and no other object, so no reply can
  run code in the grader or be an object that fools a comparison. An exception comes back as its
  type's name and message only. The check then judges the values in the grading process, which
  the student's code never ran in.
- An argument that is a function (a check's recorder, as ``check_dagger_loop`` passes) is called
  back in the grader with the child's arguments, read the same way, so the check sees those calls.

So a submission earns what its functions return, call by call, and nothing else; each exercise's
calls run its own answer cell only (another answer's function, called from inside a child, raises),
and the notebook's cells after an exercise use labkit's own version of it
(:func:`labkit.course.checks.exercise`), so no exercise's grade rests on another's answer.
What it does not stop: a child may read every file the grader can read (the bundle's instructor
notebook among them), use CPU until the caller's time limit, or call labkit's own reference
functions; it may make the grading process's cell fail (by exiting, looping, returning what cannot
be read), which scores 0, never more. Linux on x86-64 only (:func:`labkit.course.sandbox.available`).
"""

from __future__ import annotations

import ast
import builtins
import contextvars
import functools
import io
import os
import pickle
import select
import signal
import struct
import sys
import types
from collections.abc import Callable, Mapping, MutableMapping, Sequence
from typing import Any

from labkit.course import sandbox

__all__ = ["AnswerError", "Isolated", "answer", "cell_code", "defined_functions", "require_sandbox",
           "PRINTED_CHARS_MAX", "MAX_REPLY_BYTES", "SAFE_GLOBALS"]

#: The most characters of what one call printed that come back to the grader (the rest is dropped).
PRINTED_CHARS_MAX = 20_000
#: The largest reply (bytes) a child may send; a longer one is refused as an answer that cannot be read.
MAX_REPLY_BYTES = 1 << 30
#: Seconds between looks at the pipe while a child runs, so that a time limit or an interrupt stops it.
POLL_S = 0.05
#: The only classes and functions a reply may name (module, name): plain data, nothing that runs code.
SAFE_GLOBALS = frozenset({
    ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "complex"), ("builtins", "slice"),
    ("builtins", "range"), ("builtins", "bytearray"), ("collections", "OrderedDict"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    ("labkit.course.isolation", "_tensor"),
})
_HEADER = struct.Struct(">Q")
_IN_CHILD = False


class AnswerError(Exception):
    """What a student's function raised in its child, as the grader knows it: the type's name and message."""


def _exception(ename: Any, evalue: Any) -> BaseException:
    """The grader's exception for a child's ``(type name, message)``: NotImplementedError stays one (the hint)."""
    name = ename if isinstance(ename, str) and ename.isidentifier() else "Exception"
    message = evalue if type(evalue) is str else ""
    if name == "NotImplementedError":
        return NotImplementedError(message)
    base = getattr(builtins, name, None)
    bases: tuple[type, ...] = (AnswerError,)
    if isinstance(base, type) and issubclass(base, Exception):  # never SystemExit, KeyboardInterrupt
        bases = (base, AnswerError)
    try:
        return type(name, bases, {})(message)
    except TypeError:  # a builtin whose layout cannot be mixed in
        return type(name, (AnswerError,), {})(message)


def _tensor(values: Any, dtype: str, requires_grad: bool, grads: Any = ()) -> Any:
    """A tensor rebuilt from a reply's numpy array (bfloat16 travels as float32, which holds it exactly).

    ``grads``: ``(k, gradient)`` of each of the call's arguments that the child's tensor (a scalar) had
    a gradient for (argument ``k`` of :func:`_grad_leaves`): the tensor is rebuilt as its value plus
    ``sum((argument - argument.detach()) * gradient)``, which is zero but carries that gradient back
    to the grader's own argument, as the child's tensor did to the child's (``check_bc_loss`` asks).
    """
    import torch  # only a reply that holds a tensor needs it, and then the child had torch loaded

    tensor = torch.from_numpy(values.copy())
    wanted = getattr(torch, dtype.removeprefix("torch."), None)
    if isinstance(wanted, torch.dtype) and wanted != tensor.dtype:
        tensor = tensor.to(wanted)
    leaves = _LEAVES.get()
    links = [(leaves[k], g) for k, g in grads if type(k) is int and 0 <= k < len(leaves)] if grads else []
    if tensor.is_floating_point() and tensor.dim() == 0 and links:
        for leaf, grad in links:
            tensor = tensor + ((leaf - leaf.detach()) * torch.from_numpy(grad.copy()).to(leaf.dtype)).sum()
        return tensor
    return tensor.requires_grad_(bool(requires_grad)) if tensor.is_floating_point() else tensor


def _grad_leaves(values: Any, depth: int = 3) -> list[Any]:
    """The tensors among a call's arguments (in lists, tuples and dicts too) that want a gradient, in order."""
    torch = sys.modules.get("torch")
    if torch is None:
        return []
    if isinstance(values, torch.Tensor):
        return [values] if values.requires_grad and values.is_leaf else []
    if depth and isinstance(values, (list, tuple)):
        return [leaf for v in values for leaf in _grad_leaves(v, depth - 1)]
    if depth and isinstance(values, dict):
        return [leaf for v in values.values() for leaf in _grad_leaves(v, depth - 1)]
    return []


_LEAVES: contextvars.ContextVar[list[Any]] = contextvars.ContextVar("labkit_isolation_leaves", default=[])


class _Reader(pickle.Unpickler):
    """An unpickler that builds plain data only (:data:`SAFE_GLOBALS`)."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in SAFE_GLOBALS:
            raise pickle.UnpicklingError(f"a {module}.{name} cannot come back from an answer (only plain values can)")
        return super().find_class(module, name)

    def persistent_load(self, pid: Any) -> Any:
        raise pickle.UnpicklingError("no persistent references")


def _read_reply(data: bytes) -> Any:
    return _Reader(io.BytesIO(data)).load()


class _Writer(pickle.Pickler):
    """The child's pickler: tensors go as numpy arrays (a tensor's own pickle runs torch.load when read),
    a scalar with the gradients it has for the call's arguments (``leaves``)."""

    def __init__(self, file: Any, leaves: Sequence[Any] = ()) -> None:
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self.leaves = list(leaves)

    def reducer_override(self, obj: Any) -> Any:
        torch = sys.modules.get("torch")
        if torch is None or not isinstance(obj, torch.Tensor):
            return NotImplemented
        grads = []
        if obj.dim() == 0 and obj.requires_grad and obj.grad_fn is not None and self.leaves:
            found = torch.autograd.grad(obj, self.leaves, allow_unused=True, retain_graph=True)
            grads = [(k, g.detach().float().numpy()) for k, g in enumerate(found) if g is not None]
        values = obj.detach().cpu()
        dtype = str(values.dtype)
        if values.dtype == torch.bfloat16:
            values = values.float()
        return _tensor, (values.contiguous().numpy(), dtype, obj.requires_grad, grads)


def _dumps(obj: Any, leaves: Sequence[Any] = ()) -> bytes:
    buffer = io.BytesIO()
    _Writer(buffer, leaves).dump(obj)
    return buffer.getvalue()


def _write(fd: int, data: bytes) -> None:
    view = memoryview(_HEADER.pack(len(data)) + data)
    while view:
        view = view[os.write(fd, view):]


def _read_exactly(fd: int, n: int, wait: bool) -> bytes | None:
    """``n`` bytes from ``fd`` (None at end of file); ``wait``: poll, so that an interrupt or a stop gets in."""
    chunks, left = [], n
    while left:
        if wait:
            ready, _, _ = select.select([fd], [], [], POLL_S)
            if not ready:
                continue
        chunk = os.read(fd, min(left, 1 << 20))
        if not chunk:
            return None
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def _read_frame(fd: int, wait: bool = True) -> bytes | None:
    header = _read_exactly(fd, _HEADER.size, wait)
    if header is None:
        return None
    (size,) = _HEADER.unpack(header)
    if size > MAX_REPLY_BYTES:
        raise AnswerError(f"your function sent back more than {MAX_REPLY_BYTES >> 20} MiB")
    return _read_exactly(fd, size, wait)


class _Printed(io.TextIOBase):
    """The child's stdout and stderr: the first :data:`PRINTED_CHARS_MAX` characters, kept for the reply."""

    def __init__(self) -> None:
        self.parts: list[str] = []
        self.left = PRINTED_CHARS_MAX

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        text = str(text)
        if self.left > 0:
            self.parts.append(text[: self.left])
            self.left -= len(self.parts[-1])
        return len(text)


def _is_callback(value: Any) -> bool:
    """Whether an argument is called back in the grader: a plain function or method, not an object that is callable."""
    return isinstance(value, (types.FunctionType, types.MethodType, types.BuiltinFunctionType, functools.partial))


class Isolated:
    """A student's function as the grader holds it: each call runs the submitted cell in a sealed child.

    Looks like the stub it replaces (name, docstring, signature). ``isolated`` tells
    :func:`labkit.course.checks.exercise` to use labkit's own version in the notebook's later cells.
    """

    isolated = True

    def __init__(self, name: str, grade_id: str, code: str, namespace: Mapping[str, Any], stub: Any) -> None:
        if callable(stub):
            functools.update_wrapper(self, stub)
        self.name, self.grade_id, self.code, self.namespace = name, grade_id, code, namespace

    def __repr__(self) -> str:
        return f"<{self.name}, graded apart>"

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if _IN_CHILD:
            raise RuntimeError(f"{self.name} is another exercise's function: while graded, an answer runs with its "
                               "own cell only (the notebook's checks.exercise wrapper gives labkit's version)")
        out_r, out_w = os.pipe()
        in_r, in_w = os.pipe()
        sys.stdout.flush()
        pid = os.fork()
        if pid == 0:  # the child: never returns
            _child(self, args, kwargs, out_w, in_r)
        os.close(out_w)
        os.close(in_r)
        try:
            return self._serve(pid, out_r, in_w, [*args, *kwargs.values()])
        finally:
            for fd in (out_r, in_w):
                os.close(fd)
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            _reap(pid)

    def _serve(self, pid: int, out_r: int, in_w: int, given: Sequence[Any]) -> Any:
        """Answer the child's calls back, until its reply: the function's value, or its exception raised here."""
        while True:
            frame = _read_frame(out_r)
            if frame is None:
                raise AnswerError(f"{self.name}'s process ended before it returned ({_status(pid)})")
            token = _LEAVES.set(_grad_leaves(list(given)))
            try:
                reply = _read_reply(frame)
            except Exception as error:  # noqa: BLE001 - whatever a child sends, it is the answer's fault
                raise AnswerError(f"{self.name} returned a value the grader does not take back ({error}); "
                                  "return numbers, strings, lists, tuples, dicts, arrays or tensors") from None
            finally:
                _LEAVES.reset(token)
            kind = reply[0] if type(reply) is tuple and reply else None
            if kind == "call" and len(reply) == 4:
                _, index, call_args, call_kwargs = reply
                self._call_back(in_w, given, index, call_args, call_kwargs)
                continue
            printed = reply[-1] if type(reply) is tuple and type(reply[-1]) is str else ""
            if printed:
                print(printed, end="" if printed.endswith("\n") else "\n")
            if kind == "value" and len(reply) == 3:
                return reply[1]
            if kind == "raised" and len(reply) == 4:
                raise _exception(reply[1], reply[2])
            raise AnswerError(f"{self.name}'s process sent no answer the grader can read")

    @staticmethod
    def _call_back(in_w: int, given: Sequence[Any], index: Any, args: Any, kwargs: Any) -> None:
        """Run argument ``index`` (a function the check passed) here, and send its value to the child."""
        callbacks = [value for value in given if _is_callback(value)]
        try:
            if type(index) is not int or not 0 <= index < len(callbacks) or type(args) is not tuple \
                    or type(kwargs) is not dict or not all(type(k) is str for k in kwargs):
                raise AnswerError("a call back the grader cannot read")
            result: tuple = ("value", callbacks[index](*args, **kwargs))
        except Exception as error:  # noqa: BLE001 - the callback's error goes to the answer that called it
            result = ("raised", type(error).__name__, str(error))
        try:
            data = pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as error:  # noqa: BLE001
            data = pickle.dumps(("raised", type(error).__name__, str(error)))
        _write(in_w, data)


def _status(pid: int) -> str:
    """How a finished child ended, in words."""
    try:
        done, status = os.waitpid(pid, 0)
    except ChildProcessError:
        return "it was already reaped"
    if os.WIFSIGNALED(status):
        return f"killed by signal {os.WTERMSIG(status)}"
    return f"exit status {os.WEXITSTATUS(status)}" if os.WIFEXITED(status) else "it stopped"


def _reap(pid: int) -> None:
    try:
        os.waitpid(pid, 0)
    except ChildProcessError:  # already reaped by _status
        pass


def _child(fn: Isolated, args: tuple, kwargs: dict, out_w: int, in_r: int) -> None:
    """The forked child: seal, run the submitted cell and the call, send the reply, exit. Never returns."""
    global _IN_CHILD
    _IN_CHILD = True
    printed = _Printed()
    try:
        sys.stdout = sys.stderr = printed
        torch = sys.modules.get("torch")
        if torch is not None:
            torch.set_num_threads(1)  # libgomp's pool does not survive a fork: more threads hang
        sandbox.seal({out_w, in_r})
        namespace = dict(fn.namespace)
        exec(compile(fn.code, f"<your answer cell {fn.grade_id}>", "exec"), namespace)  # noqa: S102
        target = namespace.get(fn.name)
        if not callable(target):
            raise NameError(f"your answer cell does not define {fn.name}")
        stubs = iter(range(10**6))
        calls = [_call_back_stub(next(stubs), out_w, in_r) if _is_callback(a) else a for a in args]
        named = {k: _call_back_stub(next(stubs), out_w, in_r) if _is_callback(v) else v for k, v in kwargs.items()}
        reply: tuple = ("value", target(*calls, **named), "".join(printed.parts))
    except BaseException as error:  # noqa: BLE001 - everything an answer raises is its reply
        reply = ("raised", type(error).__name__, _text(error), "".join(printed.parts))
    try:
        data = _dumps(reply, _grad_leaves([*args, *kwargs.values()]))
    except BaseException as error:  # noqa: BLE001 - a value that cannot be pickled
        data = _dumps(("raised", "TypeError", f"the value cannot be sent back ({type(error).__name__}: "
                       f"{_text(error)})", ""))
    try:
        _write(out_w, data)
    finally:
        os._exit(0)


def _text(error: BaseException) -> str:
    try:
        return str(error)[:1000]
    except Exception:  # noqa: BLE001 - an exception whose str() fails
        return ""


def _call_back_stub(index: int, out_w: int, in_r: int) -> Callable[..., Any]:
    """In the child: a function that asks the grader to run its argument ``index`` and returns its value."""
    def call(*args: Any, **kwargs: Any) -> Any:
        _write(out_w, _dumps(("call", index, args, kwargs)))
        frame = _read_frame(in_r, wait=False)
        if frame is None:
            raise RuntimeError("the grader stopped answering")
        reply = pickle.loads(frame)  # the grader's own data
        if reply[0] == "raised":
            raise _exception(reply[1], reply[2])
        return reply[1]

    return call


def defined_functions(code: str) -> list[str]:
    """The functions an (instructor's) cell defines at its top level, in order."""
    try:
        body = ast.parse(code).body
    except SyntaxError:
        return []
    return [n.name for n in body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]


def require_sandbox() -> None:
    """Refuse to grade where a child cannot be sealed: grading there would not hold its guarantee.

    Raises:
        RuntimeError: not Linux on x86-64 (:func:`labkit.course.sandbox.available`).
    """
    if not sandbox.available():
        raise RuntimeError("labkit grades each answer in a sealed child process, which needs Linux on x86-64 "
                           "(Gradescope's machines); grade on such a machine")


def answer(namespace: MutableMapping[str, Any], grade_id: str, names: Sequence[str], code: str) -> None:
    """Bind each of ``names`` in ``namespace`` (the notebook's globals, where the stub defined them) to an
    :class:`Isolated` of the submitted cell ``code`` (never executed here).

    Raises:
        RuntimeError: this machine cannot seal a child (:func:`labkit.course.sandbox.available`).
    """
    require_sandbox()
    for name in names:
        namespace[name] = Isolated(name, grade_id, code, namespace, namespace.get(name))


def cell_code(stub: str, grade_id: str, code: str) -> str:
    """What the grading kernel runs for an answer cell: the instructor's ``stub``, then :func:`answer` on ``code``."""
    names = defined_functions(stub)
    return (f"{stub}\n\nimport labkit.course.isolation as _labkit_isolation\n"
            f"_labkit_isolation.answer(globals(), {grade_id!r}, {names!r}, {code!r})\ndel _labkit_isolation\n")
