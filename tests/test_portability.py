"""Issue 22: labkit assumes no Linux. The fallbacks for macOS and Windows, exercised on any OS.

Each test takes away what another platform lacks (a module, ``signal.SIGALRM``, /proc) or makes
a call fail the way it fails there (``os.replace`` on Windows while the target is open), and
checks what labkit does instead.
"""

from __future__ import annotations

import errno
import math
import os
import signal
import subprocess
import sys
import types
from pathlib import Path

import pytest

from labkit import atomic, episodes
from labkit.atomic import atomic_write, write_text

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- atomic writes


def _failing_replace(monkeypatch: pytest.MonkeyPatch, failures: int | None,
                     error: type[OSError] = PermissionError) -> list[tuple]:
    """os.replace raising ``error`` the first ``failures`` times (None: always); returns the calls."""
    real, calls = os.replace, []

    def replace(src, dst, *args, **kwargs):
        calls.append((src, dst))
        if failures is None or len(calls) <= failures:
            code = errno.EACCES if error is PermissionError else errno.ENOSPC  # OSError(EACCES) is a PermissionError
            raise error(code, "[WinError 32] the file is being used by another process", str(dst))
        return real(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(atomic, "REPLACE_RETRY_DELAYS_S", (0.001, 0.002, 0.003, 0.004))
    return calls


def test_replace_is_retried_while_the_target_is_held_open(tmp_path, monkeypatch):
    target = tmp_path / "history.json"
    write_text(target, "old\n")
    calls = _failing_replace(monkeypatch, failures=3)
    write_text(target, "new\n")
    assert len(calls) == 4 and target.read_text() == "new\n"
    assert [p.name for p in tmp_path.iterdir()] == ["history.json"]


def test_replace_gives_up_after_a_bounded_number_of_attempts(tmp_path, monkeypatch):
    target = tmp_path / "last.pt"
    target.write_bytes(b"old checkpoint")
    calls = _failing_replace(monkeypatch, failures=None)
    with pytest.raises(PermissionError) as raised:
        with atomic_write(target) as f:
            f.write(b"new checkpoint")
    assert len(calls) == len(atomic.REPLACE_RETRY_DELAYS_S) + 1 == 5
    message = str(raised.value)
    assert str(target) in message and "after 5 attempts" in message and "another program" in message
    assert "being used by another process" in message  # the OS's own reason
    assert isinstance(raised.value.__cause__, PermissionError)
    assert target.read_bytes() == b"old checkpoint"  # the original is intact
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]  # and no temporary file is left


def test_other_replace_errors_are_not_retried(tmp_path, monkeypatch):
    calls = _failing_replace(monkeypatch, failures=None, error=OSError)  # ENOSPC here
    with pytest.raises(OSError, match="another process") as raised:
        write_text(tmp_path / "x.json", "{}\n")
    assert type(raised.value) is OSError and len(calls) == 1
    assert list(tmp_path.iterdir()) == []


def test_a_temp_file_that_cannot_be_removed_does_not_hide_the_error(tmp_path, monkeypatch):
    """Windows: a scanner holding the new temporary file makes its unlink fail too; the first error is raised."""
    _failing_replace(monkeypatch, failures=None)
    real_unlink = Path.unlink

    def unlink(self, missing_ok=False):
        raise PermissionError(errno.EACCES, "held by a scanner", str(self))

    monkeypatch.setattr(Path, "unlink", unlink)
    with pytest.raises(PermissionError, match="after 5 attempts"):
        write_text(tmp_path / "x.json", "{}\n")
    monkeypatch.setattr(Path, "unlink", real_unlink)
    for leftover in tmp_path.iterdir():
        leftover.unlink()


