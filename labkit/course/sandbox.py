"""Seal a forked grading child: no file it can write, no socket, no process but itself to reach.

Why this exists: :mod:`labkit.course.isolation` runs a student's code in a child forked from the
grading process, so that nothing the code does in memory reaches the process that judges it. The
child still holds what the fork gave it: the parent's open files and sockets (a Jupyter kernel's,
whose key it could read), the right to write the files the grader reads later (labkit's modules,
the cache), to signal or trace its parent, and to fork a grandchild that outlives the call.
:func:`seal` takes all of that away before any student code runs, and nothing in the child can
give it back (a seccomp filter cannot be lifted, ``no_new_privs`` holds across ``execve``):

- every file descriptor but the child's own pipes is closed; 0, 1 and 2 are ``/dev/null``;
- shared writable memory mappings (the only memory a fork shares with its parent) are unmapped;
- a seccomp filter refuses (``EPERM``) opening a file for writing and every call that changes the
  file system, sockets, ``ptrace`` and reading or writing another process's memory, taking another
  process's file descriptors, attaching SysV shared memory, new processes (only threads may be
  created: ``clone3`` answers ``ENOSYS``, so the C library falls back to ``clone``) and signals to
  any process but the child itself.

What it leaves: reading any file the grader can read, using CPU and memory until the caller's
time limit ends the child. Linux on x86-64 only (Gradescope's machines); :func:`available` says
whether this machine is one.
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys

__all__ = ["available", "seal", "DENIED_SYSCALLS", "WRITE_FLAGS"]

#: x86-64 system calls the filter refuses outright (numbers from Linux's syscall_64.tbl).
DENIED_SYSCALLS: dict[str, int] = {
    "shmat": 30, "socket": 41, "connect": 42, "socketpair": 53, "fork": 57, "vfork": 58, "kill": 62,
    "truncate": 76, "ftruncate": 77, "rename": 82, "mkdir": 83, "rmdir": 84, "creat": 85, "link": 86,
    "unlink": 87, "symlink": 88, "chmod": 90, "fchmod": 91, "chown": 92, "fchown": 93, "lchown": 94,
    "ptrace": 101, "rt_sigqueueinfo": 129, "utime": 132, "mknod": 133, "mount": 165, "umount2": 166,
    "setxattr": 188, "lsetxattr": 189, "fsetxattr": 190, "removexattr": 197, "lremovexattr": 198,
    "fremovexattr": 199, "tkill": 200, "utimes": 235, "mkdirat": 258, "mknodat": 259, "fchownat": 260,
    "futimesat": 261, "unlinkat": 263, "renameat": 264, "linkat": 265, "symlinkat": 266, "fchmodat": 268,
    "unshare": 272, "utimensat": 280, "fallocate": 285, "rt_tgsigqueueinfo": 297, "perf_event_open": 298,
    "name_to_handle_at": 303, "open_by_handle_at": 304, "setns": 308, "process_vm_readv": 310,
    "process_vm_writev": 311, "renameat2": 316, "bpf": 321, "copy_file_range": 326,
    "pidfd_send_signal": 424, "io_uring_setup": 425, "io_uring_enter": 426, "io_uring_register": 427,
    "openat2": 437, "pidfd_getfd": 438, "fchmodat2": 452,
}
#: ``open`` flags that write: O_WRONLY, O_RDWR, O_CREAT, O_TRUNC, O_APPEND (O_TMPFILE needs one of the first two).
WRITE_FLAGS = 0o1 | 0o2 | 0o100 | 0o1000 | 0o2000
_OPEN, _OPENAT, _CLONE, _CLONE3, _TGKILL, _PRLIMIT64 = 2, 257, 56, 435, 234, 302
_CLONE_THREAD = 0x00010000
_AUDIT_ARCH_X86_64 = 0xC000003E
_X32_BIT = 0x40000000
# seccomp and BPF constants (linux/seccomp.h, linux/filter.h, linux/prctl.h)
_RET_KILL_PROCESS, _RET_ALLOW = 0x80000000, 0x7FFF0000
_RET_EPERM, _RET_ENOSYS = 0x00050000 | 1, 0x00050000 | 38
_LD_ABS, _JEQ, _JSET, _RET = 0x20, 0x15, 0x45, 0x06
_PR_SET_NO_NEW_PRIVS, _PR_SET_SECCOMP, _SECCOMP_MODE_FILTER = 38, 22, 2
_NR, _ARCH = 0, 4


def _arg(k: int) -> int:
    """Offset of system-call argument ``k``'s low 32 bits in ``struct seccomp_data`` (little-endian)."""
    return 16 + 8 * k


