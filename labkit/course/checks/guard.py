"""Run a student's function so that a check always ends, and keep what it prints to a screenful.

Why: a check calls the student's function, and an answer that loops forever would hang the
notebook's check cell with no word of why. labkit 0.6 stopped it with one SIGALRM, which an answer
looping inside a bare ``except:`` swallowed (and which Windows and other threads do not have).

Here the answer runs in a thread of its own, in this process, so it sees the notebook's objects as
they are (its globals, an env, a tensor; nothing is copied or pickled), while the check's thread
waits for it with a deadline: on every platform, from any thread, with no signal.

Stopping it at the deadline: CPython can raise an exception in another thread
(``PyThreadState_SetAsyncExc``), and the check's thread does, :class:`StopAnswer`. A bare
``except:`` can swallow that one, so the stop keeps coming: when the first :class:`StopAnswer` is
made in the answer's thread, it turns line tracing on there, and from then on every line the
answer runs asks for the stop again, lines of an ``except:`` block too, from where it escapes the
``try``. Until the deadline nothing is traced: an answer runs at full speed. What cannot be
stopped is one C call that never returns to Python (``time.sleep(1e9)``, ``sum(range(10**15))``):
after :data:`STOP_GRACE_S` the check gives up waiting, reports the time-out and says the answer
still runs (a daemon thread: restarting the kernel ends it).

What the answer prints goes to the check cell as it would, but only the first
:data:`PRINTED_CHARS_MAX` characters of a check's calls: a ``print`` in a loop could otherwise send
megabytes to the notebook. The rest is counted and reported in one line.
"""

from __future__ import annotations

import contextvars
import ctypes
import functools
import io
import os
import sys
import sysconfig
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

__all__ = ["StopAnswer", "Printed", "Answer", "run_answer", "STOP_GRACE_S", "PRINTED_CHARS_MAX"]

#: Seconds the check waits, after the deadline, for a stopped answer to end (microseconds usually;
#: more only for an answer inside one long C call).
STOP_GRACE_S = 1.0
#: Seconds between two stop requests while the check waits for a stopped answer.
STOP_RETRY_S = 0.01
#: Seconds the waiting thread sleeps at a time: short, so that Kernel > Interrupt (and Ctrl-C on
#: Windows, whose waits it does not interrupt) is seen at once.
WAIT_SLICE_S = 0.1
#: Stack of the answer's thread, as deep as a Linux main thread's: a deeply recursive answer then
#: ends in RecursionError, not in a crashed kernel (macOS gives a thread 512 KiB, Windows 1 MiB).
ANSWER_STACK_BYTES = 8 * 2**20
#: What a check's calls of the answer may print into the notebook (characters), a screenful or two.
PRINTED_CHARS_MAX = 5000


class StopAnswer(BaseException):
    """Raised inside the answer's thread at its deadline: a BaseException, so ``except Exception`` lets it through.

    Made in that thread (the interpreter makes it there), it turns on the tracing that keeps
    raising it, so that a bare ``except:`` cannot keep the answer running.
    """

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        if threading.get_ident() in _stopping:
            _trace_this_thread()


#: The threads whose answer is being stopped (thread idents).
_stopping: set[int] = set()


def _async_raiser() -> Callable[[int, int | None], int] | None:
    """CPython's ``PyThreadState_SetAsyncExc(thread id, exception class or NULL)``; None elsewhere (PyPy)."""
    if sys.implementation.name != "cpython":
        return None
    prototype = ctypes.PYFUNCTYPE(ctypes.c_int, ctypes.c_ulong, ctypes.c_void_p)  # holds the GIL, as the call needs
    return prototype(("PyThreadState_SetAsyncExc", ctypes.pythonapi))


_set_async_exc = _async_raiser()


def _ask_to_stop(ident: int) -> None:
    """Raise :class:`StopAnswer` in thread ``ident`` at its next bytecode boundary."""
    if _set_async_exc is not None:
        _set_async_exc(ident, id(StopAnswer))  # id() is the class object's address in CPython


def _keep_stopping(frame: Any, event: str, arg: Any) -> Any:
    """Trace function of a stopped answer's thread: each line the answer runs asks for the stop again.

    Only lines: a stop raised on an ``exception`` event would replace the one being raised. Not in
    this module, nor in the standard library (threading, weakref callbacks, the import system run
    there and must finish what they do), only in the answer's code and what it calls.
    """
    ident = threading.get_ident()
    if event == "line" and ident in _stopping and _answers_code(frame.f_code):
        _ask_to_stop(ident)  # raised at the next bytecode boundary, from this line of the answer
    return _keep_stopping


_OWN_FILE = __file__
_STDLIB_DIRS = tuple({os.path.normcase(sysconfig.get_paths()[key]) for key in ("stdlib", "platstdlib")})
_LIBRARY_DIRS = tuple({os.path.normcase(sysconfig.get_paths()[key]) for key in ("purelib", "platlib")})


@functools.lru_cache(maxsize=4096)
def _answers_code(code: Any) -> bool:
    """Whether a stop may be raised in ``code``: not this module's, not the standard library's, not frozen."""
    name = os.path.normcase(code.co_filename)
    if code.co_filename == _OWN_FILE or name.startswith("<frozen"):
        return False
    return not name.startswith(_STDLIB_DIRS) or name.startswith(_LIBRARY_DIRS)  # site-packages sits in the stdlib


def _trace_this_thread() -> None:
    """Trace every line this thread runs from now on: in the frames already running, and in new ones."""
    sys.settrace(_keep_stopping)
    frame = sys._getframe(1)
    while frame is not None:
        frame.f_trace = _keep_stopping
        frame = frame.f_back