def test_files_are_opened_in_binary_mode_with_newline_line_ends(tmp_path, monkeypatch):
    """Windows: os.open without O_BINARY is a text-mode descriptor (\\n bytes become \\r\\n), and text
    mode writes os.linesep; both would make a file's bytes depend on the platform."""
    fake_binary = 1 << 30  # a bit no os.open flag uses; removed again before the real call
    monkeypatch.setattr(atomic, "O_BINARY", fake_binary)
    real_open, real_fdopen, flags, fdopen_kwargs = os.open, os.fdopen, [], []

    def spy_open(path, flag, *args, **kwargs):
        flags.append(flag)
        return real_open(path, flag & ~fake_binary, *args, **kwargs)

    def spy_fdopen(fd, *args, **kwargs):
        fdopen_kwargs.append(kwargs)
        return real_fdopen(fd, *args, **kwargs)

    monkeypatch.setattr(os, "open", spy_open)
    monkeypatch.setattr(os, "fdopen", spy_fdopen)
    write_text(tmp_path / "a.txt", "one\ntwo\n")
    with atomic_write(tmp_path / "b.bin") as f:
        f.write(b"\n\r\n\x00")
    assert all(flag & fake_binary for flag in flags) and len(flags) == 2
    assert fdopen_kwargs[0] == {"encoding": "utf-8", "newline": "\n"} and fdopen_kwargs[1] == {}
    assert (tmp_path / "a.txt").read_bytes() == b"one\ntwo\n"
    assert (tmp_path / "b.bin").read_bytes() == b"\n\r\n\x00"


def test_o_binary_is_the_platforms():
    assert atomic.O_BINARY == getattr(os, "O_BINARY", 0)
    assert atomic.O_BINARY != 0 or os.name != "nt"


# --------------------------------------------------------------------------- modules Windows lacks