class _Insn(ctypes.Structure):
    _fields_ = [("code", ctypes.c_ushort), ("jt", ctypes.c_ubyte), ("jf", ctypes.c_ubyte), ("k", ctypes.c_uint)]


class _Prog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.POINTER(_Insn))]


def available() -> bool:
    """Whether this machine can seal a child: Linux on x86-64, with ``os.fork``."""
    return sys.platform == "linux" and platform.machine() in ("x86_64", "AMD64") and hasattr(os, "fork")


def _program(pid: int) -> list[tuple[int, int, int, int]]:
    """The filter, as BPF instructions ``(code, jt, jf, k)``; ``pid``: the only process it may signal."""
    p = [(_LD_ABS, 0, 0, _ARCH), (_JEQ, 1, 0, _AUDIT_ARCH_X86_64), (_RET, 0, 0, _RET_KILL_PROCESS),
         (_LD_ABS, 0, 0, _NR), (_JSET, 0, 1, _X32_BIT), (_RET, 0, 0, _RET_EPERM)]
    for nr in sorted(DENIED_SYSCALLS.values()):
        p += [(_JEQ, 0, 1, nr), (_RET, 0, 0, _RET_EPERM)]
    p += [(_JEQ, 0, 1, _CLONE3), (_RET, 0, 0, _RET_ENOSYS)]

    def when(nr: int, arg: int, test: tuple[int, int], allowed_if_true: bool) -> list[tuple[int, int, int, int]]:
        """Block for system call ``nr``: load argument ``arg``, test it, allow or refuse; the number is reloaded after."""
        code, k = test
        yes, no = (_RET_ALLOW, _RET_EPERM) if allowed_if_true else (_RET_EPERM, _RET_ALLOW)
        return [(_JEQ, 0, 4, nr), (_LD_ABS, 0, 0, _arg(arg)), (code, 0, 1, k), (_RET, 0, 0, yes), (_RET, 0, 0, no)]

    p += when(_OPEN, 1, (_JSET, WRITE_FLAGS), allowed_if_true=False)
    p += when(_OPENAT, 2, (_JSET, WRITE_FLAGS), allowed_if_true=False)
    p += when(_CLONE, 0, (_JSET, _CLONE_THREAD), allowed_if_true=True)
    p += when(_TGKILL, 0, (_JEQ, pid), allowed_if_true=True)
    p += when(_PRLIMIT64, 0, (_JEQ, 0), allowed_if_true=True)
    return p + [(_RET, 0, 0, _RET_ALLOW)]


def _close_inherited(keep: set[int]) -> None:
    """Close every descriptor but ``keep`` (all above 2); 0, 1 and 2 become ``/dev/null``."""
    null = os.open(os.devnull, os.O_RDWR)
    for fd in (0, 1, 2):
        if fd != null:
            os.dup2(null, fd)
    bounds = [2, *sorted(keep), os.sysconf("SC_OPEN_MAX")]
    for low, high in zip(bounds, bounds[1:]):
        os.closerange(low + 1, high)  # the null descriptor among them, unless it is 0-2


def _unmap_shared() -> None:
    """Unmap every shared writable mapping (``rw-s`` in ``/proc/self/maps``): the memory a fork shares."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.munmap.argtypes = (ctypes.c_void_p, ctypes.c_size_t)
    with open("/proc/self/maps") as maps:
        lines = maps.read().splitlines()
    for line in lines:
        fields = line.split()
        if len(fields) >= 2 and fields[1].startswith("rw") and fields[1][3] == "s":
            start, end = (int(x, 16) for x in fields[0].split("-"))
            libc.munmap(start, end - start)


def seal(keep: set[int]) -> None:
    """Seal this (forked) process as the module docstring says, keeping descriptors ``keep``.

    Raises:
        OSError: the filter could not be installed (the caller must then not run the student's code).
    """
    _close_inherited(keep)
    _unmap_shared()
    program = _program(os.getpid())
    insns = (_Insn * len(program))(*[_Insn(*i) for i in program])
    prog = _Prog(len(program), insns)
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl.argtypes = (ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong)
    if libc.prctl(_PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_NO_NEW_PRIVS) failed")
    if libc.prctl(_PR_SET_SECCOMP, _SECCOMP_MODE_FILTER, ctypes.addressof(prog), 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_SECCOMP) failed")