class Printed(io.TextIOBase):
    """``sys.stdout`` while an answer runs: keeps the first characters of a check's budget, counts the rest."""

    def __init__(self, budget: list[int]) -> None:
        super().__init__()
        self._budget = budget  # [characters left to the check]; shared by its calls
        self.kept: list[str] = []
        self.dropped = 0

    encoding = "utf-8"

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        text = str(text)
        keep = text[: max(self._budget[0], 0)]
        if keep:
            self.kept.append(keep)
            self._budget[0] -= len(keep)
        self.dropped += len(text) - len(keep)
        return len(text)


@dataclass
class Answer:
    """What one call of an answer came to: its value or its exception, or that it ran out of time."""

    value: Any = None
    error: BaseException | None = None
    timed_out: bool = False
    still_running: bool = False  # out of time and not stopped (a long C call): left behind
    elapsed_s: float = 0.0
    dropped_chars: int = 0  # what it printed beyond the check's budget


@dataclass
class _Call:
    """One call of the answer, shared by the check's thread and the answer's."""

    fn: Callable[..., Any]
    args: tuple
    kwargs: dict
    grad_enabled: bool | None  # torch's grad mode where the check called (it is per thread)
    finished: bool = False
    value: Any = None
    error: BaseException | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)
    done: threading.Event = field(default_factory=threading.Event)

    def run(self) -> Any:
        if self.grad_enabled is None:
            return self.fn(*self.args, **self.kwargs)
        import torch  # already imported by the caller (grad_enabled says so): costs nothing

        with torch.set_grad_enabled(self.grad_enabled):
            return self.fn(*self.args, **self.kwargs)

    def finish(self, value: Any, error: BaseException | None) -> None:
        with self.lock:
            self.finished = True  # no stop is asked for after this
        self.value, self.error = value, error
        sys.settrace(None)
        _stopping.discard(threading.get_ident())
        if _set_async_exc is not None:
            _set_async_exc(threading.get_ident(), None)  # a stop asked for just before: not for us
        self.done.set()


def _work(call: _Call) -> None:
    """The answer's thread: run it, and hand over its value or its exception, whatever comes."""
    try:
        value, error = call.run(), None
    except BaseException as raised:  # noqa: BLE001 - the answer's own errors, and the stop: all handed over
        value, error = None, raised
    while not call.finished:
        try:
            call.finish(value, error)
        except StopAnswer as late:  # a stop that came as the answer ended: it ran out of time all the same
            value, error = None, late


def _grad_mode() -> bool | None:
    """torch's grad mode in this thread, or None when torch is not imported (then no answer uses it)."""
    torch = sys.modules.get("torch")
    return None if torch is None else bool(torch.is_grad_enabled())


def run_answer(fn: Callable[..., Any], args: tuple, kwargs: dict, timeout_s: float, budget: list[int]) -> Answer:
    """``fn(*args, **kwargs)`` in a thread of its own, stopped after ``timeout_s``; what it prints is kept to ``budget``.

    ``budget`` is ``[characters]`` the check's calls may still print, shared by them. The answer's
    exception, whatever it is, comes back in :attr:`Answer.error`; an interrupt of the waiting
    thread (Kernel > Interrupt) stops the answer and is raised again.
    """
    call = _Call(fn, args, kwargs, _grad_mode())
    context = contextvars.copy_context()  # the caller's context variables (numpy's error state, …)
    thread = threading.Thread(target=context.run, args=(_work, call), daemon=True,
                              name=f"labkit answer {getattr(fn, '__name__', '')}".rstrip())
    printed, stdout = Printed(budget), sys.stdout
    start = time.monotonic()
    sys.stdout = printed
    try:
        _start(thread)
        stopped = _wait(call, thread, start + max(timeout_s, 0.0))
    finally:
        sys.stdout = stdout
        if printed.kept and stdout is not None:  # None: no console (pythonw on Windows)
            stdout.write("".join(printed.kept))
    timed_out = stopped or isinstance(call.error, StopAnswer)
    return Answer(value=call.value, error=None if timed_out else call.error, timed_out=timed_out,
                  still_running=timed_out and not call.done.is_set(), elapsed_s=time.monotonic() - start,
                  dropped_chars=printed.dropped)


def _start(thread: threading.Thread) -> None:
    """Start ``thread`` with :data:`ANSWER_STACK_BYTES` of stack (a thread gets the size set when it starts)."""
    try:
        previous = threading.stack_size(ANSWER_STACK_BYTES)
    except (ValueError, RuntimeError):  # a platform that does not let it change: its default then
        thread.start()
        return
    try:
        thread.start()
    finally:
        threading.stack_size(previous)


def _wait(call: _Call, thread: threading.Thread, deadline: float) -> bool:
    """Wait for the answer until ``deadline`` (monotonic seconds); True when it had to be stopped."""
    try:
        while not call.done.wait(min(WAIT_SLICE_S, max(deadline - time.monotonic(), 0.0))):
            if time.monotonic() >= deadline:
                _stop(call, thread)
                return True
    except BaseException:  # Kernel > Interrupt while waiting: stop the answer too, then let it through
        _stop(call, thread)
        raise
    return False


def _stop(call: _Call, thread: threading.Thread) -> None:
    """Stop the answer's thread: ask until it ends, for :data:`STOP_GRACE_S` at most."""
    ident = thread.ident
    if ident is None:
        return
    _stopping.add(ident)
    give_up = time.monotonic() + STOP_GRACE_S
    while not call.done.is_set() and time.monotonic() < give_up:
        with call.lock:
            if not call.finished:
                _ask_to_stop(ident)
        call.done.wait(STOP_RETRY_S)