def test_every_labkit_module_imports_without_the_posix_only_modules():
    """Windows has no resource, fcntl, grp or pwd: every labkit module must import without them.

    IPython (labkit.widgets imports it) is imported first: it picks its POSIX or Windows helpers by
    os.name, and its POSIX ones need fcntl and termios; what is tested is labkit's own imports.
    """
    code = ("import sys, pkgutil, importlib\n"
            "import IPython.utils.process\n"
            "for name in ('resource', 'fcntl', 'grp', 'pwd', 'termios'): sys.modules[name] = None\n"
            "import labkit\n"
            "names = [m.name for m in pkgutil.walk_packages(labkit.__path__, 'labkit.')]\n"
            "for name in names: importlib.import_module(name)\n"
            "from labkit import episodes\n"
            "assert episodes.resource is None\n"
            "peak = episodes.peak_rss_mib()\n"
            "assert peak > 0 or peak != peak, peak\n"  # a number, or NaN where nothing tells
            "print(len(names), 'modules')\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert int(done.stdout.split()[0]) >= 30


def test_peak_rss_on_windows_asks_the_win32_api(monkeypatch):
    monkeypatch.setattr(episodes, "resource", None)
    monkeypatch.setattr(episodes, "sys", types.SimpleNamespace(platform="win32"))
    monkeypatch.setattr(episodes, "_windows_peak_working_set", lambda: 300 * 2**20)
    assert episodes.peak_rss_mib() == 300.0

    def unavailable():
        raise OSError("GetProcessMemoryInfo failed")

    monkeypatch.setattr(episodes, "_windows_peak_working_set", unavailable)
    assert math.isnan(episodes.peak_rss_mib())  # a number the summary can print, not a crash


def test_peak_rss_on_macos_is_ru_maxrss_in_bytes(monkeypatch):
    fake = types.SimpleNamespace(RUSAGE_SELF=0, getrusage=lambda who: types.SimpleNamespace(ru_maxrss=512 * 2**20))
    monkeypatch.setattr(episodes, "resource", fake)
    monkeypatch.setattr(episodes, "sys", types.SimpleNamespace(platform="darwin"))
    assert episodes.peak_rss_mib() == 512.0  # /proc is not read off Linux


@pytest.mark.skipif(sys.platform != "win32", reason="the Win32 API")
def test_windows_peak_working_set_is_read():
    assert episodes._windows_peak_working_set() > 2**20


# --------------------------------------------------------------------------- the checks' time limit


def test_the_time_limit_falls_back_where_there_is_no_sigalrm(monkeypatch, capsys):
    """Windows: no SIGALRM (nor setitimer). A check then runs without a limit, and sets no handler."""
    from labkit.course import checks
    from labkit.course.checks import common
    from labkit.stats import success_interval

    def untouchable(*args):
        raise AssertionError("the fallback must not set an alarm")

    for name in ("setitimer", "getitimer"):  # the limit needs no alarm (labkit 0.7: a watched thread)
        monkeypatch.setattr(signal, name, untouchable)
    monkeypatch.delattr(signal, "SIGALRM", raising=False)
    assert not hasattr(signal, "SIGALRM")
    checks.check_success_interval(success_interval)
    assert "cases pass" in capsys.readouterr().out

    @common.time_limit(0.01)
    def slow(x):
        import time

        time.sleep(0.05)  # past the limit: nothing stops it, and it returns
        return x + 1

    assert slow(1) == 2


# --------------------------------------------------------------------------- worker processes


def test_collection_workers_are_spawned_on_every_platform(tmp_path, monkeypatch):
    """fork is Linux's default before Python 3.14, and pybullet's state does not survive it."""
    from labkit import demos

    context = demos._WorkerContext()
    assert context.get_start_method() == "spawn" and episodes.WorkerProcess._start_method == "spawn"
    seen = {}

    class NoPool:
        def __init__(self, workers, mp_context=None, **kwargs):
            seen.update(workers=workers, context=mp_context)
            raise RuntimeError("stop here")

    monkeypatch.setattr(demos, "ProcessPoolExecutor", NoPool)
    with pytest.raises(RuntimeError, match="stop here"):
        next(demos._attempt_results(iter([0]), {}, tmp_path, 0, 2, {}))
    assert seen["workers"] == 2 and isinstance(seen["context"], demos._WorkerContext)
    assert seen["context"].get_start_method() == "spawn"


# --------------------------------------------------------------------------- paths


def test_the_asset_cache_defaults_to_the_home_folder(tmp_path, monkeypatch):
    from labkit import assets

    monkeypatch.delenv("LABKIT_CACHE", raising=False)
    monkeypatch.setattr(Path, "home", staticmethod(lambda: tmp_path))
    assert assets.cache_dir() == tmp_path / ".cache" / "labkit" / "assets"
    monkeypatch.setenv("LABKIT_CACHE", str(tmp_path / "elsewhere"))
    assert assets.cache_dir() == tmp_path / "elsewhere" / "assets"


# --------------------------------------------------------------------------- torchrun


@pytest.mark.parametrize("nccl, backend", [(True, "nccl"), (False, "gloo")])
def test_gpus_join_with_gloo_where_torch_has_no_nccl(monkeypatch, nccl, backend):
    """Windows and macOS builds of torch have no nccl: a CUDA process group then uses gloo."""
    import torch
    import torch.distributed as dist

    from labkit import distributed

    joined = []
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setattr(torch.cuda, "set_device", lambda device: None)
    monkeypatch.setattr(dist, "is_initialized", lambda: False)
    monkeypatch.setattr(dist, "is_nccl_available", lambda: nccl)
    monkeypatch.setattr(dist, "init_process_group", lambda name: joined.append(name))
    group, device = distributed.join(torch.device("cuda"), batch_size=8)
    assert joined == [backend] and device == torch.device("cuda", 1) and (group.rank, group.size) == (1, 2)


def test_the_command_line_prints_symbols_on_a_console_that_cannot_encode_them(tmp_path):
    """A Windows console or pipe in cp1252 cannot encode ✓ or ≥: the CLI escapes them instead of crashing."""
    import subprocess
    import sys

    code = "import sys; from labkit.__main__ import main; main(['--help']); print('\\u2713 \\u2265')"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, env={**__import__("os").environ,
                          "PYTHONIOENCODING": "cp1252"}, timeout=60)
    assert done.returncode == 0, done.stderr.decode(errors="replace")
    assert b"\\u2713 \\u2265" in done.stdout
